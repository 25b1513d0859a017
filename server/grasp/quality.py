"""Grasp quality of a set of contacts: force closure and the Ferrari-Canny epsilon (UniFucGrasp's check).

``evaluate`` is the one call the per-frame pipeline makes: contacts (world frame, normals into the object) ->
friction cones (:mod:`~server.grasp.cones`) -> wrenches about the centre of mass (:mod:`~server.grasp.wrenches`)
-> hull test (:mod:`~server.grasp.closure`). Repeated contacts are harmless (they add nothing to the hull).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.grasp.closure import closure_of
from server.grasp.cones import (
    DEFAULT_MU,
    DEFAULT_RAYS,
    check_mu_rays,
    check_rotation,
    check_vectors,
    unit_normals,
)
from server.grasp.errors import GraspInputError
from server.grasp.min_norm import nearest_point
from server.grasp.wrenches import check_center, check_torque_length, wrench_matrix


@dataclass(frozen=True)
class GraspQuality:
    """The quality of one grasp.

    ``force_closure``: the origin is strictly inside the hull of the contact wrenches. ``epsilon``: Ferrari-Canny
    L1 quality (radius of the largest origin-centred ball in that hull; unit forces, torques divided by
    ``torque_length`` metres; 0 without force closure). ``n_contacts``: contacts given. ``mu``, ``rays``: the
    friction cones used. ``weakest_direction``: unit wrench ``[force; torque / L]`` (world frame) the grasp
    resists least (see :class:`server.grasp.closure.ClosureResult`).
    """

    force_closure: bool
    epsilon: float
    n_contacts: int
    torque_length: float
    mu: float = DEFAULT_MU
    rays: int = DEFAULT_RAYS
    weakest_direction: np.ndarray = field(default_factory=lambda: np.zeros(6), compare=False)
    support: np.ndarray | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (floats, ints, bools, lists)."""
        return {
            "force_closure": bool(self.force_closure),
            "epsilon": float(self.epsilon),
            "n_contacts": int(self.n_contacts),
            "torque_length": float(self.torque_length),
            "mu": float(self.mu),
            "rays": int(self.rays),
            "weakest_direction": [float(x) for x in self.weakest_direction],
        }


def evaluate(
    points: object,
    normals: object,
    center: object,
    torque_length: float,
    mu: float = DEFAULT_MU,
    rays: int = DEFAULT_RAYS,
    object_rotation: object | None = None,
    hint: object | None = None,
    seeds: np.ndarray | None = None,
) -> GraspQuality:
    """Force closure and epsilon of point contacts with Coulomb friction.

    ``points`` ``(n, 3)`` metres and ``normals`` ``(n, 3)`` pointing into the object (world frame; any non-zero
    length), ``center`` ``(3,)`` the object's centre of mass, ``torque_length`` ``L`` metres (the object's radius
    about ``center``), ``mu`` > 0, ``rays`` >= 3, ``object_rotation`` the object's orientation (3x3,
    object-to-world) that fixes the cones' tangent directions (identity: world axes). Zero, one or degenerate
    contacts give ``force_closure=False, epsilon=0``; bad input raises :class:`GraspInputError`.

    ``hint`` (optional, 6-vector): a wrench direction that may separate the origin from the wrench hull, e.g. the
    previous frame's ``weakest_direction`` when that frame was not in force closure. It only makes a "no" cheaper
    (see :func:`server.grasp.closure.closure_of`); the decision and epsilon are the same with or without it.
    ``seeds`` (optional, ``(s, 6)``): the previous frame's ``GraspQuality.support`` when it was force-closed: where
    the next hull search starts when the compiled polar search is not built (same decision, epsilon to round-off).
    """
    mu_f, m = check_mu_rays(mu, rays)
    length = check_torque_length(torque_length)
    p = check_vectors(points, "points")
    nrm = check_vectors(normals, "normals", n=p.shape[0])
    c = check_center(center)
    R = None if object_rotation is None else check_rotation(object_rotation)
    n_contacts = int(p.shape[0])
    W = wrench_matrix(p, unit_normals(nrm) if n_contacts else nrm, c, length, mu_f, m, R)
    closure = closure_of(W, _check_hint(hint), _check_seeds(seeds))
    return GraspQuality(
        force_closure=closure.force_closure,
        epsilon=closure.epsilon,
        n_contacts=n_contacts,
        torque_length=length,
        mu=mu_f,
        rays=m,
        weakest_direction=closure.weakest_direction,
        support=closure.support,
    )


def _check_seeds(seeds: object | None) -> np.ndarray | None:
    return _optional_wrenches(
        seeds, "seeds", "(s, 6) wrenches", lambda shape: len(shape) == 2 and shape[1] == 6
    )


def _check_hint(hint: object | None) -> np.ndarray | None:
    return _optional_wrenches(hint, "hint", "a 6-vector wrench direction", lambda shape: shape == (6,))


def _optional_wrenches(value: object | None, name: str, expected: str, shape_ok: Any) -> np.ndarray | None:
    """``value`` as a finite float64 array whose shape passes ``shape_ok`` (None stays None)."""
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if not shape_ok(arr.shape):
        raise GraspInputError(f"{name} must be {expected}, got shape {arr.shape}", code="shape")
    if not np.isfinite(arr).all():
        raise GraspInputError(f"{name} contains NaN or infinite values", code="nan")
    return arr


def evaluate_contacts(
    contacts: Iterable[Any],
    center: object,
    torque_length: float,
    mu: float = DEFAULT_MU,
    rays: int = DEFAULT_RAYS,
    object_rotation: object | None = None,
) -> GraspQuality:
    """:func:`evaluate` on contact objects with ``.pos`` and ``.normal`` (e.g. ``server.sim.contacts.Contact``)."""
    items = list(contacts)
    try:
        points = np.array([np.asarray(c.pos, dtype=np.float64) for c in items]).reshape(-1, 3)
        normals = np.array([np.asarray(c.normal, dtype=np.float64) for c in items]).reshape(-1, 3)
    except AttributeError as exc:
        raise GraspInputError(f"contacts need .pos and .normal: {exc}", code="shape") from None
    except ValueError as exc:
        raise GraspInputError(
            f"contact positions and normals must be 3-vectors: {exc}", code="shape"
        ) from None
    return evaluate(points, normals, center, torque_length, mu, rays, object_rotation)


def warm_up() -> GraspQuality:
    """Run the force-closure path once, so a process's first real call does not pay its first-use costs.

    A fresh studio server answered its first frame with two contacts in ~18 ms instead of ~2 (the lazy imports
    behind :func:`evaluate`, scipy's qhull and the nearest-point solver running for the first time). Four contacts
    at the vertices of a regular tetrahedron on the unit sphere, normals to its centre (force closure with
    mu = 0.5: the hull loop), then the same set with a hint that fails (the nearest-point path). Returns the first
    result (``force_closure`` True)."""
    tetra = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]) / np.sqrt(3.0)
    closed = evaluate(tetra, -tetra, np.zeros(3), 1.0)
    nearest_point(np.vstack([np.eye(6), -np.eye(6)])[:7] + 2.0)
    return closed
