"""Calibration fitting, samples files and the calibration store, on synthetic hands (no model file needed)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import nnls

from server.human.k2j import HUMAN_JOINT_NAMES
from server.retarget import (
    Calibration,
    CalibrationNotFoundError,
    CalibrationSamples,
    FingerBlock,
    JointMapping,
    RetargetError,
    SamplesError,
    activate_calibration,
    active_calibration,
    active_version,
    fit_calibration,
    list_calibrations,
    load_calibration,
    read_samples,
    save_calibration,
)

PAPER_W_INDEX = np.array([[0.3530, 0.4310, 0.2827], [0.2584, 0.4130, -0.0018]])
INDEX_HUMAN = ["index_mcp_flex", "index_pip_flex", "index_dip_flex"]
THUMB_HUMAN = ["thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp_flex", "thumb_ip_flex"]
L1, L2 = 0.05, 0.035  # phalanx lengths of the planar test finger, metres


def two_finger_hand(limits=(-0.5, 2.5)):
    """Index with two flexion joints (the paper's W_Index structure) and a thumb with four joints."""
    joints = {"thumb": ["t0", "t1", "t2", "t3"], "index": ["i_prox", "i_inter"]}
    names = [j for js in joints.values() for j in js]
    n = len(names)
    lim = np.tile(np.asarray(limits, float), (n, 1))
    mapping = {
        "thumb": FingerBlock(THUMB_HUMAN, joints["thumb"], np.eye(4), np.zeros(4)),
        "index": FingerBlock(INDEX_HUMAN, joints["index"], np.full((2, 3), 0.3), np.zeros(2)),
    }
    return SimpleNamespace(
        name="twofinger", version=3, handedness="right", joint_names=names,
        fingers={f: SimpleNamespace(joints=js, tip=f"{f}_tip", tip_kind="site") for f, js in joints.items()},
        limits=lim, actuator_names=[f"a_{j}" for j in names], actuator_ranges=lim.copy(), coupling=np.eye(n),
        mapping=mapping,
    )


def planar_tip_fk(finger, joint_names, theta):
    """A planar two-link finger along palm x, flexing towards -z: the fingertip in metres (palm frame)."""
    theta = np.atleast_2d(theta)
    q1, q2 = theta[:, 0], theta[:, 1]
    x = L1 * np.cos(q1) + L2 * np.cos(q1 + q2)
    z = -(L1 * np.sin(q1) + L2 * np.sin(q1 + q2))
    return np.stack([x, np.zeros_like(x), z], axis=1)


def planar_tip_jac(finger, joint_names, theta):
    theta = np.atleast_2d(theta)
    q1, q12 = theta[:, 0], theta[:, 0] + theta[:, 1]
    jac = np.zeros((theta.shape[0], 3, 2))
    jac[:, 0, 0] = -L1 * np.sin(q1) - L2 * np.sin(q12)
    jac[:, 0, 1] = -L2 * np.sin(q12)
    jac[:, 2, 0] = -(L1 * np.cos(q1) + L2 * np.cos(q12))
    jac[:, 2, 1] = -L2 * np.cos(q12)
    return planar_tip_fk(finger, joint_names, theta), jac


def index_samples(S=40, W=PAPER_W_INDEX, b=(0.05, -0.02), noise=0.0, seed=0, desc=None):
    rng = np.random.default_rng(seed)
    human = np.full((S, 20), np.nan)
    X = rng.uniform(0.0, 1.4, (S, 3))
    human[:, 5:8] = X
    Y = X @ np.asarray(W).T + np.asarray(b) + noise * rng.standard_normal((S, 2))
    return CalibrationSamples(human=human, robot=Y, robot_joint_names=["i_prox", "i_inter"]), X


def test_recovers_known_W_and_b_exactly_without_noise():
    desc = two_finger_hand()
    samples, _ = index_samples()
    calib = fit_calibration(desc, samples)
    block = calib.blocks["index"]
    assert block.human == INDEX_HUMAN and block.robot == ["i_prox", "i_inter"]
    assert np.max(np.abs(block.W - PAPER_W_INDEX)) < 1e-6
    assert np.max(np.abs(block.b - [0.05, -0.02])) < 1e-6
    fit = calib.residuals["index"]
    assert fit.samples == 40 and fit.joint_rms < 1e-9 and not fit.limits_active
    assert "thumb" not in calib.residuals  # no sample sets the thumb: its block is kept
    np.testing.assert_allclose(calib.blocks["thumb"].W, np.eye(4))
    assert calib.sample_count == 40 and calib.hand == "twofinger" and calib.hand_version == 3
    assert calib.joint_rms < 1e-9
    np.testing.assert_allclose(calib.J, np.eye(6))


def test_noise_degrades_gracefully():
    desc = two_finger_hand()
    errors = []
    for noise in (0.001, 0.01, 0.05):
        samples, _ = index_samples(S=200, noise=noise, seed=3)
        calib = fit_calibration(desc, samples)
        errors.append(np.abs(calib.blocks["index"].W - PAPER_W_INDEX).max())
        # the joint RMS is the noise level (the model is right, the data is noisy)
        assert 0.7 * noise < calib.residuals["index"].joint_rms < 1.3 * noise
    assert errors[0] < errors[1] < errors[2]
    assert errors[2] < 0.05  # the parameter error scales with the noise, no blow-up
    assert errors[1] / errors[0] == pytest.approx(10, rel=0.5)


def test_outputs_stay_inside_limits_on_saturating_samples():
    # The robot joint saturates at its upper limit while the human keeps flexing: y = min(x, hi).
    desc = two_finger_hand(limits=(0.0, 1.0))
    rng = np.random.default_rng(5)
    S = 60
    human = np.full((S, 20), np.nan)
    X = rng.uniform(0.0, 1.5, (S, 3))
    human[:, 5:8] = X
    Y = np.minimum(np.stack([X[:, 0] * 0.9, X[:, 1] * 0.8], axis=1), 1.0)
    samples = CalibrationSamples(human=human, robot=Y, robot_joint_names=["i_prox", "i_inter"])
    plain = np.linalg.lstsq(np.hstack([X, np.ones((S, 1))]), Y, rcond=None)[0].T
    plain_out = np.hstack([X, np.ones((S, 1))]) @ plain.T
    assert plain_out.max() > 1.0 + 1e-3  # unconstrained least squares leaves the limits on these samples
    calib = fit_calibration(desc, samples)
    block = calib.blocks["index"]
    out = X @ block.W.T + block.b
    assert out.max() <= 1.0 + 1e-6 and out.min() >= -1e-6
    assert calib.residuals["index"].limits_active
    # it is the constrained optimum (KKT certificate): the cost gradient is balanced by non-negative multipliers on
    # the active limit constraints, found independently with NNLS
    A = np.hstack([X, np.ones((S, 1))])
    P = np.hstack([block.W, block.b[:, None]])
    for j in range(2):
        w = P[j]
        grad = 2 * A.T @ (A @ w - Y[:, j]) / S
        upper = np.abs(A @ w - 1.0) < 1e-6
        lower = np.abs(A @ w) < 1e-6
        normals = np.vstack([A[upper], -A[lower]])  # outward constraint normals
        assert normals.shape[0] > 0
        _, rnorm = nnls(normals.T, -grad)
        assert rnorm < 1e-5 * max(1.0, np.linalg.norm(grad))


def test_fingertip_term_lowers_fingertip_error():
    # The admin's joint targets carry a systematic error on the distal joint (an affine one, so the joint-only fit
    # reproduces it exactly), while the measured fingertip positions are those of the true posture.
    desc = two_finger_hand()
    samples, _ = index_samples(S=30, b=(0.0, 0.0))
    true_theta = samples.robot.copy()
    samples.fingertips["index"] = planar_tip_fk("index", ["i_prox", "i_inter"], true_theta)
    samples.robot[:, 1] = 0.3 * samples.robot[:, 1] + 0.05
    plain = fit_calibration(desc, samples, tip_fk=planar_tip_fk)
    tips = fit_calibration(desc, samples, fingertips=True, weight=1e-2, tip_fk=planar_tip_fk)
    e_plain = plain.residuals["index"].fingertip_mm
    e_tips = tips.residuals["index"].fingertip_mm
    assert plain.residuals["index"].joint_rms < 1e-9  # joint-only fit follows the (wrong) joint targets
    assert e_plain > 5.0
    assert e_tips < 0.25 * e_plain
    assert tips.fingertips and tips.weight == 1e-2
    # exact gradients (tip_jac) reach the same optimum as finite differences
    exact = fit_calibration(desc, samples, fingertips=True, weight=1e-2, tip_fk=planar_tip_fk, tip_jac=planar_tip_jac)
    assert exact.residuals["index"].fingertip_mm == pytest.approx(e_tips, rel=0.05, abs=0.05)
    # the weight trades joint error for fingertip error monotonically
    mid = fit_calibration(desc, samples, fingertips=True, weight=1e-4, tip_fk=planar_tip_fk)
    assert e_tips <= mid.residuals["index"].fingertip_mm + 1e-6 <= e_plain + 1e-3


def test_fingertips_need_an_fk_and_targets():
    desc = two_finger_hand()
    samples, _ = index_samples()
    with pytest.raises(RetargetError, match="FK"):
        fit_calibration(desc, samples, fingertips=True)
    with pytest.raises(RetargetError, match="no fingertip targets"):
        fit_calibration(desc, samples, fingertips=True, tip_fk=planar_tip_fk)


def test_too_few_and_singular_samples():
    desc = two_finger_hand()
    samples, _ = index_samples(S=3)
    with pytest.raises(RetargetError, match="at least 4 samples") as e:
        fit_calibration(desc, samples)
    assert e.value.code == "too_few_samples"
    samples, _ = index_samples(S=20)
    samples.human[:, 7] = 0.3  # DIP never moves
    samples.robot[:] = samples.human[:, 5:8] @ PAPER_W_INDEX.T
    with pytest.raises(RetargetError, match=r"index_dip_flex.*do not vary") as e:
        fit_calibration(desc, samples)
    assert e.value.code == "singular"
    # a ridge towards the current block makes it solvable, and keeps the unobserved column's weight
    calib = fit_calibration(desc, samples, regularization=1e-6)
    pred = samples.human[:, 5:8] @ calib.blocks["index"].W.T + calib.blocks["index"].b
    np.testing.assert_allclose(pred, samples.robot, atol=1e-4)
    empty = CalibrationSamples(human=np.zeros((2, 20)), robot=np.full((2, 1), np.nan), robot_joint_names=["t0"])
    with pytest.raises(RetargetError, match="no sample sets all") as e:
        fit_calibration(desc, empty)


def test_samples_checked_against_the_hand():
    desc = two_finger_hand(limits=(0.0, 1.0))
    samples, _ = index_samples()
    samples.robot_joint_names[0] = "i_proximal"
    with pytest.raises(SamplesError, match="i_proximal") as e:
        fit_calibration(desc, samples)
    assert e.value.code == "unknown_joint"
    samples, _ = index_samples()
    samples.robot[4, 0] = 1.7
    with pytest.raises(SamplesError, match="outside its limits") as e:
        fit_calibration(desc, samples)
    assert e.value.code == "limits"
    # a reading a hair past a stop (encoder noise) is clipped onto the stop, not refused
    samples, _ = index_samples()
    samples.robot[:] = np.clip(samples.robot, 0, 1)
    samples.robot[4, 0] = 1.004
    calib = fit_calibration(desc, samples)
    assert samples.robot[4, 0] == 1.0 and calib.residuals["index"].samples == 40


def test_samples_shape_errors():
    with pytest.raises(SamplesError, match=r"expected \(samples, 20\)") as e:
        CalibrationSamples(human=np.zeros((5, 19)), robot=np.zeros((5, 1)), robot_joint_names=["a"])
    assert e.value.code == "shape"
    with pytest.raises(SamplesError, match=r"expected \(5, 2\)"):
        CalibrationSamples(human=np.zeros((5, 20)), robot=np.zeros((5, 1)), robot_joint_names=["a", "b"])
    with pytest.raises(SamplesError, match="keypoints"):
        CalibrationSamples(human=np.zeros((2, 20)), robot=np.zeros((2, 1)), robot_joint_names=["a"],
                           keypoints=np.zeros((2, 20, 3)))


def _write(tmp_path, name, content):
    p = tmp_path / name
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return p


def test_read_json_samples_named_and_positional(tmp_path):
    desc = two_finger_hand()
    samples, X = index_samples(S=10)
    rows = [{"frame": s, "human": dict(zip(INDEX_HUMAN, X[s].tolist())),
             "robot": {"i_prox": float(samples.robot[s, 0]), "i_inter": float(samples.robot[s, 1])}} for s in range(10)]
    path = _write(tmp_path, "s.json", {"format": "ufg-calibration-samples", "hand": "twofinger", "samples": rows})
    read = read_samples(path)
    assert len(read) == 10 and read.robot_joint_names == ["i_prox", "i_inter"]
    np.testing.assert_allclose(read.human[:, 5:8], X)
    assert np.all(np.isnan(read.human[:, :5]))
    np.testing.assert_array_equal(read.frames, np.arange(10))
    calib = fit_calibration(desc, read)
    assert np.abs(calib.blocks["index"].W - PAPER_W_INDEX).max() < 1e-6
    # round trip through the writer
    again = read_samples(read.write(tmp_path / "again.json"))
    np.testing.assert_array_equal(np.isnan(again.human), np.isnan(read.human))
    np.testing.assert_allclose(np.nan_to_num(again.human), np.nan_to_num(read.human))
    positional = {"human_joint_names": INDEX_HUMAN, "robot_joint_names": ["i_prox", "i_inter"],
                  "samples": [{"human": X[s].tolist(), "robot": samples.robot[s].tolist()} for s in range(10)]}
    np.testing.assert_allclose(read_samples(_write(tmp_path, "p.json", positional)).robot, samples.robot)


def test_read_samples_errors(tmp_path):
    def err(content, name="s.json"):
        with pytest.raises(SamplesError) as e:
            read_samples(_write(tmp_path, name, content))
        return e.value

    assert "3 human values but 2" in str(err({"human_joint_names": INDEX_HUMAN[:2], "robot_joint_names": ["a"],
                                              "samples": [{"human": [1, 2, 3], "robot": [0]}]}))
    e = err({"samples": [{"human": {"index_knuckle": 1.0}, "robot": {"a": 0.0}}]})
    assert e.code == "unknown_joint" and "index_knuckle" in str(e)
    e = err({"human_joint_names": ["index_knuckle"], "robot_joint_names": ["a"], "samples": []})
    assert e.code == "unknown_joint"
    assert err({"robot_joint_names": ["a"], "samples": []}).code == "too_few_samples"
    assert "neither human angles nor keypoints" in str(err({"robot_joint_names": ["a"], "samples": [{"robot": [0]}]}))
    assert "not valid JSON" in str(err("{nope"))
    assert err({"samples": [{"robot": {"a": 0}, "keypoints": [[0, 0, 0]] * 20}]}).code == "shape"
    assert "not a number" in str(err({"samples": [{"robot": {"a": "x"}, "human": {}}]}))
    with pytest.raises(SamplesError, match="does not exist"):
        read_samples(tmp_path / "missing.json")


def test_read_csv_samples(tmp_path):
    samples, X = index_samples(S=8)
    lines = ["frame,human.index_mcp_flex,human.index_pip_flex,human.index_dip_flex,robot.i_prox,robot.i_inter,note"]
    for s in range(8):
        lines.append(",".join([str(s), *map(repr, X[s].tolist()), *map(repr, samples.robot[s].tolist()), "pinch"]))
    read = read_samples(_write(tmp_path, "s.csv", "\n".join(lines) + "\n"))
    np.testing.assert_allclose(read.human[:, 5:8], X)
    np.testing.assert_allclose(read.robot, samples.robot)
    assert read.notes[0] == "pinch"
    with pytest.raises(SamplesError, match="unknown CSV column 'knuckle'"):
        read_samples(_write(tmp_path, "bad.csv", "knuckle,robot.a\n1,2\n"))
    with pytest.raises(SamplesError, match="fewer cells") as e:
        read_samples(_write(tmp_path, "short.csv", "human.index_mcp_flex,robot.a\n1\n"))
    assert e.value.code == "shape"
    with pytest.raises(SamplesError, match="unknown human joint names"):
        read_samples(_write(tmp_path, "h.csv", "human.index_knuckle,robot.a\n1,2\n"))


# -- the store -------------------------------------------------------------------------------------------------------
def test_store_versions_activation_and_round_trip(ufg_env):
    desc = two_finger_hand()
    samples, _ = index_samples()
    assert list_calibrations("twofinger") == [] and active_version("twofinger") == 0
    assert active_calibration("twofinger") is None
    c1 = save_calibration(fit_calibration(desc, samples, author="ada"))
    c2 = save_calibration(fit_calibration(desc, index_samples(noise=0.01)[0], author="bob"))
    assert (c1.version, c2.version) == (1, 2)
    assert (ufg_env / "calibrations" / "twofinger" / "v2.json").is_file()
    assert list_calibrations("twofinger") == [1, 2]
    back = load_calibration("twofinger", 1)
    assert back.author == "ada" and back.created_at == c1.created_at
    for f, block in c1.blocks.items():
        np.testing.assert_array_equal(back.blocks[f].W, block.W)
        np.testing.assert_array_equal(back.blocks[f].b, block.b)
    assert back.residuals["index"].joint_rms == c1.residuals["index"].joint_rms
    np.testing.assert_array_equal(back.J, c1.J)
    activate_calibration("twofinger", 2)
    assert active_version("twofinger") == 2 and active_calibration("twofinger").author == "bob"
    assert active_calibration("twofinger").joint_rms == pytest.approx(c2.residuals["index"].joint_rms)
    from server.retarget import Retargeter

    assert Retargeter.for_hand(desc).calibration_version == 2
    assert Retargeter.for_hand(desc, calibration="default").calibration_version == 0
    assert Retargeter.for_hand(desc, calibration=1).calibration_version == 1
    jam = JointMapping.from_description(desc, active_calibration("twofinger"))
    np.testing.assert_allclose(jam.W[4:, 5:8], c2.blocks["index"].W)
    activate_calibration("twofinger", 0)
    assert active_calibration("twofinger") is None
    with pytest.raises(CalibrationNotFoundError, match="versions: \\[1, 2\\]"):
        activate_calibration("twofinger", 7)
    with pytest.raises(RetargetError, match="invalid hand name"):
        list_calibrations("../etc")


def test_calibration_json_errors():
    with pytest.raises(RetargetError, match="not a calibration file"):
        Calibration.from_json(json.dumps({"hand": "x"}))
    with pytest.raises(RetargetError, match="not valid JSON"):
        Calibration.from_json("{")
    with pytest.raises(RetargetError, match="malformed"):
        Calibration.from_json(json.dumps({"format": "ufg-calibration", "blocks": {}}))


def test_human_names_constant_is_the_k2j_one():
    from server.retarget.mapping import HUMAN_INDEX

    assert list(HUMAN_INDEX) == list(HUMAN_JOINT_NAMES)


def test_evaluate_on_held_out_samples():
    from server.retarget import evaluate_calibration

    desc = two_finger_hand()
    calib = fit_calibration(desc, index_samples(seed=1)[0])
    held, _ = index_samples(S=12, seed=2)
    held.fingertips["index"] = planar_tip_fk("index", ["i_prox", "i_inter"], held.robot)
    fitted = evaluate_calibration(desc, held, calib, tip_fk=planar_tip_fk)["index"]
    default = evaluate_calibration(desc, held, None, tip_fk=planar_tip_fk)["index"]
    assert fitted.samples == 12 and fitted.joint_rms < 1e-9 and fitted.fingertip_mm < 1e-6
    assert default.joint_rms > 0.05 and default.fingertip_mm > 1.0
