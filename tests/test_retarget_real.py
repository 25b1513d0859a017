"""Retargeting on real data: the 621 recorded human frames on every bundled hand and every real third-party hand.

Real hands from ``../shared/data/hands`` are imported through ``server.robots``' importer into the per-test store
(``ufg_env``), then retargeted with the default mapping derived for them. Checks: joint values inside the limits,
actuator commands inside their ranges, no NaN, smooth over time; RTJ identities on every bundled hand; the fingertip
term with the real MuJoCo FK; left/right handling.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.retarget import (
    Actuation,
    CalibrationSamples,
    HandednessMismatchError,
    JointMapping,
    Retargeter,
    fit_calibration,
)
from server.robots import list_hands, load_hand

BUNDLED = list_hands()
REAL_HANDS = [
    ("shadow_hand_menagerie", "right_hand.xml"),
    ("inspire_hand_robosuite", "inspire_right_hand.xml"),
    ("hnu_hand_unifucgrasp", "hunan_hand.urdf"),
    ("allegro_hand_menagerie", "right_hand.xml"),
]


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    kp = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    assert kp.shape == (621, 21, 3)
    return kp


def check_retargeted(desc, retargeter: Retargeter, kp: np.ndarray) -> None:
    res = retargeter(kp)
    T, n = res.theta.shape
    assert (T, n) == (621, len(desc.joint_names))
    assert res.u.shape == (621, len(desc.actuator_names))
    assert np.all(np.isfinite(res.theta)) and np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.residual))
    lim = np.asarray(desc.limits)
    assert np.all(res.theta >= lim[:, 0] - 1e-12) and np.all(res.theta <= lim[:, 1] + 1e-12)
    rng = np.asarray(desc.actuator_ranges)
    assert np.all(res.u >= rng[:, 0] - 1e-12) and np.all(res.u <= rng[:, 1] + 1e-12)
    # Smooth: JAM never amplifies a frame-to-frame change beyond |W| (clipping is 1-Lipschitz) ...
    d_theta = np.abs(np.diff(res.theta, axis=0))
    d_human = np.abs(np.diff(res.angles, axis=0))
    bound = d_human @ np.abs(retargeter.mapping.W).T
    assert np.all(d_theta <= bound + 1e-9)
    # ... and the motion is smooth in the bulk: median change per frame (30 fps) is small, and the worst jump stays
    # far below the joint ranges
    moving = lim[:, 1] - lim[:, 0] > 1e-6
    assert np.median(d_theta[:, moving]) < 0.03
    assert np.percentile(d_theta, 99) < 0.35
    assert np.max(d_theta) < 2.0
    # the hand actually moves: the fingers flex over the recording
    assert np.max(np.ptp(res.theta, axis=0)) > 0.3
    # the single-frame path gives the same numbers as the batch
    for t in (0, 300, 620):
        one = retargeter(kp[t])
        np.testing.assert_allclose(one.theta[0], res.theta[t], atol=1e-9)
        np.testing.assert_allclose(one.u[0], res.u[t], atol=1e-9)
        np.testing.assert_allclose(one.residual[0], res.residual[t], atol=1e-9)


@pytest.mark.shared
@pytest.mark.parametrize("hand", BUNDLED)
def test_bundled_hand_retargets_real_frames(hand, frames):
    desc = load_hand(hand)
    check_retargeted(desc, Retargeter(desc), frames)


@pytest.mark.parametrize("hand", BUNDLED)
def test_rtj_identities_on_bundled_hands(hand):
    desc = load_hand(hand)
    act = Actuation.from_description(desc)
    J, Jp = act.J, act.J_pinv
    np.testing.assert_allclose(J @ Jp @ J, J, atol=1e-10)
    np.testing.assert_allclose(Jp @ J @ Jp, Jp, atol=1e-10)
    # coupled joints reproduce their coupling: theta = J u for u inside the ranges gives back theta exactly
    rng = np.random.default_rng(0)
    lo, hi = act.actuator_ranges[:, 0], act.actuator_ranges[:, 1]
    u0 = lo + (hi - lo) * rng.uniform(0.05, 0.95, (64, act.n_actuators))
    theta = act.joints(u0)
    u, residual = act.command(theta)
    np.testing.assert_allclose(u @ J.T, theta, atol=1e-10)
    np.testing.assert_allclose(residual, 0.0, atol=1e-10)


@pytest.mark.parametrize("hand", BUNDLED)
def test_simulated_hand_follows_its_coupling(hand):
    """The model's own coupling (tendons, equalities, linkages) puts the joints where RTJ's J says: theta = J u."""
    import mujoco

    from server.robots import compile_hand

    desc = load_hand(hand)
    act = Actuation.from_description(desc)
    model = compile_hand(desc)
    model.opt.gravity[:] = 0.0
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(model)
    act_ids = [model.actuator(a).id for a in desc.actuator_names]
    qadr = [model.jnt_qposadr[model.joint(j).id] for j in desc.joint_names]
    lo, hi = act.actuator_ranges[:, 0], act.actuator_ranges[:, 1]
    for fraction in (0.25, 0.7):
        u = lo + (hi - lo) * fraction
        data.ctrl[act_ids] = u
        for _ in range(4000):
            mujoco.mj_step(model, data)
        np.testing.assert_allclose(data.qpos[qadr], act.joints(u), atol=0.01)


def _import_real(folder: str, model: str, name: str):
    from server.robots import import_hand

    path = require_shared("hands", folder, model)
    return import_hand(path, name=name).desc


@pytest.mark.shared
@pytest.mark.parametrize("folder,model", REAL_HANDS)
def test_real_hand_imported_and_retargeted(folder, model, frames, ufg_env):
    from server.sim.fk import default_mapping_from_model

    desc = _import_real(folder, model, name=folder.split("_")[0] + "_real")
    retargeter = Retargeter.for_hand(desc)  # no calibration in the fresh store, measured roles for the defaults
    if not desc.mapping:
        for finger, block in default_mapping_from_model(desc).items():
            np.testing.assert_array_equal(retargeter.mapping.blocks[finger].W, block.W)
    # every finger joint of an imported hand is driven by the default mapping
    finger_joints = [j for spec in desc.fingers.values() for j in spec.joints]
    mapped = dict(zip(desc.joint_names, retargeter.mapping.mapped))
    assert finger_joints and all(mapped[j] for j in finger_joints)
    check_retargeted(desc, retargeter, frames)
    # the derived signs are physical: when the person closes the hand the robot's fingertips come towards the palm
    from server.sim.fk import RobotFK

    res = retargeter(frames)
    flex = res.angles[:, [5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19]].sum(axis=1)
    closed, opened = int(np.argmax(flex)), int(np.argmin(flex))
    tips = RobotFK(desc).fingertips(res.theta[[closed, opened]])
    for finger in ("index", "middle", "ring", "little"):
        if finger in tips:
            d_closed, d_open = np.linalg.norm(tips[finger], axis=1)
            assert d_closed < d_open - 0.01, (finger, d_closed, d_open)


@pytest.mark.shared
def test_fingertip_term_with_real_fk(frames):
    """Inspire (bundled, MuJoCo FK): joint targets with a systematic distal error, fingertip targets of the true
    posture; the fingertip term brings the fitted fingertips much closer."""
    from server.sim.fk import RobotFK

    desc = load_hand("inspire")
    fk = RobotFK(desc)
    jam = JointMapping.from_description(desc)
    picks = np.linspace(0, 620, 40).astype(int)
    res = Retargeter(desc)(frames[picks])
    block = jam.blocks["index"]
    cols = [desc.joint_names.index(r) for r in block.robot]
    true_theta = res.theta[:, cols]
    tips = fk.tip_fk("index", block.robot, true_theta)
    wrong = true_theta.copy()
    wrong[:, 1] = np.clip(0.5 * wrong[:, 1], 0, None)
    samples = CalibrationSamples(human=res.angles, robot=wrong, robot_joint_names=block.robot,
                                 fingertips={"index": tips})
    plain = fit_calibration(desc, samples, tip_fk=fk.tip_fk, regularization=1e-6)
    tipped = fit_calibration(desc, samples, fingertips=True, weight=1e-2, tip_fk=fk.tip_fk, tip_jac=fk.tip_fk_jac,
                             regularization=1e-6)
    e0 = plain.residuals["index"].fingertip_mm
    e1 = tipped.residuals["index"].fingertip_mm
    assert e0 > 3.0
    assert e1 < 0.5 * e0
    # the analytic Jacobian agrees with finite differences of the FK
    theta0 = np.array([[0.4, 0.6], [1.0, 0.2]])
    _, jac = fk.tip_fk_jac("index", block.robot, theta0)
    for j in range(2):
        step = np.zeros(2)
        step[j] = 1e-6
        fd = (fk.tip_fk("index", block.robot, theta0 + step) - fk.tip_fk("index", block.robot, theta0 - step)) / 2e-6
        np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-6)
    # the FK itself: fingertips move towards the palm (-z) as the finger flexes
    straight = fk.tip_fk("index", block.robot, np.zeros((1, 2)))[0]
    bent = fk.tip_fk("index", block.robot, np.array([[1.0, 1.0]]))[0]
    assert bent[2] < straight[2] - 0.02


@pytest.mark.shared
def test_left_hand_needs_a_left_robot_hand(frames):
    from server.robots import mirror_hand

    desc = load_hand("inspire")
    left_kp = frames[:50] * np.array([-1.0, 1.0, 1.0])  # the mirror image of the recorded right hand
    with pytest.raises(HandednessMismatchError, match="inspire_left") as e:
        Retargeter(desc)(left_kp, handedness="left")
    assert e.value.code == "handedness"
    right = Retargeter(desc)(frames[:50])
    left = Retargeter(mirror_hand(desc))(left_kp, handedness="left")
    np.testing.assert_allclose(left.theta, right.theta, atol=1e-9)  # same joint values drive the mirrored hand
    with pytest.warns(UserWarning, match="mirror-image"):
        mirrored = Retargeter(desc, on_mismatch="mirror")(left_kp, handedness="left")
    assert mirrored.handedness_mismatch
    np.testing.assert_allclose(mirrored.theta, right.theta, atol=1e-9)


@pytest.mark.shared
def test_measured_roles_on_the_bundled_inspire():
    from server.sim.fk import joint_roles

    roles = joint_roles(load_hand("inspire"))
    assert roles["thumb_yaw"].kind == "abduction"
    for name in ("index_proximal", "index_intermediate", "little_proximal", "thumb_pitch"):
        assert roles[name].kind == "flexion" and roles[name].sign == 1.0
