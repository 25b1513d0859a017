"""A capture's lift test runs in a lift worker process, off the server that serves the streams (issue 33): the real
server on SQLite, the real recording streamed over the real WebSocket, real MuJoCo in a real spawned worker.

The capture is acknowledged once committed, its verdict ``pending``; the verdict then comes as a ``verdict``
message on the session's stream and in ``GET /api/grasps/{id}``; the inline mode (``UFG_LIFT_WORKERS=0``) gives
the same verdict for the same grasp; a worker killed with SIGKILL mid-verdict gives an ``error`` verdict, the server
stays up with the grasp stored and the next capture is judged by a fresh worker; a shutdown marks what is left."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from api_harness import recorded_frames, running_studio

from server.client import StreamConnection


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("lift_async"), env={"UFG_LIFT_WORKERS": "1"}) as s:
        yield s


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


def _verdict(stream: StreamConnection, grasp_id: int, timeout_s: float = 60.0) -> dict:
    """Read the stream until the verdict of ``grasp_id`` comes (frames' replies are skipped)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = stream.recv(deadline - time.monotonic())
        if "verdict" in msg and msg["verdict"]["grasp_id"] == grasp_id:
            return msg["verdict"]
    raise AssertionError(f"no verdict for grasp {grasp_id} within {timeout_s} s")


def _capture(studio, sid: int, wait: bool = False) -> tuple[dict, float]:
    with studio.http("annotator") as c:
        t0 = time.perf_counter()
        r = c.post(f"/api/sessions/{sid}/captures", json={}, params={"wait": "true"} if wait else None)
        assert r.status_code == 201, r.text
        return r.json(), time.perf_counter() - t0


def _get(studio, gid: int) -> dict:
    with studio.http("annotator") as c:
        r = c.get(f"/api/grasps/{gid}")
        assert r.status_code == 200, r.text
        return r.json()


def _wait_done(studio, gid: int, timeout_s: float = 60.0) -> dict:
    """``GET /api/grasps/{gid}`` until its lift state is no longer ``pending``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        g = _get(studio, gid)
        if g["lift_state"] != "pending":
            return g
        time.sleep(0.05)
    raise AssertionError(f"grasp {gid} still pending after {timeout_s} s")


def test_capture_is_acknowledged_before_its_verdict_which_comes_on_the_stream_and_in_get(studio, frames):
    runner = studio.app.state.lifts
    assert not runner.inline and len(runner.pids()) == 1 and os.getpid() not in runner.pids()
    sid = studio.new_session()
    with studio.stream(sid) as stream:
        for i, kp in enumerate(frames[:150]):
            assert "error" not in stream.round_trip(i, kp)
        grasp, _ = _capture(studio, sid)
        # acknowledged: committed (status pending, version 1), its lift verdict not in yet
        assert grasp["status"] == "pending" and grasp["version"] == 1 and grasp["source"] == "capture"
        assert grasp["lift_state"] == "pending" and grasp["lift_passed"] is None and grasp["lift_error"] == ""
        assert grasp["force_closure"] is not None and len(grasp["joint_values"]) == len(grasp["joint_names"])
        verdict = _verdict(stream, grasp["id"])
        # the stream goes on after the verdict
        assert "error" not in stream.round_trip(1000, frames[150])
    assert verdict["lift_state"] == "done" and isinstance(verdict["lift_passed"], bool)
    # the verdict completes the capture: the row's version stays (a review of version 1 stands)
    assert verdict["lift_error"] == "" and verdict["version"] == 1 and verdict["wait_ms"] > 0
    # the disturbance test is run after a passing lift test only (the real recording's grasp drops the object)
    assert (verdict["disturbance"] is None) is (not verdict["lift_passed"])
    stored = _get(studio, grasp["id"])
    assert stored["lift_state"] == "done" and stored["version"] == 1 and stored["status"] == "pending"
    assert stored["lift_passed"] is verdict["lift_passed"]
    assert stored["lift_translation_m"] == verdict["lift_translation_m"]
    assert stored["lift_rotation_deg"] == verdict["lift_rotation_deg"]
    assert stored["meta"]["lift_reason"] == verdict["lift_reason"]
    assert stored["lift_params"]["height_m"] == pytest.approx(studio.app.state.settings.lift_height_m)
    # the list views show the state too
    with studio.http("annotator") as c:
        items = c.get(f"/api/sessions/{sid}/captures").json()["items"]
    assert [(g["id"], g["lift_state"]) for g in items] == [(grasp["id"], "done")]


def test_a_review_made_before_the_verdict_stands(studio, frames):
    """A reviewer accepts the capture while its verdict is still to be written; the verdict then keeps the
    review. The verdict writer (one thread) is held busy until the accept is in, so the order does not depend on
    how fast this machine runs the lift test (a 0.13 s window once raced on a quiet CI machine)."""
    import threading

    app = studio.app
    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    release = threading.Event()
    app.state.lifts._writer.submit(release.wait, 60)  # the verdict's write queues behind this
    try:
        grasp, _ = _capture(studio, sid)
        with studio.http("reviewer") as c:
            r = c.post(f"/api/grasps/{grasp['id']}/accept", json={"version": grasp["version"], "note": "early"})
            assert r.status_code == 200, r.text
            assert r.json()["lift_state"] == "pending"  # accepted before its verdict
    finally:
        release.set()
    done = _wait_done(studio, grasp["id"])
    assert done["status"] == "accepted" and done["version"] == 2 and done["lift_state"] == "done"


def test_the_capture_reply_is_the_grasp_as_stored(studio, frames):
    """A capture's reply is built from the values it wrote, not read back (issue 33: less Python beside the
    streams): it equals ``GET /api/grasps/{id}`` key for key, bit for bit, for a session's first capture (its
    hand and object rows read) and its next (kept); a review's reply equals the GET after it too."""
    import threading

    app = studio.app
    sid = studio.new_session()
    studio.feed(sid, frames[:180])
    release = threading.Event()
    app.state.lifts._writer.submit(release.wait, 60)  # the verdicts wait: the GET shows the grasp as acknowledged
    try:
        replies = [_capture(studio, sid)[0] for _ in range(2)]
        for reply in replies:
            assert reply == _get(studio, reply["id"])
            assert reply["lift_state"] == "pending" and reply["annotator"] == "annotator"
        assert replies[0]["category"] is not None and replies[0]["id"] != replies[1]["id"]
        with studio.http("reviewer") as c:
            r = c.post(f"/api/grasps/{replies[0]['id']}/reject", json={"version": 1, "note": "slipped"})
        assert r.status_code == 200, r.text
        decided = r.json()
        assert decided == _get(studio, replies[0]["id"])
        assert decided["status"] == "rejected" and decided["version"] == 2 and decided["reviewer"] == "reviewer"
        assert [(v["decision"], v["reviewer"], v["note"]) for v in decided["reviews"]] == [
            ("reject", "reviewer", "slipped")]  # fmt: skip
    finally:
        release.set()


def test_the_disturbance_test_runs_in_the_worker_beside_the_lift_test(studio):
    """A passing grasp's verdict carries the disturbance test (``UFG_CAPTURE_DISTURBANCE``: pushes of 1x the
    object's weight from six directions), run in the lift worker from the captured state after the lift test: the
    verdict message has it, ``GET /api/grasps/{id}`` shows it in ``meta.disturbance`` (where the exports read it),
    and it is what the same function gives inline, to the bit. The state is a scripted power grasp's (the real
    recording's captures drop the object in the lift test, and a grasp that drops it is not pushed)."""
    from annotation_db.engine import session_scope
    from annotation_db.queries import add_grasp, get_user
    from server.robots import load_hand
    from server.sim.capture import record_from_state
    from server.sim.grasps import GRASP_TABLE, execute_grasp, judge, power_grasp
    from server.sim.lift_jobs import disturbance_verdict, fingerprint, judge_capture
    from server.sim.scene import build_scene
    from server.studio.core import ensure_hand, ensure_object
    from server.studio.lifts import LiftJob

    app = studio.app
    scene = build_scene(load_hand("inspire"), "bottle_small")
    run = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE["inspire"].get("bottle_small", {})))
    params, disturb = app.state.settings.lift_params(), app.state.settings.capture_disturbance_params()
    assert disturb == {"force_x_weight": 1.0}  # on by default
    quality, _ = judge(scene, run)
    record = record_from_state(scene, run.state, run.contacts, quality, None, source="capture",
                               meta={"lift_state": "pending"})  # fmt: skip
    with session_scope(app.state.engine) as s:
        ensure_hand(s, "inspire")
        ensure_object(s, "bottle_small")
        gid = add_grasp(s, record, annotator=get_user(s, "annotator")).id
    task = {"hand": "inspire", "object": "bottle_small", "table": False, "state": run.state, "params": params,
            "fingerprint": fingerprint(scene.model), "disturbance": disturb}  # fmt: skip
    job = app.state.lifts.submit(LiftJob(grasp_id=gid, session_id=None, task=task))
    assert job.done.wait(60) and job.message is not None
    verdict = job.message["verdict"]
    assert verdict["lift_state"] == "done" and verdict["lift_passed"] is True, verdict
    pushed = verdict["disturbance"]
    assert isinstance(pushed["passed"], bool) and pushed["force_x_weight"] == 1.0
    assert set(pushed["translation_m"]) == set(pushed["rotation_deg"]) == {"+x", "-x", "+y", "-y", "+z", "-z"}
    stored = _get(studio, gid)
    assert stored["lift_state"] == "done" and stored["meta"]["disturbance"]["passed"] is pushed["passed"]
    assert stored["meta"]["disturbance"]["translation_m"] == pushed["translation_m"]
    inline = judge_capture(scene, run.state, params, disturb)["disturbance"]
    assert inline == stored["meta"]["disturbance"]  # the same verdict in the worker and here
    # a grasp that drops its object in the lift test is not pushed: no disturbance verdict
    assert disturbance_verdict(scene, run.state, False, disturb) is None
    assert disturbance_verdict(scene, run.state, True, None) is None  # UFG_CAPTURE_DISTURBANCE=0


def test_inline_mode_gives_the_same_verdict_for_the_same_grasp(studio, frames):
    """The same frames through two fresh sessions give the same captured state; judged by the worker and inline
    (``UFG_LIFT_WORKERS=0``'s path), the same verdict, to the bit."""
    from server.studio.lifts import runner_from_settings

    app = studio.app
    got = {}
    for mode in ("worker", "inline"):
        sid = studio.new_session()
        studio.feed(sid, frames[:240])
        if mode == "worker":
            got[mode] = studio.capture(sid, wait=True)
        else:
            pool_runner = app.state.lifts
            settings = app.state.settings.model_copy(update={"lift_workers": 0})
            app.state.lifts = runner_from_settings(app.state.engine, app.state.sessions, settings).start()
            try:
                got[mode], _ = _capture(studio, sid)  # no wait: inline replies with the verdict
            finally:
                app.state.lifts = pool_runner
    worker, inline = got["worker"], got["inline"]
    assert worker["lift_state"] == inline["lift_state"] == "done"
    assert inline["version"] == worker["version"] == 1
    assert np.array_equal(worker["joint_values"], inline["joint_values"])  # the same captured grasp
    for key in ("lift_passed", "lift_translation_m", "lift_rotation_deg", "lift_params"):
        assert worker[key] == inline[key], key
    assert worker["meta"]["lift_reason"] == inline["meta"]["lift_reason"]


def test_a_worker_killed_mid_verdict_gives_an_error_verdict_and_the_server_goes_on(studio, frames):
    app = studio.app
    runner = app.state.lifts
    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    studio.capture(sid, wait=True)  # the worker has this scene built
    settings = app.state.settings
    # a long lift test (5 s of settling first, ~0.13 s of MuJoCo here; a longer rise and hold for a faster
    # machine), so the kill lands while it runs
    app.state.settings = settings.model_copy(update={"lift_settle_s": 5.0, "lift_duration_s": 5.0, "lift_hold_s": 5.0})
    try:
        with studio.stream(sid) as stream:
            (victim,) = runner.pids()
            grasp, _ = _capture(studio, sid)
            assert grasp["lift_state"] == "pending"
            time.sleep(0.02)
            os.kill(victim, signal.SIGKILL)
            verdict = _verdict(stream, grasp["id"])
    finally:
        app.state.settings = settings
    assert verdict["lift_state"] == "error" and verdict["lift_passed"] is None
    assert "lift worker died" in verdict["lift_error"] and "ufg sim relift --apply" in verdict["lift_error"]
    with studio.http() as c:
        assert c.get("/api/health").status_code == 200  # the server is up
    stored = _get(studio, grasp["id"])  # the grasp is stored, with the error
    assert stored["lift_state"] == "error" and stored["lift_error"] == verdict["lift_error"]
    assert stored["status"] == "pending" and len(stored["joint_values"]) == len(stored["joint_names"])
    # a fresh worker judges the next capture
    after = studio.capture(sid, wait=True)
    assert after["lift_state"] == "done" and isinstance(after["lift_passed"], bool)
    assert runner.restarts >= 1 and victim not in runner.pids()
    with studio.http() as c:
        workers = c.get("/api/health").json()["lift_workers"]
    assert workers["workers"] == 1 and workers["pending"] == 0 and workers["restarts"] == runner.restarts


def test_a_shutdown_marks_the_verdicts_still_pending(studio, frames):
    from server.studio.lifts import runner_from_settings

    app = studio.app
    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    settings = app.state.settings
    pool_runner = app.state.lifts
    long = settings.model_copy(update={"lift_settle_s": 5.0, "lift_duration_s": 5.0, "lift_hold_s": 5.0,
                                       "lift_drain_s": 0.0})
    app.state.settings = long
    app.state.lifts = runner_from_settings(app.state.engine, app.state.sessions, long).start()
    try:
        grasp, _ = _capture(studio, sid)
        assert grasp["lift_state"] == "pending"
        assert app.state.lifts.close() == 1  # no drain time: marked at once
    finally:
        app.state.settings = settings
        app.state.lifts = pool_runner
    stored = _get(studio, grasp["id"])
    assert stored["lift_state"] == "error" and "shut down" in stored["lift_error"]


def test_a_capture_left_pending_by_a_server_that_died_is_marked_at_the_next_start(studio, frames):
    """A SIGKILLed server leaves its pending verdicts pending; the next start (``LiftRunner.recover``, run by the
    lifespan before any capture) marks them error. Here: a row left as that server left it, then recover()."""
    import sqlalchemy as sa

    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp

    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    grasp = studio.capture(sid, wait=True)
    with session_scope(studio.app.state.engine) as s:  # as committed by a capture whose server then died
        meta = {**grasp["meta"], "lift_state": "pending"}
        s.execute(sa.update(Grasp).where(Grasp.id == grasp["id"]).values(
            meta=meta, lift_passed=None, lift_translation_m=None, lift_rotation_deg=None))  # fmt: skip
    assert _get(studio, grasp["id"])["lift_state"] == "pending"
    assert studio.app.state.lifts.recover() == 1
    stored = _get(studio, grasp["id"])
    assert stored["lift_state"] == "error" and "server stopped before" in stored["lift_error"]


def test_a_worker_refuses_a_scene_that_is_not_the_sessions(studio, frames):
    """The worker judges only on the live session's own scene (a hand or object imported again under its name since
    the session started would be another model): the verdict is then an error, never a verdict on the wrong scene."""
    from server.sim import lift_jobs

    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    live = studio.app.state.sessions.get(sid)
    state, _, _ = live.pipeline.snapshot()
    task = {"hand": live.hand, "object": live.object, "table": False, "state": state,
            "params": studio.app.state.settings.lift_params()}  # fmt: skip
    good = lift_jobs.judge({**task, "fingerprint": lift_jobs.fingerprint(live.pipeline.scene.model)})
    assert isinstance(good["passed"], bool)
    with pytest.raises(lift_jobs.SceneMismatchError, match="differs from the live session's"):
        lift_jobs.judge({**task, "fingerprint": "0" * 16})


def test_what_the_start_loaded_is_kept_out_of_the_gcs_full_passes(studio):
    """A full pass of the cyclic GC holds the GIL while it walks every object it tracks (~235k after a start, nearly
    all the libraries'): 180-310 ms measured at load 9, every live stream stalled meanwhile. The lifespan freezes
    them: a full pass walks only what came after."""
    import gc

    assert gc.get_freeze_count() > 50_000
