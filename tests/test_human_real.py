"""K2J on the real human hand data (shared/data/human): all 621 frames of the recorded keypoints and of the
MediaPipe Tasks JSON give finite, in-range, smooth angles; both recordings of the same video agree; the biomimetic
model reproduces the real hand."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.human import (
    ANATOMICAL_RANGES,
    HUMAN_JOINT_NAMES,
    forward_kinematics,
    guess_handedness,
    handedness_score,
    joint_angle_error,
    k2j,
    mirror_keypoints,
)
from server.human.io import read_keypoints

pytestmark = pytest.mark.shared

N_FRAMES = 621


@pytest.fixture(scope="module")
def recorded():
    path = require_shared("human", "recorded_keypoints", "human_joint_right.npy")
    return read_keypoints(path)


@pytest.fixture(scope="module")
def mediapipe():
    path = require_shared("human", "mediapipe_keypoints", "hand_video_keypoints.json")
    return read_keypoints(path)


def _check_angles(angles: np.ndarray) -> None:
    assert angles.shape == (N_FRAMES, 20)
    assert np.all(np.isfinite(angles))
    lo, hi = ANATOMICAL_RANGES[:, 0], ANATOMICAL_RANGES[:, 1]
    outside = (angles < lo) | (angles > hi)
    bad = {HUMAN_JOINT_NAMES[j]: int(outside[:, j].sum()) for j in np.flatnonzero(outside.any(axis=0))}
    assert not bad, f"frames outside the anatomical ranges, per joint: {bad}"
    step = np.degrees(np.abs(np.diff(angles, axis=0)))
    median_step = np.median(step, axis=0)
    print(
        f"\nmedian frame-to-frame change per joint (deg): max {median_step.max():.2f}, mean {median_step.mean():.2f}"
    )
    assert np.all(median_step < 5.0), dict(zip(HUMAN_JOINT_NAMES, median_step.round(2)))
    # the hand really moves: open/close over the video (not a constant output)
    span = np.degrees(angles.max(axis=0) - angles.min(axis=0))
    flex = [i for i, n in enumerate(HUMAN_JOINT_NAMES) if n.endswith("pip_flex")]
    assert np.all(span[flex] > 45.0)


def test_recorded_keypoints_all_frames(recorded):
    assert recorded.source == "npy" and recorded.n_frames == N_FRAMES and not recorded.errors
    res = k2j(recorded.keypoints, recorded.handedness)
    _check_angles(res.angles)
    np.testing.assert_allclose(res.palm_size.mean(), 0.0970, atol=0.001)  # SOURCE.txt: mean 0.0970 m


def test_mediapipe_json_all_frames(mediapipe):
    assert mediapipe.source == "mediapipe" and mediapipe.n_frames == N_FRAMES and not mediapipe.errors
    assert mediapipe.handedness == "right" and mediapipe.fps == 30.0
    res = k2j(mediapipe.keypoints, mediapipe.handedness)
    _check_angles(res.angles)


def test_real_hands_are_right_hands_by_geometry(recorded, mediapipe):
    for rec in (recorded, mediapipe):
        score = handedness_score(rec.keypoints)
        assert np.all(score > 0.1), score.min()
        assert guess_handedness(mirror_keypoints(rec.keypoints)) == "left"


def test_two_recordings_of_the_same_video_agree(recorded, mediapipe):
    # legacy MediaPipe rotated into a MANO wrist frame vs MediaPipe Tasks in its own world frame: K2J is rotation
    # invariant, so the angles must agree up to the trackers' differences
    a = k2j(recorded.keypoints).angles
    b = k2j(mediapipe.keypoints).angles
    e = np.degrees(joint_angle_error(a, b))
    print(f"\nE between the two recordings: {e:.2f} deg")
    assert e < 2.0


def test_single_frame_path_on_real_frames(mediapipe):
    batch = k2j(mediapipe.keypoints)
    for i in range(0, N_FRAMES, 31):
        np.testing.assert_allclose(k2j(mediapipe.keypoints[i]).angles[0], batch.angles[i], atol=1e-10)


def test_model_reproduces_the_real_hand(recorded):
    # K2J then FK with the measured palm pose and size: the model's human proportions put the keypoints back near
    # the real ones (the model has fixed proportions and planar fingers, so not exactly)
    kp = recorded.keypoints
    res = k2j(kp)
    back = forward_kinematics(res.angles, res.palm_R, res.palm_T, res.palm_size)
    err = np.linalg.norm(back - kp, axis=-1)
    tips = err[:, [4, 8, 12, 16, 20]]
    print(
        f"\nFK(K2J) fingertip error: median {np.median(tips) * 1000:.1f} mm, p95 {np.percentile(tips, 95) * 1000:.1f} mm"
    )
    assert np.median(err[:, [0, 5, 9, 13, 17]]) < 0.004
    assert np.median(tips) < 0.015
    assert np.percentile(tips, 95) < 0.035
