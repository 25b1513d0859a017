"""Live sessions in worker processes (issue 31): the real server on SQLite with ``UFG_SESSION_WORKERS=2``, the real
recording over the real WebSocket, real MuJoCo in two real spawned session workers.

A worker's frames are the in-process pipeline's, bit for bit (the same reply but for latency); sessions go to the
least loaded worker; a capture and its lift test read the frame's state snapshot; a worker killed with SIGKILL
loses only its in-flight frame: its sessions' streams get one ``worker_lost`` error and go on, rebuilt on the other
worker from their last snapshot, and what was stored stays; ``--workers`` / ``UFG_SESSION_WORKERS`` set it."""

from __future__ import annotations

import argparse
import json
import os
import signal
import time

import numpy as np
import pytest
from api_harness import recorded_frames, running_studio

from server.studio.sessions import FrameUpdate, build_pipeline


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    # the lift test inline, on the snapshot (no third process)
    env = {"UFG_SESSION_WORKERS": "2", "UFG_LIFT_WORKERS": "0"}
    with running_studio(tmp_path_factory.mktemp("session_workers"), env=env) as s:
        s.app.state.session_workers.start(wait=True)
        yield s


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


def _close(studio, *sids: int) -> None:
    with studio.http("annotator") as c:
        for sid in sids:
            assert c.delete(f"/api/sessions/{sid}").status_code in (200, 204)


def test_a_worker_session_gives_the_in_process_frames_bit_for_bit(studio, frames):
    pool = studio.app.state.session_workers
    assert len(pool.pids()) == 2 and os.getpid() not in pool.pids()
    assert pool._loop is not None and all(w.thread is None or not w.thread.is_alive() for w in pool._slots)
    sid = studio.new_session()
    live = studio.app.state.sessions.get(sid)
    assert pool.worker_of(sid) in pool.pids()
    ref = build_pipeline("inspire", "bottle_small")
    got: list[FrameUpdate] = []
    live.subscribe(got.append)
    studio.feed(sid, frames[:80])
    assert len(got) == 80
    for i, update in enumerate(got):
        mine = ref.process(frames[i], index=update.frame.seq)
        assert update.result.ok == mine.ok
        if not mine.ok:
            continue
        r = update.result
        assert np.array_equal(r.state.qpos, mine.state.qpos) and np.array_equal(r.u, mine.u)
        assert r.epsilon == mine.epsilon and r.force_closure == mine.force_closure
        assert [(c.finger, c.part) for c in r.contacts] == [(c.finger, c.part) for c in mine.contacts]
        sent = json.loads(update.encoded())
        here = FrameUpdate(sid, update.frame, mine, 0.0, 0).to_message()
        assert sent.pop("latency_ms") >= 0 and sent.pop("dropped") == 0
        here.pop("latency_ms"), here.pop("dropped")
        assert sent == here
    # what a capture reads: the newest accepted frame's snapshot, as the worker's force-closure check had it
    state, contacts, quality = live.pipeline.snapshot()
    last = live.last_good.result
    assert np.array_equal(state.qpos, last.state.qpos) and quality.epsilon == last.epsilon
    assert len(contacts) == len(last.contacts)
    _close(studio, sid)
    assert pool.worker_of(sid) is None


def test_sessions_go_to_the_least_loaded_worker(studio):
    pool = studio.app.state.session_workers
    a, b = studio.new_session(), studio.new_session()
    assert {pool.worker_of(a), pool.worker_of(b)} == set(pool.pids())
    _close(studio, a, b)


def test_stream_and_capture_read_the_snapshot(studio, frames):
    sid = studio.new_session()
    live = studio.app.state.sessions.get(sid)
    with studio.stream(sid) as stream:
        replies = [stream.round_trip(i, kp) for i, kp in enumerate(frames[:150])]
        assert all("error" not in m for m in replies) and replies[-1]["latency_ms"] > 0
        with studio.http("annotator") as c:
            r = c.post(f"/api/sessions/{sid}/captures", json={})
        assert r.status_code == 201, r.text
        grasp = r.json()
        assert "error" not in stream.round_trip(1000, frames[150])  # the stream goes on
    assert grasp["lift_state"] == "done" and isinstance(grasp["lift_passed"], bool)  # inline, on the snapshot
    last = replies[-1]
    assert grasp["joint_values"] == pytest.approx([last["q"][n] for n in grasp["joint_names"]], abs=1e-12)
    assert grasp["force_closure"] == last["force_closure"]
    assert live.last_good.frame.seq == 1000
    _close(studio, sid)


def test_a_killed_worker_loses_only_its_frame_in_flight(studio, frames):
    pool = studio.app.state.session_workers
    sid = studio.new_session()
    with studio.stream(sid) as stream:
        for i, kp in enumerate(frames[:120]):
            assert "error" not in stream.round_trip(i, kp)
        with studio.http("annotator") as c:
            kept = c.post(f"/api/sessions/{sid}/captures", json={}).json()
        before = stream.round_trip(200, frames[120])
        victim = pool.worker_of(sid)
        stream.send(201, frames[121])  # in flight (or just done) when the kill lands
        os.kill(victim, signal.SIGKILL)
        lost, seen = None, []
        deadline = time.monotonic() + 30
        while lost is None and time.monotonic() < deadline:
            msg = stream.recv(30)
            seen.append(msg)
            if msg.get("error", {}).get("code") == "worker_lost":
                lost = msg
        assert lost is not None, seen
        assert lost["seq"] in (201, None)
        # rebuilt on the other worker from its last snapshot: the next frames go on from there
        after = [stream.round_trip(300 + i, kp) for i, kp in enumerate(frames[122:130])]
        assert all("error" not in m for m in after), after
        assert pool.worker_of(sid) not in (None, victim) and victim not in pool.pids()
        palm_before = np.array(before["base_pose"]["pos"])
        palm_after = np.array(after[0]["base_pose"]["pos"])
        assert np.linalg.norm(palm_after - palm_before) < 0.02  # no jump back to the approach pose
    with studio.http("annotator") as c:
        assert c.get(f"/api/grasps/{kept['id']}").status_code == 200  # nothing stored is lost
        assert c.get("/api/health").status_code == 200
    assert pool.rebuilt >= 1
    deadline = time.monotonic() + 60
    while len(pool.pids()) < 2 and time.monotonic() < deadline:  # a fresh worker took the dead one's place
        time.sleep(0.1)
    assert len(pool.pids()) == 2
    _close(studio, sid)


def test_workers_flag_and_setting(monkeypatch):
    from server.cli.api import _settings
    from server.core.config import Settings
    from server.errors import UserError

    monkeypatch.setenv("UFG_SESSION_WORKERS", "3")
    assert Settings().session_workers == 3
    monkeypatch.delenv("UFG_SESSION_WORKERS")
    assert Settings().session_workers == 0  # the default: in process
    args = argparse.Namespace(workers=2, host=None, port=None, viewer_port=None, no_viewer=True)
    assert _settings(args).session_workers == 2
    args.workers = 0
    assert _settings(args).session_workers == 0
    with pytest.raises(UserError):
        _settings(argparse.Namespace(workers=-1))


def test_parts_edits_reach_the_worker_and_idle_sessions_are_closed_there(studio, frames):
    from server.objects import load_object

    pool = studio.app.state.session_workers
    sid = studio.new_session()
    studio.feed(sid, frames[:20])
    rebuilt, worker = pool.rebuilt, pool.worker_of(sid)
    assert studio.app.state.sessions.refresh_object_parts(load_object("bottle_small")) >= 1
    assert studio.feed(sid, frames[20:25]).result.ok  # the worker took the parts and goes on
    assert pool.rebuilt == rebuilt and pool.worker_of(sid) == worker  # on the same worker, not rebuilt
    live = studio.app.state.sessions.get(sid)
    assert live in studio.app.state.sessions.close_idle(0.0)  # as the idle reaper does
    assert pool.worker_of(sid) is None and all(sid not in w.sessions for w in pool._slots if w is not None)


def test_a_worker_session_started_from_a_stored_grasp_blends_as_in_process(studio, frames):
    """Fix in a live session (issue 29) with the pipeline in a worker: the restored state and the palm anchor reach
    the worker, so its first frames blend from the stored grasp exactly as an in-process pipeline does."""
    import threading
    from types import SimpleNamespace

    from server.studio.auth import CurrentUser
    from server.studio.capture import grasp_to_fix, start_from_grasp

    first = studio.new_session()
    studio.feed(first, frames[:60])
    gid = studio.capture(first)["id"]
    _close(studio, first)
    user = CurrentUser(id=0, name="reviewer", role="reviewer")
    record = grasp_to_fix(studio.app.state.engine, user, gid, "inspire", "bottle_small")

    sid = studio.new_session()
    live = studio.app.state.sessions.get(sid)
    start_from_grasp(live, record)
    ref = build_pipeline("inspire", "bottle_small")
    start_from_grasp(SimpleNamespace(lock=threading.Lock(), pipeline=ref, fixes=None), record)  # type: ignore[arg-type]
    got: list[FrameUpdate] = []
    live.subscribe(got.append)
    studio.feed(sid, frames[100:110])
    assert len(got) == 10
    for i, update in enumerate(got):
        mine = ref.process(frames[100 + i], index=update.frame.seq)
        assert update.result.ok == mine.ok
        if mine.ok:
            assert np.array_equal(update.result.state.qpos, mine.state.qpos), i
            assert np.array_equal(update.result.palm_T, mine.palm_T), i
    _close(studio, sid)


def test_health_shows_the_workers_and_the_server_slot_takes_the_first_session(studio, frames):
    """``GET /api/health`` -> ``session_workers``; with ``UFG_SESSION_WORKERS_HERE=1`` the first live session runs
    in the server process (its own frame pool) and the next ones on the least loaded worker, none moved after."""
    pool = studio.app.state.session_workers
    pool.here_limit = 1
    try:
        first, second, third = studio.new_session(), studio.new_session(), studio.new_session()
        sessions = studio.app.state.sessions
        assert pool.worker_of(first) is None and first in pool.here
        assert not getattr(sessions.get(first).pipeline, "remote", False)
        assert {pool.worker_of(second), pool.worker_of(third)} == set(pool.pids())  # one each
        assert studio.feed(first, frames[:5]).result.ok and studio.feed(second, frames[:5]).result.ok
        here, there, token = sessions.get(first), sessions.get(second), object()
        assert here.claim_stream(token) and here.alone  # its frames may run inline in the loop
        assert there.claim_stream(token) and not here.alone  # a worker session streams: not while it does
        there.release_stream(token), here.release_stream(token)
        with studio.http("annotator") as c:
            health = c.get("/api/health").json()["session_workers"]
        assert health["workers"] == 2 and health["in_server"] == 1 and health["in_server_limit"] == 1
        assert sorted(w["sessions"] for w in health["per_worker"]) == [1, 1] and health["reader"] == "event loop"
        assert all(w["ready"] for w in health["per_worker"]) and health["restarts"] >= 0
        _close(studio, first)
        assert not pool.here
        fourth = studio.new_session()  # the server's slot is free again and the least loaded: taken
        assert pool.worker_of(fourth) is None and fourth in pool.here
        _close(studio, second, third, fourth)
    finally:
        pool.here_limit = 0
