"""``ufg retarget`` and ``ufg calibrate record/fit/show/activate`` end to end, on the bundled Inspire hand and the
real recorded frames (written to temporary files, never into the repository)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from conftest import require_shared

from server.cli import main
from server.human.k2j import k2j
from server.robots import load_hand

INDEX = ["index_proximal", "index_intermediate"]
MIDDLE = ["middle_proximal", "middle_intermediate"]
W_TRUE = np.array([[0.50, 0.30, 0.10], [0.20, 0.55, 0.15]])
B_TRUE = np.array([0.02, 0.01])


@pytest.fixture()
def recording(tmp_path):
    kp = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))[:200].copy()
    path = tmp_path / "rec.npy"
    np.save(path, kp)
    return path, kp


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_retarget_writes_named_json_lines(recording, tmp_path, capsys, ufg_env):
    path, kp = recording
    kp = kp[:40].copy()
    kp[7] = np.nan  # a frame with no hand
    np.save(path, kp)
    out = tmp_path / "out.jsonl"
    code, _, err = run(capsys, "retarget", path, "--hand", "inspire", "--out", out)
    assert code == 0, err
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["frame"] for line in lines] == list(range(40))
    assert "error" in lines[7] and "joints" not in lines[7]
    desc = load_hand("inspire")
    good = [line for line in lines if "joints" in line]
    assert len(good) == 39
    for line in good:
        assert list(line["joints"]) == desc.joint_names
        assert list(line["actuators"]) == desc.actuator_names
        q = np.array(list(line["joints"].values()))
        assert np.all(q >= desc.limits[:, 0] - 1e-12) and np.all(q <= desc.limits[:, 1] + 1e-12)
        assert line["residual"] >= 0
    assert "39/40 frames" in err and "1 invalid" in err
    # stdout variant, same numbers; --palm adds the palm pose
    code, stdout, _ = run(capsys, "retarget", path, "--hand", "inspire", "--palm")
    assert code == 0
    with_palm = [json.loads(x) for x in stdout.splitlines()]
    assert [{k: v for k, v in x.items() if k != "palm"} for x in with_palm] == lines
    palm = with_palm[3]["palm"]
    assert np.linalg.norm(palm["quat_wxyz"]) == pytest.approx(1.0)
    assert np.linalg.norm(np.asarray(palm["pos"]) - kp[3].mean(axis=0)) < 0.08  # the palm centre is on the hand


def test_retarget_handedness_mismatch(recording, capsys, ufg_env):
    path, _ = recording
    code, _, err = run(capsys, "retarget", path, "--hand", "inspire", "--handedness", "left")
    assert code == 2 and "inspire_left" in err
    with pytest.warns(UserWarning, match="mirror-image"):
        code, stdout, _ = run(capsys, "retarget", path, "--hand", "inspire", "--handedness", "left",
                              "--on-mismatch", "mirror")
    assert code == 0 and len(stdout.splitlines()) == 200


def _targets(kp, frames_wanted=14):
    """Robot targets for index and middle from a known W, b on frames where they stay inside the limits."""
    angles = k2j(kp).angles
    desc = load_hand("inspire")
    lim = desc.limits[[desc.joint_names.index(j) for j in INDEX]]
    idx = angles[:, 5:8] @ W_TRUE.T + B_TRUE
    mid = angles[:, 9:12] @ W_TRUE.T + B_TRUE
    ok = np.flatnonzero(np.all((idx > lim[:, 0]) & (idx < lim[:, 1]) & (mid > lim[:, 0]) & (mid < lim[:, 1]), axis=1))
    frames = ok[np.linspace(0, len(ok) - 1, frames_wanted).astype(int)]
    targets = [{"frame": int(f), "note": "pose",
                "robot": {**dict(zip(INDEX, idx[f].tolist())), **dict(zip(MIDDLE, mid[f].tolist()))}}
               for f in frames]
    return {"units": "rad", "targets": targets}, frames


def test_record_fit_show_activate_retarget(recording, tmp_path, capsys, ufg_env):
    path, kp = recording
    targets, frames = _targets(kp)
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps(targets))
    samples = tmp_path / "samples.json"
    code, out, err = run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", path,
                         "--targets", tfile, "--out", samples)
    assert code == 0, err
    data = json.loads(samples.read_text())
    assert data["hand"] == "inspire" and len(data["samples"]) == len(frames)
    assert [s["frame"] for s in data["samples"]] == frames.tolist()
    assert set(data["samples"][0]["robot"]) == set(INDEX + MIDDLE)

    calib_out = tmp_path / "calib.json"
    code, out, err = run(capsys, "calibrate", "fit", "inspire", samples, "--author", "ada", "--out", calib_out)
    assert code == 0, err
    assert "saved as inspire v1" in out and "index" in out and "tip mean" in out
    calib = json.loads(calib_out.read_text())
    for finger in ("index", "middle"):
        block = calib["blocks"][finger]
        np.testing.assert_allclose(block["W"], W_TRUE, atol=1e-6)
        np.testing.assert_allclose(block["b"], B_TRUE, atol=1e-6)
        assert calib["residuals"][finger]["joint_rms"] < 1e-7
        # fingertip consistency with the (scaled) human fingertips, reported with the real FK: human and robot
        # fingers differ in proportions, so this is a few centimetres at most, not zero
        assert 0.0 < calib["residuals"][finger]["fingertip_mm"] < 60.0
    assert set(calib["residuals"]) == {"index", "middle"}  # the others were not set by any sample
    assert (ufg_env / "calibrations" / "inspire" / "v1.json").is_file()

    code, out, _ = run(capsys, "calibrate", "show", "inspire")
    assert code == 0 and "versions [1]" in out and "default (v0)" in out
    # check on held-out postures: the fitted version maps them exactly, the default mapping does not
    held_targets, _ = _targets(kp[100:], frames_wanted=6)
    held_kp = tmp_path / "held.npy"
    np.save(held_kp, kp[100:])
    held = tmp_path / "held_targets.json"
    held.write_text(json.dumps(held_targets))
    held_samples = tmp_path / "held.json"
    assert run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", held_kp, "--targets", held,
               "--out", held_samples)[0] == 0
    code, out, err = run(capsys, "calibrate", "check", "inspire", held_samples, "--calibration", "1", "--json")
    assert code == 0, err
    fitted = json.loads(out)["residuals"]
    code, out, _ = run(capsys, "calibrate", "check", "inspire", held_samples, "--calibration", "default", "--json")
    default = json.loads(out)["residuals"]
    for finger in ("index", "middle"):
        assert fitted[finger]["samples"] == 6 and fitted[finger]["joint_rms"] < 1e-6
        assert default[finger]["joint_rms"] > 0.01
    code, out, _ = run(capsys, "calibrate", "check", "inspire", held_samples, "--calibration", "1")
    assert code == 0 and "calibration v1 on 6 samples" in out
    code, out, _ = run(capsys, "calibrate", "show", "inspire", "--version", "1", "--json")
    assert json.loads(out)["calibration"]["author"] == "ada"

    before = tmp_path / "before.jsonl"
    assert run(capsys, "retarget", path, "--hand", "inspire", "--out", before)[0] == 0
    code, out, _ = run(capsys, "calibrate", "activate", "inspire", "1")
    assert code == 0 and "v1" in out
    after = tmp_path / "after.jsonl"
    code, _, err = run(capsys, "retarget", path, "--hand", "inspire", "--out", after)
    assert code == 0 and "calibration v1" in err
    f = int(frames[3])
    joints = json.loads(after.read_text().splitlines()[f])["joints"]
    expected = k2j(kp[f]).angles[0, 5:8] @ W_TRUE.T + B_TRUE
    np.testing.assert_allclose([joints[j] for j in INDEX], expected, atol=1e-6)
    assert before.read_text() != after.read_text()
    # the left variant shares the calibration: the mirrored keypoints give the same joint values on inspire_left
    left = tmp_path / "left.npy"
    np.save(left, kp * np.array([-1.0, 1.0, 1.0]))
    left_out = tmp_path / "left.jsonl"
    code, _, err = run(capsys, "retarget", left, "--hand", "inspire_left", "--handedness", "left", "--out", left_out)
    assert code == 0 and "calibration v1" in err, err
    joints_left = json.loads(left_out.read_text().splitlines()[f])["joints"]
    np.testing.assert_allclose([joints_left[j] for j in INDEX], expected, atol=1e-6)
    # back to the default mapping
    assert run(capsys, "calibrate", "activate", "inspire", "0")[0] == 0
    default = tmp_path / "default.jsonl"
    assert run(capsys, "retarget", path, "--hand", "inspire", "--out", default)[0] == 0
    assert default.read_text() == before.read_text()


def test_fit_with_fingertips_from_the_cli(recording, tmp_path, capsys, ufg_env):
    path, kp = recording
    targets, _ = _targets(kp)
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps(targets))
    samples = tmp_path / "samples.json"
    assert run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", path, "--targets", tfile,
               "--out", samples)[0] == 0
    code, out, err = run(capsys, "calibrate", "fit", "inspire", samples, "--fingertips", "--json", "--no-save")
    assert code == 0, err
    calib = json.loads(out)
    assert calib["fit"]["fingertips"] and calib["fit"]["tip_scale"] > 0  # human fingertips scaled to the robot
    assert calib["residuals"]["index"]["fingertip_mm"] is not None
    assert not (ufg_env / "calibrations" / "inspire").exists()


def test_record_by_prompt(recording, tmp_path, capsys, monkeypatch, ufg_env):
    path, _ = recording
    answers = ["index_proximal=oops", "knuckle=1", "index_proximal=30 index_intermediate=20 # pinch", ""]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(answers) + "\n"))
    out = tmp_path / "s.json"
    code, stdout, err = run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", path,
                            "--frames", "10,20", "--degrees", "--out", out)
    assert code == 0, err
    assert "not a number" in stdout and "expected joint=value" in stdout
    data = json.loads(out.read_text())
    assert len(data["samples"]) == 1
    s = data["samples"][0]
    assert s["frame"] == 10 and s["note"] == "pinch"
    assert s["robot"]["index_proximal"] == pytest.approx(np.radians(30))


def test_cli_bad_input(recording, tmp_path, capsys, ufg_env):
    path, _ = recording
    code, _, err = run(capsys, "calibrate", "fit", "inspire", tmp_path / "missing.json")
    assert code == 2 and "does not exist" in err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"samples": [{"human": {"index_mcp_flex": 0.1}, "robot": {"index_knuckle": 0.2}}]}))
    code, _, err = run(capsys, "calibrate", "fit", "inspire", bad)
    assert code == 2 and "index_knuckle" in err
    few = tmp_path / "few.json"
    few.write_text(json.dumps({"samples": [{"human": {"index_mcp_flex": 0.1 * k, "index_pip_flex": 0.05 * k,
                                                      "index_dip_flex": 0.01 * k * k},
                                            "robot": {"index_proximal": 0.1 * k, "index_intermediate": 0.1}}
                                           for k in range(1, 4)]}))
    code, _, err = run(capsys, "calibrate", "fit", "inspire", few)
    assert code == 2 and "at least 4 samples" in err
    code, _, err = run(capsys, "calibrate", "activate", "inspire", "9")
    assert code == 2 and "no calibration version 9" in err
    targets = tmp_path / "t.json"
    targets.write_text(json.dumps({"targets": [{"frame": 5000, "robot": {"index_proximal": 0.1}}]}))
    code, _, err = run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", path, "--targets",
                       targets, "--out", tmp_path / "o.json")
    assert code == 2 and "outside the recording" in err
    targets.write_text(json.dumps({"targets": [{"frame": 5, "robot": {"index_proximal": 9.0}}]}))
    code, _, err = run(capsys, "calibrate", "record", "--hand", "inspire", "--keypoints", path, "--targets",
                       targets, "--out", tmp_path / "o.json")
    assert code == 2 and "outside its limits" in err
    junk = tmp_path / "junk.npy"
    np.save(junk, np.zeros((4, 20, 3)))
    code, _, err = run(capsys, "retarget", junk, "--hand", "inspire")
    assert code == 2
