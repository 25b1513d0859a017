"""Force closure and the Ferrari-Canny epsilon quality (L1 grasp wrench space) from a contact wrench matrix.

A grasp is in **force closure** when the origin lies strictly inside the convex hull of all contact wrenches ``W``
(``(n*rays, 6)``, see :mod:`server.grasp.wrenches`): the contacts can then resist any external wrench.
**Epsilon** (Ferrari & Canny 1992, the L1 quality) is the radius of the largest origin-centred ball inside that
hull, i.e. the smallest distance from the origin to a hull facet; 0 when the grasp is not in force closure. Units
are those of the wrench rows (unit forces; torques divided by the torque length ``L``).

Two exact implementations:

- :func:`plain_hull_closure`: qhull over all ``n*rays`` points (the reference and the benchmark baseline).
- :func:`hull_closure`: the same answer without building the whole 6-D hull. A cutting-plane loop builds the
  hull of a small subset ``S`` of the wrenches; ``hull(S)`` lies inside ``hull(W)``, so its nearest facet is a lower
  bound on epsilon, and when no wrench of ``W`` lies beyond that facet it is a facet of ``hull(W)`` too: the bound
  is the answer. Otherwise the wrenches beyond the nearest facets join ``S`` and the loop repeats. The same test
  certifies "not force closure" (a facet of ``hull(W)`` with the origin on its outer side), and a few fixed
  support directions reject most open grasps before any hull is built. ``S`` starts from a facet of ``hull(W)``
  locally nearest the origin, found by a local search in the polar (:mod:`server.grasp.polar`, compiled C,
  microseconds): the loop's hulls then stay small (5 contacts: ~0.25 instead of ~0.6 ms); that search also proves
  most of the open sets the probes leave (a direction no wrench supports, method ``"polar"``). Without the
  compiled search ``S`` starts from the extremes along the axes (or a hint's or seeds' start, see
  :func:`closure_of`).
  ``hull(S)`` is grown in place (qhull's incremental mode: each step adds its new wrenches to the hull built so
  far) with qhull's cheapest options (``Q0``: no merging); when round-off breaks a ``Q0`` hull, it is built again
  with ``Qx`` (merging) for the rest of that set, and only a flat subset is completed first. When qhull finds
  ``S`` flat, ``S`` is completed along the missing directions, or ``W`` itself is proven flat (rank < 6: no force
  closure). qhull is never joggled (``QJ``): a joggled hull reports false closures with epsilon ~1e-11. Without
  the compiled search, when a ``hint`` (the previous frame's separating direction) fails, the set is probably
  still open: the hull's point nearest the origin (:mod:`server.grasp.min_norm`, Wolfe) is tried first, a proof in
  ~0.2 ms where the loop may build hulls of hundreds of facets (up to ~4 ms on the real 9-13-contact frames).

Both return a :class:`ClosureResult`; :func:`hull_force_closure` and :func:`plain_hull_force_closure` give the
``(force_closure, epsilon)`` pair of the module contract.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

try:  # the bare qhull wrapper behind ConvexHull: no neighbour/simplex arrays we do not need
    from scipy.spatial._qhull import _Qhull
except ImportError:  # pragma: no cover - a scipy without the private class: ConvexHull does the same, slower
    _Qhull = None

from server.grasp.errors import GraspInputError
from server.grasp.min_norm import nearest_point
from server.grasp.polar import polar_start

CLOSURE_TOL = 1e-9
"""Force closure needs epsilon > ``CLOSURE_TOL * s``, ``s`` the largest absolute wrench component (the origin
strictly inside the hull)."""

CERTIFY_TOL = 1e-12
"""A wrench no further than ``CERTIFY_TOL * s`` beyond a facet counts as on it (qhull's own round-off ~1e-15)."""

_AXES = np.vstack([np.eye(6), -np.eye(6)])
_RANDOM_DIRECTIONS = np.random.default_rng(20260101).normal(size=(20, 6))
_FACETS_PER_STEP = 16
"""Facets of hull(S), nearest first, whose outside wrenches join S in one step of the cutting-plane loop."""
_POLAR_STARTS = 3
"""Start directions of the polar local search (the probe directions the wrenches support least): 1 finds the
nearest facet on ~60 % of the benchmark's force-closed 5-contact sets, 3 on ~90 %, 6 on ~96 % with larger start
sets (no faster)."""
_PROBE_DIRECTIONS = np.vstack(
    [_AXES, _RANDOM_DIRECTIONS / np.linalg.norm(_RANDOM_DIRECTIONS, axis=1)[:, None]]
)


@dataclass(frozen=True)
class ClosureResult:
    """Force closure of a wrench set.

    ``epsilon``: the Ferrari-Canny L1 quality (>= 0, 0 when not in force closure). ``weakest_direction``: a unit
    6-D wrench direction ``u`` (world frame, ``[force; torque / L]``) minimising the support ``max_k u . w_k``: the
    outward normal of the nearest hull facet (the direction the contacts push least), or one they cannot push at
    all when there is no force closure (zeros when the set is empty). ``method``: how it was decided.
    ``support``: for a force-closed set decided by the cutting-plane loop, the subset ``S`` of wrenches whose hull
    certified epsilon (``(s, 6)``); pass it as ``seeds`` for the next, similar set (the next stream frame).
    """

    force_closure: bool
    epsilon: float
    weakest_direction: np.ndarray
    method: str
    support: np.ndarray | None = field(default=None, compare=False, repr=False)


def check_wrenches(wrenches: object) -> np.ndarray:
    """``wrenches`` as a finite float64 ``(k, 6)`` array."""
    W = np.asarray(wrenches, dtype=np.float64)
    if W.ndim == 1 and W.size == 0:
        W = W.reshape(0, 6)
    if W.ndim != 2 or W.shape[1] != 6:
        raise GraspInputError(f"wrenches must have shape (k, 6), got {W.shape}", code="shape")
    if not np.isfinite(W).all():
        raise GraspInputError("wrenches contain NaN or infinite values", code="nan")
    return W


def _scale(W: np.ndarray) -> float:
    """The largest absolute wrench component (tolerances are relative to it)."""
    return float(np.max(np.abs(W))) if W.shape[0] else 0.0


def _degenerate(W: np.ndarray, scale: float) -> ClosureResult | None:
    """Not force closure when there are too few wrenches or they span fewer than 6 dimensions."""
    direction = np.zeros(6)
    if W.shape[0] == 0:
        return ClosureResult(False, 0.0, direction, "empty")
    if scale == 0.0:
        direction[0] = 1.0
        return ClosureResult(False, 0.0, direction, "rank")
    _, s, vt = np.linalg.svd(W, full_matrices=W.shape[0] < 6)  # vt is 6x6 either way
    if W.shape[0] < 7 or s[-1] <= CLOSURE_TOL * scale:
        # Fewer than 7 wrenches cannot surround the origin in 6-D; otherwise they lie (numerically) in a
        # hyperplane through it. Either way the direction of least support is the last singular vector.
        v = vt[-1]
        if np.max(W @ v) > np.max(-(W @ v)):
            v = -v
        return ClosureResult(False, 0.0, v, "rank")
    return None


class _GrowingHull:
    """``hull(W[chosen])`` kept across the cutting-plane loop's steps, ``chosen`` only ever growing.

    qhull runs in incremental mode: a step's new wrenches are added to the hull built so far (``qh_addpoint``)
    instead of building the larger subset from scratch; the facets are the same (to round-off). Measured on the
    benchmark's sets: -12 % median at 5 contacts, -30 % mean at 20 (rebuilding repeated the earlier steps' work).
    ``options``: ``Q0`` (no merging, the cheapest) until round-off breaks it, then :meth:`merged` starts again
    with ``Qx`` (merging), and ``Q12`` (qhull's wide merges for near-duplicate wrenches; exact facets, no joggle)
    after that (the last: its failure ends the loop, and the plain hull decides); ``Q0`` is not tried again for
    this set.
    """

    def __init__(self, W: np.ndarray) -> None:
        self.W = W
        self.options = b"Q0"
        self._qhull: Any = None  # scipy's Qhull wrapper (scipy ships no type information)
        self._inside = np.zeros(W.shape[0], dtype=bool)

    def equations(self, chosen: np.ndarray) -> NDArray[np.float64]:
        """The facets of ``hull(W[chosen])`` as qhull's ``(F, 7)`` equations: unit outward normal ``a`` (the first
        six columns) and ``-b`` (the last), ``a . x <= b`` inside. Raises ``QhullError`` (the hull is then dropped:
        the next call builds afresh)."""
        eq: NDArray[np.float64]
        try:
            self._update(chosen)
            if _Qhull is None:  # pragma: no cover
                eq = self._qhull.equations
            elif self.options == b"Q0":
                # no merging: every facet is a simplex, and the C-built arrays cost half the Python facet lists
                eq = self._qhull.get_simplex_facet_array()[2]
            else:
                eq = np.asarray(self._qhull.get_hull_facets()[1])
            return eq
        except QhullError:
            self.close()
            raise

    def _update(self, chosen: np.ndarray) -> None:
        if self._qhull is None:
            points = np.ascontiguousarray(self.W[chosen])
            if _Qhull is None:  # pragma: no cover
                self._qhull = ConvexHull(points, incremental=True, qhull_options=self.options.decode())
            else:
                self._qhull = _Qhull(b"i", points, self.options, incremental=True)
            self._inside = chosen.copy()
            return
        new = chosen & ~self._inside
        if new.any():
            self._qhull.add_points(np.ascontiguousarray(self.W[new]))
            self._inside |= new

    def merged(self, chosen: np.ndarray) -> np.ndarray:
        """After a round-off failure: the equations of ``hull(W[chosen])`` built again with the next merging
        option."""
        self.close()
        if self.options == b"Q0":
            self.options = b"Qx"
            with contextlib.suppress(QhullError):
                return self.equations(chosen)
        self.options = b"Q12"
        return self.equations(chosen)

    def close(self) -> None:
        if self._qhull is not None:
            self._qhull.close()
            self._qhull = None


def plain_hull_closure(wrenches: object) -> ClosureResult:
    """Force closure and epsilon from qhull over *all* wrenches (scipy ``ConvexHull``, default options).

    The reference implementation: epsilon = min over facets of the facet's distance from the origin.
    """
    W = check_wrenches(wrenches)
    scale = _scale(W)
    degenerate = _degenerate(W, scale)
    if degenerate is not None:
        return degenerate
    hull = None
    # Full rank (checked above) yet qhull may fail: near-duplicate points make "dupridge" topology errors; Q12 lets
    # qhull merge across them, Q14 also merges the pinched vertices of such a ridge (exact facets, no joggling: a
    # real replay's 11 contacts, 66 wrenches, fail with Q12 alone and give ours and the LP's answer with Q14).
    # Still failing: flat within its precision.
    for options in (None, "Qt Q12", "Qt Q12 Q14"):
        try:
            hull = ConvexHull(W, qhull_options=options)
            break
        except QhullError:
            continue
    if hull is None:
        return ClosureResult(False, 0.0, np.linalg.svd(W, full_matrices=False)[2][-1], "qhull_flat")
    offsets = -hull.equations[:, 6]
    nearest = int(np.argmin(offsets))
    eps = float(offsets[nearest])
    closed = eps > CLOSURE_TOL * scale
    return ClosureResult(closed, eps if closed else 0.0, hull.equations[nearest, :6].copy(), "plain_hull")


def _complete_affinely(W: np.ndarray, chosen: np.ndarray, tol: float) -> np.ndarray | None:
    """Add to ``chosen`` the extreme wrenches along the directions ``W[chosen]`` does not span affinely.

    Returns ``None`` once ``W[chosen]`` spans R^6 affinely, or a unit direction ``v`` along which all of ``W`` is
    flat (``W @ v`` constant to ``tol``): then ``hull(W)`` has no interior and there is no force closure.
    """
    for _ in range(7):
        P = W[chosen]
        centred = P - P.mean(axis=0)
        _, s, vt = np.linalg.svd(centred, full_matrices=centred.shape[0] < 6)
        rank = int(np.sum(s > tol))
        if rank >= 6:
            return None
        null = vt[rank:]
        along = W @ null.T  # (k, 6 - rank)
        spread = along.max(axis=0) - along.min(axis=0)
        flat = np.flatnonzero(spread <= 2.0 * tol)
        if flat.size:
            v: NDArray[np.float64] = null[flat[0]]
            return -v if float(np.mean(W @ v)) > 0.0 else v
        chosen[np.argmax(along, axis=0)] = True
        chosen[np.argmin(along, axis=0)] = True
    return None


def hull_closure(wrenches: object) -> ClosureResult:
    """Force closure and epsilon, exactly as :func:`plain_hull_closure`, by the cutting-plane loop.

    ``wrenches`` ``(k, 6)``. Returns a :class:`ClosureResult`; falls back to the plain hull where qhull rejects
    a subset.
    """
    return closure_of(check_wrenches(wrenches))


def closure_of(
    W: np.ndarray, hint: np.ndarray | None = None, seeds: np.ndarray | None = None
) -> ClosureResult:
    """:func:`hull_closure` on a wrench matrix already checked (finite float64 ``(k, 6)``).

    ``hint``: a unit 6-D direction that probably separates (e.g. the previous frame's ``weakest_direction`` of a
    grasp that was not in force closure: frames are temporally coherent). When no wrench has a component above
    the closure tolerance along it, the origin is not strictly inside the hull (``epsilon <= h(hint) <= tol``): no
    force closure, decided with one product (method ``"hint"``). Then the polar local search
    (:mod:`server.grasp.polar`) either finds a direction no wrench supports (method ``"polar"``) or gives the loop
    its start: a facet of the hull locally nearest the origin.

    Without the compiled search, a failed hint sends the set, probably still open, to the hull's point nearest the
    origin (method ``"min_norm"``), and when the origin turns out inside, the simplex of wrenches around it that
    Wolfe's iteration ends on starts the loop. ``seeds`` ``(s, 6)``: wrenches of a similar set's certifying subset
    (``ClosureResult.support`` of the previous frame when it was force-closed); the loop then starts from the
    wrenches of ``W`` nearest to them instead of the extremes along the axes (-40 % on the real replay's
    force-closed frames). With the compiled search both are unused: its start does as well or better.

    The decision never depends on the hint, the seeds or the start, epsilon only to round-off (the nearest facet's
    plane computed from other points, ~1e-16). A zero hint is no hint.
    """
    if W.shape[0] < 7:
        return _degenerate(W, _scale(W))  # type: ignore[return-value]  # always a result below 7 wrenches
    support = W @ _PROBE_DIRECTIONS.T
    h = support.max(axis=0)
    scale = max(h[: _AXES.shape[0]].tolist())  # max |W_ij|: the +-axis supports
    if scale <= 0.0:
        return _degenerate(W, 0.0)  # type: ignore[return-value]
    closure_tol = CLOSURE_TOL * scale
    certify_tol = CERTIFY_TOL * scale
    hint_norm = 0.0 if hint is None else float(np.sqrt(hint @ hint))
    if hint_norm == 0.0:
        hint = None
    # The support of a unit direction bounds epsilon from above: h(u) <= tol proves "not force closure".
    if hint is not None and float(np.max(W @ hint)) <= closure_tol * hint_norm:
        return ClosureResult(False, 0.0, hint / hint_norm, "hint")
    # Cheap exact rejection first: a direction along which no wrench has a positive component.
    weakest = int(h.argmin())
    if h[weakest] <= closure_tol:
        return ClosureResult(False, 0.0, _PROBE_DIRECTIONS[weakest].copy(), "probe")
    total = np.add.reduce(W, axis=0)  # along the mean wrench (its length does not matter)
    norm = math.sqrt(total @ total)
    if norm > 0.0 and -float((W @ total).min()) <= closure_tol * norm:
        return ClosureResult(False, 0.0, -total / norm, "probe")
    # A local search in the polar (server.grasp.polar, microseconds; None without the compiled library): a direction
    # no wrench supports proves an open set, and otherwise its facet, locally nearest the origin, starts the loop
    # with small hulls. On the real replay it does better than the hint's and the seeds' starts below (inspire's
    # quality p99 0.70 -> 0.60 ms), which only a checkout without the library uses.
    polar = polar_start(W, _PROBE_DIRECTIONS[h.argsort()[:_POLAR_STARTS]], certify_tol)
    if polar is not None and polar.ray is not None and float((W @ polar.ray).max()) <= closure_tol:
        return ClosureResult(False, 0.0, polar.ray, "polar")
    from_polar = polar is not None and np.count_nonzero(polar.chosen) >= 7
    if from_polar and polar is not None:
        chosen = polar.chosen
    else:
        corral = None
        if hint is not None:
            # The previous frame was open and this one probably is too, but not along the same direction: the
            # hull's point nearest the origin (Wolfe, ~10 small solves) proves it where the cutting-plane loop
            # below would grow hulls of hundreds of facets before one certifies. (Without a hint, closure is as
            # likely as not and the loop goes first: it decides both ways.)
            separating, corral = _separating_direction(W, closure_tol)
            if separating is not None:
                return ClosureResult(False, 0.0, separating, "min_norm")
        chosen = _start_set(W, support, corral, seeds)
    decided = _cutting_plane(W, chosen, closure_tol, certify_tol)
    if decided is None and from_polar:
        # qhull gave up on every option for a subset grown from the polar start (seen once in 1500 stress sets with
        # exactly repeated wrenches): the axis extremes' subsets are other hulls, ~1 ms against the plain hull's 4-40
        decided = _cutting_plane(W, _start_set(W, support, None, None), closure_tol, certify_tol)
    if decided is not None:
        return decided
    result = plain_hull_closure(W)
    return ClosureResult(
        result.force_closure, result.epsilon, result.weakest_direction, "plain_hull_fallback"
    )


def _start_set(
    W: np.ndarray, support: np.ndarray, corral: np.ndarray | None, seeds: np.ndarray | None
) -> np.ndarray:
    """The cutting-plane loop's first subset ``S`` (a mask over ``W``'s rows): Wolfe's final simplex when there is
    one, the wrenches nearest a similar set's ``seeds``, and the extremes along +-each axis (``support``: ``W``
    times the probe directions) when that makes fewer than 7."""
    chosen = np.zeros(W.shape[0], dtype=bool)
    if corral is not None:
        # Wolfe ended with a simplex of wrenches around the origin: hull(S) holds the origin from the first step
        chosen[corral] = True
    if seeds is not None and seeds.shape[0] >= 7:
        # the wrench of W nearest each seed (squared distances by one product)
        d2 = np.einsum("ij,ij->i", W, W)[:, None] - 2.0 * (W @ seeds.T)
        chosen[np.argmin(d2, axis=0)] = True
    if np.count_nonzero(chosen) < 7:
        chosen[np.argmax(support[:, : _AXES.shape[0]], axis=0)] = True  # the extremes along +-each axis
    return chosen


def _cutting_plane(
    W: np.ndarray, chosen: np.ndarray, closure_tol: float, certify_tol: float
) -> ClosureResult | None:
    """The cutting-plane loop from the subset ``chosen`` (grown in place): a certified result, or ``None`` when qhull
    could not go on (the caller asks the plain hull)."""
    completed = False
    hull = _GrowingHull(W)
    try:
        for _ in range(W.shape[0] + 1):
            try:
                equations = hull.equations(chosen)
            except QhullError as exc:
                if not completed and _flat_input(exc):
                    # Seed (or W itself) not full-dimensional: complete it once, or prove W flat.
                    completed = True
                    flat = _complete_affinely(W, chosen, closure_tol)
                    if flat is not None:
                        return ClosureResult(False, 0.0, flat, "rank")
                    continue
                # Round-off broke Q0's topology (concave ridges): merge facets (Qx) for the rest of this set, whose
                # larger subsets would fail the same way (each failed build costs as much as a good one).
                try:
                    equations = hull.merged(chosen)
                except QhullError:
                    break
            # the facets nearest the origin first (offset b = -equations[:, 6]); one array call per step: the
            # arrays are small, and numpy's per-call cost is most of the loop's own time
            order = (-equations[:, 6]).argsort()
            if -equations[order[0], 6] <= closure_tol:
                # Origin outside (or on) hull(S). A facet no wrench passes is a facet of hull(W): no force closure.
                nearest = equations[order[: np.count_nonzero(equations[:, 6] >= -closure_tol)]]
            else:
                # Only the facets nearest the origin can bound epsilon; look at those first.
                nearest = equations[order[:_FACETS_PER_STEP]]
            # > 0 where a wrench is outside the facet: a . w - b
            beyond = W @ nearest[:, :6].T
            beyond += nearest[:, 6]
            worst = beyond.max(axis=0)
            if nearest[0, 6] >= -closure_tol:
                certified = np.flatnonzero(worst <= certify_tol)
                if certified.size:
                    return ClosureResult(False, 0.0, nearest[certified[0], :6].copy(), "cutting_plane")
                added = beyond.argmax(axis=0)
            else:
                if worst[0] <= certify_tol:
                    return ClosureResult(
                        True, float(-nearest[0, 6]), nearest[0, :6].copy(), "cutting_plane", W[chosen]
                    )
                # h_W(a) = b + worst bounds epsilon from above; facets below that bound need their violators.
                bound = np.maximum(worst, 0.0)
                bound -= nearest[:, 6]
                upper = bound.min()
                grow = (nearest[:, 6] > -upper) & (worst > certify_tol)
                added = beyond[:, grow].argmax(axis=0)
            if chosen[added].all():
                break
            chosen[added] = True
    finally:
        hull.close()
    return None


_FLAT_ERRORS = ("QH6154", "QH6214")
"""qhull's errors for input that is not full-dimensional (initial simplex flat; not enough points): the other errors
under ``Q0`` are round-off in the topology (e.g. ``QH6115`` concave ridges), which merging (``Qx``) repairs."""


def _flat_input(exc: QhullError) -> bool:
    message = str(exc)
    return any(code in message for code in _FLAT_ERRORS)


def _separating_direction(W: np.ndarray, closure_tol: float) -> tuple[np.ndarray | None, np.ndarray]:
    """A unit direction no wrench has a component above ``closure_tol`` along (so no force closure), from the
    point of ``hull(W)`` nearest the origin (:func:`server.grasp.min_norm.nearest_point`); ``None`` when that point
    is (numerically) the origin or its direction does not check out. The check is one product, so the answer does not
    rest on the iteration."""
    nearest = nearest_point(W)
    x = nearest.x
    distance = float(np.sqrt(x @ x))
    if distance <= 0.0:
        return None, nearest.corral
    u = -x / distance
    return (u if float(np.max(W @ u)) <= closure_tol else None), nearest.corral


def hull_force_closure(wrenches: object) -> tuple[bool, float]:
    """``(force_closure, epsilon)`` of the ``(k, 6)`` wrenches (the fast exact :func:`hull_closure`)."""
    result = hull_closure(wrenches)
    return result.force_closure, result.epsilon


def plain_hull_force_closure(wrenches: object) -> tuple[bool, float]:
    """``(force_closure, epsilon)`` from the plain hull over all wrenches (:func:`plain_hull_closure`)."""
    result = plain_hull_closure(wrenches)
    return result.force_closure, result.epsilon
