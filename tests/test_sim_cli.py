"""``ufg sim grasp / lift / replay`` end to end through ``server.cli.main``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import require_shared

from server.cli import main


def _json_out(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_grasp_then_lift_the_stored_record(ufg_env, tmp_path, capsys):
    out = tmp_path / "grasp.json"
    assert (
        main(["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--out", str(out), "--json"])
        == 0
    )
    res = _json_out(capsys)
    assert res["force_closure"] and res["lift_passed"] and res["epsilon"] > 0
    assert len(res["fingers"]) >= 3
    rec = json.loads(out.read_text())
    assert rec["hand"] == "inspire" and rec["object_name"] == "bottle_small" and rec["source"] == "scripted"
    assert rec["force_closure"] is True and rec["lift_params"]["height_m"] == 0.10
    assert len(rec["joint_names"]) == 12 and len(rec["actuator_values"]) == 6
    assert main(["sim", "lift", str(out), "--json"]) == 0
    lift = _json_out(capsys)
    assert lift["passed"] and lift["translation_m"] < 0.05 and lift["params"]["max_rotation_deg"] == 15.0
    # a lower lift: the parameters travel with the result
    assert main(["sim", "lift", str(out), "--height", "0.05", "--json"]) == 0
    assert _json_out(capsys)["params"]["height_m"] == 0.05


def test_lift_criteria_come_from_the_record_the_options_and_the_settings(ufg_env, tmp_path, capsys, monkeypatch):
    """``ufg sim lift`` judges a grasp with the parameters it was judged with (its ``lift_params``), the studio's
    ``UFG_LIFT_*`` settings when it has none; ``--max-translation`` etc. replace them; bad values exit 2."""
    from server.core.config import _cached, get_settings

    out = tmp_path / "grasp.json"
    # ufg sim grasp takes the options too: a limit no real grasp meets fails the lift test, and says so
    argv = ["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--json", "--out", str(out)]
    assert main([*argv, "--max-translation", "0.0001"]) == 1
    res = _json_out(capsys)
    assert res["force_closure"] and not res["lift_passed"] and "(limit 0.0 cm)" in res["lift_reason"]
    rec = json.loads(out.read_text())
    assert rec["lift_params"]["max_translation_m"] == 0.0001 and rec["lift_passed"] is False
    # the record's own strict limit is used again, an option replaces it
    assert main(["sim", "lift", str(out), "--json"]) == 1
    assert _json_out(capsys)["params"]["max_translation_m"] == 0.0001
    assert main(["sim", "lift", str(out), "--max-translation", "0.05", "--hold-duration", "0.5", "--json"]) == 0
    lift = _json_out(capsys)
    assert lift["passed"] and lift["params"]["max_translation_m"] == 0.05 and lift["params"]["hold_duration_s"] == 0.5
    assert lift["sim_time_s"] == pytest.approx(1.5)
    # a record without lift parameters (an imported grasp) gets the studio's settings
    del rec["lift_params"]
    out.write_text(json.dumps(rec))
    monkeypatch.setenv("UFG_LIFT_MAX_ROTATION_DEG", "0.001")
    get_settings(fresh=True)
    assert main(["sim", "lift", str(out), "--json"]) == 1
    lift = _json_out(capsys)
    assert lift["params"]["max_rotation_deg"] == 0.001 and "(limit 0.0 deg)" in lift["reason"]
    # bad values: a clear message, exit 2, nothing run
    assert main(["sim", "lift", str(out), "--hold-duration", "0"]) == 2
    assert "hold_duration_s must be > 0" in capsys.readouterr().err
    rec["lift_params"] = "strict"
    out.write_text(json.dumps(rec))
    assert main(["sim", "lift", str(out)]) == 2
    assert "lift_params must be an object" in capsys.readouterr().err
    rec["lift_params"] = {"height_m": "high"}
    out.write_text(json.dumps(rec))
    assert main(["sim", "lift", str(out)]) == 2
    assert "lift_params must be numbers by lift parameter" in capsys.readouterr().err
    monkeypatch.setenv("UFG_LIFT_HOLD_S", "0")
    _cached.cache_clear()  # read again by the command
    assert main(argv) == 2
    assert "bad setting UFG_LIFT_HOLD_S='0'" in capsys.readouterr().err


def test_lift_judges_several_files_in_parallel(ufg_env, tmp_path, capsys):
    """``ufg sim lift A.json B.json``: one line per file and a summary, exit 1 when one fails; each judged as alone;
    a bad file among them is refused before any work."""
    held = tmp_path / "held.json"
    assert main(["sim", "grasp", "--hand", "hnu", "--object", "mug_small", "--out", str(held)]) == 0
    capsys.readouterr()
    strict = tmp_path / "strict.json"
    rec = json.loads(held.read_text())
    strict.write_text(json.dumps({**rec, "lift_params": {**rec["lift_params"], "max_rotation_deg": 0.001}}))
    assert main(["sim", "lift", str(held), str(strict), "--workers", "2"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{held}: hnu on mug_small: PASSED; moved ")
    assert lines[1].startswith(f"{strict}: hnu on mug_small: FAILED (object turned ") and lines[2] == (
        "2 grasps: 1 pass, 1 fail"
    )
    assert main(["sim", "lift", str(held), str(strict), "--json"]) == 1
    first, second = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert (first["file"], first["passed"], second["passed"]) == (str(held), True, False)
    assert main(["sim", "lift", str(held), "--json"]) == 0  # alone: the same measures
    alone = _json_out(capsys)
    assert (alone["translation_m"], alone["rotation_deg"]) == (first["translation_m"], first["rotation_deg"])
    assert main(["sim", "lift", str(held), str(tmp_path / "nope.json")]) == 2
    assert "no grasp file at" in capsys.readouterr().err
    assert main(["sim", "lift", str(held), "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err


def test_a_searched_pose_is_kept_with_an_imported_object(ufg_env, tmp_path, capsys):
    """``--search --save`` keeps the holding pose in the imported object's ``object.toml``; a later ``ufg sim
    grasp`` (no search) and a live session's approach start from it; a bundled object, or a pose that does not
    hold, keeps nothing."""
    import tomllib

    import trimesh

    from server.objects import import_object, load_object
    from server.sim.grasps import approach_pose, power_grasp
    from server.sim.scene import build_scene

    bundled = load_object("bottle_small")
    parts = tmp_path / "parts.obj"
    trimesh.util.concatenate([trimesh.load(p, force="mesh") for p in bundled.collision_parts]).export(parts)
    import_object(bundled.visual_mesh, "bottle", name="my_bottle", mass=bundled.mass, collision=parts)
    argv = ["sim", "grasp", "--hand", "hnu", "--object", "my_bottle", "--json"]
    assert main([*argv, "--pose", "gap=0.3", "--save"]) == 1  # misses: nothing kept
    assert "nothing kept" in _json_out(capsys)["saved"]
    assert load_object("my_bottle").scripted_grasps == {}
    assert main([*argv, "--search", "--save", "--no-progress"]) == 0
    found = _json_out(capsys)
    assert found["lift_passed"] and found["force_closure"] and "pose kept with my_bottle for hnu" in found["saved"]
    kept = tomllib.loads((ufg_env / "objects" / "my_bottle" / "object.toml").read_text())["scripted_grasp"]["hnu"]
    assert {k: found["pose"][k] for k in kept} == kept and {"axis_x", "gap", "azimuth_deg"} <= set(kept)
    # the next plain run starts from the kept pose, and so does a live session's approach
    assert main(argv) == 0
    again = _json_out(capsys)["pose"]
    assert {k: again[k] for k in kept} == kept
    scene = build_scene("hnu", "my_bottle")
    approach = power_grasp(scene, **{**kept, "gap": max(kept["gap"], 0.005), "thumb_up": bool(kept["thumb_up"]),
                                     "overhead": bool(kept["overhead"])})  # fmt: skip
    R, T = approach_pose(scene)
    assert np.allclose(R, approach.palm_R) and np.allclose(T, approach.palm_T)
    assert main(["objects", "show", "my_bottle"]) == 0
    assert f"  grasp       hnu: axis_x={kept['axis_x']:g}, " in capsys.readouterr().out
    assert main(["sim", "grasp", "--hand", "hnu", "--object", "bottle_small", "--save"]) == 2
    assert "bundled object" in capsys.readouterr().err
    # a kept pose edited by hand with a key the scripted grasp does not take: said so, not silently ignored
    toml = ufg_env / "objects" / "my_bottle" / "object.toml"
    toml.write_text(toml.read_text().replace("axis_x =", "axis_y ="))
    assert main(argv) == 2
    assert "[scripted_grasp.hnu]: unknown pose keys ['axis_y']" in capsys.readouterr().err


def test_replay_lift_tests_the_frames_in_force_closure(ufg_env, tmp_path, capsys):
    """``ufg sim replay --lift``: every frame in force closure is lift-tested as a capture there would be; the summary
    says how many held and which, each such frame's ``--out`` line carries its lift result; the criteria options
    apply. A hand closing on the mug (the real recording's first palm pose and size) holds it for some frames only."""
    from browser_fixtures import closing_keypoints

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    closing = closing_keypoints(recorded[0], 40)
    path = tmp_path / "closing.npy"
    np.save(path, np.concatenate([closing, np.repeat(closing[-1:], 20, axis=0)]))
    out = tmp_path / "frames.jsonl"
    argv = ["sim", "replay", str(path), "--hand", "inspire", "--object", "mug_small", "--no-progress", "--lift"]
    assert main([*argv, "--json", "--out", str(out)]) == 0
    lift = json.loads(capsys.readouterr().out)["lift"]
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    closed = [x["frame"] for x in lines if x["ok"] and x["force_closure"]]
    assert lift["tested"] == len(closed) > lift["held"] > 0, lift
    assert [x["frame"] for x in lines if "lift" in x] == closed
    assert [x["frame"] for x in lines if x.get("lift", {}).get("passed")] == lift["frames_held"]
    assert lift["params"]["max_rotation_deg"] == 15.0
    assert main([*argv]) == 0  # the text summary names the frames
    text = capsys.readouterr().out
    assert f"lift test: {lift['held']} of the {lift['tested']} frames in force closure hold (frames " in text
    assert main([*argv, "--json", "--max-rotation", "0.001"]) == 0  # no frame holds that still
    assert json.loads(capsys.readouterr().out)["lift"]["held"] == 0
    assert main([*argv, "--workers", "0"]) == 2
    assert main([*argv, "--hold-duration", "0", "--out", str(tmp_path / "none.jsonl")]) == 2  # before any work
    assert "hold_duration_s must be > 0" in capsys.readouterr().err and not (tmp_path / "none.jsonl").exists()
    assert main([*argv[:-1], "--max-rotation", "10"]) == 2  # without --lift
    assert "the lift options (max_rotation_deg) need --lift" in capsys.readouterr().err


def test_grasp_with_a_pose_that_misses_exits_1(ufg_env, capsys):
    # palm 30 cm from the bottle: nothing to hold
    code = main(
        ["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--pose", "gap=0.3", "--json"]
    )
    assert code == 1
    res = _json_out(capsys)
    assert res["contacts"] == 0 and not res["force_closure"] and not res["lift_passed"]
    assert "no finger touched bottle_small" in res["note"] and "gap +0.300 m" in res["note"]
    assert main(["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--json"]) == 0
    assert "note" not in _json_out(capsys)  # the tabled grasp holds


def test_search_keeps_the_given_pose_keys_and_shows_progress(ufg_env, capsys):
    """``--search --pose K=V``: every candidate keeps K (before, --pose silently turned the search off); the
    tries are counted on stderr, and ``--no-progress`` leaves stderr empty."""
    argv = ["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--search", "--json"]
    assert main([*argv, "--pose", "thumb_abduction=-0.7"]) == 0
    captured = capsys.readouterr()
    res = json.loads(captured.out)
    assert res["pose"]["thumb_abduction"] == -0.7 and res["lift_passed"] and res["force_closure"]
    assert "search:" in captured.err and "pose/s" in captured.err
    assert main([*argv, "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


def test_replay_real_frames_writes_one_line_per_frame(ufg_env, tmp_path, capsys):
    kp = require_shared("human", "recorded_keypoints", "human_joint_right.npy")
    out = tmp_path / "r.jsonl"
    code = main(
        [
            "sim",
            "replay",
            str(kp),
            "--hand",
            "inspire",
            "--object",
            "bottle_small",
            "--out",
            str(out),
            "--limit",
            "300",
            "--json",
        ]
    )
    assert code == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)  # the progress bar is on stderr: stdout is the one summary line
    assert "replay" in captured.err and "300/300" in captured.err
    assert f"{summary['frames_in_force_closure']} in force closure" in captured.err
    assert summary["frames"] == 300 and summary["valid_frames"] == 300
    assert summary["frames_in_contact"] > 0 and summary["frames_in_force_closure"] > 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 300 and [d["frame"] for d in lines] == list(range(300))
    assert all(np.isfinite(d["epsilon"]) for d in lines)
    assert sum(d["force_closure"] for d in lines) == summary["frames_in_force_closure"]


def test_replay_mediapipe_json_and_offset(ufg_env, tmp_path, capsys):
    js = require_shared("human", "mediapipe_keypoints", "hand_video_keypoints.json")
    code = main(
        [
            "sim",
            "replay",
            str(js),
            "--hand",
            "hnu",
            "--object",
            "mug_small",
            "--limit",
            "20",
            "--offset",
            "0,-0.3,0.3",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "20 frames" in text and "hnu on mug_small" in text


def test_bad_input_exits_2(ufg_env, tmp_path, capsys):
    assert (
        main(["sim", "replay", str(tmp_path / "nope.npy"), "--hand", "inspire", "--object", "bottle_small"])
        == 2
    )
    assert main(["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--pose", "wrist=1"]) == 2
    assert "unknown --pose key" in capsys.readouterr().err
    assert main(["sim", "grasp", "--hand", "no_such_hand", "--object", "bottle_small"]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["sim", "lift", str(bad)]) == 2
    bad.write_text(json.dumps({"hand": "inspire"}))
    assert main(["sim", "lift", str(bad)]) == 2
    assert "object_name" in capsys.readouterr().err
