"""``ufg k2j``: in-process through server.cli.main and once as a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO_ROOT, require_shared

from server.cli import main
from server.human import HUMAN_JOINT_NAMES, forward_kinematics, k2j, random_rotations, sample_angles
from server.human.io import write_keypoints_json


def _lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_k2j_npy_to_jsonl_with_rejected_frames(tmp_path, capsys, ufg_env):
    angles = sample_angles(6, rng=1)
    R = random_rotations(6, rng=2)
    kp = forward_kinematics(angles, R, np.zeros(3), 0.09)
    kp[2, 5] = np.nan
    kp[4, 7] = kp[4, 6]
    src = tmp_path / "kp.npy"
    np.save(src, kp)
    out = tmp_path / "angles.jsonl"
    assert main(["k2j", str(src), "--out", str(out)]) == 0
    assert "6 frames" in capsys.readouterr().err
    rows = _lines(out.read_text())
    assert [r["frame"] for r in rows] == list(range(6))
    assert "NaN" in rows[2]["error"] and rows[4]["frame"] == 4
    assert "mm long" in rows[4]["error"]
    good = [r for r in rows if "angles" in r]
    assert len(good) == 4
    for r in good:
        assert list(r["angles"]) == list(HUMAN_JOINT_NAMES)
        got = np.array([r["angles"][n] for n in HUMAN_JOINT_NAMES])
        np.testing.assert_allclose(got, angles[r["frame"]], atol=1e-3)
        q = np.array(r["palm"]["quat_wxyz"])
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-6
        np.testing.assert_allclose(r["palm"]["pos"], k2j(kp[r["frame"]]).palm_T[0], atol=1e-6)
        assert r["palm"]["size"] == pytest.approx(0.09, abs=1e-6)


def test_k2j_stdout_left_hand_json(tmp_path, capsys):
    kp = forward_kinematics(sample_angles(3, rng=3), np.eye(3), np.zeros(3), 0.1)
    kp[..., 0] *= -1  # a left hand
    src = write_keypoints_json(tmp_path / "left.json", kp, handedness="left")
    assert main(["k2j", str(src)]) == 0
    cap = capsys.readouterr()
    rows = _lines(cap.out)
    assert len(rows) == 3 and all("angles" in r for r in rows)
    assert "handedness left (mirrored" in cap.err
    # forcing the wrong handedness still runs (the user asked for it) but gives different angles, with a warning
    assert main(["k2j", str(src), "--handedness", "right"]) == 0
    cap = capsys.readouterr()
    wrong = _lines(cap.out)
    assert wrong[0]["angles"] != rows[0]["angles"]
    assert "look like a left hand" in cap.err
    # a left hand mislabelled in the file: --handedness auto decides from the geometry
    src = write_keypoints_json(tmp_path / "mislabelled.json", kp, handedness="right")
    assert main(["k2j", str(src), "--handedness", "auto"]) == 0
    cap = capsys.readouterr()
    assert _lines(cap.out) == rows and "handedness left" in cap.err and "warning" not in cap.err


def test_k2j_bad_files_exit_2(tmp_path, capsys):
    junk = tmp_path / "junk.json"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 10 * 1024 * 1024, dtype=np.uint8).tobytes())
    assert main(["k2j", str(junk)]) == 2
    assert "not a keypoint file" in capsys.readouterr().err
    assert main(["k2j", str(tmp_path / "missing.npy")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["k2j"]) == 2
    assert "needs a keypoint FILE" in capsys.readouterr().err
    good = tmp_path / "good.npy"
    np.save(good, forward_kinematics(np.zeros((1, 20)), np.eye(3), np.zeros(3), 0.09))
    assert main(["k2j", str(good), "--out", str(tmp_path / "no" / "such" / "dir.jsonl")]) == 2
    assert "cannot write" in capsys.readouterr().err
    # every frame rejected: the lines are still written, but the exit code says nothing was converted
    bad = tmp_path / "cm.npy"
    np.save(bad, forward_kinematics(np.zeros((2, 20)), np.eye(3), np.zeros(3), 0.09) * 100)
    out = tmp_path / "o.jsonl"
    assert main(["k2j", str(bad), "-o", str(out)]) == 2
    assert len(_lines(out.read_text())) == 2 and "no frame" in capsys.readouterr().err


def test_k2j_demo(capsys):
    assert main(["k2j", "--demo"]) == 0
    out = capsys.readouterr().out
    assert "index_pip_flex" in out and "E = " in out
    rows = [
        line.split() for line in out.splitlines() if line.split() and line.split()[0] in HUMAN_JOINT_NAMES
    ]
    assert len(rows) == 20
    for _, true, got in rows:
        assert abs(float(true) - float(got)) < 0.05


@pytest.mark.shared
def test_k2j_subprocess_on_the_mediapipe_file(tmp_path):
    src = require_shared("human", "mediapipe_keypoints", "hand_video_keypoints.json")
    out = tmp_path / "angles.jsonl"
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "k2j", str(src), "--out", str(out)],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "621 converted, 0 rejected" in proc.stderr
    rows = _lines(out.read_text())
    assert len(rows) == 621 and all(np.isfinite(list(r["angles"].values())).all() for r in rows)
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"\x93NUMPY" + bytes(range(256)) * 100)
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "k2j", str(junk)], cwd=REPO_ROOT, capture_output=True, text=True,
        timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and "ufg: error:" in proc.stderr and "Traceback" not in proc.stderr
