"""A start set for the force-closure cutting-plane loop from a local search in the polar (:mod:`.closure`).

When the origin is inside ``conv(W)`` the polar set ``P* = {y : W y <= 1}`` is a polytope whose vertices are the
hull's facets (facet ``a . x <= b`` is the vertex ``a / b``), so the facet nearest the origin, the one that gives
epsilon, is the vertex of largest norm. From a few start directions (the probe directions the wrenches support
least), a walk from ``y = 0`` to a vertex and simplex pivots on ``max c . y`` with ``c = y / |y|`` reach a vertex
that is a local maximum of ``|y|``: a facet of ``conv(W)`` locally nearest the origin. The wrenches tight there,
plus the one furthest on the other side, start the loop: on the benchmark's force-closed 5-contact sets from 3
directions the search ends on the true nearest facet 9 times in 10 and the loop needs about half the qhull work of
the start from the axis extremes (its hulls stay smaller). It is only a start: every answer is still certified by
the loop's hulls, so the decision and epsilon never depend on it.

The search runs in a few microseconds of C (``_polar.c``, built by ``make`` into ``_polar.so`` next to this file and
called through ctypes; no Python headers needed). Without the library (a checkout not built by ``make``),
:data:`AVAILABLE` is False and the loop starts from the axis extremes: same answers, slower.

A search that finds ``P*`` unbounded along a direction ``u`` (no wrench has a component above the tolerance along
it) returns ``u``: a candidate proof that the origin is not strictly inside, which the caller checks with one
product.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LIBRARY = Path(__file__).with_name("_polar.so")
MAX_PIVOTS = 50
"""Pivots per search (degenerate vertices can stall the simplex method); the vertex reached so far is used."""
TIGHT_TOL = 1e-9
"""A wrench is on the end vertex's facet when ``1 - w . y <= TIGHT_TOL`` (``y`` the polar vertex)."""


def _load() -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL(str(LIBRARY))
        fn = lib.ufg_polar_start
    except (OSError, AttributeError):  # not built, built for another machine, or an old build
        return None
    fn.restype = ctypes.c_int
    p = ctypes.c_void_p
    fn.argtypes = [p, ctypes.c_int, p, ctypes.c_int, ctypes.c_int, ctypes.c_double, ctypes.c_double, p, p, p]
    return lib


_LIB = _load()
AVAILABLE = _LIB is not None
"""Whether the compiled search is loaded (``make`` builds it; see the module docstring)."""


@dataclass(frozen=True)
class PolarStart:
    """``chosen``: mask over the wrenches (the loop's start set; empty when no search reached a vertex);
    ``ray``: a unit direction no wrench was found to support (check it before using it as a proof), else None."""

    chosen: np.ndarray
    ray: np.ndarray | None


def polar_start(W: np.ndarray, directions: np.ndarray, tol: float) -> PolarStart | None:
    """Local searches from each row of ``directions`` (``(m, 6)``, unit) over the wrenches ``W`` (``(k, 6)``,
    finite float64); ``tol``: the smallest component along a move that counts as blocking it (``W``'s units).
    None when the compiled search is not available."""
    if _LIB is None:
        return None
    W = np.ascontiguousarray(W, dtype=np.float64)
    dirs = np.ascontiguousarray(directions, dtype=np.float64)
    k = W.shape[0]
    mask = np.zeros(k, dtype=np.uint8)
    scratch = np.empty(k, dtype=np.uint8)
    ray = np.zeros(6)
    found = _LIB.ufg_polar_start(
        W.ctypes.data, k, dirs.ctypes.data, dirs.shape[0], MAX_PIVOTS, float(tol), TIGHT_TOL,
        mask.ctypes.data, ray.ctypes.data, scratch.ctypes.data,
    )  # fmt: skip
    if found < 0:
        return PolarStart(np.zeros(k, dtype=bool), ray)
    return PolarStart(mask.view(bool), None)
