"""The paper's six virtual links as numbers: palm pose ``(R, T)`` <-> the six base joint values (pure numpy).

Convention (what :func:`server.robots.mount.mount_on_base` builds): one body ``base`` whose frame *is the palm
frame*, under the world with a fixed rest orientation ``R0`` (default identity) and six joints in this order:

- ``base_x, base_y, base_z``: slides along the **world** x, y, z axes (metres): the palm centre ``T``;
- ``base_rx, base_ry, base_rz``: hinges applied one after the other about the *moving* x, then y, then z axis
  (intrinsic x-y-z Euler angles, radians): ``R = R0 @ Rx(a) @ Ry(b) @ Rz(c)``.

Gimbal lock: at ``b = +-pi/2`` (the palm's rotated z axis along ``R0``'s x axis) ``a`` and ``c`` turn about the
same axis and only ``a + c`` (or ``a - c``) is determined; near it, small palm rotations need large, fast swings of
``a`` and ``c``. :func:`pose_to_base_joints` keeps the previous ``c`` there and always picks, of the two Euler
solutions and all their 2*pi shifts, the one closest to the previous targets, so a continuous palm motion gives
continuous joint targets. Choose ``R0`` so that the working orientations stay far from ``b = +-pi/2`` (e.g. with the
default ``R0 = I`` the lock is at palm z axis = +-world x; a palm facing the table, z up, is 90 degrees away).
"""

from __future__ import annotations

import numpy as np

BASE_JOINT_NAMES: tuple[str, ...] = ("base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz")
BASE_ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{n}_act" for n in BASE_JOINT_NAMES)
GIMBAL_EPS = 1e-6


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(b: float) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(c_: float) -> np.ndarray:
    c, s = np.cos(c_), np.sin(c_)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """``Rx(a) @ Ry(b) @ Rz(c)`` for intrinsic x-y-z angles ``(a, b, c)`` radians."""
    a, b, c = np.asarray(angles, float)
    return rot_x(a) @ rot_y(b) @ rot_z(c)


def matrix_to_euler_xyz(R: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Intrinsic x-y-z angles ``(a, b, c)`` of ``R``; the solution nearest ``previous`` (3,) when given."""
    R = np.asarray(R, float)
    sb = float(np.clip(R[0, 2], -1.0, 1.0))
    cb = float(np.hypot(R[0, 0], R[0, 1]))
    if cb > GIMBAL_EPS:
        a = np.arctan2(-R[1, 2], R[2, 2])
        b = np.arctan2(sb, cb)
        c = np.arctan2(-R[0, 1], R[0, 0])
        candidates = [np.array([a, b, c]), np.array([a + np.pi, np.pi - b, c + np.pi])]
    else:  # gimbal lock: keep c, solve a from Rx(a) = R Rz(c)^T Ry(b)^T
        b = np.pi / 2 if sb > 0 else -np.pi / 2
        c = 0.0 if previous is None else float(previous[2])
        M = R @ rot_z(c).T @ rot_y(b).T
        a = np.arctan2(M[2, 1], M[1, 1])
        candidates = [np.array([a, b, c])]
    if previous is None:
        return _wrap(candidates[0])
    prev = np.asarray(previous, float)
    best = [prev + _wrap(cand - prev) for cand in candidates]
    return min(best, key=lambda x: float(np.sum((x - prev) ** 2)))


def pose_to_base_joints(
    R: np.ndarray, T: np.ndarray, previous: np.ndarray | None = None, rest_R: np.ndarray | None = None
) -> np.ndarray:
    """The six base joint targets ``(x, y, z, a, b, c)`` that put the palm frame at ``(R, T)`` (world frame).

    ``previous`` (6,): the last targets, for continuity (see the module docstring on gimbal lock).
    ``R`` may be ``(3, 3)`` or ``(K, 3, 3)`` with ``T`` ``(K, 3)``: a trajectory, each frame continuing the last.
    """
    R = np.asarray(R, float)
    T = np.asarray(T, float)
    R0 = np.eye(3) if rest_R is None else np.asarray(rest_R, float)
    if R.ndim == 3:
        out = np.zeros((R.shape[0], 6))
        prev = previous
        for k in range(R.shape[0]):
            out[k] = pose_to_base_joints(R[k], T[k], prev, R0)
            prev = out[k]
        return out
    prev_angles = None if previous is None else np.asarray(previous, float)[3:6]
    angles = matrix_to_euler_xyz(R0.T @ R, prev_angles)
    return np.concatenate([T.reshape(3), angles])


def base_joints_to_pose(q: np.ndarray, rest_R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_to_base_joints`: ``(R (3,3), T (3,))`` of the palm frame for base joints ``q`` (6,)."""
    q = np.asarray(q, float)
    R0 = np.eye(3) if rest_R is None else np.asarray(rest_R, float)
    return R0 @ euler_xyz_to_matrix(q[3:6]), q[0:3].copy()


def _wrap(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x, float) + np.pi) % (2 * np.pi) - np.pi
