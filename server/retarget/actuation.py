"""RTJ, robot joints to actuators: ``u = J+ theta``.

A hand's coupling matrix ``J`` (``n`` joints x ``m`` actuators, ``theta = J @ u``) is the identity for a fully actuated
hand and carries the linkage / tendon ratios for coupled joints (``server.robots.coupling.coupling_from_model`` reads
them from the model). RTJ inverts it with the Moore-Penrose pseudo-inverse ``J+`` (precomputed once), clips ``u`` to the
actuator ranges, and reports the residual ``||J u - theta||`` (radians): how far the requested joint angles are from
what the actuators can produce (zero when ``theta`` lies in the range of ``J`` and ``u`` is not clipped).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.retarget.errors import RetargetError


def _checked_coupling(J: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    J = np.asarray(J, dtype=float)
    ranges = np.asarray(ranges, dtype=float)
    if J.ndim != 2 or J.shape[1] == 0:
        raise RetargetError(f"coupling J has shape {J.shape}, expected (joints, actuators)", code="coupling")
    if ranges.shape != (J.shape[1], 2):
        raise RetargetError(
            f"actuator ranges have shape {ranges.shape}, expected ({J.shape[1]}, 2) for J of shape {J.shape}",
            code="shape",
        )
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(ranges))):
        raise RetargetError("coupling J or actuator ranges contain NaN or inf", code="nan")
    if np.any(ranges[:, 0] > ranges[:, 1]):
        raise RetargetError("actuator ranges have lower > upper", code="limits")
    return J, ranges


@dataclass(frozen=True)
class Actuation:
    """RTJ for one hand: ``J`` ``(n, m)``, ``actuator_ranges`` ``(m, 2)``, and the precomputed ``J_pinv`` ``(m, n)``."""

    J: np.ndarray
    actuator_ranges: np.ndarray
    J_pinv: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        J, ranges = _checked_coupling(self.J, self.actuator_ranges)
        object.__setattr__(self, "J", J)
        object.__setattr__(self, "actuator_ranges", ranges)
        object.__setattr__(self, "J_pinv", np.linalg.pinv(J))

    @classmethod
    def from_description(cls, desc: Any, calibration: Any = None) -> Actuation:
        """RTJ from ``desc.coupling`` and ``desc.actuator_ranges``; a calibration's ``J`` wins when it has one."""
        J = getattr(calibration, "J", None) if calibration is not None else None
        return cls(np.asarray(desc.coupling if J is None else J, dtype=float), np.asarray(desc.actuator_ranges))

    @property
    def n_joints(self) -> int:
        return int(self.J.shape[0])

    @property
    def n_actuators(self) -> int:
        return int(self.J.shape[1])

    def command(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actuator commands ``u`` ``(T, m)`` and residuals ``||J u - theta||`` ``(T,)`` for ``theta`` ``(T, n)``.

        A single ``(n,)`` frame gives ``(m,)`` and a scalar residual.
        """
        theta = np.asarray(theta, dtype=float)
        if theta.shape[-1] != self.n_joints or theta.ndim not in (1, 2):
            raise RetargetError(
                f"robot joint angles have shape {theta.shape}, expected (T, {self.n_joints})", code="shape"
            )
        u = theta @ self.J_pinv.T
        np.clip(u, self.actuator_ranges[:, 0], self.actuator_ranges[:, 1], out=u)
        reached = u @ self.J.T
        reached -= theta
        residual = np.sqrt(np.einsum("...i,...i->...", reached, reached))
        return u, residual

    def joints(self, u: np.ndarray) -> np.ndarray:
        """The joint angles the actuators produce: ``theta = J @ u``, ``(T, n)`` for ``u`` ``(T, m)``."""
        theta: NDArray[np.float64] = np.asarray(u, dtype=float) @ self.J.T
        return theta
