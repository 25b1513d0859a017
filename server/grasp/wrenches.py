"""Contact wrenches: each friction-cone ray force as a 6-D wrench about the object's centre of mass.

For a ray force ``f`` applied at contact point ``p`` the wrench is ``[f; (p - c) x f / L]`` (world frame): ``c``
is the object's centre of mass and ``L`` a characteristic length (e.g. the object's radius about ``c``) that makes
torques comparable to forces, so that the epsilon quality does not depend on the unit of length. ``L`` is stored
with every quality value.
"""

from __future__ import annotations

import numpy as np

from server.grasp.cones import (
    DEFAULT_MU,
    DEFAULT_RAYS,
    check_mu_rays,
    check_rotation,
    check_vectors,
    cone_rays,
    cross,
    unit_normals,
)
from server.grasp.errors import GraspInputError


def check_torque_length(torque_length: object) -> float:
    """The torque normalisation length ``L`` in metres: finite and > 0."""
    try:
        value = float(torque_length)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise GraspInputError(
            f"torque_length must be a length in metres, got {torque_length!r}", code="torque_length"
        ) from None
    if not np.isfinite(value) or value <= 0.0:
        raise GraspInputError(
            f"torque_length must be finite and > 0 metres (e.g. the object's radius), got {torque_length!r}",
            code="torque_length",
        )
    return value


def contact_wrenches(
    points: object,
    normals: object,
    center: object,
    torque_length: float,
    mu: float = DEFAULT_MU,
    rays: int = DEFAULT_RAYS,
    object_rotation: object | None = None,
) -> np.ndarray:
    """The ``(n * rays, 6)`` wrench matrix ``[f; (p - c) x f / L]``, contact-major (rows ``i*rays .. i*rays+rays-1``
    belong to contact ``i``).

    ``points`` ``(n, 3)`` metres and ``normals`` ``(n, 3)`` into the object, both world frame; ``center`` ``(3,)``
    the object's centre of mass; ``torque_length`` metres.
    """
    p = check_vectors(points, "points")
    nrm = unit_normals(check_vectors(normals, "normals", n=p.shape[0]))
    c = check_center(center)
    length = check_torque_length(torque_length)
    mu_f, m = check_mu_rays(mu, rays)
    R = None if object_rotation is None else check_rotation(object_rotation)
    return wrench_matrix(p, nrm, c, length, mu_f, m, R)


def check_center(center: object) -> np.ndarray:
    """The object's centre of mass as a finite ``(3,)`` array."""
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (3,):
        raise GraspInputError(f"center must have shape (3,), got {c.shape}", code="shape")
    if not np.isfinite(c).all():
        raise GraspInputError("center contains NaN or infinite values", code="nan")
    return c


def wrench_matrix(
    points: np.ndarray,
    unit_normals: np.ndarray,
    center: np.ndarray,
    torque_length: float,
    mu: float,
    rays: int,
    object_rotation: np.ndarray | None,
) -> np.ndarray:
    """:func:`contact_wrenches` on inputs already checked."""
    forces = cone_rays(unit_normals, mu, rays, object_rotation)  # (n, rays, 3)
    out = np.empty((points.shape[0], rays, 6))
    out[:, :, :3] = forces
    out[:, :, 3:] = cross((points - center)[:, None, :], forces)
    out[:, :, 3:] /= torque_length
    return out.reshape(-1, 6)
