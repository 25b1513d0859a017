"""The point of a convex hull nearest the origin (Wolfe's minimum-norm-point algorithm), for force closure.

The force-closure question "is the origin strictly inside ``hull(W)``?" (``W`` the ``(k, 6)`` contact wrenches of
:mod:`server.grasp.wrenches`) has a cheap certificate when the answer is no: the point ``x`` of ``hull(W)`` nearest
the origin. Every wrench then satisfies ``w . x >= |x|^2``, so along ``u = -x / |x|`` no wrench has a positive
component (``max_k u . w_k <= -|x| < 0``): the contacts cannot push along ``u`` at all. Checking that takes one
matrix product, so a caller can trust the certificate without trusting the iteration that found it.

Wolfe (1976), "Finding the nearest point in a polytope": keep a *corral*, a few affinely independent points of
``W`` whose affine hull's nearest point to the origin lies inside their simplex; add the point most opposite the
current ``x``; when the new affine minimiser leaves the simplex, step back to its boundary and drop the points with
zero weight. In 6-D the corral holds at most 7 points, so each step solves an 8x8 linear system. When the origin is
inside ``hull(W)`` the iteration ends with ``x`` ~ 0 (a full simplex around the origin): that is *not* a proof of
strict interiority (the origin may sit on a facet); the caller decides with its exact test
(:func:`server.grasp.closure.closure_of` then runs its cutting-plane loop).

Public: :func:`nearest_point`, :class:`NearestPoint`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

_MAX_MAJOR = 30
"""Major iterations (points added) before giving up: on contact wrenches it converges in ~5-15; a set whose hull
touches the origin can cycle on round-off (each step then costs as much as a useful one), and the caller checks
what it returns anyway."""

_MAX_SOLVES = 60
"""Affine sub-problems (8x8 solves, ~10 us each) in all, major and minor cycles together: bounds the worst case."""

_WEIGHT_TOL = 1e-12
"""Barycentric weights at or below this are zero (the point leaves the corral)."""

_ZERO = np.zeros(1)


@dataclass(frozen=True)
class NearestPoint:
    """Result of :func:`nearest_point`.

    ``x``: the point of ``hull(points)`` nearest the origin (to round-off); ``corral``: indices of the points whose
    convex combination ``weights`` is ``x``; ``converged``: Wolfe's optimality test held (``False`` when the
    iteration stalled on round-off or ran out of steps: ``x`` is then only a point of the hull).
    """

    x: np.ndarray
    corral: np.ndarray
    weights: np.ndarray
    converged: bool


def _affine_minimiser(Q: np.ndarray) -> np.ndarray:
    """Weights ``a`` (sum 1) minimising ``|a @ Q|`` over the affine hull of the rows of ``Q`` ``(m, d)``.

    Solves ``[Q Q^T 1; 1^T 0] [a; mu] = [0; 1]`` (least squares when the rows are affinely dependent)."""
    m = Q.shape[0]
    K = np.ones((m + 1, m + 1))
    K[:m, :m] = Q @ Q.T
    K[m, m] = 0.0
    rhs = np.zeros(m + 1)
    rhs[m] = 1.0
    # LAPACK's gesv, as np.linalg.solve calls it, without numpy's wrapper (~3 us instead of ~13 at this size:
    # a call runs 10-60 of these)
    _, _, sol, info = lapack.dgesv(K, rhs)
    if info != 0:  # singular: the rows are affinely dependent
        sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
    weights: NDArray[np.float64] = sol[:m]
    return weights


def nearest_point(points: np.ndarray, tol: float = 1e-12) -> NearestPoint:
    """The point of the convex hull of ``points`` ``(k, d)`` (float64, finite, ``k >= 1``) nearest the origin.

    ``tol``: relative optimality tolerance, Wolfe's test ``|x|^2 - min_k x . p_k <= tol * max_k |p_k|^2``. The
    corral starts at the point nearest the origin.
    """
    P = points
    sq = np.einsum("ij,ij->i", P, P)
    scale = float(sq.max())
    first = int(np.argmin(sq))
    corral = [first]
    weights = np.ones(1)
    x = P[first].copy()
    converged = False
    last_xx = np.inf
    solves = 0
    for _ in range(_MAX_MAJOR):
        if solves > _MAX_SOLVES:
            break
        along = P @ x
        j = int(along.argmin())
        xx = float(x @ x)
        if xx - float(along[j]) <= tol * scale or xx <= tol * scale * 1e-6:
            converged = True
            break
        if xx >= last_xx * (1.0 - 1e-12):
            break  # no progress (round-off near the origin): stop rather than cycle
        last_xx = xx
        if j in corral:
            break  # round-off: the most opposite point is already in the corral
        corral.append(j)
        weights = np.concatenate((weights, _ZERO))
        # minor cycle: project onto the corral's affine hull, step back into the simplex when that leaves it
        while True:
            solves += 1
            Q = P[corral]
            a = _affine_minimiser(Q)
            if (a > _WEIGHT_TOL).all():
                weights = a
                break
            # the segment from the current weights to a leaves the simplex: stop where a weight reaches zero
            neg = a <= _WEIGHT_TOL
            ratio = weights[neg] / np.maximum(weights[neg] - a[neg], 1e-300)
            theta = float(min(1.0, ratio.min()))
            weights = weights + theta * (a - weights)
            keep = weights > _WEIGHT_TOL
            if not keep.any():  # pragma: no cover - round-off; keep the newest point
                keep[-1] = True
            corral = [c for c, k in zip(corral, keep) if k]
            weights = weights[keep]
            weights = weights / weights.sum()
            if len(corral) == 1:
                break
        x = weights @ P[corral]
    return NearestPoint(x=x, corral=np.asarray(corral, dtype=np.intp), weights=weights, converged=converged)
