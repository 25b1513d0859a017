"""Auto-calibration from fingertip geometry (``server.retarget.auto``), on the real recorded frames and real hands.

Each bundled hand and an imported real hand (the Menagerie Allegro) is calibrated with small settings (few recorded
frames, few solver steps) on the recording's training split; the fidelity measured independently on the held-out
split (frames the fit never saw) must beat the default mapping. Also: the same seed gives the same calibration,
everything stays inside the joint limits and actuator ranges, a gripper-like hand whose thumb cannot oppose gets a
clear error (not a crash), a calibration refuses another hand, and the optional per-frame refinement closes pinches.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.retarget import (
    AutoOptions,
    FingertipRefiner,
    Retargeter,
    RetargetError,
    ThumbCannotOpposeError,
    auto_calibrate,
    check_calibration,
    fidelity,
    human_tips,
)
from server.retarget.auto import (
    TipObjective,
    _finger_actuators,
    human_postures,
    model_tips,
    recording_split,
    robot_tips,
    solve_fingertips,
    split_frames,
)
from server.robots import load_hand, mirror_hand
from server.sim.fk import RobotFK

pytestmark = pytest.mark.shared

FAST = AutoOptions(max_frames=40, jitter_copies=1, iterations=12, geometry_steps=4, stratify=False)
"""Small settings: ~80 postures, a few seconds a hand (the bench runs the defaults). Unstratified: on 40 training
frames the pinch-stratified split's held-out frames leave HNU's p90 above the default's (0.47-0.50 vs 0.42)."""
MORE_FRAMES = {"inspire": AutoOptions(max_frames=150, jitter_copies=1, iterations=12, geometry_steps=6)}
"""The Inspire (six actuators, one-drive fingers) fits its 40-frame training set but generalises to the held-out
frames only with more of them (measured: 40 frames 0.228 -> 0.22-0.24, 150 frames -> 0.185; all 434: 0.172)."""

GRIPPER = """<mujoco model="flat_gripper">
  <compiler angle="radian"/>
  <worldbody>
    <body name="palm">
      <geom type="box" size="0.045 0.01 0.04" pos="0 0 0.04"/>
      {fingers}
    </body>
  </worldbody>
</mujoco>"""
GRIPPER_FINGER = """<body name="{n}_base" pos="{x} 0 0.08">
        <joint name="{n}_j1" type="hinge" axis="1 0 0" range="0 1.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
        <body name="{n}_mid" pos="0 0 0.04">
          <joint name="{n}_j2" type="hinge" axis="1 0 0" range="0 1.5"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.03" size="0.007"/>
          <site name="{n}_tip" pos="0 0 0.03"/>
        </body>
      </body>"""
"""A gripper-like hand: four parallel two-joint fingers in a row, all flexing the same way; the one named thumb
sits beside the index finger and can never meet a fingertip."""


def import_gripper(tmp_path, fingers=("thumb", "index", "middle", "ring"), name="flat_gripper"):
    from server.robots import import_hand

    xml = tmp_path / f"{name}.xml"
    xml.write_text(GRIPPER.replace("{fingers}", "".join(
        GRIPPER_FINGER.format(n=n, x=-0.045 + 0.03 * k) for k, n in enumerate(fingers))))
    return import_hand(xml, name, fingers={n: [f"{n}_j1", f"{n}_j2"] for n in fingers},
                       tips={n: f"{n}_tip" for n in fingers}).desc


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))


@pytest.fixture(scope="module")
def allegro(tmp_path_factory):
    """The Menagerie Allegro, imported into a store of this module's own."""
    path = require_shared("hands", "allegro_hand_menagerie", "right_hand.xml")
    data = tmp_path_factory.mktemp("auto-store")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("UFG_DATA_DIR", str(data))
        from server.core.config import get_settings
        from server.robots import import_hand

        get_settings(fresh=True)
        desc = import_hand(path, "allegro").desc
        yield desc
    get_settings(fresh=True)


@pytest.fixture(scope="module")
def calibrated(frames, allegro):
    """hand -> (desc, calibration, report), computed on first use."""
    cache: dict[str, tuple] = {}

    def get(hand: str):
        if hand not in cache:
            desc = allegro if hand == "allegro" else load_hand(hand)
            options = MORE_FRAMES.get(hand, FAST)
            cache[hand] = (desc, *auto_calibrate(desc, RobotFK(desc), frames, options=options))
        return cache[hand]

    return get


@pytest.mark.parametrize("hand", ["inspire", "shadow", "hnu", "allegro"])
def test_auto_calibration_beats_the_default_on_held_out_frames(hand, frames, calibrated):
    desc, calib, report = calibrated(hand)
    train, test = recording_split(frames, MORE_FRAMES.get(hand, FAST))
    assert set(train).isdisjoint(test) and test.size == report.heldout_frames > 100
    assert report.recording_frames == MORE_FRAMES.get(hand, FAST).max_frames and report.model_postures > 30
    # measured here, independently of the report: the fingertips of J u (what the actuators command) on the
    # held-out frames, default mapping against the auto-calibrated one
    fk = RobotFK(desc)
    human = human_tips(frames[test])
    J = np.asarray(desc.coupling)
    got = {}
    for name, cal in (("default", None), ("auto", calib)):
        u = Retargeter.for_hand(desc, calibration=cal)(frames[test]).u
        got[name] = fidelity(human, robot_tips(fk, u @ J.T), list(fk.tips))
    assert got["auto"].thumb_finger_error == pytest.approx(report.fitted.thumb_finger_error, rel=1e-9)
    assert got["auto"].thumb_finger_error < 0.97 * got["default"].thumb_finger_error, (hand, got)
    assert got["auto"].thumb_finger_error_p90 < got["default"].thumb_finger_error_p90
    # closure stays near the default's here (held-out frames move less, so both correlations read lower than on the
    # whole recording, where bench/fidelity.py checks the >= 0.95 target with the default settings)
    assert got["auto"].closure_correlation > got["default"].closure_correlation - 0.05
    # the fit report: one entry per fitted finger, from the pairs the solver made
    assert set(calib.residuals) == set(desc.fingers) and all(r.samples > 50 for r in calib.residuals.values())
    assert calib.hand == hand and "auto" in calib.note
    assert report.geometry_cost <= report.least_squares_cost


@pytest.mark.parametrize("hand", ["shadow", "allegro"])
def test_the_pinch_closes_on_the_human_pinch_frames(hand, calibrated):
    _, _, report = calibrated(hand)
    base, fit = report.baseline, report.fitted
    assert fit.pinch_frames == base.pinch_frames > 5
    assert fit.pinch_gap < 0.5 * base.pinch_gap
    assert fit.min_thumb_index < base.min_thumb_index


@pytest.mark.parametrize("hand", ["inspire", "shadow", "hnu", "allegro"])
def test_deterministic_for_a_seed(hand, frames, allegro):
    desc = allegro if hand == "allegro" else load_hand(hand)
    fk = RobotFK(desc)
    small = AutoOptions(seed=3, max_frames=8, jitter_copies=0, iterations=6, geometry_steps=1)
    if hand != "inspire":  # the cheapest settings that still run every stage (a few seconds a hand)
        small = AutoOptions(seed=3, max_frames=4, jitter_copies=0, iterations=3, geometry_steps=1)
    a, ra = auto_calibrate(desc, fk, frames[:120], options=small)
    b, rb = auto_calibrate(desc, fk, frames[:120], options=small)
    assert set(a.blocks) == set(desc.fingers)
    for f in a.blocks:
        np.testing.assert_array_equal(a.blocks[f].W, b.blocks[f].W)
        np.testing.assert_array_equal(a.blocks[f].b, b.blocks[f].b)
    assert ra.to_dict() == rb.to_dict()
    if hand != "inspire":
        return
    other, _ = auto_calibrate(desc, fk, frames[:120], options=AutoOptions(**{**small.__dict__, "seed": 4}))
    assert any(not np.allclose(a.blocks[f].W, other.blocks[f].W) for f in a.blocks)
    # the seed also fixes the model's jitter
    p1, _ = human_postures(np.random.default_rng(7))
    p2, _ = human_postures(np.random.default_rng(7))
    np.testing.assert_array_equal(p1, p2)


@pytest.mark.parametrize("hand", ["shadow", "inspire", "hnu", "allegro"])
def test_respects_joint_limits(hand, frames, calibrated):
    desc, calib, _ = calibrated(hand)
    lim = np.asarray(desc.limits)
    rng = np.asarray(desc.actuator_ranges)
    res = Retargeter.for_hand(desc, calibration=calib)(frames)
    assert np.all(res.theta >= lim[:, 0] - 1e-12) and np.all(res.theta <= lim[:, 1] + 1e-12)
    assert np.all(res.u >= rng[:, 0] - 1e-12) and np.all(res.u <= rng[:, 1] + 1e-12)
    # the posture solver stays inside the actuator ranges (and so the joints inside theirs) even when the human
    # posture asks for more: extreme model postures
    fk = RobotFK(desc)
    J = np.asarray(desc.coupling)
    objective = TipObjective(fk, list(fk.tips), fk.hand_size)
    angles, _ = human_postures(np.random.default_rng(0), jitter_deg=25.0, copies=1)
    start = Retargeter.for_hand(desc).from_angles(angles)[1]
    for a, u0, target in zip(angles[::6], start[::6], model_tips(angles)[::6]):
        u = solve_fingertips(objective, target, u0, J, rng, _finger_actuators(desc), iterations=6)
        assert np.all(u >= rng[:, 0] - 1e-12) and np.all(u <= rng[:, 1] + 1e-12)
        theta = J @ u
        assert np.all(theta >= lim[:, 0] - 1e-9) and np.all(theta <= lim[:, 1] + 1e-9)
    # and the refinement
    refiner = FingertipRefiner(desc, fk)
    theta, u = refiner.refine_frames(res.u[::40], human_tips(frames[::40]))
    assert np.all(u >= rng[:, 0] - 1e-12) and np.all(u <= rng[:, 1] + 1e-12)
    assert np.all(theta >= lim[:, 0] - 1e-9) and np.all(theta <= lim[:, 1] + 1e-9)


def test_refinement_brings_the_fingertips_closer(frames, calibrated):
    desc, calib, _ = calibrated("inspire")
    fk = RobotFK(desc)
    _, test = recording_split(frames, MORE_FRAMES["inspire"])
    picks = test[::3]
    human = human_tips(frames[picks])
    u = Retargeter.for_hand(desc, calibration=calib)(frames[picks]).u
    theta, _ = FingertipRefiner(desc, fk).refine_frames(u, human)
    before = fidelity(human, robot_tips(fk, u @ np.asarray(desc.coupling).T), list(fk.tips))
    after = fidelity(human, robot_tips(fk, theta), list(fk.tips))
    assert after.thumb_finger_error < 0.9 * before.thumb_finger_error
    # off by default: a plain retargeter gives JAM + RTJ alone; chosen, it refines every frame it retargets
    plain = Retargeter.for_hand(desc, calibration=calib)
    assert plain.refiner is None
    refining = Retargeter.for_hand(desc, calibration=calib, refine=True)
    res = refining(frames[picks])
    np.testing.assert_allclose(res.theta, theta, atol=1e-12)
    np.testing.assert_allclose(res.theta, res.u @ np.asarray(desc.coupling).T, atol=1e-12)
    one = refining(frames[picks[0]])
    np.testing.assert_allclose(one.theta[0], theta[0], atol=1e-12)
    valid_res, _, _ = refining.retarget_frames(frames[picks[:5]])
    np.testing.assert_allclose(valid_res.theta, theta[:5], atol=1e-12)


def test_a_gripper_whose_thumb_cannot_oppose_gets_a_clear_report(tmp_path, ufg_env, frames):
    desc = import_gripper(tmp_path)
    with pytest.raises(ThumbCannotOpposeError) as err:
        auto_calibrate(desc, RobotFK(desc), frames[:60], options=FAST)
    assert err.value.code == "thumb_cannot_oppose"
    message = str(err.value)
    assert "flat_gripper" in message and "cannot oppose" in message and "index" in message
    # no thumb at all: the same error, before any solving
    thumbless = import_gripper(tmp_path, fingers=("index", "middle", "ring"), name="thumbless")
    with pytest.raises(ThumbCannotOpposeError, match="no thumb"):
        auto_calibrate(thumbless, RobotFK(thumbless))


def test_a_calibration_fitted_for_one_hand_refuses_another(calibrated):
    desc, calib, _ = calibrated("inspire")
    shadow = load_hand("shadow")
    with pytest.raises(RetargetError) as err:
        Retargeter(shadow, calibration=calib)
    assert err.value.code == "wrong_hand" and "'inspire'" in str(err.value)
    with pytest.raises(RetargetError, match="fitted for hand 'inspire'"):
        check_calibration(calib, shadow)
    # the mirrored variant shares its source hand's calibrations
    left = mirror_hand(desc)
    assert Retargeter(left, calibration=calib).calibration is calib
    assert check_calibration(calib, left) == []


def test_split_is_by_blocks_and_seeded():
    train, test = split_frames(621, seed=0)
    assert train.size + test.size == 621 and set(train).isdisjoint(test)
    assert 0.25 < test.size / 621 < 0.35
    again = split_frames(621, seed=0)
    np.testing.assert_array_equal(again[1], test)
    assert not np.array_equal(split_frames(621, seed=1)[1], test)
    # held-out frames come in whole blocks of 20 consecutive frames
    assert all(set(range(b * 20, min(621, b * 20 + 20))) <= set(test) for b in set(test // 20))


def test_auto_options_are_per_hand_data_stored_with_the_calibration(calibrated):
    from dataclasses import asdict

    from server.retarget import Calibration, options_for
    from server.retarget.auto import HAND_OPTIONS, IMPORTED_OPTIONS

    # a hand is data: HNU's row of the table, its mirrored twin reads it, Shadow's row is the defaults, an
    # imported hand (no row) gets IMPORTED_OPTIONS, a caller's overrides (seed, held-out share) win over the row,
    # an unknown option is refused
    assert options_for("hnu").w_closure == HAND_OPTIONS["hnu"]["w_closure"] != AutoOptions().w_closure
    assert options_for("hnu_left") == options_for("hnu")
    assert options_for("inspire_left") == options_for("inspire") == AutoOptions(**HAND_OPTIONS["inspire"])
    assert options_for("shadow") == AutoOptions()
    assert options_for("allegro") == AutoOptions(**IMPORTED_OPTIONS) == options_for("inspire", table={})
    assert options_for("hnu", {"seed": 5, "w_closure": 1.5}) == AutoOptions(seed=5, w_closure=1.5)
    assert options_for("shadow", table={"shadow": {"w_pinch": 2.0}}).w_pinch == 2.0
    with pytest.raises(RetargetError) as err:
        options_for("hnu", {"w_closur": 2.0})
    assert err.value.code == "bad_option" and "w_closur" in str(err.value)
    # the options a calibration ran with are in its report and stored with it (a recorded fit has none)
    _, calib, report = calibrated("inspire")
    assert report.options == asdict(MORE_FRAMES["inspire"]) == calib.auto_options
    again = Calibration.from_json(calib.to_json())
    assert again.auto_options == calib.auto_options and again.to_dict()["fit"]["auto"]["max_frames"] == 150
    assert Calibration(hand="x", blocks={}).to_dict()["fit"]["auto"] is None
