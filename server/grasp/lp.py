"""An independent force-closure test by linear programming, to cross-check the hull (no epsilon).

The origin is strictly inside ``conv(W)`` (``W`` the ``(k, 6)`` contact wrenches) exactly when the wrenches span
R^6 and the origin is a convex combination with *all* weights strictly positive. The LP

    maximise t   subject to   W^T lam = 0,   sum(lam) = 1,   lam_k >= t,   lam >= 0

has optimum ``t* > 0`` exactly then (``t* <= 1/k``). Solved with HiGHS (``scipy.optimize.linprog``).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

from server.grasp.closure import check_wrenches

LP_MARGIN_TOL = 1e-10
"""Force closure needs ``t* > LP_MARGIN_TOL``."""

RANK_TOL = 1e-9
"""Wrenches span R^6 when the smallest singular value exceeds ``RANK_TOL`` times the largest."""


def lp_closure_margin(wrenches: object) -> float:
    """The LP optimum ``t*``: the largest weight every wrench can get in a convex combination equal to zero.

    ``> 0`` when the origin is in the relative interior of the hull; ``-inf`` when the origin is not in the hull.
    """
    W = check_wrenches(wrenches)
    k = W.shape[0]
    if k == 0:
        return float("-inf")
    # Variables x = [lam (k), t]; minimise -t.
    cost = np.zeros(k + 1)
    cost[-1] = -1.0
    a_eq = np.zeros((7, k + 1))
    a_eq[:6, :k] = W.T
    a_eq[6, :k] = 1.0
    b_eq = np.zeros(7)
    b_eq[6] = 1.0
    # t - lam_k <= 0
    a_ub = np.hstack([-np.eye(k), np.ones((k, 1))])
    bounds = [(0.0, None)] * k + [(None, 1.0)]
    for method in ("highs", "highs-ipm"):  # dual simplex first; interior point when it cannot decide
        res = linprog(cost, A_ub=a_ub, b_ub=np.zeros(k), A_eq=a_eq, b_eq=b_eq, bounds=bounds, method=method)
        if res.status in (0, 2):
            break
    if res.status == 2:  # infeasible: the origin is not a convex combination of the wrenches
        return float("-inf")
    if res.status != 0:
        raise RuntimeError(f"force-closure LP failed: {res.message}")
    return float(res.x[-1])


def lp_force_closure(wrenches: object) -> bool:
    """Force closure by LP: ``W`` has rank 6 and ``lp_closure_margin(W) > LP_MARGIN_TOL``."""
    W = check_wrenches(wrenches)
    if W.shape[0] < 7:
        return False
    s = np.linalg.svd(W, compute_uv=False)
    if s[0] == 0.0 or s[-1] <= RANK_TOL * s[0]:
        return False
    return lp_closure_margin(W) > LP_MARGIN_TOL
