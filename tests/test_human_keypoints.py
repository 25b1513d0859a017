"""Keypoint validation: every error code with a specific message, on shapes, NaN, units, zero bones, flat palms."""

from __future__ import annotations

import numpy as np
import pytest

from server.errors import UserError
from server.human import KeypointError, forward_kinematics, k2j, k2j_frames, validate_keypoints
from server.human.keypoints import frame_errors, palm_frame

_POSE = np.radians([-15, 20, 15, 10, 5, 30, 40, 20, 0, 35, 45, 20, 4, 40, 45, 20, 6, 45, 40, 15])
GOOD = forward_kinematics(_POSE, np.eye(3), np.array([0.1, 0.2, 0.5]), 0.09)[0]


def _code(kp) -> tuple[str, str]:
    with pytest.raises(KeypointError) as exc:
        validate_keypoints(kp)
    # the single-frame fast path must refuse the same frames with the same error
    with pytest.raises(KeypointError) as exc2:
        k2j(kp)
    assert exc2.value.code == exc.value.code
    assert isinstance(exc.value, UserError)
    return exc.value.code, str(exc.value)


def test_good_frames_pass_and_keep_shape():
    assert validate_keypoints(GOOD).shape == (1, 21, 3)
    assert validate_keypoints(np.stack([GOOD] * 4)).shape == (4, 21, 3)
    assert validate_keypoints(GOOD.tolist()).dtype == np.float64
    assert frame_errors(np.stack([GOOD] * 3)) == {}


@pytest.mark.parametrize(
    "bad",
    [np.zeros((20, 3)), np.zeros((21, 2)), np.zeros((2, 21, 3, 1)), np.zeros(63), np.zeros((0, 21, 3)), "hand",
     [[1, 2, 3]] * 20, [["a", "b", "c"]] * 21],
)  # fmt: skip
def test_wrong_shape(bad):
    with pytest.raises(KeypointError) as exc:
        validate_keypoints(bad)
    assert exc.value.code == "shape"
    assert "21, 3)" in str(exc.value)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nan_and_inf(value):
    kp = GOOD.copy()
    kp[7, 1] = value
    code, msg = _code(kp)
    assert code == "nan"
    assert "7 (index_dip)" in msg


def test_wrong_units_are_a_bone_length_error():
    code, msg = _code(GOOD * 100.0)  # centimetres
    assert code == "bone_length" and "900.0 cm" in msg and "metres" in msg
    code, msg = _code(GOOD * 0.3)  # a 2.7 cm "palm"
    assert code == "bone_length" and "2.7 cm" in msg


def test_zero_length_bones():
    kp = GOOD.copy()
    kp[11] = kp[10]  # middle DIP on the PIP
    code, msg = _code(kp)
    assert code == "zero_bone"
    assert "middle_pip -> middle_dip (keypoints 10->11)" in msg and "0.00 mm" in msg
    kp = GOOD.copy()
    kp[1] = kp[0]  # thumb CMC on the wrist
    code, msg = _code(kp)
    assert code == "zero_bone" and "keypoints 0->1" in msg


def test_collapsed_palm():
    kp = GOOD.copy()
    # move the index, ring and little rays so their MCPs sit on the wrist -> middle-MCP line: no palm plane, while
    # every bone keeps its length
    w, m = kp[0], kp[9]
    for j, t in ((5, 0.8), (13, 0.6), (17, 0.4)):
        shift = w + t * (m - w) - kp[j]
        kp[j : j + 4] += shift
    code, msg = _code(kp)
    assert code == "degenerate_palm" and "palm" in msg
    # a hand squashed flat onto a line (all points on the x axis, distinct) is degenerate as well
    line = np.zeros((21, 3))
    line[:, 0] = np.linspace(0.0, 0.2, 21)
    line[9, 0] = 0.09
    with pytest.raises(KeypointError) as exc:
        validate_keypoints(line)
    assert exc.value.code in ("degenerate_palm", "zero_bone")


def test_all_frames_are_checked_and_the_first_is_named():
    kp = np.stack([GOOD] * 5)
    kp[2, 3] = np.nan
    kp[4, 14] = kp[4, 13]
    errors = frame_errors(kp)
    assert sorted(errors) == [2, 4]
    assert errors[2][0] == "nan" and errors[4][0] == "zero_bone"
    with pytest.raises(KeypointError) as exc:
        validate_keypoints(kp)
    assert "frame 2" in str(exc.value) and "1 more bad frames" in str(exc.value)
    _, valid, errs = k2j_frames(kp)
    assert valid.tolist() == [0, 1, 3] and errs[4].startswith("frame 4:")


def test_palm_frame_is_orthonormal_right_handed():
    rng = np.random.default_rng(0)
    kp = GOOD[None] + rng.normal(scale=0.003, size=(50, 21, 3))
    R, centre = palm_frame(kp)
    np.testing.assert_allclose(
        np.matmul(np.swapaxes(R, 1, 2), R), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # x points from the palm centre towards the middle MCP (positive component), z is normal to index/ring rays
    assert np.all(np.einsum("ti,ti->t", R[:, :, 0], kp[:, 9] - centre) > 0)
    np.testing.assert_allclose(np.einsum("ti,ti->t", R[:, :, 2], kp[:, 5] - centre), 0.0, atol=1e-12)


def test_k2j_frames_agrees_with_the_validator_near_every_threshold():
    # frames straddling each threshold: palm size 4/20 cm, bone 2 % of the palm, palm sine 0.1, plus NaN/inf
    rng = np.random.default_rng(11)
    frames = []
    for scale in (0.039 / 0.09, 0.041 / 0.09, 0.199 / 0.09, 0.201 / 0.09):
        frames.append(GOOD * scale)
    for frac in (0.015, 0.025):
        kp = GOOD.copy()
        d = kp[15] - kp[14]
        kp[15:17] -= d - d / np.linalg.norm(d) * frac * 0.09  # ring DIP at frac * palm size from the PIP
        frames.append(kp)
    w, m = GOOD[0], GOOD[9]
    for t_shift in (0.0, 0.3, 1.0):
        kp = GOOD.copy()
        for j, t in ((5, 0.8), (13, 0.6), (17, 0.4)):
            target = w + t * (m - w)
            kp[j : j + 4] += (target - kp[j]) * (1.0 - t_shift)
        frames.append(kp)
    frames.append(np.where(np.arange(63).reshape(21, 3) == 40, np.inf, GOOD))
    frames += list(GOOD + rng.normal(scale=0.004, size=(20, 21, 3)))
    kp = np.stack(frames)
    expected = frame_errors(kp)
    assert {0, 3, 4, 6, 9} <= set(expected) and not {1, 2, 5, 8} & set(expected)
    _, valid, errors = k2j_frames(kp)
    assert set(errors) == set(expected)
    assert set(valid.tolist()) == set(range(len(kp))) - set(expected)
    for i in range(len(kp)):  # the single-frame path refuses exactly the same frames
        if i in expected:
            with pytest.raises(KeypointError):
                k2j(kp[i])
        else:
            k2j(kp[i])
