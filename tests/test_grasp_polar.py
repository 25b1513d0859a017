"""The polar local search that starts the force-closure loop (``server.grasp.polar``, C in ``_polar.c``): its
unbounded directions are real separating directions, on force-closed sets it ends on a facet of the hull (the true
nearest one on most sets), and odd input (flat, duplicated, few rows, huge or tiny scales) neither crashes nor
returns a false proof. The answers of ``hull_closure`` never depend on it (tests/test_grasp_closure.py checks them
with and without it)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from server.grasp import contact_wrenches, plain_hull_closure
from server.grasp.closure import _PROBE_DIRECTIONS, CERTIFY_TOL
from server.grasp.polar import AVAILABLE, LIBRARY, polar_start
from server.grasp.samples import KINDS, random_contact_set

if not AVAILABLE:
    if os.environ.get("CI") == "true":
        pytest.fail(f"{LIBRARY} is not built: `make` compiles it", pytrace=False)
    pytestmark = pytest.mark.skip(reason=f"{LIBRARY} not built (run make)")


def _search(W: np.ndarray, starts: int = 3):
    h = (W @ _PROBE_DIRECTIONS.T).max(axis=0)
    return polar_start(W, _PROBE_DIRECTIONS[h.argsort()[:starts]], CERTIFY_TOL * np.abs(W).max())


def _sets(seed: int, count: int, sizes=(3, 4, 5, 6, 8, 10)):
    rng = np.random.default_rng(seed)
    for i in range(count):
        n = int(rng.choice(sizes))
        yield contact_wrenches(*random_contact_set(rng, n, KINDS[i % len(KINDS)]))


def test_unbounded_directions_separate_and_closed_sets_end_on_their_nearest_facet():
    rays = closed = nearest = 0
    for W in _sets(3, 600):
        ref = plain_hull_closure(W)
        start = _search(W)
        scale = np.abs(W).max()
        if start.ray is not None:
            # a proof of "not force closure": no wrench has a component above the tolerance along it
            assert np.linalg.norm(start.ray) == pytest.approx(1.0)
            assert np.max(W @ start.ray) <= 1e-12 * scale
            assert not ref.force_closure
            rays += 1
            continue
        if ref.force_closure:
            closed += 1
            assert np.count_nonzero(start.chosen) >= 7
            hull = ConvexHull(W, qhull_options="Qt Q12")
            facet = hull.simplices[np.argmin(-hull.equations[:, 6])]
            nearest += bool(start.chosen[facet].all())
    assert rays > 100 and closed > 200
    # three start directions find the facet that gives epsilon on most force-closed sets (measured ~90 %); the loop
    # certifies it, or another, either way
    assert nearest >= 0.75 * closed, (nearest, closed)


def test_odd_input_never_gives_a_false_proof():
    rng = np.random.default_rng(8)
    base = next(iter(_sets(1, 1, (5,))))
    cases = {
        "flat": np.hstack([base[:, :5], np.zeros((base.shape[0], 1))]),
        "duplicated": np.vstack([base, base, base]),
        "seven rows": base[:7],
        "tiny": base * 1e-9,
        "huge": base * 1e9,
        "jittered copies": np.vstack([base, base + rng.normal(scale=1e-13, size=base.shape)]),
        "one contact": base[:6],
    }
    for name, W in cases.items():
        ref = plain_hull_closure(W)
        start = _search(W)
        assert start.chosen.shape == (W.shape[0],) and start.chosen.dtype == bool, name
        if start.ray is not None:
            assert np.max(W @ start.ray) <= 1e-12 * np.abs(W).max(), name
            assert not ref.force_closure, name
    # the flat set has a direction nothing supports: the search finds one
    assert _search(cases["flat"]).ray is not None


def test_searches_on_threads_give_the_same_masks():
    sets = list(_sets(5, 200))
    alone = [_search(W) for W in sets]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(_search, sets))
    for a, b in zip(alone, threaded, strict=True):
        assert np.array_equal(a.chosen, b.chosen)
        assert (a.ray is None) == (b.ray is None)


def test_when_qhull_gives_up_on_the_polar_start_the_axis_start_is_tried_before_the_plain_hull(monkeypatch):
    """A subset grown from the polar start on which qhull fails under every option (seen with exactly repeated
    wrenches) is not the end: the loop runs again from the axis extremes, whose subsets are other hulls."""
    from server.grasp import closure

    W = next(W for W in _sets(12, 50, (6,)) if plain_hull_closure(W).force_closure)  # one the loop decides
    reference = plain_hull_closure(W)
    real = closure._cutting_plane
    starts: list[np.ndarray] = []

    def first_gives_up(W, chosen, closure_tol, certify_tol):
        starts.append(chosen.copy())
        return None if len(starts) == 1 else real(W, chosen, closure_tol, certify_tol)

    monkeypatch.setattr(closure, "_cutting_plane", first_gives_up)
    result = closure.hull_closure(W)
    assert len(starts) == 2
    assert result.method == "cutting_plane"
    axes = np.zeros(W.shape[0], dtype=bool)
    axes[np.argmax(W @ closure._AXES.T, axis=0)] = True
    assert np.array_equal(starts[1], axes)
    assert result.force_closure == reference.force_closure
    assert result.epsilon == pytest.approx(reference.epsilon, abs=1e-12)


def test_the_library_is_built_from_the_present_source_and_answers():
    """CI runs the fast path (the module fails there when the library is missing): built from the present
    source, not a stale build, and answering."""
    source = LIBRARY.with_name("_polar.c")
    assert LIBRARY.stat().st_mtime >= source.stat().st_mtime, "the library is older than _polar.c: run make"
    W = next(iter(_sets(3, 1, (5,))))
    start = polar_start(W, np.eye(6)[:3], 1e-12)
    assert start is not None and start.chosen.shape == (W.shape[0],)
    assert start.ray is not None or np.count_nonzero(start.chosen) >= 6
