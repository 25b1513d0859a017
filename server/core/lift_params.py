"""How a lift test is run and judged: :class:`LiftParams`, plain values (``server.sim.lift`` runs the test).

It lives here, beside the settings, because ``Settings.lift_params()`` builds one from the ``UFG_LIFT_*`` values:
the settings must not import the simulation (``server.sim`` imports the settings, not the other way round).
``server.sim.lift`` re-exports both names.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, overload

from server.errors import UserError


class LiftParamsError(UserError):
    code = "lift_params"


@dataclass(frozen=True)
class LiftParams:
    """How a lift test is run and judged (metres, seconds, degrees).

    ``timestep``: None = the scene's (0.002 s); ``control_every``: base target updates every so many steps.
    ``settle_s``: before the lift, this long with the hold weld off and the object's weight cancelled, so a grasp
    captured against the annotation weld first finds the balance of its own finger forces (0 = straight from the
    captured state, as the issue describes; the judged change still starts at the captured pose).
    ``stop_when_fallen``: end the test once the object has provably fallen out of the hand (the verdict, fail, can
    no longer change; see the module docstring).
    """

    height_m: float = 0.10
    lift_duration_s: float = 1.0
    hold_duration_s: float = 1.0
    max_translation_m: float = 0.05
    max_rotation_deg: float = 15.0
    timestep: float | None = None
    control_every: int = 1
    settle_s: float = 0.0
    stop_when_fallen: bool = True

    def validate(self) -> None:
        for name in ("lift_duration_s", "hold_duration_s", "max_translation_m", "max_rotation_deg"):
            if not getattr(self, name) > 0:
                raise LiftParamsError(f"lift parameter {name} must be > 0, got {getattr(self, name)}")
        if not math.isfinite(self.height_m) or abs(self.height_m) > 1.0:
            raise LiftParamsError(f"lift height must be a finite number of metres within +-1, got {self.height_m}")
        for name in ("lift_duration_s", "hold_duration_s"):  # 10 s = 5000 steps a phase: a typo, not a test
            if getattr(self, name) > 10.0:
                raise LiftParamsError(f"lift parameter {name} must be <= 10 s, got {getattr(self, name)}")
        if self.timestep is not None and not (0 < self.timestep <= 0.01):
            raise LiftParamsError(f"lift timestep must be in (0, 0.01] s, got {self.timestep}")
        if self.control_every < 1:
            raise LiftParamsError("control_every must be >= 1")
        if not (0.0 <= self.settle_s <= 5.0):
            raise LiftParamsError(f"settle_s must be in [0, 5] s, got {self.settle_s}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LiftParams:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)

    @overload
    @classmethod
    def of_record(cls, record: Any, default: LiftParams) -> LiftParams: ...
    @overload
    @classmethod
    def of_record(cls, record: Any, default: None = None) -> LiftParams | None: ...
    @classmethod
    def of_record(cls, record: Any, default: LiftParams | None = None) -> LiftParams | None:
        """The parameters a grasp record (a ``GraspRecord`` dict) was judged with, its ``lift_params``; ``default``
        when it has none (an empty or missing table)."""
        own = record.get("lift_params")
        return cls.from_dict(dict(own)) if isinstance(own, dict) and own else default
