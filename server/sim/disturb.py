"""The disturbance test: does a grasp hold the object against pushes from six directions?

The paper also judges "manipulation under predefined disturbances"; DexGraspBench applies forces along the six
world axes. From a captured state (the object free, the hand at its targets, the palm held where it is, gravity
on), an external force of ``force_x_weight`` times the object's weight pushes its centre of mass along +x, -x, +y,
-y, +z, -z in turn (each from the same captured state) for ``duration_s``; the grasp passes when in every direction
the object's pose relative to the palm changed by less than ``max_translation_m`` and ``max_rotation_deg``.

Public: :class:`DisturbParams`, :class:`DisturbResult`, :func:`disturbance_test`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from server.errors import UserError
from server.sim.scene import Scene, set_object_hold
from server.sim.session import SimState

DIRECTIONS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("+x", (1.0, 0.0, 0.0)), ("-x", (-1.0, 0.0, 0.0)), ("+y", (0.0, 1.0, 0.0)),
    ("-y", (0.0, -1.0, 0.0)), ("+z", (0.0, 0.0, 1.0)), ("-z", (0.0, 0.0, -1.0)),
)


class DisturbParamsError(UserError):
    code = "disturb_params"


@dataclass(frozen=True)
class DisturbParams:
    """How the disturbance test pushes (a multiple of the object's weight, for ``duration_s`` seconds, each of the
    six directions) and judges (metres, degrees, relative to the palm)."""

    force_x_weight: float = 1.0
    duration_s: float = 0.5
    max_translation_m: float = 0.02
    max_rotation_deg: float = 10.0

    def validate(self) -> None:
        if not 0 < self.force_x_weight <= 20:
            raise DisturbParamsError(f"force_x_weight must be in (0, 20], got {self.force_x_weight}")
        if not 0 < self.duration_s <= 5:
            raise DisturbParamsError(f"duration_s must be in (0, 5] s, got {self.duration_s}")
        if not (self.max_translation_m > 0 and self.max_rotation_deg > 0):
            raise DisturbParamsError("the disturbance limits must be > 0")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DisturbResult:
    """``passed`` when every direction held; per direction the translation (m) and rotation (deg) relative to the
    palm at the end of its push; ``reason`` names the directions that failed."""

    passed: bool
    params: DisturbParams
    translation_m: dict[str, float] = field(default_factory=dict)
    rotation_deg: dict[str, float] = field(default_factory=dict)
    reason: str = ""

    def to_dict(self) -> dict:
        return {"passed": self.passed, "params": self.params.to_dict(), "translation_m": dict(self.translation_m),
                "rotation_deg": dict(self.rotation_deg), "reason": self.reason}  # fmt: skip


def _relative(scene: Scene, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    Rp, pp = scene.palm_pose(data)
    return Rp.T @ data.xmat[scene.object_body_id].reshape(3, 3), Rp.T @ (data.xpos[scene.object_body_id] - pp)


def disturbance_test(scene: Scene, state: SimState, params: DisturbParams | None = None) -> DisturbResult:
    """Push the object of ``state`` from six directions (see the module docstring); the state is not changed."""
    params = params or DisturbParams()
    params.validate()
    model = scene.model
    data = mujoco.MjData(model)
    body = scene.object_body_id
    weight = float(model.body_mass[body] * np.linalg.norm(model.opt.gravity))
    n = max(1, round(params.duration_s / model.opt.timestep))
    trans, rot, failed = {}, {}, []
    for name, d in DIRECTIONS:
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = state.qpos, state.qvel, state.ctrl
        data.ctrl[scene.base_actuator_ids] = state.base_target  # the palm held where it was captured
        set_object_hold(scene, data, False)
        mujoco.mj_forward(model, data)
        R0, p0 = _relative(scene, data)
        data.xfrc_applied[body, :3] = params.force_x_weight * weight * np.asarray(d)
        mujoco.mj_step(model, data, nstep=n)
        mujoco.mj_forward(model, data)
        R1, p1 = _relative(scene, data)
        finite = bool(np.all(np.isfinite(data.qpos)))
        t = float(np.linalg.norm(p1 - p0)) if finite else float("inf")
        c = (np.trace(R0.T @ R1) - 1.0) / 2.0
        r = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))) if finite else float("inf")
        trans[name], rot[name] = round(t, 6), round(r, 4)
        if t >= params.max_translation_m or r >= params.max_rotation_deg:
            failed.append(f"{name}: moved {100 * t:.1f} cm, turned {r:.1f} deg")
    return DisturbResult(passed=not failed, params=params, translation_m=trans, rotation_deg=rot,
                         reason="; ".join(failed))  # fmt: skip
