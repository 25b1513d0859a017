"""The per-frame fingertip refinement (``server.retarget.refine``) on real hands and the real recorded frames: its
vectorised residual is the auto-calibration's objective, a step is kept only if it lowers that objective (never
worse than JAM's answer, the Allegro included), the pinch closure closes a pinch beyond the human's reading while
leaving open frames alone; and the generated grasp templates use the hand's active calibration."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.retarget import FingertipRefiner, Retargeter, fidelity, human_tips, pinch_closure
from server.retarget.auto import TipObjective, pinch_frames, split_frames
from server.retarget.refine import CLOSE_FULL, CLOSE_START, CONTACT
from server.robots import load_hand
from server.sim.fk import RobotFK

pytestmark = pytest.mark.shared


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))


@pytest.fixture(scope="module")
def allegro(tmp_path_factory):
    path = require_shared("hands", "allegro_hand_menagerie", "right_hand.xml")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("UFG_DATA_DIR", str(tmp_path_factory.mktemp("refine-store")))
        from server.core.config import get_settings
        from server.robots import import_hand

        get_settings(fresh=True)
        yield import_hand(path, "allegro").desc
    get_settings(fresh=True)


def test_pinch_closure_is_smooth_monotone_and_leaves_open_distances():
    d = np.linspace(0.0, 1.0, 2001)
    c = pinch_closure(d)
    np.testing.assert_array_equal(c[d >= CLOSE_START], d[d >= CLOSE_START])
    np.testing.assert_allclose(c[d <= CLOSE_FULL], CONTACT)
    assert np.all(np.diff(c) >= -1e-12)  # monotone: a wider human pinch never asks for a tighter robot one
    h = 1e-7
    for x, slope in ((CLOSE_START, 1.0), (CLOSE_FULL, 0.0)):  # C1: no kink where the closure starts or ends
        left, right = (pinch_closure(np.array([x, x - h])) @ [1, -1]) / h, (pinch_closure(np.array([x + h, x])) @ [1, -1]) / h
        assert left == pytest.approx(slope, abs=1e-4) and right == pytest.approx(slope, abs=1e-4)
    assert pinch_closure(np.array([0.159]))[0] < 0.06


@pytest.mark.parametrize("hand", ["shadow", "inspire"])
def test_the_vectorised_residual_is_the_auto_calibration_objective(hand, frames):
    desc = load_hand(hand)
    fk = RobotFK(desc)
    ref = FingertipRefiner(desc, fk, closure=False)
    obj = TipObjective(fk, list(fk.tips), fk.hand_size)
    picks = frames[::97]
    u0 = Retargeter.for_hand(desc, calibration=None)(picks).u
    human = human_tips(picks)
    for t in range(len(picks)):
        u = u0[t] + 0.05 * ref.movable
        anchor = ref.J @ u0[t]
        r0, j0 = obj.residual(ref.J @ u, human[t], anchor, ref.ridge)
        assert ref.cost(u, human[t], u0[t]) == pytest.approx(float(r0 @ r0), rel=1e-6)
        w, wt = ref.residual.prepare(human[t : t + 1])
        r, jr, _ = ref.residual(u, w[0], wt[0])
        d = (u - u0[t])[ref.idx]
        np.testing.assert_allclose(jr.T @ r + ref.residual.R @ d, (j0 @ ref.residual.Jm).T @ r0, atol=1e-6)


@pytest.mark.parametrize("hand", ["hnu", "allegro"])
def test_the_hot_paths_agree_with_the_plain_ones(hand, frames, allegro):
    """The refinement's shortcuts change no number: positions-only FK (``tips_pos``) and the Jacobian reusing its
    kinematics equal a fresh ``tips_jac``; a frame with no thumb-finger pair near a pinch prepares the same targets
    with and without the pinch closure, a pinch frame gets ``pinch_closure`` of the human's distances."""
    desc = allegro if hand == "allegro" else load_hand(hand)
    fk, fresh = RobotFK(desc), RobotFK(desc)
    J = np.asarray(desc.coupling)
    u = Retargeter.for_hand(desc, calibration=None)(frames[::50]).u
    for q in u @ J.T:
        pos = fk.tips_pos(q)
        p2, j2 = fk.tips_jac(q)  # reuses tips_pos's kinematics
        p3, j3 = fresh.tips_jac(q.copy())
        np.testing.assert_allclose(pos, p3, atol=1e-15)
        np.testing.assert_allclose(p2, p3, atol=1e-15)
        np.testing.assert_allclose(j2, j3, atol=1e-15)
    np.testing.assert_allclose(fk.tips_jac((u @ J.T)[0])[1], fresh.tips_jac((u @ J.T)[0])[1], atol=1e-15)
    human = human_tips(frames)
    closing, literal = FingertipRefiner(desc, fk), FingertipRefiner(desc, fk, closure=False)
    res = closing.residual
    H = human[:, res.rows]  # the robot's fingers, its order
    others = [i for i in range(res.k) if i != res.thumb]
    d = np.linalg.norm(H[:, [res.thumb]] - H[:, others], axis=-1)  # thumb-finger distances, (T, K)
    far, near = np.flatnonzero(d.min(axis=1) > CLOSE_START)[:5], np.flatnonzero(d.min(axis=1) < CLOSE_FULL + 0.02)[:5]
    assert far.size and near.size
    for a, b in zip(closing.residual.prepare(human[far]), literal.residual.prepare(human[far])):
        np.testing.assert_array_equal(a, b)
    w, wt = res.prepare(human[near])
    K = res.K
    np.testing.assert_allclose(wt[:, :K] / w[:, :K], pinch_closure(d[near]), atol=1e-9)


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_refinement_is_never_worse_than_jam(hand, frames, allegro):
    """Each kept step lowers the objective: on every frame the refined cost is at most JAM's, and on the whole the
    fingertip fidelity is better (the Allegro's plain damped steps used to double its error)."""
    desc = allegro if hand == "allegro" else load_hand(hand)
    fk = RobotFK(desc)
    picks = frames[::9]
    human = human_tips(picks)
    u = Retargeter.for_hand(desc, calibration=None)(picks).u
    for closure in (False, True):
        ref = FingertipRefiner(desc, fk, closure=closure)
        theta, v = ref.refine_frames(u, human)
        np.testing.assert_allclose(theta, v @ ref.J.T, atol=1e-12)
        rng = np.asarray(desc.actuator_ranges)
        assert np.all(v >= rng[:, 0] - 1e-12) and np.all(v <= rng[:, 1] + 1e-12)
        for t in range(len(picks)):
            assert ref.cost(v[t], human[t], u[t]) <= ref.cost(u[t], human[t]) + 1e-12
    J = np.asarray(desc.coupling)
    tips = list(fk.tips)
    robot = np.stack([fk.tips_jac(q)[0] for q in theta]) / fk.hand_size
    before = fidelity(human, np.stack([fk.tips_jac(q)[0] for q in u @ J.T]) / fk.hand_size, tips)
    after = fidelity(human, robot, tips)
    assert after.thumb_finger_error < before.thumb_finger_error


def test_pinch_closure_closes_shadows_pinch_and_keeps_the_pinch_frames_near(frames):
    """The human's closest thumb-index approach is 0.159 hand sizes; with the closure Shadow's refined thumb meets
    its index tip (<= 0.10) on those frames, while the pinch frames as a whole stay near the human's and
    frames with an open thumb are not pulled in (the 0.05 target itself is bench/fidelity.py's, from the auto JAM)."""
    desc = load_hand("shadow")
    fk = RobotFK(desc)
    human = human_tips(frames)
    pinch = pinch_frames(human)
    d_human = np.linalg.norm(human[:, 0] - human[:, 1], axis=-1)
    tight = np.flatnonzero(d_human < 0.2)
    open_ = np.flatnonzero(d_human > 0.6)[::25]
    picks = np.concatenate([np.flatnonzero(pinch), open_])
    u = Retargeter.for_hand(desc, calibration=None)(frames[picks]).u
    got = {}
    for closure in (False, True):
        # from the default mapping (Shadow's thumb 0.58 away on the pinch frames) more steps than the default 2,
        # which start from an auto-calibrated JAM in bench/fidelity.py
        theta, _ = FingertipRefiner(desc, fk, closure=closure, steps=8, tol=0.0).refine_frames(u, human[picks])
        tips = np.stack([fk.tips_jac(q)[0] for q in theta]) / fk.hand_size
        got[closure] = np.linalg.norm(tips[:, 0] - tips[:, 1], axis=-1)
    on_tight = np.isin(picks, tight)
    assert got[True][on_tight].min() <= 0.10 < got[False][on_tight].min()
    is_pinch = np.isin(picks, np.flatnonzero(pinch))
    gap = {c: float(np.mean(np.abs(got[c][is_pinch] - d_human[picks][is_pinch]))) for c in got}
    assert gap[True] <= gap[False] + 0.02 and gap[True] <= 0.06  # bench/fidelity.py: 0.02-0.03 from the auto JAM
    np.testing.assert_allclose(got[True][~is_pinch], got[False][~is_pinch], atol=0.02)


def test_a_stratified_split_keeps_pinches_on_both_sides(frames):
    pinch = pinch_frames(human_tips(frames))
    for seed in range(6):
        train, test = split_frames(len(frames), seed, 0.3, 20, strata=pinch)
        assert set(train).isdisjoint(test) and train.size + test.size == len(frames)
        assert pinch[train].sum() > 0 and pinch[test].sum() > 0
    again = split_frames(len(frames), 2, 0.3, 20, strata=pinch)
    np.testing.assert_array_equal(again[1], split_frames(len(frames), 2, 0.3, 20, strata=pinch)[1])


def test_generated_grasp_templates_use_the_active_calibration(ufg_env):
    """``ufg dataset generate``'s candidates are retargeted through the hand's active calibration: activating one
    changes the template's actuator targets to that calibration's JAM + RTJ, activating 0 brings the default back."""
    from server.dataset.judge import _scene, build_candidate, candidate_rng
    from server.dataset.templates import templates_for
    from server.retarget.calibration import Calibration, activate_calibration, save_calibration
    from server.retarget.mapping import FingerBlock, JointMapping

    desc = load_hand("inspire")
    blocks = {f: FingerBlock(human=b.human, robot=b.robot, W=0.7 * np.asarray(b.W), b=np.asarray(b.b) + 0.05)
              for f, b in JointMapping.from_description(desc).blocks.items()}
    calib = save_calibration(Calibration(hand="inspire", blocks=blocks, note="test"))
    scene = _scene("inspire", "bottle_small")
    template = templates_for("bottle")[0]
    got = {}
    for version in (0, calib.version, 0):
        activate_calibration("inspire", version)
        grasp, info = build_candidate(scene, template, candidate_rng(0, "inspire", "bottle_small", 0))
        got.setdefault(version, []).append(grasp.u_close)
        closed = np.asarray(info["human_angles"])[None]
        expect = Retargeter.for_hand(desc, calibration=version or None).from_angles(closed)[1][0]
        lim = scene.model.actuator_ctrlrange[scene.hand_actuator_ids]
        np.testing.assert_allclose(grasp.u_close, np.clip(expect, lim[:, 0], lim[:, 1]), atol=1e-9)
    assert not np.allclose(got[0][0], got[calib.version][0])
    np.testing.assert_allclose(got[0][0], got[0][1])



def test_cross_terms_keep_one_linear_w():
    """The geometry stage's cross terms enter at weight 0 (the same JAM until the stage moves them) and the blocks
    still compile into one valid W."""
    from server.retarget.auto import CROSS_TERMS, with_cross_terms
    from server.retarget.mapping import JointMapping

    inspire = load_hand("inspire")
    plain = JointMapping.from_description(inspire)
    blocks = with_cross_terms(plain.blocks)
    assert blocks["thumb"].human[-4:] == CROSS_TERMS["thumb"]
    assert np.all(blocks["index"].W[:, -2:] == 0.0)
    np.testing.assert_array_equal(JointMapping.from_blocks(inspire.joint_names, inspire.limits, blocks).W, plain.W)
