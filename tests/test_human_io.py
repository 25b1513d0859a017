"""Keypoint files: npy, our JSON, MediaPipe Tasks JSON (real file and edited copies), junk and malformed files."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from conftest import require_shared

from server.human import forward_kinematics, k2j_frames, sample_angles
from server.human.io import KeypointFileError, read_keypoints, write_keypoints_json

KP = forward_kinematics(sample_angles(5, rng=0), np.eye(3), np.zeros(3), 0.09)


def test_npy_round_trip(tmp_path):
    p = tmp_path / "kp.npy"
    np.save(p, KP)
    rec = read_keypoints(p)
    assert rec.source == "npy" and rec.handedness == "right" and rec.frame == "world" and rec.errors == {}
    np.testing.assert_array_equal(rec.keypoints, KP)
    np.save(p, KP[0].astype(np.float32))  # a single frame, float32
    rec = read_keypoints(p, handedness="left")
    assert (
        rec.keypoints.shape == (1, 21, 3) and rec.keypoints.dtype == np.float64 and rec.handedness == "left"
    )


def test_npy_named_anything_is_detected_by_content(tmp_path):
    p = tmp_path / "recording.bin"
    with p.open("wb") as fh:
        np.save(fh, KP)
    assert read_keypoints(p).n_frames == 5


@pytest.mark.parametrize(
    ("array", "needle"),
    [(np.zeros((5, 20, 3)), "(T, 21, 3)"), (np.array(["a"] * 63).reshape(21, 3), "numeric"),
     (np.zeros((5, 21, 3), dtype=complex), "numeric")],
)  # fmt: skip
def test_npy_wrong_content(tmp_path, array, needle):
    p = tmp_path / "bad.npy"
    np.save(p, array)
    with pytest.raises(KeypointFileError) as exc:
        read_keypoints(p)
    assert needle in str(exc.value)


def test_npy_object_array_is_refused_without_unpickling(tmp_path):
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True)
    with pytest.raises(KeypointFileError) as exc:
        read_keypoints(p)
    assert "numeric" in str(exc.value)


def test_npy_truncated_and_lying_header(tmp_path):
    p = tmp_path / "kp.npy"
    np.save(p, KP)
    data = p.read_bytes()
    p.write_bytes(data[:-100])
    with pytest.raises(KeypointFileError) as exc:
        read_keypoints(p)
    assert "truncated" in str(exc.value)
    # a header that announces 10^9 frames must be refused from the header, not by trying to allocate 500 GB
    header = data[: data.index(b"\n") + 1].replace(b"(5, 21, 3)", b"(1000000000, 21, 3)")
    p.write_bytes(header + data[len(header) :])
    t0 = time.perf_counter()
    with pytest.raises(KeypointFileError):
        read_keypoints(p)
    assert time.perf_counter() - t0 < 1.0


def test_junk_10mb_is_refused_quickly(tmp_path):
    rng = np.random.default_rng(0)
    junk = rng.integers(0, 256, size=10 * 1024 * 1024, dtype=np.uint8).tobytes()
    for name, head in (
        ("junk.npy", b""),
        ("junk.json", b""),
        ("junk2.json", b"{"),
        ("junk3.npy", b"\x93NUMPY"),
    ):
        p = tmp_path / name
        p.write_bytes(head + junk)
        t0 = time.perf_counter()
        with pytest.raises(KeypointFileError) as exc:
            read_keypoints(p)
        assert time.perf_counter() - t0 < 2.0
        msg = str(exc.value)
        assert str(p) in msg and len(msg) < 400  # names the file, does not dump the junk


def test_missing_empty_and_directory(tmp_path):
    with pytest.raises(KeypointFileError) as exc:
        read_keypoints(tmp_path / "nope.npy")
    assert exc.value.code == "not_found"
    (tmp_path / "empty.json").write_bytes(b"")
    with pytest.raises(KeypointFileError, match="empty"):
        read_keypoints(tmp_path / "empty.json")
    with pytest.raises(KeypointFileError, match="directory"):
        read_keypoints(tmp_path)


def test_our_json_round_trip_with_missing_and_bad_frames(tmp_path):
    kp = KP.copy()
    kp[2] = np.nan
    p = write_keypoints_json(tmp_path / "kp.json", kp, handedness="left", frame="camera", fps=25.0)
    doc = json.loads(p.read_text())
    assert doc["frame"] == "camera" and doc["handedness"] == "left" and doc["frames"][2] is None
    doc["frames"][3] = [[0.0, 0.0]] * 21  # malformed frame
    p.write_text(json.dumps(doc))
    rec = read_keypoints(p)
    assert rec.source == "json" and rec.handedness == "left" and rec.frame == "camera" and rec.fps == 25.0
    assert sorted(rec.errors) == [2, 3] and "no hand" in rec.errors[2] and "21 points" in rec.errors[3]
    np.testing.assert_allclose(rec.keypoints[[0, 1, 4]], KP[[0, 1, 4]], atol=1e-7)
    assert np.isnan(rec.keypoints[[2, 3]]).all()
    assert read_keypoints(p, handedness="right").handedness == "right"
    # a bare list of frames works too, and a single frame is not broadcast over a list
    p.write_text(json.dumps(KP.tolist()))
    assert read_keypoints(p).n_frames == 5
    p.write_text(json.dumps({"frames": KP[0].tolist()}))  # one frame not wrapped in a list: 21 bad "frames"
    rec = read_keypoints(p)
    assert rec.n_frames == 21 and len(rec.errors) == 21 and np.isnan(rec.keypoints).all()


@pytest.mark.parametrize(
    ("doc", "needle"),
    [('{"frames": []}', "no frames"), ('{"points": [1, 2]}', '"frames"'), ("[1, 2, 3", "not valid JSON"),
     ('{"frame": "body", "frames": [null]}', '"frame" must be'), ('{"handedness": "x", "frames": [null]}', "handedness"),
     ("[" * 100_000 + "]" * 100_000, "JSON")],
)  # fmt: skip
def test_our_json_errors(tmp_path, doc, needle):
    p = tmp_path / "bad.json"
    p.write_text(doc)
    with pytest.raises(KeypointFileError) as exc:
        read_keypoints(p)
    assert needle in str(exc.value)


def test_invalid_utf8_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_bytes(b'{"frames": ["\xff\xfe"]}')
    with pytest.raises(KeypointFileError, match="UTF-8"):
        read_keypoints(p)


@pytest.mark.shared
def test_mediapipe_real_file_and_missing_hands(tmp_path):
    src = require_shared("human", "mediapipe_keypoints", "hand_video_keypoints.json")
    rec = read_keypoints(src)
    assert (
        rec.source == "mediapipe" and rec.n_frames == 621 and rec.errors == {} and rec.handedness == "right"
    )
    doc = json.loads(src.read_text())
    first = doc["frames"][0]["hands"][0]
    np.testing.assert_allclose(rec.keypoints[0], first["world_landmarks_m"])
    # edit a copy: two frames without a hand, one with a broken landmark list, one with two hands
    doc["frames"][10]["hands"] = []
    del doc["frames"][11]["hands"][0]["world_landmarks_m"]
    doc["frames"][12]["hands"] = []
    other = dict(
        first,
        handedness="Left",
        score=0.99,
        world_landmarks_m=(np.array(first["world_landmarks_m"]) * -1).tolist(),
    )
    doc["frames"][13]["hands"].append(other)
    p = tmp_path / "mp.json"
    p.write_text(json.dumps(doc))
    rec = read_keypoints(p)
    assert sorted(rec.errors) == [10, 11, 12]
    assert "no hand detected" in rec.errors[10] and "world_landmarks_m" in rec.errors[11]
    # frame 13: the hand matching the file's handedness (Right) wins over the higher-scored Left one
    np.testing.assert_allclose(rec.keypoints[13], doc["frames"][13]["hands"][0]["world_landmarks_m"])
    _, valid, errors = k2j_frames(rec.keypoints, rec.handedness)
    assert len(valid) == 618 and set(errors) == {10, 11, 12}
    # asking for the left hand picks the Left-labelled one in frame 13
    left = read_keypoints(p, handedness="left")
    np.testing.assert_allclose(left.keypoints[13], other["world_landmarks_m"])
