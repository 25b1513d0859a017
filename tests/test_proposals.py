"""Model proposals on a real studio (uvicorn, SQLite): a tiny CVAE trained on scripted grasps judged in MuJoCo (the
tiny preset, a few real torch steps), activated by an admin, proposing judged grasps on a bundled object that are
stored as pending ``source = model`` grasps with their provenance and reviewed like any grasp; every bad request is
a clear 4xx/503 with nothing stored."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import sqlalchemy as sa
from api_harness import running_studio
from conftest import REPO_ROOT

from server.cli import main

TRAIN_OBJECTS = ["mug_small", "mug_large", "bottle_small"]


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("proposals")) as s:
        yield s


@pytest.fixture(scope="module")
def trained(studio, tmp_path_factory):
    """Scripted inspire grasps stored in the studio's own database and exported (``ufg learn seed``), a tiny model
    trained on them (``ufg learn train``), not yet active."""
    from server.cli.learn import seed_export

    export = tmp_path_factory.mktemp("export") / "inspire"
    summary = seed_export("inspire", export, TRAIN_OBJECTS, [0.0, 180.0], progress=False)
    assert summary["exported"] >= 2, summary
    args = ["learn", "train", "--data", str(export), "--preset", "tiny", "--out", "tiny_p", "--max-steps", "4"]
    assert main([*args, "--no-progress"]) == 0
    return {"export": export, "summary": summary}


@pytest.fixture(scope="module")
def active(studio, trained):
    with studio.http("admin") as c:
        r = c.post("/api/models/tiny_p/activate")
        assert r.status_code == 200, r.text
    return "tiny_p"


def _grasps(studio) -> int:
    from annotation_db.engine import session_scope

    with session_scope(studio.app.state.engine, readonly=True) as s:
        return int(s.scalar(sa.text("SELECT count(*) FROM grasps")))


def _refused(studio, body: dict, status: int, code: str, who: str = "annotator") -> str:
    before = _grasps(studio)
    with studio.http(who) as c:
        r = c.post("/api/proposals", json=body)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code, err
    assert _grasps(studio) == before, "a refused proposal stored grasps"
    return err["message"]


def test_without_any_model_a_proposal_is_409_no_model(studio):
    msg = _refused(studio, {"hand": "inspire", "object": "mug_small", "n": 2}, 409, "no_model")
    assert "ufg learn train" in msg
    with studio.http("annotator") as c:
        assert c.get("/api/models").json() == {"active": None, "torch": True, "items": []}


def test_an_admin_activates_a_trained_model_and_the_list_shows_metrics_and_data(studio, trained, capsys):
    msg = _refused(studio, {"hand": "inspire", "object": "mug_small", "n": 2}, 409, "no_active_model")
    assert "tiny_p" in msg and "activate" in msg
    for who in ("annotator", "reviewer"):
        with studio.http(who) as c:
            assert c.post("/api/models/tiny_p/activate").status_code == 403
    with studio.http("admin") as c:
        r = c.post("/api/models/nope/activate")
        assert r.status_code == 404 and "tiny_p" in r.json()["error"]["message"]
        r = c.post("/api/models/tiny_p/activate")
        assert r.status_code == 200, r.text
        assert r.json()["active"] is True
    with studio.http("annotator") as c:
        listing = c.get("/api/models").json()
        one = c.get("/api/models/tiny_p").json()
    assert listing["active"] == "tiny_p"
    [m] = listing["items"]
    assert m["name"] == "tiny_p" and m["active"] and m["hands"] == ["inspire"] and m["steps"] == 4
    assert m["metrics"]["loss"] > 0 and m["preset"] == "tiny"
    manifest = (trained["export"] / "manifest.json").read_bytes()
    [d] = m["data"]
    assert d["manifest_sha256"] == __import__("hashlib").sha256(manifest).hexdigest()
    assert d["train_grasps"] + d["test_grasps"] == trained["summary"]["exported"]
    assert one["weights_sha256"] == m["weights_sha256"] and one["hands"]["inspire"]["joint_names"]
    from annotation_db.engine import session_scope
    from annotation_db.models import AuditEntry

    with session_scope(studio.app.state.engine, readonly=True) as s:
        entry = s.scalars(sa.select(AuditEntry).where(AuditEntry.action == "model.activate")).all()[-1]
        assert entry.target_id == "tiny_p" and entry.detail["by"] == "admin"
    # the CLI sees and sets the same thing
    assert main(["learn", "list"]) == 0
    assert "* tiny_p" in capsys.readouterr().out
    assert main(["learn", "activate", "tiny_p", "--by", "cli"]) == 0
    assert main(["learn", "activate", "nope"]) == 2


def test_proposals_are_judged_ranked_and_stored_pending_with_their_provenance(studio, active):
    before = _grasps(studio)
    with studio.http("annotator") as c:
        r = c.post("/api/proposals", json={"hand": "inspire", "object": "mug_small", "n": 3, "seed": 7})
        assert r.status_code == 201, r.text
        reply = r.json()
        assert _grasps(studio) == before + 3
        assert reply["model"] == "tiny_p" and reply["seed"] == 7 and reply["n"] == 3
        items = reply["items"]
        assert [i["rank"] for i in items] == [0, 1, 2] and sorted(i["index"] for i in items) == [0, 1, 2]
        keys = [(not i["lift_passed"], not i["force_closure"], -i["epsilon"]) for i in items]
        assert keys == sorted(keys), "held first, then force closure, then epsilon"
        assert reply["held"] == sum(i["lift_passed"] for i in items)
        for item in items:
            g = c.get(f"/api/grasps/{item['grasp_id']}").json()
            assert g["status"] == "pending" and g["source"] == "model" and g["annotator"] == "annotator"
            assert g["hand"] == "inspire" and g["object_name"] == "mug_small" and g["version"] == 1
            p = g["meta"]["proposal"]
            assert p["model"] == "tiny_p" and p["seed"] == 7 and p["n"] == 3 and p["index"] == item["index"]
            assert p["weights_sha256"] == reply["weights_sha256"] and p["rank"] == item["rank"]
            assert len(p["latent"]) == 4 and p["latent"] == item["latent"]
            assert g["source_ref"].startswith("model:tiny_p:") and g["source_ref"].endswith(f":i{item['index']}")
            assert g["lift_passed"] == item["lift_passed"] and g["force_closure"] == item["force_closure"]
            assert g["lift_params"]["height_m"] == pytest.approx(0.10)
            assert g["joint_values"] == pytest.approx(item["joint_values"])
        # the same model, seed and count are the same grasps: refused, not stored twice
        again = c.post("/api/proposals", json={"hand": "inspire", "object": "mug_small", "n": 3, "seed": 7})
        assert again.status_code == 409 and again.json()["error"]["code"] == "already_proposed"
        listed = c.get("/api/grasps", params={"status": "pending", "hand": "inspire"}).json()
        assert {i["grasp_id"] for i in items} <= {g["id"] for g in listed["items"]}
    assert _grasps(studio) == before + 3


def test_a_background_proposal_run_is_polled_for_its_progress(studio, active):
    import time

    before = _grasps(studio)
    with studio.http("annotator") as c:
        body = {"hand": "inspire", "object": "mug_small", "n": 3, "seed": 11, "background": True}
        r = c.post("/api/proposals", json=body)
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["status"] in ("running", "done") and job["n"] == 3
        deadline = time.monotonic() + 60
        seen = list(job["items"])  # each judged proposal listed as soon as it is judged, before the ranked reply
        while job["status"] == "running" and time.monotonic() < deadline:
            time.sleep(0.02)
            job = c.get(f"/api/proposals/jobs/{job['id']}", params={"since": len(seen)}).json()
            assert 0 <= job["judged"] <= 3 and job["since"] == len(seen)
            if job["status"] == "running":
                assert job["reply"] is None and len(seen) + len(job["items"]) <= 3
            seen += job["items"]
        assert job["status"] == "done" and job["judged"] == 3, job
        assert job["reply"]["seed"] == 11 and len(job["reply"]["items"]) == 3
        assert sorted(i["index"] for i in seen) == [0, 1, 2] and all("grasp_id" not in i for i in seen)
        ranked = {i["index"]: i for i in job["reply"]["items"]}
        for i in seen:  # what was shown while judging is what was stored, only ranked
            assert {k: v for k, v in ranked[i["index"]].items() if k not in ("rank", "grasp_id")} == i
        whole = c.get(f"/api/proposals/jobs/{job['id']}").json()
        assert [i["index"] for i in whole["items"]] == [i["index"] for i in seen]
        assert _grasps(studio) == before + 3
        # its errors are answered at once, nothing started: the same seed again, an unknown object
        again = c.post("/api/proposals", json=body)
        assert again.status_code == 409 and again.json()["error"]["code"] == "already_proposed"
        bad = c.post("/api/proposals", json={**body, "object": "nope"})
        assert bad.status_code == 404
    with studio.http("annotator2") as c:  # not theirs
        assert c.get(f"/api/proposals/jobs/{job['id']}").status_code == 404
    with studio.http("admin") as c:
        assert c.get(f"/api/proposals/jobs/{job['id']}").json()["status"] == "done"
    assert _grasps(studio) == before + 3


def _progress_messages(stream, until: str = "done", timeout_s: float = 60.0) -> list[dict]:
    """The ``proposals`` messages on ``stream`` up to the first with ``status`` ``until`` (or ``failed``)."""
    import time

    got, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = stream.recv(timeout=max(0.1, deadline - time.monotonic()))
        if "proposals" in msg:
            got.append(msg["proposals"])
            if msg["proposals"]["status"] in (until, "failed"):
                return got
    raise AssertionError(f"no {until!r} proposals message within {timeout_s} s: {got}")


def test_a_live_sessions_stream_gets_its_proposals_progress_and_only_its_owner_asks(studio, active):
    """``session``: the annotator's own live session's stream gets one ``proposals`` message per judged proposal,
    then one once they are stored (background job or plain request); another's session, an admin's ask for it or a
    session that is not live are refused before any work, nothing stored."""
    from server.client import StudioClient

    sid = studio.new_session("annotator", obj="mug_small")
    before = _grasps(studio)
    with StudioClient(studio.url, studio.tokens["annotator"]) as me, me.stream(sid) as stream:
        assert stream.hello["session"] == sid
        with studio.http("annotator") as c:
            body = {"hand": "inspire", "object": "mug_small", "n": 3, "seed": 31, "session": sid}
            r = c.post("/api/proposals", json={**body, "background": True})
            assert r.status_code == 202, r.text
            job = r.json()["id"]
            got = _progress_messages(stream)
            reply = c.get(f"/api/proposals/jobs/{job}").json()["reply"]
            assert [m["judged"] for m in got] == [1, 2, 3, 3] and {m["of"] for m in got} == {3}
            assert {m["job"] for m in got} == {job} and [m["status"] for m in got] == ["judging"] * 3 + ["done"]
            assert [m["stored"] for m in got] == [0, 0, 0, 3] and got[-1]["held"] == reply["held"]
            r = c.post("/api/proposals", json={**body, "seed": 32, "n": 2})  # answered in its request: no job
            assert r.status_code == 201, r.text
            got = _progress_messages(stream)
            assert [(m["job"], m["status"], m["judged"], m["stored"]) for m in got] == [
                (None, "judging", 1, 0), (None, "judging", 2, 0), (None, "done", 2, 2)]
            assert got[-1]["held"] == r.json()["held"]
        assert _grasps(studio) == before + 5
        # not yours: refused before any work, nothing sent on the owner's stream, nothing stored
        refused = {"hand": "inspire", "object": "mug_small", "n": 2, "session": sid}
        for who in ("annotator2", "admin"):
            with studio.http(who) as c:
                r = c.post("/api/proposals", json=refused)
                assert r.status_code == 403 and "not yours" in r.json()["error"]["message"], r.text
        with studio.http("annotator") as c:
            r = c.post("/api/proposals", json={**refused, "session": 10**6, "background": True})
            assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", r.text
        assert _grasps(studio) == before + 5
        assert stream.poll(0.3) is None, "a refused request sent a progress message"
    with studio.http("annotator") as c:
        assert c.delete(f"/api/sessions/{sid}").status_code == 200


def test_a_failed_run_reports_failed_on_the_stream_and_in_its_job():
    """:class:`ProposalJobs` with a run that fails: the job says so and the stream's last message is ``failed``
    with the error's code (in the background and answered in the request)."""
    import time

    from server.errors import ConflictError
    from server.studio.auth import CurrentUser
    from server.studio.proposal_jobs import ProposalJobs, StreamProgress

    def run(progress, _on_item):
        progress(1, 2)
        raise ConflictError("changed", code="model_changed")

    sent: list[dict] = []
    jobs = ProposalJobs(lambda _exc: 409)
    job = jobs.start(1, 2, run, StreamProgress(sent.append, 2))
    owner = CurrentUser(id=1, name="a", role="annotator")
    deadline = time.monotonic() + 10
    while jobs.get(job["id"], owner)["status"] == "running" and time.monotonic() < deadline:
        time.sleep(0.01)
    view = jobs.get(job["id"], owner)
    assert view["status"] == "failed" and view["error"] == {"code": "model_changed", "message": "changed",
                                                             "status": 409}  # fmt: skip
    assert [m["proposals"] for m in sent] == [
        {"job": job["id"], "status": "judging", "judged": 1, "of": 2, "stored": 0, "held": None},
        {"job": job["id"], "status": "failed", "judged": 1, "of": 2, "stored": 0, "held": None,
         "error": "model_changed"},
    ]  # fmt: skip
    sent.clear()
    with pytest.raises(ConflictError):
        jobs.run_now(run, StreamProgress(sent.append, 2))
    assert [(m["proposals"]["job"], m["proposals"]["status"]) for m in sent] == [(None, "judging"), (None, "failed")]


def _inline_items(seed: int, n: int) -> dict[int, dict]:
    """The same proposals judged in this process (``UFG_LIFT_WORKERS=0``'s path), by their index."""
    from server.core.config import get_settings
    from server.studio.proposals import _judge, resolve_model

    items, _, _, _ = _judge(resolve_model(None), "inspire", "mug_small", n, seed, "x:", get_settings().lift_params())
    return {i["index"]: i for i in items}


VERDICT_KEYS = ("force_closure", "epsilon", "penetration_m", "lift_passed", "lift_translation_m", "lift_rotation_deg",
                "contacts", "fingers", "parts", "base_pos", "base_quat_wxyz", "joint_values", "rank", "latent",
                "proposed")  # fmt: skip


def test_proposals_are_judged_in_the_lift_worker_with_the_inline_verdicts(studio, active):
    lifts = studio.app.state.lifts
    assert not lifts.inline and lifts.pids(), "the studio runs a lift worker (UFG_LIFT_WORKERS default 1)"
    judged, sampled = lifts.proposals_judged, lifts.proposals_sampled
    with studio.http("annotator") as c:
        r = c.post("/api/proposals", json={"hand": "inspire", "object": "mug_small", "n": 4, "seed": 23})
        assert r.status_code == 201, r.text
    assert lifts.proposals_judged == judged + 4, "the 4 proposals were judged in the worker, not in the server"
    assert lifts.proposals_sampled == sampled + 1, "sampled (torch) and planned in the worker too, in one call"
    worker = {i["index"]: i for i in r.json()["items"]}
    inline = _inline_items(23, 4)
    assert set(worker) == set(inline) == {0, 1, 2, 3}
    for i in range(4):
        assert {k: worker[i][k] for k in VERDICT_KEYS} == {k: inline[i][k] for k in VERDICT_KEYS}, i


def test_a_lift_runner_judges_a_planned_proposal_as_inline(studio, active):
    """One proposal planned here, judged by a fresh worker pool and by ``execute_and_judge`` in this process: the
    same verdict and record, bit for bit; a scene that is not the worker's is a 409, not a wrong verdict."""
    import os

    import numpy as np

    from server.core.config import get_settings
    from server.errors import ConflictError
    from server.learn.sample import grasp_scene, plan_grasp, sample_grasps
    from server.sim.verdict import execute_and_judge
    from server.studio.lifts import LiftRunner
    from server.studio.proposals import _loaded, proposal_tasks, resolve_model

    loaded, cache = _loaded(resolve_model(None))
    prop = sample_grasps(loaded, "inspire", "mug_small", 2, 5, cache)
    scene = grasp_scene("inspire", "mug_small", cache)
    grasps = [plan_grasp(scene, cache[("hand", "inspire")], prop.pos[i], prop.R[i], prop.theta[i]) for i in (0, 1)]
    params = get_settings().lift_params()
    env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
    runner = LiftRunner(None, None, workers=1, env=env).start()
    try:
        seen = []
        out = runner.judge_proposals(proposal_tasks("inspire", "mug_small", scene, grasps, params),
                                     progress=lambda done, n: seen.append((done, n)))  # fmt: skip
        assert seen == [(1, 2), (2, 2)]
        for g, v in zip(grasps, out, strict=True):
            here = execute_and_judge(scene, g, params)
            assert v.to_dict() == here.to_dict()
            assert np.array_equal(v.record.joint_values, here.record.joint_values)
            assert np.array_equal(v.record.base_pos, here.record.base_pos)
        bad = proposal_tasks("inspire", "mug_small", scene, grasps[:1], params, fingerprint="0" * 16)
        with pytest.raises(ConflictError) as err:
            runner.judge_proposals(bad)
        assert err.value.code == "scene_changed"
        assert runner.proposals_judged == 2
    finally:
        runner.close()


def test_a_lift_worker_killed_while_judging_proposals_is_a_503_and_the_next_run_judges(studio, active):
    import os
    import signal
    import threading

    from server.core.config import get_settings
    from server.errors import UnavailableError
    from server.learn.sample import grasp_scene, plan_grasp, sample_grasps
    from server.studio.lifts import LiftRunner
    from server.studio.proposals import _loaded, proposal_tasks, resolve_model

    loaded, cache = _loaded(resolve_model(None))
    prop = sample_grasps(loaded, "inspire", "mug_small", 12, 9, cache)
    scene = grasp_scene("inspire", "mug_small", cache)
    grasps = [plan_grasp(scene, cache[("hand", "inspire")], prop.pos[i], prop.R[i], prop.theta[i]) for i in range(12)]
    tasks = proposal_tasks("inspire", "mug_small", scene, grasps, get_settings().lift_params())
    env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
    runner = LiftRunner(None, None, workers=1, env=env).start()
    try:
        (pid,) = runner.pids()
        started = threading.Event()
        threading.Thread(target=lambda: (started.wait(30), os.kill(pid, signal.SIGKILL))).start()
        with pytest.raises(UnavailableError) as err:
            runner.judge_proposals(tasks, progress=lambda done, n: started.set())
        assert err.value.code == "lift_worker" and "ask again" in str(err.value)
        assert runner.restarts == 1
        assert len(runner.judge_proposals(tasks[:2])) == 2 and runner.pids() != [pid]
    finally:
        runner.close()


def test_a_reviewer_accepts_a_proposal_and_an_annotator_cannot(studio, active):
    with studio.http("annotator") as c:
        reply = c.post("/api/proposals", json={"hand": "inspire", "object": "bottle_small", "n": 2}).json()
        gid = reply["items"][0]["grasp_id"]
        assert 0 <= reply["seed"] < 2**31  # drawn fresh
        r = c.post(f"/api/grasps/{gid}/accept", json={"version": 1, "note": "mine"})
        assert r.status_code == 403
    with studio.http("annotator2") as c:
        assert c.get(f"/api/grasps/{gid}").status_code == 403  # another annotator's proposal
    with studio.http("reviewer") as c:
        r = c.post(f"/api/grasps/{gid}/accept", json={"version": 1, "note": "good proposal"})
        assert r.status_code == 200, r.text
        g = r.json()
        assert g["status"] == "accepted" and g["reviewer"] == "reviewer" and g["source"] == "model"
        other = reply["items"][1]["grasp_id"]
        assert c.post(f"/api/grasps/{other}/reject", json={"version": 1, "note": "no"}).json()["status"] == "rejected"
        by_source = c.get("/api/grasps/stats").json()["by_source"]  # the dashboard's acceptance rate per source
    assert by_source["model"]["accepted"] >= 1 and by_source["model"]["rejected"] >= 1
    assert by_source["generated"]["accepted"] >= 2 and "human" not in by_source  # the scripted grasps
    with studio.http("reviewer") as c:
        by_model = c.get("/api/grasps/stats").json()["by_model"]
    assert list(by_model) == ["tiny_p"]
    m = by_model["tiny_p"]
    assert m["accepted"] >= 1 and m["rejected"] >= 1 and m["accepted"] + m["rejected"] + m["pending"] >= 5
    assert 0 <= m["median_decision_s"] < 120
    with studio.http("annotator2") as c:  # an annotator counts their own proposals only
        assert c.get("/api/grasps/stats").json()["by_model"] == {}


def test_a_proposal_fixed_in_a_live_session_links_the_capture_to_it(studio, active):
    import numpy as np
    from api_harness import recorded_frames

    with studio.http("annotator") as c:
        pid = c.post("/api/proposals", json={"hand": "inspire", "object": "mug_small", "n": 1}).json()["items"][0][
            "grasp_id"
        ]
        proposal = c.get(f"/api/grasps/{pid}").json()
        sessions = len(studio.app.state.sessions.list())
        r = c.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small", "fix": pid})
        assert r.status_code == 409 and r.json()["error"]["code"] == "fix_mismatch"
        r = c.post("/api/sessions", json={"hand": "inspire", "object": "mug_small", "fix": 10**9})
        assert r.status_code == 404
        assert len(studio.app.state.sessions.list()) == sessions  # nothing started
        r = c.post("/api/sessions", json={"hand": "inspire", "object": "mug_small", "fix": pid})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["fixes"] == pid
    with studio.http("annotator2") as c:  # not theirs to correct, nor to see
        assert c.post("/api/sessions", json={"hand": "inspire", "object": "mug_small", "fix": pid}).status_code == 403
        assert c.get(f"/api/sessions/{sid}").status_code in (403, 404)
        assert c.get(f"/api/sessions/{sid}/captures").status_code in (403, 404)
        assert sid not in [x["id"] for x in c.get("/api/sessions").json()["items"]]
    live = studio.app.state.sessions.get(sid)
    # the session starts at the proposal's joints, its palm where the proposal put it relative to the object
    state = live.pipeline.session.state()
    assert np.allclose(state.joint_values, proposal["joint_values"], atol=1e-9)
    from server.sim.capture import record_palm_world

    R, T = record_palm_world(live.pipeline.scene, {**proposal, "meta": {}})
    Rs = np.zeros(9)
    __import__("mujoco").mju_quat2Mat(Rs, state.base_pose[1])
    assert np.allclose(state.base_pose[0], T, atol=2e-3) and np.allclose(Rs.reshape(3, 3), R, atol=1e-3)
    # the annotator's own hand takes over; the capture names the proposal it corrects
    studio.feed(sid, recorded_frames()[:40])
    grasp = studio.capture(sid)
    assert grasp["source"] == "capture" and grasp["session_id"] == sid and grasp["meta"]["fixes"] == pid
    with studio.http("annotator") as c:
        assert c.delete(f"/api/sessions/{sid}").status_code == 200


def test_train_from_studio_learns_from_the_accepted_grasps_of_the_chosen_sources(studio, active, tmp_path, capsys):
    with studio.http("annotator") as c:
        gid = c.post("/api/proposals", json={"hand": "inspire", "object": "mug_large", "n": 1}).json()["items"][0][
            "grasp_id"
        ]
    with studio.http("reviewer") as c:
        assert c.post(f"/api/grasps/{gid}/accept", json={"version": 1}).status_code == 200
    from annotation_db.engine import session_scope

    with session_scope(studio.app.state.engine, readonly=True) as s:
        by_source = dict(
            s.execute(sa.text("SELECT source, count(*) FROM grasps WHERE status = 'accepted' GROUP BY source")).all()
        )
    assert by_source.get("model", 0) >= 1 and by_source.get("scripted", 0) >= 2 and "capture" not in by_source
    args = ["learn", "train", "--from-studio", "--hands", "inspire", "--preset", "tiny", "--max-steps", "2"]
    assert main([*args, "--sources", "generated", "model", "--out", "tiny_loop", "--no-progress", "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    [d] = info["data"]
    assert d["source"].endswith("models/tiny_loop/data/inspire")
    assert d["train_grasps"] + d["test_grasps"] == by_source["model"] + by_source["scripted"]
    manifest = json.loads((__import__("pathlib").Path(d["source"]) / "manifest.json").read_text())
    assert manifest["query"]["source"] == "generated,model" and manifest["query"]["statuses"] == ["accepted"]
    # the new model judged beside the active one on one of its unseen objects
    test_obj = min(o for o, split in d["splits"].items() if split == "test")
    ev = ["learn", "eval", "--model", "tiny_loop", "--compare", "@active", "--seeds", "41", "-n", "1"]
    out = tmp_path / "eval"
    assert main([*ev, "--objects", test_obj, "--out", str(out), "--no-progress", "--json"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert {r["method"] for r in report["rows"]} >= {"tiny_loop", "tiny_p"}
    capsys.readouterr()
    # resuming trains on the same export; nothing human to learn from is a clear error
    assert main([*args[:-1], "3", "--sources", "generated", "model", "--out", "tiny_loop", "--no-progress"]) == 0
    assert main([*args, "--sources", "human", "--out", "tiny_human", "--no-progress"]) == 2
    assert "no accepted grasps from human" in capsys.readouterr().err
    with studio.http("annotator") as c:
        names = [m["name"] for m in c.get("/api/models").json()["items"]]
    assert "tiny_loop" in names and "tiny_human" not in names


def test_bad_proposals_are_clear_errors_with_nothing_stored(studio, active):
    base = {"hand": "inspire", "object": "mug_small"}
    for n in (0, 10**6, -1):
        msg = _refused(studio, {**base, "n": n}, 422, "validation")
        assert "1..64" in msg
    assert "hand" in _refused(studio, {**base, "hand": "no_such_hand", "n": 2}, 404, "not_found")
    assert "object" in _refused(studio, {**base, "object": "no_such_object", "n": 2}, 404, "not_found")
    assert "tiny_p" in _refused(studio, {**base, "n": 2, "model": "no_such_model"}, 404, "not_found")
    msg = _refused(studio, {**base, "hand": "shadow", "n": 2}, 409, "model_hand")
    assert "trained for inspire" in msg
    _refused(studio, {**base, "n": 2, "seed": -1}, 422, "validation")
    _refused(studio, {**base, "n": 2, "extra": 1}, 422, "validation")
    with studio.http() as c:
        assert c.post("/api/proposals", json={**base, "n": 2}).status_code == 401


def test_a_model_activated_or_retrained_while_proposing_is_409_model_changed(studio, active, trained):
    """A real second model activated, and a real retraining of the named model, while the proposals are judged
    (from the first judged proposal's callback, between the sampling and the storing): 409 ``model_changed``,
    nothing stored; a lift worker asked to sample weights that are not the stored ones refuses as well."""
    from server.core.config import get_settings
    from server.errors import ConflictError
    from server.learn.store import activate_model, read_info
    from server.studio.proposals import propose

    train = ["learn", "train", "--data", str(trained["export"]), "--preset", "tiny", "--out", "tiny_q",
             "--no-progress"]  # fmt: skip
    assert main([*train, "--max-steps", "2"]) == 0
    engine, lifts, lift = studio.app.state.engine, studio.app.state.lifts, get_settings().lift_params()
    before = _grasps(studio)

    def once(fn):
        done: list[int] = []
        return lambda _item, _verdict: done or (done.append(1), fn())

    try:
        with pytest.raises(ConflictError) as err:  # the active model asked for; an admin activates another
            propose(engine, "inspire", "mug_small", 2, seed=41, lift_params=lift, lifts=lifts,
                    on_item=once(lambda: activate_model("tiny_q", by="test")))  # fmt: skip
        assert err.value.code == "model_changed" and "tiny_q" in str(err.value) and "activated" in str(err.value)
    finally:
        activate_model("tiny_p", by="test")
    old_sha = read_info("tiny_q")["weights_sha256"]
    with pytest.raises(ConflictError) as err:  # the model named, retrained under its name meanwhile
        propose(engine, "inspire", "mug_small", 2, model="tiny_q", seed=42, lift_params=lift, lifts=lifts,
                on_item=once(lambda: main([*train, "--max-steps", "4"])))  # fmt: skip
    assert err.value.code == "model_changed" and "retrained" in str(err.value)
    assert read_info("tiny_q")["weights_sha256"] != old_sha
    assert _grasps(studio) == before, "a run whose model changed stored grasps"
    with pytest.raises(ConflictError) as err:  # a worker loading weights that are not the ones asked for refuses
        lifts.sample_proposals({"model": "tiny_q", "weights_sha256": "0" * 64, "hand": "inspire",
                                "object": "mug_small", "n": 1, "seed": 0})  # fmt: skip
    assert err.value.code == "model_changed"
    # asked again, it proposes from the weights stored now
    reply = propose(engine, "inspire", "mug_small", 2, model="tiny_q", seed=42, lift_params=lift, lifts=lifts)
    assert reply["weights_sha256"] == read_info("tiny_q")["weights_sha256"] and _grasps(studio) == before + 2


@pytest.mark.postgres
def test_proposals_are_stored_the_same_on_postgresql(studio, active):
    """The same proposal work against a PostgreSQL database (hand and object registered there, grasps written in
    one transaction, the repeat refused)."""
    from pg import pg_server

    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade
    from annotation_db.models import Grasp
    from server.errors import ConflictError
    from server.studio.proposals import propose

    engine = make_engine(pg_server().create_database())
    try:
        upgrade(engine)
        reply = propose(engine, "inspire", "mug_small", 2, seed=3)
        assert reply["model"] == "tiny_p" and len(reply["items"]) == 2
        with session_scope(engine, readonly=True) as s:
            rows = s.scalars(sa.select(Grasp).order_by(Grasp.id)).all()
            assert [g.source for g in rows] == ["model", "model"] and {g.status for g in rows} == {"pending"}
            assert sorted(g.meta["proposal"]["index"] for g in rows) == [0, 1]
            assert {g.id for g in rows} == {i["grasp_id"] for i in reply["items"]}
        with pytest.raises(ConflictError) as e:
            propose(engine, "inspire", "mug_small", 2, seed=3)
        assert e.value.code == "already_proposed"
    finally:
        engine.dispose()


def test_without_torch_a_proposal_is_503_and_the_models_still_list(tmp_path):
    """A server where torch cannot be imported (an import hook refuses it, as an install without the learn extra
    would): proposals answer 503 ``torch_missing``, nothing stored; listing models needs no torch."""
    code = f"""
import importlib.abc, json, os, sys
class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, NoTorch())
os.environ["UFG_DATA_DIR"] = {str(tmp_path)!r}
os.environ["UFG_VIEWER"] = "0"
os.environ.pop("UFG_DATABASE_URL", None)
from fastapi.testclient import TestClient
from server.api import create_app
app = create_app(viewer=False)
with TestClient(app) as c:
    h = {{"Authorization": "Bearer " + app.state.admin_token}}
    r = c.post("/api/proposals", json={{"hand": "inspire", "object": "mug_small", "n": 2}}, headers=h)
    m = c.get("/api/models", headers=h)
    torch_listed = m.json()["torch"]
    n = c.get("/api/grasps/stats", headers=h).json()["total"]
print(json.dumps({{"status": r.status_code, "body": r.json(), "models": m.status_code, "grasps": n, "listed": torch_listed,
                  "torch": "torch" in sys.modules}}))
"""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["status"] == 503 and res["body"]["error"]["code"] == "torch_missing", res
    assert "pip install" in res["body"]["error"]["message"]
    assert res["models"] == 200 and res["grasps"] == 0 and res["torch"] is False and res["listed"] is False
