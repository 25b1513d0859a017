"""Random but realistic contact sets, for cross-checks and benchmarks (not used on the live path).

Each kind puts ``n`` point contacts on an object surface with normals pointing into the object, the way a hand
touches it, and returns ``(points (n,3), normals (n,3), center (3,), torque_length)`` in metres:

- ``"sphere"``: anywhere on a sphere (radius 3-6 cm), normals inward within ~10 deg, centre of mass offset.
- ``"box"``: on the faces of a box (2-12 cm sides), exact face normals (many shared, a degenerate-ish case).
- ``"one_side"``: on one hemisphere of a sphere only (pushes from one side: usually no force closure).
- ``"pinch"``: a thumb on one side, the fingers on the opposite side of a box (usually force closure).
- ``"random"``: random points near the origin with random normals (mostly open).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.grasp.errors import GraspInputError

KINDS = ("sphere", "box", "one_side", "pinch", "random")


def _unit(v: np.ndarray) -> NDArray[np.float64]:
    out: NDArray[np.float64] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return out


def random_contact_set(
    rng: np.random.Generator, n_contacts: int, kind: str = "sphere"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One random contact set of ``kind`` (see the module docstring)."""
    n = int(n_contacts)
    if n < 0:
        raise GraspInputError(f"n_contacts must be >= 0, got {n_contacts}", code="shape")
    if kind in ("sphere", "one_side"):
        radius = rng.uniform(0.03, 0.06)
        d = _unit(rng.normal(size=(n, 3)))
        if kind == "one_side":
            axis = _unit(rng.normal(size=3))
            d = _unit(d * np.where(d @ axis < 0, -1.0, 1.0)[:, None] + 0.5 * axis)
        points = radius * d
        normals = _unit(-d + 0.18 * rng.normal(size=(n, 3)))
        center = rng.uniform(-0.2, 0.2, size=3) * radius
        return points, normals, center, float(radius)
    if kind in ("box", "pinch"):
        half = rng.uniform(0.01, 0.06, size=3)
        if kind == "box":
            face = rng.integers(0, 3, size=n)
            sign = rng.choice([-1.0, 1.0], size=n)
        else:
            face = np.full(n, int(rng.integers(0, 3)))
            sign = np.where(np.arange(n) == 0, -1.0, 1.0)
        points = rng.uniform(-1.0, 1.0, size=(n, 3)) * half
        normals = np.zeros((n, 3))
        points[np.arange(n), face] = sign * half[face]
        normals[np.arange(n), face] = -sign
        center = rng.uniform(-0.1, 0.1, size=3) * half
        return points, normals, center, float(np.linalg.norm(half))
    if kind == "random":
        points = rng.uniform(-0.05, 0.05, size=(n, 3))
        normals = _unit(rng.normal(size=(n, 3)))
        return points, normals, np.zeros(3), 0.05
    raise GraspInputError(f"unknown contact-set kind {kind!r}; use one of {', '.join(KINDS)}", code="kind")
