"""K2J: FK -> K2J round trip, noise, palm frame conventions, left hands, invariances (hypothesis), frame rejection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.human import (
    ANATOMICAL_RANGES,
    HUMAN_JOINT_NAMES,
    KeypointError,
    forward_kinematics,
    guess_handedness,
    handedness_score,
    joint_angle_error,
    k2j,
    k2j_frames,
    mirror_keypoints,
    per_joint_error,
    random_rotations,
    rotation_to_quat_wxyz,
    sample_angles,
)

N_ROUND_TRIP = 10_000


def _random_poses(n: int, seed: int):
    rng = np.random.default_rng(seed)
    angles = sample_angles(n, rng)
    R = random_rotations(n, rng)
    T = rng.uniform(-1.0, 1.0, size=(n, 3))
    size = rng.uniform(0.07, 0.12, size=n)
    return angles, R, T, size, rng


def test_names_and_ranges():
    assert len(HUMAN_JOINT_NAMES) == 20 and len(set(HUMAN_JOINT_NAMES)) == 20
    assert HUMAN_JOINT_NAMES[:4] == ("thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp_flex", "thumb_ip_flex")
    assert HUMAN_JOINT_NAMES[4:8] == ("index_mcp_abd", "index_mcp_flex", "index_pip_flex", "index_dip_flex")
    assert HUMAN_JOINT_NAMES[-1] == "little_dip_flex"
    assert ANATOMICAL_RANGES.shape == (20, 2)
    assert np.all(ANATOMICAL_RANGES[:, 0] < 0) and np.all(ANATOMICAL_RANGES[:, 1] > 0)
    # every flexion can reach at least 60 degrees, no abduction exceeds 60 degrees either way
    flex = [i for i, n in enumerate(HUMAN_JOINT_NAMES) if n.endswith("_flex")]
    abd = [i for i, n in enumerate(HUMAN_JOINT_NAMES) if n.endswith("_abd")]
    assert np.all(ANATOMICAL_RANGES[flex, 1] >= np.radians(60))
    assert np.all(np.abs(ANATOMICAL_RANGES[abd]) <= np.radians(60))
    with pytest.raises(ValueError):
        ANATOMICAL_RANGES[0, 0] = 0.0  # read-only


def test_round_trip_10k_random_poses():
    angles, R, T, size, _ = _random_poses(N_ROUND_TRIP, seed=1)
    kp = forward_kinematics(angles, R, T, size)
    res = k2j(kp)
    err_deg = np.degrees(joint_angle_error(res.angles, angles))
    worst_deg = np.degrees(np.max(np.abs(res.angles - angles)))
    print(f"\nround trip on {N_ROUND_TRIP} poses: E = {err_deg:.2e} deg, worst joint {worst_deg:.3f} deg")
    assert err_deg < 0.5
    assert worst_deg < 2.0
    np.testing.assert_allclose(res.palm_R, R, atol=1e-9)
    np.testing.assert_allclose(res.palm_T, T, atol=1e-9)
    np.testing.assert_allclose(res.palm_size, size, rtol=1e-9)
    assert res.handedness == "right" and res.mirrored is False


def test_round_trip_with_keypoint_noise_reports_E():
    angles, R, T, size, rng = _random_poses(2000, seed=2)
    kp = forward_kinematics(angles, R, T, size)
    clean = np.degrees(joint_angle_error(k2j(kp).angles, angles))
    report = {}
    for sigma in (0.002, 0.005):
        noisy = kp + rng.normal(scale=sigma, size=kp.shape)
        res, valid, _ = k2j_frames(noisy)
        assert len(valid) >= 0.95 * len(kp)  # noise may collapse a short bone now and then
        e = np.degrees(joint_angle_error(res.angles, angles[valid]))
        per = np.degrees(per_joint_error(res.angles, angles[valid]))
        report[sigma] = e
        print(f"\nE with {sigma * 1000:.0f} mm keypoint noise: {e:.2f} deg (worst joint {per.max():.1f} deg)")
        assert np.isfinite(e) and np.all(np.isfinite(per))
    # noise must hurt, more noise more; but stay far from random angles (~70 deg RMS for these ranges)
    assert clean < report[0.002] < report[0.005]
    assert report[0.002] < 20.0
    assert report[0.005] < 45.0


def test_single_frame_path_matches_batch():
    angles, R, T, size, rng = _random_poses(200, seed=3)
    kp = forward_kinematics(angles, R, T, size) + rng.normal(scale=0.001, size=(200, 21, 3))
    batch = k2j(kp)
    for i in range(0, 200, 7):
        one = k2j(kp[i])
        assert one.angles.shape == (1, 20) and one.palm_R.shape == (1, 3, 3) and one.palm_size.shape == (1,)
        np.testing.assert_allclose(one.angles[0], batch.angles[i], atol=1e-10)
        np.testing.assert_allclose(one.palm_R[0], batch.palm_R[i], atol=1e-12)
        np.testing.assert_allclose(one.palm_T[0], batch.palm_T[i], atol=1e-12)
        left = k2j(mirror_keypoints(kp[i]), "left")
        np.testing.assert_allclose(left.angles[0], batch.angles[i], atol=1e-10)


def test_palm_frame_convention_on_a_known_hand():
    # flat right hand, palm facing -z (back of the hand up, towards +z), fingers along +y: the palm frame must have
    # x = +y (distal), z = +z (dorsal), y = z x x = -x (towards the thumb)
    R_in = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns: x->+Y, y->-X, z->+Z
    kp = forward_kinematics(np.zeros(20), R_in, np.zeros(3), 0.09)[0]
    res = k2j(kp)
    R = res.palm_R[0]
    np.testing.assert_allclose(R, R_in, atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the thumb is on the +y (radial) side of the palm frame; fingertips of a flat hand lie distal
    local = (kp - res.palm_T[0]) @ R
    assert local[4, 1] > 0.0 and local[20, 1] < 0.0
    assert np.all(local[[8, 12, 16, 20], 0] > local[[5, 9, 13, 17], 0] + 0.03)
    # palm centre = centroid of wrist + four MCPs
    np.testing.assert_allclose(res.palm_T[0], kp[[0, 5, 9, 13, 17]].mean(axis=0), atol=1e-12)
    # the paper's normal (ring - palm) x (index - palm) is the +z column
    n = np.cross(kp[13] - res.palm_T[0], kp[5] - res.palm_T[0])
    np.testing.assert_allclose(n / np.linalg.norm(n), R[:, 2], atol=1e-12)


def test_flexion_is_positive_towards_the_palm():
    # curl every finger: the tips must move to the palm side (-z of the palm frame) and all flexions read positive
    pose = np.zeros(20)
    flex = [i for i, n in enumerate(HUMAN_JOINT_NAMES) if n.endswith("_flex") and not n.startswith("thumb")]
    pose[flex] = np.radians(40.0)
    kp = forward_kinematics(pose, np.eye(3), np.zeros(3), 0.09)[0]
    assert np.all(kp[[8, 12, 16, 20], 2] < -0.02)
    got = k2j(kp).angles[0]
    assert np.all(got[flex] > np.radians(39.9))
    # spreading the fingers (positive abduction) moves index radially (+y) and little ulnarly (-y)
    spread = np.zeros(20)
    spread[[4, 16]] = np.radians(20.0)
    kp2 = forward_kinematics(spread, np.eye(3), np.zeros(3), 0.09)[0]
    kp0 = forward_kinematics(np.zeros(20), np.eye(3), np.zeros(3), 0.09)[0]
    assert kp2[8, 1] > kp0[8, 1] + 0.01 and kp2[20, 1] < kp0[20, 1] - 0.01


def test_fist_keeps_abduction_defined():
    # MCP flexed to 90 degrees: the proximal phalanx points along the palm normal, abduction comes from the bend plane
    pose = np.zeros(20)
    for f in range(1, 5):
        pose[4 * f : 4 * f + 4] = np.radians([10.0 * (-1) ** f, 90.0, 90.0, 40.0])
    kp = forward_kinematics(pose, np.eye(3), np.zeros(3), 0.09)[0]
    rng = np.random.default_rng(4)
    got = k2j(kp + rng.normal(scale=0.0005, size=kp.shape)).angles[0]
    abd = [4, 8, 12, 16]
    assert np.max(np.abs(np.degrees(got[abd] - pose[abd]))) < 5.0


def test_left_hand_is_mirrored_into_the_right_convention():
    angles, R, T, size, _ = _random_poses(50, seed=5)
    right = forward_kinematics(angles, R, T, size)
    left = mirror_keypoints(right)
    res = k2j(left, handedness="left")
    assert res.mirrored is True and res.handedness == "left"
    np.testing.assert_allclose(res.angles, angles, atol=1e-3)
    # the pose returned is that of the mirrored keypoints (= the right hand we started from)
    np.testing.assert_allclose(res.palm_T, T, atol=1e-9)
    # treating the left hand as a right one gives nonsense: flexions flip sign
    wrong = k2j(left, handedness="right").angles
    assert joint_angle_error(wrong, angles) > np.radians(20)
    with pytest.raises(KeypointError) as exc:
        k2j(left, handedness="both")
    assert exc.value.code == "handedness"


def test_handedness_from_geometry():
    angles, R, T, size, rng = _random_poses(2000, seed=8)
    right = forward_kinematics(angles, R, T, size) + rng.normal(scale=0.002, size=(2000, 21, 3))
    score = handedness_score(right)
    assert np.mean(score > 0) > 0.99  # every in-range pose, noisy, reads as a right hand
    np.testing.assert_allclose(handedness_score(mirror_keypoints(right)), -score, atol=1e-12)
    assert guess_handedness(right) == "right" and guess_handedness(mirror_keypoints(right)) == "left"
    bad = right[:3].copy()
    bad[:, 0] = np.nan
    assert np.isnan(handedness_score(bad)).all()
    with pytest.raises(KeypointError):
        guess_handedness(bad)


def test_k2j_frames_rejects_bad_frames_one_by_one():
    angles, R, T, size, _ = _random_poses(6, seed=6)
    kp = forward_kinematics(angles, R, T, size)
    kp[1, 3] = np.nan
    kp[4] *= 100.0  # centimetres
    res, valid, errors = k2j_frames(kp)
    assert valid.tolist() == [0, 2, 3, 5]
    assert sorted(errors) == [1, 4]
    assert "NaN" in errors[1] and "cm" in errors[4]
    np.testing.assert_allclose(res.angles, angles[valid], atol=1e-3)
    with pytest.raises(KeypointError) as exc:
        k2j(kp)
    assert exc.value.code == "nan" and "frame 1" in str(exc.value)
    empty, idx, errs = k2j_frames(kp[[1, 4]])
    assert empty.n_frames == 0 and len(idx) == 0 and len(errs) == 2


def test_quaternions_match_rotations():
    R = random_rotations(500, rng=7)
    q = rotation_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1.0)
    w, x, y, z = q.T
    back = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )
    np.testing.assert_allclose(back, R, atol=1e-12)
    np.testing.assert_allclose(rotation_to_quat_wxyz(np.eye(3)), [1, 0, 0, 0], atol=1e-15)


_BASE_KP = forward_kinematics(np.radians(
    [-15, 20, 15, 10, 5, 30, 40, 20, 0, 35, 45, 20, 4, 40, 45, 20, 6, 45, 40, 15]), np.eye(3), np.zeros(3), 0.09)[0]  # fmt: skip
_BASE_ANGLES = k2j(_BASE_KP).angles[0]
_unit = st.floats(-1.0, 1.0, allow_nan=False)


def _rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    v = np.array(q, dtype=float)
    if np.linalg.norm(v) < 1e-3:
        v = np.array([1.0, 0.0, 0.0, 0.0])
    return random_rotations_from_quat(v / np.linalg.norm(v))


def random_rotations_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=60, deadline=None)
@given(
    q=st.tuples(_unit, _unit, _unit, _unit),
    t=st.tuples(*[st.floats(-5.0, 5.0)] * 3),
    noise_seed=st.integers(0, 99),
)
def test_rigid_motion_leaves_angles_unchanged(q, t, noise_seed):
    R = _rotation(q)
    # a noisy (non-model) hand, so the property is about K2J, not about FK
    kp = _BASE_KP + np.random.default_rng(noise_seed).normal(scale=0.002, size=(21, 3))
    base = k2j(kp)
    moved = kp @ R.T + np.array(t)
    res = k2j(moved)
    np.testing.assert_allclose(res.angles, base.angles, atol=1e-7)
    np.testing.assert_allclose(res.palm_R[0], R @ base.palm_R[0], atol=1e-9)
    np.testing.assert_allclose(res.palm_T[0], R @ base.palm_T[0] + np.array(t), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(scale=st.floats(0.5, 2.0), noise_seed=st.integers(0, 99))
def test_uniform_scaling_leaves_angles_unchanged(scale, noise_seed):
    kp = _BASE_KP + np.random.default_rng(noise_seed).normal(scale=0.002, size=(21, 3))
    base = k2j(kp)
    res = k2j(kp * scale)
    np.testing.assert_allclose(res.angles, base.angles, atol=1e-7)
    assert res.palm_size[0] == pytest.approx(scale * base.palm_size[0])
    # and the angles are still those of the underlying pose, to within the noise
    assert joint_angle_error(res.angles[0], _BASE_ANGLES) < np.radians(25)
