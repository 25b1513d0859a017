"""Rotation vectors and matrices: the exponential map (Rodrigues) and its inverse, numpy only.

Used where a pose is blended or a joint is turned about its axis: the fix blend of :mod:`server.pipeline` (a
proposal's palm eased into the tracked one) and the UniFucGrasp hand model's forward kinematics
(:mod:`server.robots.unifucgrasp`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["axis_angle_matrix", "rotation_exp", "rotation_log"]

Array = NDArray[np.float64]


def axis_angle_matrix(axis: Array, angle: float) -> Array:
    """The rotation by ``angle`` rad about the unit vector ``axis`` (Rodrigues' formula, written out)."""
    x, y, z = (float(v) for v in axis)
    c, s = float(np.cos(angle)), float(np.sin(angle))
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def rotation_exp(w: Array) -> Array:
    """The rotation matrix of the rotation vector ``w`` (axis * angle, rad)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    return axis_angle_matrix(np.asarray(w, dtype=float) / angle, angle)


def rotation_log(R: Array) -> Array:
    """The rotation vector (axis * angle, rad, angle in [0, pi]) of the rotation matrix ``R``."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = float(np.arccos(c))
    v: Array = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]], dtype=float)
    if angle < 1e-9:
        half: Array = 0.5 * v
        return half
    if np.pi - angle < 1e-6:  # half a turn: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(axis))
        col: Array = np.asarray(R[:, i] + np.eye(3)[i], dtype=float)
        out: Array = angle * col / float(np.linalg.norm(col))
        return out
    scaled: Array = angle / (2.0 * float(np.sin(angle))) * v
    return scaled
