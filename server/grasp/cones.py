"""Polyhedral friction cones: the m unit forces a point contact with Coulomb friction can apply.

For a contact with unit normal ``n`` pointing *into* the object (the direction a finger pushes), friction
coefficient ``mu`` and ``m`` rays, ray ``j`` is

    w_j = cos(theta) n + sin(theta) (cos(phi_j) t1 + sin(phi_j) t2),   theta = arctan(mu),  phi_j = 2 pi j / m,

a unit force on the boundary of the Coulomb cone (UniFucGrasp's force-closure check, 6 rays and mu = 0.5 by
default). ``t1, t2`` is a tangent basis of the contact plane. Its orientation about ``n`` matters for an m-ray
cone, so it is fixed in the *object* frame: give ``object_rotation`` (object-to-world, 3x3) and the cones move with
the object, which makes the grasp quality invariant to moving the object.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.grasp.errors import GraspInputError

DEFAULT_MU = 0.5
DEFAULT_RAYS = 6
MIN_NORMAL_NORM = 1e-9
_EYE3 = np.eye(3)
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE3  # np.allclose's atol + rtol * |I|


def check_mu_rays(mu: float, rays: int) -> tuple[float, int]:
    """Validate the friction coefficient (> 0, finite) and the ray count (integer >= 3)."""
    try:
        mu_f = float(mu)
    except (TypeError, ValueError):
        raise GraspInputError(f"friction coefficient mu must be a number, got {mu!r}", code="mu") from None
    if not np.isfinite(mu_f) or mu_f <= 0.0:
        raise GraspInputError(f"friction coefficient mu must be finite and > 0, got {mu!r}", code="mu")
    if isinstance(rays, bool) or not isinstance(rays, (int, np.integer)) or rays < 3:
        raise GraspInputError(f"friction cone rays must be an integer >= 3, got {rays!r}", code="rays")
    return mu_f, int(rays)


def check_vectors(values: object, name: str, n: int | None = None) -> np.ndarray:
    """``values`` as a finite float64 ``(n, 3)`` array (``(3,)`` is one row); raise :class:`GraspInputError`."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GraspInputError(f"{name} must have shape (n, 3), got {arr.shape}", code="shape")
    if n is not None and arr.shape[0] != n:
        raise GraspInputError(f"{name} has {arr.shape[0]} rows, expected {n} (one per contact)", code="shape")
    if not np.isfinite(arr).all():
        raise GraspInputError(f"{name} contains NaN or infinite values", code="nan")
    return arr


def check_rotation(rotation: object | None) -> np.ndarray:
    """``rotation`` as a 3x3 rotation matrix (identity for ``None``)."""
    if rotation is None:
        return np.eye(3)
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape != (3, 3):
        raise GraspInputError(f"object_rotation must be a 3x3 matrix, got shape {R.shape}", code="shape")
    if not np.isfinite(R).all():
        raise GraspInputError("object_rotation contains NaN or infinite values", code="nan")
    # np.allclose(R.T @ R, I, atol=1e-6) written out: 5 us instead of 25 (this runs for every stream frame)
    if not (np.abs(R.T @ R - _EYE3) <= _ORTHO_TOL).all() or np.linalg.det(R) < 0:
        raise GraspInputError(
            "object_rotation is not a rotation matrix (orthonormal, det +1)", code="rotation"
        )
    return R


def unit_normals(normals: object) -> np.ndarray:
    """Normalise ``(n, 3)`` contact normals; a (near) zero normal raises ``zero_normal``."""
    arr = check_vectors(normals, "normals")
    norms = np.linalg.norm(arr, axis=1)
    bad = np.flatnonzero(norms < MIN_NORMAL_NORM)
    if bad.size:
        raise GraspInputError(
            f"contact normal {int(bad[0])} has zero length: every contact needs a direction into the object",
            code="zero_normal",
        )
    unit: NDArray[np.float64] = arr / norms[:, None]
    return unit


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis (length 3), broadcasting; several times faster than ``np.cross`` on small
    arrays."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def tangent_basis(
    normals: np.ndarray, object_rotation: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Right-handed tangent vectors ``(t1, t2)``, each ``(n, 3)``, with ``t1 x t2 = n`` for unit ``normals``.

    Built in the object frame (``object_rotation`` maps object to world; ``None`` = world frame): ``t1`` is the
    object x axis (or y when the normal is within ~25 deg of x) made orthogonal to ``n``.
    """
    local = normals if object_rotation is None else normals @ object_rotation  # R^T n per row
    use_y = np.abs(local[:, 0]) >= 0.9
    # t1 = ref - (ref . n) n with ref = e_x (or e_y), normalised
    t1 = -local * np.where(use_y, local[:, 1], local[:, 0])[:, None]
    t1[:, 0] += ~use_y
    t1[:, 1] += use_y
    t1 /= np.sqrt(np.einsum("ij,ij->i", t1, t1))[:, None]
    t2 = cross(local, t1)
    if object_rotation is None:
        return t1, t2
    return t1 @ object_rotation.T, t2 @ object_rotation.T


def friction_cone_forces(
    normals: object,
    mu: float = DEFAULT_MU,
    rays: int = DEFAULT_RAYS,
    object_rotation: object | None = None,
) -> np.ndarray:
    """The ``(n, rays, 3)`` unit ray forces of each contact's linearised friction cone (world frame).

    ``normals`` ``(n, 3)`` point into the object (any non-zero length; normalised here).
    """
    mu_f, m = check_mu_rays(mu, rays)
    n = unit_normals(normals)
    R = None if object_rotation is None else check_rotation(object_rotation)
    return cone_rays(n, mu_f, m, R)


def cone_rays(
    unit_normals: np.ndarray, mu: float, rays: int, object_rotation: np.ndarray | None
) -> np.ndarray:
    """:func:`friction_cone_forces` on inputs already checked (unit ``(n, 3)`` normals, a rotation or ``None``)."""
    t1, t2 = tangent_basis(unit_normals, object_rotation)
    theta = np.arctan(mu)
    phi = 2.0 * np.pi * np.arange(rays) / rays
    c, s = np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)
    forces: NDArray[np.float64] = (
        np.cos(theta) * unit_normals[:, None, :]
        + c[None, :, None] * t1[:, None, :]
        + s[None, :, None] * t2[:, None, :]
    )
    return forces
