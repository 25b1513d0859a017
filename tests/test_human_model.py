"""The biomimetic hand model: proportions scale with the palm size, the palm layout fits the palm frame, FK shapes."""

from __future__ import annotations

import numpy as np
import pytest

from server.human import (
    ANATOMICAL_RANGES,
    fingertips,
    forward_kinematics,
    k2j,
    random_rotations,
    sample_angles,
)
from server.human.keypoints import BONE_PARENTS, palm_frame
from server.human.model import PALM_LAYOUT, SEGMENT_LENGTHS


def test_palm_layout_satisfies_the_palm_frame_definition():
    wrist, _cmc, index, middle, ring, little = PALM_LAYOUT
    np.testing.assert_allclose((wrist + index + middle + ring + little) / 5, 0.0, atol=1e-12)  # palm centre
    assert index[2] == 0.0 and ring[2] == 0.0  # the palm plane contains the index and ring MCPs
    assert middle[1] == 0.0 and middle[0] > 0  # x points at the middle MCP
    assert np.linalg.norm(middle - wrist) == pytest.approx(1.0)  # palm units
    assert index[1] > 0 > little[1]  # right hand: radial side is +y
    assert PALM_LAYOUT[1, 2] < 0  # the thumb CMC sits on the palmar side


@pytest.mark.parametrize("size", [0.07, 0.097, 0.12])
def test_segments_scale_with_the_palm_size(size):
    angles = sample_angles(20, rng=0)
    kp = forward_kinematics(angles, random_rotations(20, rng=1), np.zeros(3), size)
    bones = np.linalg.norm(kp[:, 1:] - kp[:, BONE_PARENTS], axis=-1)  # (T, 20)
    segs = bones.reshape(20, 5, 4)[:, :, 1:]
    np.testing.assert_allclose(segs, np.broadcast_to(SEGMENT_LENGTHS * size, segs.shape), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(kp[:, 9] - kp[:, 0], axis=-1), size, rtol=1e-12)
    # human proportions: middle finger longest, little shortest, a 9.7 cm palm gives a ~18-19 cm hand
    lengths = SEGMENT_LENGTHS.sum(axis=1)
    assert lengths[2] == lengths[1:].max() and lengths[4] == lengths.min()
    assert 1.8 < 1.0 + lengths[2] < 2.1  # wrist -> middle tip of the straight hand, palm units


def test_fk_broadcasting_and_fingertips():
    pose = sample_angles(1, rng=2)[0]
    R = random_rotations(1, rng=3)[0]
    kp = forward_kinematics(pose, R, np.array([0.1, 0.2, 0.3]), 0.09)
    assert kp.shape == (1, 21, 3)
    tips = fingertips(pose, R, np.array([0.1, 0.2, 0.3]), 0.09)
    np.testing.assert_array_equal(tips, kp[:, [4, 8, 12, 16, 20]])
    many = forward_kinematics(np.stack([pose] * 4), np.stack([R] * 4), np.zeros((4, 3)), np.full(4, 0.09))
    np.testing.assert_allclose(many - many[:, :1], np.broadcast_to(kp - kp[:, :1], (4, 21, 3)), atol=1e-15)
    Rk, Tk = palm_frame(kp)
    np.testing.assert_allclose(Rk[0], R, atol=1e-12)
    np.testing.assert_allclose(Tk[0], [0.1, 0.2, 0.3], atol=1e-12)


def test_sampling_helpers():
    a = sample_angles(5000, rng=4, margin=0.01)
    assert a.shape == (5000, 20)
    assert np.all(a >= ANATOMICAL_RANGES[:, 0] + 0.01) and np.all(a <= ANATOMICAL_RANGES[:, 1] - 0.01)
    assert np.all(a.max(axis=0) - a.min(axis=0) > 0.9 * (np.diff(ANATOMICAL_RANGES, axis=1)[:, 0] - 0.02))
    R = random_rotations(1000, rng=5)
    np.testing.assert_allclose(
        np.matmul(R, np.swapaxes(R, 1, 2)), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert abs(R[:, :, 2].mean(axis=0)).max() < 0.1  # uniform: no preferred axis
    # the same seed gives the same poses (reproducible calibration sampling)
    np.testing.assert_array_equal(sample_angles(3, rng=7), sample_angles(3, rng=7))


def test_rest_pose_is_a_flat_open_hand():
    kp = forward_kinematics(np.zeros(20), np.eye(3), np.zeros(3), 0.09)[0]
    assert np.all(
        np.abs(
            kp[[5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20], 2]
            - kp[[5, 5, 5, 5, 9, 9, 9, 9, 13, 13, 13, 13, 17, 17, 17, 17], 2]
        )
        < 1e-12
    )
    np.testing.assert_allclose(k2j(kp).angles[0], 0.0, atol=1e-9)
