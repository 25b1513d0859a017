"""The fast force-closure test against the references: the LP on 10k random contact sets, the plain hull's epsilon
on a few hundred (same decision, same epsilon to 1e-9)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from server.grasp import contact_wrenches, hull_closure, lp_force_closure, plain_hull_closure
from server.grasp.samples import KINDS, random_contact_set


def random_wrench_sets(seed: int, count: int, sizes: tuple[int, ...]):
    rng = np.random.default_rng(seed)
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        n = int(rng.choice(sizes))
        points, normals, center, length = random_contact_set(rng, n, kind)
        mu = float(rng.choice([0.3, 0.5, 0.8]))
        yield kind, n, contact_wrenches(points, normals, center, length, mu=mu, rays=6)


def _decisions_against_the_lp(count: int) -> Counter[str]:
    mismatches = []
    methods: Counter[str] = Counter()
    closed = 0
    for i, (kind, n, W) in enumerate(random_wrench_sets(2026, count, (2, 3, 4, 5, 6))):
        ours = hull_closure(W)
        methods[ours.method] += 1
        closed += ours.force_closure
        if ours.force_closure != lp_force_closure(W):
            mismatches.append((i, kind, n, ours.epsilon))
    assert not mismatches, mismatches[:10]
    # a real mix: both answers common
    assert 0.2 * count < closed < 0.8 * count
    return methods


@pytest.mark.slow
def test_decisions_equal_the_lp_on_10k_random_contact_sets():
    methods = _decisions_against_the_lp(10_000)
    # every early exit exercised: the polar search's unbounded direction among them
    assert {"probe", "polar", "cutting_plane"} <= set(methods), methods


def test_without_the_compiled_polar_search_decisions_still_equal_the_lp(monkeypatch):
    """A checkout not built by ``make`` has no ``_polar.so``: the loop starts from the axis extremes and proves flat
    sets by their rank, with the same answers."""
    from server.grasp import closure

    monkeypatch.setattr(closure, "polar_start", lambda *args: None)
    methods = _decisions_against_the_lp(1500)
    assert {"rank", "probe", "cutting_plane"} <= set(methods), methods
    assert "polar" not in methods



def test_epsilon_equals_the_plain_hull_on_300_random_contact_sets():
    worst = 0.0
    closed = 0
    for kind, n, W in random_wrench_sets(7, 300, (3, 4, 5, 6, 8, 10)):
        ours, ref = hull_closure(W), plain_hull_closure(W)
        assert ours.force_closure == ref.force_closure, (kind, n, ours, ref)
        worst = max(worst, abs(ours.epsilon - ref.epsilon))
        closed += ref.force_closure
        if ours.force_closure:
            # the certificate: no wrench lies beyond the reported nearest facet
            assert np.max(W @ ours.weakest_direction) == pytest.approx(ours.epsilon, abs=1e-9)
    assert worst <= 1e-9
    assert 60 < closed < 280


def test_epsilon_matches_on_large_contact_sets():
    rng = np.random.default_rng(99)
    for n in (15, 20):
        for kind in ("sphere", "box", "pinch"):
            W = contact_wrenches(*random_contact_set(rng, n, kind))
            ours, ref = hull_closure(W), plain_hull_closure(W)
            assert ours.force_closure == ref.force_closure
            assert ours.epsilon == pytest.approx(ref.epsilon, abs=1e-9)


def test_row_order_and_duplicates_do_not_change_the_answer():
    rng = np.random.default_rng(4)
    W = contact_wrenches(*random_contact_set(rng, 6, "sphere"))
    base = hull_closure(W)
    assert base.force_closure
    for _ in range(10):
        shuffled = np.vstack([W, W[:7]])[rng.permutation(W.shape[0] + 7)]
        again = hull_closure(shuffled)
        assert again.force_closure and again.epsilon == pytest.approx(base.epsilon, abs=1e-12)


@pytest.mark.parametrize("polar_search", [True, False], ids=["polar start", "axis start"])
def test_a_q0_round_off_failure_switches_the_set_to_merged_hulls(monkeypatch, polar_search):
    """When round-off breaks a Q0 hull (qhull QH6115, concave ridges) the loop builds that set's hull again with Qx
    and keeps it for the rest of the set instead of failing Q0 again (a failed build costs as much as a good one);
    a flat subset is still completed first. Answers stay the plain hull's. Near-duplicate wrenches (two contacts
    a picometre apart, as MuJoCo reports on a mesh edge) are what breaks Q0: every other set gets a jittered
    copy of its rows."""
    from scipy.spatial import QhullError

    from server.grasp import closure

    builds: list[tuple[bytes, str]] = []
    real = closure._GrowingHull._update

    def logged(self, chosen):
        try:
            real(self, chosen)
        except QhullError as exc:
            builds.append((self.options, "flat" if closure._flat_input(exc) else "round-off"))
            raise
        builds.append((self.options, "ok"))

    monkeypatch.setattr(closure._GrowingHull, "_update", logged)
    if not polar_search:  # the axis extremes' start sets are flat now and then: the completion path
        monkeypatch.setattr(closure, "polar_start", lambda *args: None)
    seen = {"round-off": 0, "flat": 0}
    rng = np.random.default_rng(11)
    for i, (_, _, W) in enumerate(random_wrench_sets(2026, 400, (3, 5, 8, 10))):
        ref = plain_hull_closure(W)  # of the rows without their copies: qhull's default options fail on those
        if i % 2:
            W = np.vstack([W, W + rng.normal(scale=1e-12, size=W.shape)])
        builds.clear()
        ours = closure.hull_closure(W)
        assert ours.force_closure == ref.force_closure and abs(ours.epsilon - ref.epsilon) <= 1e-9
        failures = [i for i, (_, what) in enumerate(builds) if what == "round-off"]
        for what in ("round-off", "flat"):
            seen[what] += any(w == what for _, w in builds)
        if failures:
            after = builds[failures[0] + 1 :]
            assert all(opt != b"Q0" for opt, _ in after), builds
    assert seen["round-off"] >= 10, seen
    assert seen["flat"] >= (0 if polar_search else 1), seen  # the completion path too
