"""``ufg sim relift`` / :func:`server.sim.relift.rejudge`: stored grasps of a real SQLite database judged again.

The database holds real captures of scripted grasps (the session's state after closing on the object, recorded with
its force closure and lift test, as the studio stores a capture): two holding grasps, the same Inspire grasp with
the hand opened (it drops the object), one whose stored verdict says the opposite of what it is (as a grasp judged
by an older simulator would), and one on an object removed from the store since.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from server.cli import main
from server.sim.lift import LiftParams
from server.sim.relift import rejudge

pytest_plugins = ("pg",)  # db_url: a fresh database on SQLite and on PostgreSQL


def _capture(hand: str, obj: str, opened: bool = False) -> dict:
    from server.sim.capture import record_from_state
    from server.sim.grasps import GRASP_TABLE, execute_grasp, judge, power_grasp
    from server.sim.scene import build_scene

    scene = build_scene(hand, obj)
    grasp = power_grasp(scene, **GRASP_TABLE[hand].get(obj, {}))
    run = execute_grasp(scene, grasp)
    if opened:
        ctrl = run.state.ctrl.copy()
        ctrl[scene.hand_actuator_ids] = grasp.u_open
        opened_state = dataclasses.replace(run.state, ctrl=ctrl, u=np.asarray(grasp.u_open, dtype=float))
        run = dataclasses.replace(run, state=opened_state)
    quality, lift = judge(scene, run)
    return record_from_state(scene, run.state, run.contacts, quality, lift, source="scripted").to_dict()


@pytest.fixture(scope="module")
def captures() -> dict[str, dict]:
    return {
        "held": _capture("inspire", "bottle_small"),
        "hnu": _capture("hnu", "mug_small"),
        "opened": _capture("inspire", "bottle_small", opened=True),
    }


def _fill(engine, captures) -> dict[str, int]:
    """The captures (and the two doctored ones) stored as pending grasps of alice in a migrated ``engine``; their
    ids. The grasp on ``gone_bottle`` is stored while that object exists, then the object is removed."""
    from annotation_db import queries
    from annotation_db.engine import session_scope
    from server.objects import import_object, load_object, remove_object
    from server.studio.core import ensure_hand, ensure_object

    # an imported copy of a bundled bottle, removed after its grasp is stored
    import_object(load_object("bottle_small").visual_mesh, "bottle", name="gone_bottle", mass=0.2,
                  collision=load_object("bottle_small").collision_parts[0])  # fmt: skip
    gone = {**captures["held"], "object_name": "gone_bottle"}
    wrong = {**captures["held"], "lift_passed": not captures["held"]["lift_passed"]}
    ids = {}
    with session_scope(engine) as s:
        queries.create_user(s, "alice", "annotator")
        for key, rec in (("held", captures["held"]), ("hnu", captures["hnu"]), ("opened", captures["opened"]),
                         ("wrong", wrong), ("gone", gone)):  # fmt: skip
            ensure_hand(s, rec["hand"])
            ensure_object(s, rec["object_name"])
            ids[key] = queries.add_grasp(s, {**rec, "annotator": "alice", "status": "pending"}).id
    remove_object("gone_bottle")
    return ids


@pytest.fixture
def stored(ufg_env, captures):
    """A migrated SQLite database in the data dir with the captures (and the two doctored ones); their ids."""
    from annotation_db.engine import make_engine
    from annotation_db.migrate import upgrade

    engine = make_engine()
    upgrade(engine)
    yield _fill(engine, captures)
    engine.dispose()


def test_rejudged_grasps_keep_their_verdicts_and_a_wrong_one_is_found(stored, captures, capsys, tmp_path):
    assert captures["held"]["lift_passed"] and captures["hnu"]["lift_passed"]
    assert not captures["opened"]["lift_passed"]
    out = tmp_path / "relift.jsonl"
    code = main(["sim", "relift", "--workers", "2", "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert code == 1, text  # a verdict changed and a grasp could not be rebuilt
    assert "re-judged 5 stored grasps (inspire 4, hnu 1)" in text
    assert "3 pass, 1 fail; 1 verdicts changed, 1 could not be rebuilt" in text
    assert f"#{stored['wrong']} inspire on bottle_small (pending): failed, now passes" in text
    assert f"#{stored['gone']} inspire on gone_bottle" in text and "cannot build the scene" in text
    assert "nothing was stored: --apply stores the changed verdicts" in text
    lines = {row["id"]: row for row in map(json.loads, out.read_text().splitlines())}
    assert sorted(lines) == sorted(stored.values())
    for key in ("held", "hnu", "opened"):
        row = lines[stored[key]]
        assert row["passed"] == row["stored_passed"] == captures[key]["lift_passed"] and not row["changed"], row
        assert row["lift"]["params"] == captures[key]["lift_params"]
    for key in ("held", "hnu"):  # the rebuilt holding grasps measure as their captures did, to a few millimetres
        row = lines[stored[key]]
        assert abs(row["lift"]["translation_m"] - captures[key]["lift_translation_m"]) < 0.005, row
        assert abs(row["lift"]["rotation_deg"] - captures[key]["lift_rotation_deg"]) < 2.5, row
    assert lines[stored["opened"]]["lift"]["stopped_early"]  # the dropped object ends its test early
    assert lines[stored["wrong"]]["changed"] and lines[stored["wrong"]]["passed"]
    assert lines[stored["gone"]]["passed"] is None and "gone_bottle" in lines[stored["gone"]]["error"]


def test_filters_parameters_and_bad_input(stored, captures, capsys):
    assert main(["sim", "relift", "--hand", "hnu", "--json", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["grasps"] == 1 and summary["hands"] == {"hnu": 1} and summary["changed"] == []
    assert summary["passed"] == 1 and summary["lift_tests_per_s"] > 0
    # judged with other parameters: a 2 cm lift still holds, and the override is reported
    ids = [str(stored["held"]), str(stored["opened"])]
    code = main(["sim", "relift", "--id", ids[0], "--id", ids[1], "--height", "0.02", "--json", "--no-progress"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["grasps"] == 2 and summary["override"] == {"height_m": 0.02}
    assert summary["passed"] == 1 and summary["failed"] == 1
    # stricter criteria: the held grasp fails too, its verdict changed
    code = main(["sim", "relift", "--id", ids[0], "--max-rotation", "0.001", "--json", "--no-progress"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 1 and summary["override"] == {"max_rotation_deg": 0.001} and summary["changed"] == [int(ids[0])]
    for argv, message in (
        (["--hand", "shadow"], "no stored grasps match (hand shadow)"),
        (["--status", "accepted"], "no stored grasps match (status accepted)"),
        (["--status", "approved"], "unknown status"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--limit", "0"], "--limit must be >= 1"),
        (["--height", "nan"], "lift height must be a finite number of metres"),
        (["--height", "3"], "within +-1, got 3.0"),
        (["--hold-duration", "100"], "hold_duration_s must be <= 10 s"),
        (["--timestep", "0.5"], "lift timestep must be in (0, 0.01]"),
        (["--lift-duration", "-1"], "lift_duration_s must be > 0"),
        (["--id", "99999"], "99999"),
        (["--id", "1", "--hand", "hnu"], "--id picks grasps by id"),
        (["--out", "/no/such/folder/r.jsonl"], "no folder /no/such/folder"),
    ):
        assert main(["sim", "relift", "--no-progress", *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv


def test_a_large_set_is_judged_window_by_window_with_the_same_result(stored, capsys, monkeypatch):
    import server.cli.sim as sim_cli
    import server.sim.relift as relift_module  # rejudge builds its scenes with the build_scene it imported

    assert main(["sim", "relift", "--json", "--no-progress"]) == 1
    whole = json.loads(capsys.readouterr().out)
    built = []
    real_build = relift_module.build_scene
    monkeypatch.setattr(relift_module, "build_scene", lambda *a, **k: built.append(a) or real_build(*a, **k))
    monkeypatch.setattr(sim_cli, "RELIFT_WINDOW", 2)  # 5 grasps: three windows, one transaction each
    assert main(["sim", "relift", "--json", "--no-progress"]) == 1
    windowed = json.loads(capsys.readouterr().out)
    keys = ("grasps", "hands", "passed", "failed", "changed", "not_rebuilt")
    assert {k: windowed[k] for k in keys} == {k: whole[k] for k in keys}
    assert sorted(built) == [("hnu", "mug_small"), ("inspire", "bottle_small"), ("inspire", "gone_bottle")]


def test_rejudge_takes_records_from_files_too(captures):
    """``ufg sim grasp --out`` files (no database id) judge the same, one worker or two."""
    records = [json.loads(json.dumps(captures[k], default=str)) for k in ("held", "opened")]
    one, two = rejudge(records, workers=1), rejudge(records, workers=2)
    assert [r.result.passed for r in one] == [True, False] == [r.result.passed for r in two]
    assert [r.result.translation_m for r in one] == [r.result.translation_m for r in two]
    assert all(r.grasp_id is None and not r.changed for r in one)
    with pytest.raises(Exception, match="unknown lift parameters"):
        rejudge(records, {"lift_height": 0.2})
    assert np.isfinite(one[0].stored_translation_m)
    # a record judged with its own parameters; one without (imported) with the ``unjudged`` ones
    bare = {k: v for k, v in records[0].items() if k != "lift_params"}
    own, other = rejudge([records[0], bare], unjudged=LiftParams(height_m=0.03), workers=1)
    assert own.result.params.height_m == 0.10 and other.result.params.height_m == 0.03


def _row(engine, grasp_id: int):
    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp

    with session_scope(engine, readonly=True) as s:
        g = s.get(Grasp, grasp_id)
        return {k: getattr(g, k) for k in ("lift_passed", "lift_translation_m", "lift_rotation_deg", "lift_params",
                                           "status", "version", "reviewer_id")}  # fmt: skip


def test_apply_stores_the_changed_and_the_missing_verdicts(ufg_env, db_url, captures, capsys):
    """``--apply`` on both backends: the wrong verdict and a grasp never judged get the new result (version bumped,
    an audit entry with both results, the reviewer's status kept); the others are not touched; a second run finds
    nothing to store."""
    import mujoco

    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade

    engine = make_engine(db_url)
    upgrade(engine)
    ids = _fill(engine, captures)
    unjudged = {**captures["hnu"], "lift_passed": None, "lift_translation_m": None, "lift_rotation_deg": None,
                "lift_params": {}}  # fmt: skip
    with session_scope(engine) as s:
        ids["unjudged"] = queries.add_grasp(s, {**unjudged, "annotator": "alice", "status": "pending"}).id
        queries.create_user(s, "rita", "reviewer")
        g = queries.get_grasp(s, ids["wrong"])
        queries.review_grasp(s, g.id, queries.get_user(s, "rita"), "accept", g.version)  # accepted on a wrong verdict
    before = {k: _row(engine, i) for k, i in ids.items() if k != "gone"}

    code = main(["sim", "relift", "--db", db_url, "--apply", "--json", "--no-progress"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 1, summary  # a verdict changed, the removed object's grasp is not rebuilt
    assert summary["changed"] == [ids["wrong"]] and summary["not_rebuilt"] == [ids["gone"]]
    assert summary["never_judged_before"] == 1
    assert sorted(summary["stored"]) == sorted([ids["wrong"], ids["unjudged"]]) and summary["changed_meanwhile"] == []
    after = {k: _row(engine, i) for k, i in ids.items() if k != "gone"}
    for key in ("held", "hnu", "opened"):
        assert after[key] == before[key], key  # a verdict that stands is left as stored, version and all
    for key in ("wrong", "unjudged"):
        assert after[key]["version"] == before[key]["version"] + 1, key
        assert after[key]["lift_passed"] is True
        assert after[key]["lift_params"] == captures["held"]["lift_params"]  # what it was judged with now
    assert after["wrong"]["status"] == "accepted" and after["wrong"]["reviewer_id"] == before["wrong"]["reviewer_id"]
    assert abs(after["wrong"]["lift_translation_m"] - captures["held"]["lift_translation_m"]) < 0.005
    assert abs(after["unjudged"]["lift_translation_m"] - captures["hnu"]["lift_translation_m"]) < 0.005
    with session_scope(engine, readonly=True) as s:
        entries = {int(e.target_id): e.detail for e in queries.list_audit(s, action="grasp.relift")}
    assert sorted(entries) == sorted([ids["wrong"], ids["unjudged"]])
    assert entries[ids["wrong"]]["before"]["passed"] is False and entries[ids["wrong"]]["after"]["passed"] is True
    assert entries[ids["unjudged"]]["before"] == {"passed": None, "translation_m": None, "rotation_deg": None}
    assert entries[ids["wrong"]]["mujoco"] == mujoco.__version__

    again = [arg for k in ("held", "wrong", "unjudged") for arg in ("--id", str(ids[k]))]
    code = main(["sim", "relift", "--db", db_url, "--apply", "--no-progress", *again])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "0 verdicts changed" in text and "stored the new lift result of 0 grasps" in text
    assert _row(engine, ids["wrong"]) == after["wrong"]
    engine.dispose()


def test_apply_leaves_a_grasp_reviewed_meanwhile(stored, capsys, monkeypatch):
    """A reviewer decides on a grasp while relift is judging it: the decision wins, the new verdict is not stored
    (the row version moved), relift says so and exits 1; the next run stores it."""
    import server.sim.relift as relift_module
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope

    engine = make_engine()
    with session_scope(engine) as s:
        queries.create_user(s, "rita", "reviewer")
    real = relift_module.rejudge

    def judged_while_reviewed(records, *args, **kwargs):
        out = real(records, *args, **kwargs)
        with session_scope(engine) as s:  # the reviewer's request, between the read and the write
            g = queries.get_grasp(s, stored["wrong"])
            queries.review_grasp(s, g.id, queries.get_user(s, "rita"), "reject", g.version, note="looks off")
        return out

    monkeypatch.setattr(relift_module, "rejudge", judged_while_reviewed)
    code = main(["sim", "relift", "--id", str(stored["wrong"]), "--apply", "--no-progress"])
    text = capsys.readouterr().out
    assert code == 1 and f"changed while being judged (reviewed or edited meanwhile): #{stored['wrong']}" in text
    row = _row(engine, stored["wrong"])
    assert row["status"] == "rejected" and row["lift_passed"] is False  # the review stands, nothing else written
    monkeypatch.setattr(relift_module, "rejudge", real)
    assert main(["sim", "relift", "--id", str(stored["wrong"]), "--apply", "--json", "--no-progress"]) == 1
    assert json.loads(capsys.readouterr().out)["stored"] == [stored["wrong"]]
    row = _row(engine, stored["wrong"])
    assert row["status"] == "rejected" and row["lift_passed"] is True
    engine.dispose()


def test_apply_with_other_criteria_stores_every_verdict_with_them(stored, capsys, tmp_path):
    """Judged by other criteria (``--max-translation``), a grasp whose verdict stands is stored too: its stored
    result says how it was judged; the same run again finds nothing to store."""
    from annotation_db.engine import make_engine

    engine = make_engine()
    keys = ("held", "hnu", "opened")
    before = {k: _row(engine, stored[k]) for k in keys}
    read = ["sim", "relift", "--json", "--no-progress", *(a for k in keys for a in ("--id", str(stored[k])))]
    argv = [*read, "--max-translation", "0.06", "--apply"]
    assert main(argv) == 0  # no verdict changed
    summary = json.loads(capsys.readouterr().out)
    assert summary["changed"] == [] and sorted(summary["stored"]) == sorted(stored[k] for k in keys)
    for k in keys:
        row = _row(engine, stored[k])
        assert row["lift_params"]["max_translation_m"] == 0.06 and row["version"] == before[k]["version"] + 1, k
        assert row["lift_passed"] == before[k]["lift_passed"] and row["status"] == before[k]["status"], k
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["stored"] == []
    # without --apply the report says which were judged by other criteria
    assert main([*read, "--max-translation", "0.07", "--out", str(tmp_path / "r.jsonl")]) == 0
    lines = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [x["params_changed"] for x in lines] == [True] * 3 and not any(x["changed"] for x in lines)
    engine.dispose()


def test_relift_and_lift_on_the_batch_engine_give_the_threads_verdicts(stored, captures, capsys, tmp_path):
    """``--engine local`` (one process: the engine's own path, tasks by content hash, ``run_lift``) judges every
    stored grasp as this process's threads do, to the last bit, the grasp on a removed object included."""
    rows = {}
    for name, extra in (("threads", []), ("engine", ["--engine", "local", "--workers", "1"])):
        out = tmp_path / f"{name}.jsonl"
        assert main(["sim", "relift", "--workers", "2", "--out", str(out), "--no-progress", *extra]) == 1
        rows[name] = {r["id"]: r for r in map(json.loads, out.read_text().splitlines())}
        for r in rows[name].values():
            if r["lift"]:
                r["lift"].pop("wall_time_s")
    capsys.readouterr()
    assert rows["engine"] == rows["threads"]
    assert rows["engine"][stored["wrong"]]["changed"] and "gone_bottle" in rows["engine"][stored["gone"]]["error"]
    files = []
    for key in ("held", "opened"):
        files.append(tmp_path / f"{key}.json")
        files[-1].write_text(json.dumps(captures[key], default=str))
    assert main(["sim", "lift", *map(str, files), "--json", "--engine", "local", "--workers", "1"]) == 1
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["passed"] for x in lines] == [True, False]
    assert lines[0]["translation_m"] == rows["threads"][stored["held"]]["lift"]["translation_m"]
