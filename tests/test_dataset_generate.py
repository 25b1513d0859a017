"""``ufg dataset generate`` (server/dataset): real candidates in real MuJoCo on real SQLite; the functional
criterion; stored grasps (source generated, pending, provenance); idempotent, resumable after a real kill; bad input
writes nothing."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time

import pytest
import sqlalchemy as sa

from annotation_db.engine import make_engine, session_scope
from annotation_db.migrate import upgrade
from annotation_db.models import Grasp
from server.cli import main
from server.dataset.engine import LocalEngine
from server.dataset.generate import DatasetError, generate, plan
from server.dataset.judge import build_candidate, candidate_rng, functional_verdict, run_candidate
from server.dataset.templates import TemplateError, check_hand_fingers, get_template
from server.sim.grasps import execute_grasp

ONE = LocalEngine(1)  # in this process: the scenes stay built from test to test
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture()
def db(ufg_env):
    engine = make_engine()
    upgrade(engine)
    return engine


def _generated(engine) -> list[Grasp]:
    with session_scope(engine, readonly=True) as s:
        rows = list(s.scalars(sa.select(Grasp).where(Grasp.source == "generated").order_by(Grasp.id)))
        s.expunge_all()
    return rows


def test_functional_criterion_rejects_a_grasp_whose_template_finger_is_off_its_part(ufg_env):
    """A real HNU grasp on the bundled drill: its middle, ring and little fingers hold the grip (drill_grip passes);
    the same contacts judged by a template that needs the thumb on the trigger fail, saying why."""
    from server.dataset.judge import _scene

    scene = _scene("hnu", "drill_small")
    grip = get_template("drill_grip")
    for k in range(12):
        grasp, _ = build_candidate(scene, grip, candidate_rng(0, "hnu", "drill_small", k))
        run = execute_grasp(scene, grasp)
        ok, _ = functional_verdict(grip, run.contacts)
        if ok:
            break
    assert ok, "no candidate of drill_grip put a finger of the template on the handle"
    on_trigger = {c.finger for c in run.contacts if c.part == "trigger"}
    off = dataclasses.replace(grip, part="trigger", fingers=tuple(sorted({"thumb", "index"} - on_trigger)))
    bad, why = functional_verdict(off, run.contacts)
    assert not bad and "on the trigger" in why
    avoid = dataclasses.replace(grip, avoid=("handle",))
    bad, why = functional_verdict(avoid, run.contacts)
    assert not bad and "to keep clear" in why


def test_a_candidate_is_a_pure_function_of_its_task(ufg_env):
    task = {"hand": "inspire", "object": "bottle_small", "template": "bottle_wrap", "seed": 4, "index": 1}
    a, b = run_candidate(task), run_candidate(dict(task))
    assert a["ok"] == b["ok"] and a["reason"] == b["reason"] and a["epsilon"] == b["epsilon"]
    other = run_candidate({**task, "index": 2})
    assert (other["epsilon"], other["penetration"]) != (a["epsilon"], a["penetration"])


def test_the_optional_disturbance_test_pushes_from_six_directions(ufg_env):
    base = {"hand": "inspire", "object": "bottle_small", "template": "bottle_wrap", "seed": 0}
    task = next(t for t in ({**base, "index": k} for k in range(8)) if run_candidate(t)["ok"])
    assert run_candidate(task)["disturbance"] is None  # off unless asked for
    gentle = run_candidate({**task, "judge": {"disturbance": {"force_x_weight": 0.3}}})
    assert gentle["ok"] and gentle["disturbance"]["passed"]
    assert set(gentle["disturbance"]["translation_m"]) == {"+x", "-x", "+y", "-y", "+z", "-z"}
    assert gentle["record"]["meta"]["generated"]["disturbance"]["params"]["force_x_weight"] == 0.3
    hard = run_candidate({**task, "judge": {"disturbance": {"force_x_weight": 10.0}}})
    assert not hard["ok"] and hard["reason"].startswith("disturbance:") and hard["record"] is None


def test_generate_stores_pending_generated_grasps_with_provenance_and_is_idempotent(db):
    summary = generate(db, ["inspire"], ["bottle_small"], per_object=2, seed=0, engine=ONE)
    rows = _generated(db)
    assert summary.validated == len(rows) == 2 and summary.tried >= 2
    assert all(g.status == "pending" and g.force_closure and g.lift_passed for g in rows)
    assert all(g.source_ref.startswith("gen:inspire:bottle_small:s0:k") for g in rows)
    gen = rows[0].meta["generated"]
    assert gen["template"] == "bottle_wrap" and gen["seed"] == 0 and "judge" in gen and "drawn" in gen
    assert rows[0].lift_params and rows[0].human_angles is not None
    assert not any(p == "cap" for g in rows for p in g.contact_parts)
    assert summary.by_group["bottle/inspire"]["validated"] == 2
    again = generate(db, ["inspire"], ["bottle_small"], per_object=2, seed=0, engine=ONE)
    assert again.tried == 0 and again.already == 2 and len(_generated(db)) == 2


def test_exports_take_a_source(db, tmp_path, capsys):
    import json

    generate(db, ["inspire"], ["bottle_small"], per_object=1, seed=1, engine=ONE)
    base = ["export", "--hand", "inspire", "--format", "jsonl", "--status", "pending"]
    assert main([*base, "--out", str(tmp_path / "gen"), "--source", "generated", "--no-progress"]) == 0
    manifest = json.loads((tmp_path / "gen" / "manifest.json").read_text())
    assert manifest["query"]["source"] == "generated"
    rows = [json.loads(line) for p in (tmp_path / "gen").rglob("*.jsonl") for line in p.read_text().splitlines()]
    assert len(rows) == 1
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "human"), "--source", "human", "--no-progress"]) == 2
    assert "no" in capsys.readouterr().err.lower()


def test_stats_count_sources_and_measure_diversity(db, tmp_path, capsys):
    import json

    from server.dataset.stats import log_run

    summary = generate(db, ["inspire"], ["bottle_small"], per_object=3, seed=2, engine=ONE)
    log_run(summary.to_dict(), hands=["inspire"])
    assert main(["dataset", "stats", "--json", "--plot", str(tmp_path / "stats.png")]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["grasps"] == 3 and stats["by"]["source"] == {"generated": 3}
    assert stats["by"]["category_hand"] == {"bottle/inspire": 3} and stats["by"]["status"] == {"pending": 3}
    row = stats["pass_rate_per_template"]["bottle_wrap"]
    assert row["validated"] == 3 and row["tried"] >= 3
    d = stats["diversity"]["inspire"]
    assert len(d["entropy_bits"]) == len(d["joints"]) and d["mean_entropy_bits"] > 0 and len(d["pca_std_rad"]) == 3
    assert (tmp_path / "stats.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_killed_generate_resumes_without_duplicates(db, ufg_env):
    argv = [sys.executable, "-m", "server.cli", "dataset", "generate", "--hands", "inspire", "--objects",
            "bottle_small", "--objects", "bottle_large", "--per-object", "2", "--workers", "1", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": REPO}
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not _generated(db):
        time.sleep(0.2)
    assert proc.poll() is None, f"generate ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    first = {g.source_ref for g in _generated(db)}
    assert 0 < len(first) < 4
    done = subprocess.run(argv, check=False, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-800:]
    rows = _generated(db)
    refs = [g.source_ref for g in rows]
    assert len(refs) == len(set(refs)) == 4 and first <= set(refs)
    assert {g.object_id for g in rows} and "already stored" in done.stdout


def test_bad_input_is_a_clear_error_and_writes_nothing(db, capsys):
    base = ["dataset", "generate", "--hands", "inspire", "--objects", "bottle_small", "--no-progress"]
    cases = [
        (["--per-object", "0"], "--per-object"),
        (["--per-object", str(10**9)], "--per-object"),
        (["--per-object", "2", "--hands", "nohand"], "nohand"),
        (["--per-object", "2", "--objects", "car_*"], "no object matches"),
        (["--per-object", "2", "--template", "mug_handle"], "has grasp templates"),
        (["--per-object", "2", "--engine", "spark"], "unknown engine"),
        (["--per-object", "2", "--disturbance", "0"], "force_x_weight"),
    ]
    for extra, message in cases:
        argv = base + extra
        assert main(argv) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert _generated(db) == []
    with pytest.raises(DatasetError):
        plan(["inspire"], ["bottle_small"], 0, 0)
    # a count per hand (the seed preset's 70 for Inspire, 30 for the others): every hand needs one, each checked
    assert len(plan(["inspire", "hnu"], ["bottle_small"], {"inspire": 70, "hnu": 30}, 0)) == 2
    with pytest.raises(DatasetError, match="no per-object count for hand 'hnu'"):
        plan(["inspire", "hnu"], ["bottle_small"], {"inspire": 70}, 0)
    with pytest.raises(DatasetError, match="--per-object"):
        plan(["inspire", "hnu"], ["bottle_small"], {"inspire": 70, "hnu": 0}, 0)
    needs_little = dataclasses.replace(get_template("knife_handle"), fingers=("little",))
    with pytest.raises(TemplateError, match="needs the little finger"):
        check_hand_fingers(needs_little, {"thumb", "index", "middle", "ring"}, "allegro")


def test_a_hands_tuning_is_data_next_to_the_template(monkeypatch):
    """``HAND_TUNING``: a hand's own ranges, thumb, squeeze and posture deltas replace the template's for that hand
    only (its left twin reads its right hand's); the template's human posture and criterion stay; a key the
    generator does not read is a clear error."""
    from server.dataset import templates as T

    base = get_template("bottle_wrap")
    shadow = T.for_hand(base, "shadow")
    assert shadow.tuned_for == "shadow" and T.for_hand(base, "shadow_left") == shadow
    assert shadow.thumb_up is False and shadow.hint is False and shadow.height != base.height
    assert (shadow.part, shadow.avoid, shadow.fingers, shadow.posture) == (base.part, base.avoid, base.fingers,
                                                                           base.posture)  # fmt: skip
    assert T.for_hand(base, "inspire") is base and base.tuned_for is None
    monkeypatch.setitem(T.HAND_TUNING, "mug_handle", {"hnu": {"squeeze": 0.9, "posture": {"index_mcp_flex": 0.1},
                                                              "open": {"index_pip_flex": 0.2}}})  # fmt: skip
    mug = get_template("mug_handle")
    tuned = T.for_hand(mug, "hnu")
    assert tuned.squeeze == 0.9 and tuned.posture["index_mcp_flex"] == pytest.approx(mug.posture["index_mcp_flex"] + 0.1)
    assert tuned.open_posture == {**T.HUMAN_OPEN, "index_pip_flex": 0.2}
    assert tuned.to_dict()["tuned_for"] == "hnu" and tuned.to_dict()["squeeze"] == 0.9
    # an entry for some objects only (``<hand>@<glob>``), on top of the hand's own
    monkeypatch.setitem(T.HAND_TUNING, "mug_handle", {"hnu": {"squeeze": 0.9},
                                                      "hnu@ycb_*": {"height": (0.4, 0.5)}})  # fmt: skip
    assert T.for_hand(mug, "hnu", "ycb_025_mug").height == (0.4, 0.5) == T.for_hand(mug, "hnu_left", "ycb_9").height
    assert T.for_hand(mug, "hnu", "ycb_025_mug").squeeze == 0.9
    assert T.for_hand(mug, "hnu", "mug_s0000").height == mug.height == T.for_hand(mug, "inspire", "ycb_025_mug").height
    monkeypatch.setitem(T.HAND_TUNING, "mug_handle", {"hnu": {"grip_strength": 2}})
    with pytest.raises(TemplateError) as err:
        T.for_hand(mug, "hnu")
    assert err.value.code == "bad_tuning" and "grip_strength" in str(err.value)
