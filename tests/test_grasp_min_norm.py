"""Wolfe's nearest point of a convex hull (``server.grasp.min_norm``): known answers in 2-D and 3-D, agreement with
a generic constrained solver on random 6-D sets, and its certificate of "no force closure" matching the LP."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from server.grasp import contact_wrenches, lp_force_closure
from server.grasp.min_norm import nearest_point
from server.grasp.samples import KINDS, random_contact_set


def test_segment_triangle_and_a_square_around_the_origin():
    seg = nearest_point(np.array([[1.0, -1.0], [1.0, 3.0]]))
    np.testing.assert_allclose(seg.x, [1.0, 0.0], atol=1e-12)
    assert seg.converged and sorted(seg.corral.tolist()) == [0, 1]
    np.testing.assert_allclose(seg.weights.sum(), 1.0)
    # a vertex is nearest: the corral shrinks to it
    tri = nearest_point(np.array([[2.0, 1.0, 0.0], [3.0, 2.0, 0.0], [2.0, 3.0, 1.0]]))
    np.testing.assert_allclose(tri.x, [2.0, 1.0, 0.0], atol=1e-12)
    assert tri.corral.tolist() == [0]
    # a face is nearest: the foot of the perpendicular from the origin
    face = nearest_point(np.array([[1.0, -1.0, -1.0], [1.0, 2.0, -1.0], [1.0, -1.0, 2.0], [5.0, 0.0, 0.0]]))
    np.testing.assert_allclose(face.x, [1.0, 0.0, 0.0], atol=1e-12)
    inside = nearest_point(np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]))
    assert np.linalg.norm(inside.x) < 1e-9 and inside.converged


def _reference_distance(P: np.ndarray) -> float:
    k = P.shape[0]
    res = minimize(
        lambda lam: float(np.sum((lam @ P) ** 2)),
        np.full(k, 1.0 / k),
        jac=lambda lam: 2.0 * P @ (lam @ P),
        bounds=[(0.0, 1.0)] * k,
        constraints=[{"type": "eq", "fun": lambda lam: lam.sum() - 1.0}],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return float(np.linalg.norm(res.x @ P))


def test_distance_matches_a_generic_solver_on_random_6d_sets():
    rng = np.random.default_rng(3)
    for _ in range(60):
        k = int(rng.integers(7, 40))
        P = rng.normal(size=(k, 6)) + rng.normal(size=6) * rng.uniform(0.5, 3.0)
        r = nearest_point(P)
        assert r.converged
        # x is the stated convex combination of the corral
        np.testing.assert_allclose(r.weights @ P[r.corral], r.x, atol=1e-12)
        assert np.all(r.weights >= 0) and r.weights.sum() == pytest.approx(1.0)
        assert np.linalg.norm(r.x) == pytest.approx(_reference_distance(P), abs=1e-6)
        # optimality: no point is on the origin's side of the plane through x normal to x
        assert np.min(P @ r.x) >= r.x @ r.x - 1e-9


def test_its_separating_direction_is_a_no_force_closure_certificate():
    rng = np.random.default_rng(8)
    proved = 0
    for i in range(400):
        points, normals, center, length = random_contact_set(
            rng, int(rng.integers(2, 9)), KINDS[i % len(KINDS)]
        )
        W = contact_wrenches(points, normals, center, length)
        x = nearest_point(W).x
        d = np.linalg.norm(x)
        if d > 1e-9 and np.max(W @ (-x / d)) <= 1e-9 * np.max(np.abs(W)):
            proved += 1
            assert not lp_force_closure(W)
        elif lp_force_closure(W):
            assert d < 1e-6  # the origin is inside: the nearest point is (numerically) the origin
    assert proved > 100
