"""``ufg calibrate auto`` and ``POST /api/hands/{name}/calibrations/auto`` end to end: a real studio (uvicorn, SQLite
file), the bundled hands, the real recorded frames; admin only, 4xx on bad input, CLI exit code 2 on bad input,
the stored version used by the retargeter, a live session with the per-frame refinement."""

from __future__ import annotations

import json

import numpy as np
import pytest
from api_harness import recorded_frames, running_studio
from conftest import require_shared

from server.cli import main

pytestmark = pytest.mark.shared


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture()
def recording(tmp_path):
    kp = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    path = tmp_path / "rec.npy"
    np.save(path, kp)
    return path


def test_cli_auto_calibrates_saves_and_reports(recording, capsys, ufg_env):
    code, out, err = run(capsys, "calibrate", "auto", "inspire", "--keypoints", recording, "--max-frames", "30",
                         "--seed", "2", "--author", "ada")
    assert code == 0, err
    assert "saved as inspire v1, not active" in out
    assert "held-out fidelity, default -> auto" in out and "pinch frames" in out
    for finger in ("thumb", "index", "middle", "ring", "little"):
        assert f"\n{finger} " in out  # the per-finger fit table
    assert "auto inspire" in err  # the progress bar
    stored = json.loads((ufg_env / "calibrations" / "inspire" / "v1.json").read_text())
    assert stored["author"] == "ada" and "seed 2" in stored["note"]
    assert "options: seed=2, w_vector=0.2, max_frames=30 " in out and stored["fit"]["auto"]["seed"] == 2
    assert set(stored["residuals"]) == {"thumb", "index", "middle", "ring", "little"}
    # JSON report; --no-save adds no version; --activate makes the next one active and retarget uses it
    code, out, _ = run(capsys, "calibrate", "auto", "inspire", "--no-save", "--json", "--no-progress",
                       "--keypoints", recording, "--max-frames", "30", "--seed", "2")
    assert code == 0
    payload = json.loads(out)
    # the fit lowers the thumb-finger error on the frames it fitted; on the held-out part of 30 frames (a few
    # pinch frames) it moves either way with the seed and even with a 1e-16 change of the palm rotation (seeds 0-5:
    # held-out pinch gap better for 5 of 6): bench/fidelity.py measures held-out fidelity on the whole recording
    report = payload["report"]
    assert report["train_fitted"]["thumb_finger_error"] < report["train_baseline"]["thumb_finger_error"]
    assert report["fitted"]["frames"] > 0 and report["baseline"]["pinch_gap"] is not None
    assert payload["calibration"]["blocks"]["thumb"]["W"] == stored["blocks"]["thumb"]["W"]  # same seed, same fit
    assert sorted(p.name for p in (ufg_env / "calibrations" / "inspire").glob("v*.json")) == ["v1.json"]
    assert run(capsys, "calibrate", "activate", "inspire", "1")[0] == 0
    code, _, err = run(capsys, "retarget", recording, "--hand", "inspire", "--out", ufg_env / "q.jsonl")
    assert code == 0 and "calibration v1" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("calibrate", "auto", "no_such_hand"), "no_such_hand"),
        (("calibrate", "auto", "inspire", "--seed", "-1"), "--seed"),
        (("calibrate", "auto", "inspire", "--heldout", "1.5"), "--heldout"),
        (("calibrate", "auto", "inspire", "--max-frames", "0"), "--max-frames"),
        (("calibrate", "auto", "inspire", "--keypoints", "/nonexistent/rec.npy"), "rec.npy"),
    ],
)
def test_cli_bad_input_exits_2(argv, message, capsys, ufg_env):
    code, _, err = run(capsys, *argv)
    assert code == 2 and message in err and "Traceback" not in err


def test_cli_gripper_gets_a_clear_report(tmp_path, capsys, ufg_env):
    from test_retarget_auto import import_gripper

    import_gripper(tmp_path)
    code, _, err = run(capsys, "calibrate", "auto", "flat_gripper", "--no-progress")
    assert code == 2 and "cannot oppose" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("auto-api")) as s:
        yield s


def test_api_auto_calibration(studio):
    # the Inspire: six actuators, the cheapest fit (Shadow's 20 with the cross terms take 8-23 s here)
    kp = recorded_frames()[:200]
    body = {"seed": 1, "keypoints": kp.tolist(), "max_frames": 16, "note": "api auto"}
    for who in ("annotator", "reviewer"):
        with studio.http(who) as c:
            assert c.post("/api/hands/inspire/calibrations/auto", json=body).status_code == 403
    with studio.http() as c:
        assert c.post("/api/hands/inspire/calibrations/auto", json=body).status_code == 401
    with studio.http("admin") as c:
        r = c.post("/api/hands/inspire/calibrations/auto", json=body)
        assert r.status_code == 201, r.text
        cal = r.json()
        assert cal["hand"] == "inspire" and cal["author"] == "admin" and cal["note"] == "api auto"
        assert cal["active"] is False and cal["version"] >= 1
        report = cal["report"]
        assert report["recording_frames"] == 16 and report["heldout_frames"] > 0
        assert report["fitted"]["thumb_finger_error"] < report["baseline"]["thumb_finger_error"]
        assert set(cal["residuals"]) == {"thumb", "index", "middle", "ring", "little"}
        # the options it ran with (the Inspire's row of HAND_OPTIONS + what was sent), stored
        assert cal["fit"]["auto"] == report["options"] and report["options"]["seed"] == 1
        assert report["options"]["max_frames"] == 16 and report["options"]["w_vector"] == 0.2
        stored = c.get(f"/api/hands/inspire/calibrations/{cal['version']}").json()
        assert stored["fit"]["auto"] == report["options"]
        listed = c.get("/api/hands/inspire/calibrations").json()
        assert cal["version"] in [item["version"] for item in listed["items"]]
        # bad input: 4xx with a message, never a 500
        bad = [
            ({"keypoints": [[[0.0, 0.0]]]}, 400),
            ({"keypoints": kp[:1].tolist()}, 400),
            ({"seed": -1}, 422),
            ({"heldout": 1.5}, 422),
            ({"max_frames": 0}, 422),
            ({"handedness": "middle"}, 422),
            ({"bogus": 1}, 422),
        ]
        for payload, status in bad:
            r = c.post("/api/hands/inspire/calibrations/auto", json=payload)
            assert r.status_code == status, (payload, r.text)
            assert r.json()["error"]["message"]
        r = c.post("/api/hands/no_such_hand/calibrations/auto", json={})
        assert r.status_code == 404 and "no_such_hand" in r.json()["error"]["message"]


def test_api_session_with_the_refinement(studio):
    with studio.http("annotator") as c:
        r = c.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small", "refine": True})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        plain = c.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small"})
        assert plain.status_code == 201, plain.text
    refined = studio.app.state.sessions.get(sid).pipeline.retargeter
    default = studio.app.state.sessions.get(plain.json()["id"]).pipeline.retargeter
    assert refined.refiner is not None and default.refiner is None
    kp = recorded_frames()[300]
    assert not np.allclose(refined(kp).theta, default(kp).theta)
    studio.feed(sid, recorded_frames()[:5])
