"""The separating-direction hint of the force-closure test (``closure_of(W, hint)``, ``evaluate(..., hint=)``, the
pipeline's warm start, and the nearest-point proof a failed hint leads to): it only makes "not force closure" cheaper
and never changes a decision or an epsilon, on random contact sets with arbitrary hints and on the 621 real recorded
frames replayed in the sim, where the plain hull reference agrees too."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.grasp import contact_wrenches, evaluate, lp_force_closure
from server.grasp.closure import closure_of, plain_hull_closure
from server.grasp.errors import GraspInputError
from server.grasp.samples import KINDS, random_contact_set
from server.pipeline import FramePipeline
from server.sim import build_scene
from server.sim.contacts import contact_arrays


@pytest.mark.parametrize("polar_search", [True, False], ids=["polar search", "no compiled search"])
def test_any_hint_leaves_decision_and_epsilon_unchanged_on_random_sets(monkeypatch, polar_search):
    from server.grasp import closure

    if not polar_search:
        monkeypatch.setattr(closure, "polar_start", lambda *args: None)
    proofs = ("hint", "polar", "min_norm") if polar_search else ("hint", "min_norm")
    rng = np.random.default_rng(11)
    previous = None
    used = nearest = 0
    for i in range(1000):
        n = int(rng.choice([3, 4, 5, 6, 8, 10]))
        points, normals, center, length = random_contact_set(rng, n, KINDS[i % len(KINDS)])
        W = contact_wrenches(points, normals, center, length)
        plain = closure_of(W)
        hints = [rng.normal(size=6), -plain.weakest_direction, plain.weakest_direction]
        if previous is not None:
            hints.append(previous)  # another set's separating direction, as a stale cache would give
        for hint in hints:
            hinted = closure_of(W, hint)
            assert hinted.force_closure == plain.force_closure, (i, hint)
            # a failed hint may start the hull search from Wolfe's simplex: the same facet, to round-off
            assert hinted.epsilon == pytest.approx(plain.epsilon, rel=1e-12, abs=1e-15)
            assert hinted.method != "plain_hull_fallback"
            if hinted.method in proofs:
                used += 1
                nearest += hinted.method != "hint"
                # the certificate: no wrench has a positive component along the direction
                assert np.max(W @ hinted.weakest_direction) <= 1e-9 * np.max(np.abs(W))
                assert np.linalg.norm(hinted.weakest_direction) == pytest.approx(1.0)
        if not plain.force_closure:
            previous = plain.weakest_direction
    assert used > 60
    # a hint that fails on an open set sends it to the polar search's or the nearest-point proof instead of the
    # hull loop
    assert nearest > 60


def test_hinted_no_agrees_with_the_lp():
    rng = np.random.default_rng(5)
    checked = 0
    for i in range(300):
        points, normals, center, length = random_contact_set(rng, 5, KINDS[i % len(KINDS)])
        W = contact_wrenches(points, normals, center, length)
        for hint in (closure_of(W).weakest_direction, rng.normal(size=6)):
            r = closure_of(W, hint)
            if r.method in ("hint", "polar", "min_norm"):
                assert not lp_force_closure(W)
                checked += 1
    assert checked > 40


def test_bad_hints_are_user_errors():
    rng = np.random.default_rng(0)
    points, normals, center, length = random_contact_set(rng, 4, "sphere")
    with pytest.raises(GraspInputError, match="6-vector"):
        evaluate(points, normals, center, length, hint=np.ones(5))
    with pytest.raises(GraspInputError, match="NaN"):
        evaluate(points, normals, center, length, hint=np.full(6, np.nan))
    # a zero hint proves nothing and is ignored
    assert evaluate(points, normals, center, length, hint=np.zeros(6)) == evaluate(
        points, normals, center, length
    )


def test_warm_start_never_changes_an_answer_on_the_real_replay():
    frames = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    scene = build_scene("inspire", "bottle_small")
    warm, cold = FramePipeline(scene), FramePipeline(scene, warm_start=False)
    hits = closed = checked = seeded = 0
    previous = None
    for kp in frames:
        a, b = warm.process(kp), cold.process(kp)
        assert a.ok and b.ok
        # the two pipelines step identical sims: identical contacts, and the same grasp answers
        assert len(a.contacts) == len(b.contacts)
        # (after a force-closed frame the warm pipeline starts its hull search from that frame's certifying
        # wrenches: the same facet, its plane computed from other points, so epsilon to round-off)
        assert a.force_closure == b.force_closure and a.epsilon == pytest.approx(b.epsilon, abs=1e-12)
        closed += a.force_closure
        if len(a.contacts) >= 2:
            d = warm.session.data
            pts, nrm, _ = contact_arrays(a.contacts)
            W = contact_wrenches(
                pts, nrm, scene.object_com(d), scene.obj.radius, object_rotation=scene.object_rotation(d)
            )
            r = closure_of(W, previous)
            assert r.force_closure == a.force_closure and r.epsilon == pytest.approx(a.epsilon, abs=1e-12)
            seeded += a.quality.support is not None and warm._support is not None
            hits += r.method == "hint"
            if len(a.contacts) >= 8 or a.force_closure:
                # the plain hull agrees (these real sets repeat MuJoCo contacts ~1e-18 m apart: qhull's
                # "dupridge" errors, which once read as "flat", are retried with Q12)
                ref = plain_hull_closure(W)
                assert ref.force_closure == a.force_closure
                assert ref.epsilon == pytest.approx(a.epsilon, abs=1e-9)
                checked += 1
            previous = None if r.force_closure else r.weakest_direction
    assert closed > 0 and hits > 0 and checked >= closed and seeded > 0


def test_seeds_leave_decision_and_epsilon_unchanged_on_random_sets():
    """``closure_of(W, seeds=...)``: the hull search starts from the wrenches nearest a previous certifying subset
    (the stream's force-closed frames); any seeds, even another set's, give the same decision and epsilon to
    round-off."""
    rng = np.random.default_rng(21)
    previous = None
    seeded = 0
    for i in range(600):
        n = int(rng.choice([4, 5, 6, 8, 10]))
        points, normals, center, length = random_contact_set(rng, n, KINDS[i % len(KINDS)])
        W = contact_wrenches(points, normals, center, length)
        plain = closure_of(W)
        for seeds in (plain.support, previous, rng.normal(size=(9, 6)), rng.normal(size=(3, 6))):
            if seeds is None:
                continue
            r = closure_of(W, seeds=seeds)
            assert r.force_closure == plain.force_closure, i
            assert r.epsilon == pytest.approx(plain.epsilon, abs=1e-12)
            seeded += 1
        if plain.force_closure:
            assert plain.support is not None and plain.support.shape[1] == 6
            previous = plain.support
    assert seeded > 1000
    with pytest.raises(GraspInputError, match="seeds"):
        points, normals, center, length = random_contact_set(rng, 4, "sphere")
        evaluate(points, normals, center, length, seeds=np.ones((3, 5)))
