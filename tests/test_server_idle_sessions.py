"""Live sessions left behind (a tab closed without Stop) are closed by the server after UFG_SESSION_IDLE_MIN minutes
without a stream, a frame or a capture; an open stream keeps a session however long nothing moves. A real server, the
real recording, a short limit (1.8 s)."""

from __future__ import annotations

import time

import pytest
from api_harness import recorded_frames, running_studio

from server.client import StreamConnection, StudioError


def _live(studio, session_id: int) -> bool:
    return studio.app.state.sessions.find(session_id) is not None


def _wait_closed(studio, session_id: int, limit_s: float = 15.0) -> float:
    t0 = time.monotonic()
    while _live(studio, session_id):
        assert time.monotonic() - t0 < limit_s, f"session {session_id} still live after {limit_s} s"
        time.sleep(0.05)
    return time.monotonic() - t0


def test_idle_sessions_are_closed_and_an_open_stream_keeps_its_own(tmp_path, monkeypatch):
    from annotation_db.engine import session_scope
    from annotation_db.queries import list_audit

    monkeypatch.setenv("UFG_SESSION_IDLE_MIN", "0.03")  # 1.8 s
    frames = recorded_frames()
    with running_studio(tmp_path) as studio:
        assert studio.app.state.session_reaper.period_s == 0.5
        idle, kept = studio.new_session("annotator"), studio.new_session("annotator")
        studio.feed(idle, frames[:3])
        fed = time.monotonic()
        stream_url = f"{studio.ws_url}/api/sessions/{{}}/stream?token={studio.tokens['annotator']}"
        with studio.http("annotator") as c, StreamConnection(stream_url.format(kept)) as stream:
            assert "q" in stream.round_trip(0, frames[0])
            time.sleep(0.2)  # the API gives idle_s to 0.1 s: on a fast machine all of the above takes < 0.05 s
            views = {s["id"]: s for s in c.get("/api/sessions").json()["items"]}
            assert views[kept]["streaming"] and views[kept]["idle_s"] == 0.0
            assert not views[idle]["streaming"] and 0.2 <= views[idle]["idle_s"] < 1.8
            _wait_closed(studio, idle)
            assert time.monotonic() - fed >= 1.8  # not before its time
            row = c.get(f"/api/sessions/{idle}").json()
            assert row["live"] is False and row["ended_at"], row
            # nothing moved on the open stream for longer than the limit: still live
            time.sleep(2.5)
            assert _live(studio, kept) and "q" in stream.round_trip(1, frames[1])
            # the expired session cannot be streamed to any more (4404: not live)
            with pytest.raises(StudioError) as info:
                StreamConnection(stream_url.format(idle))
            assert info.value.code == "closed_4404", info.value
        # its stream closed, the other session expires in turn
        assert _wait_closed(studio, kept) >= 1.5
        with session_scope(studio.app.state.engine, readonly=True) as s:
            entries = list_audit(s, action="session.expired")
            assert sorted(int(e.target_id) for e in entries) == sorted([idle, kept])
            assert all(e.actor_id is None and e.detail["owner"] == "annotator" for e in entries)


def test_zero_means_never(tmp_path, monkeypatch):
    monkeypatch.setenv("UFG_SESSION_IDLE_MIN", "0")
    with running_studio(tmp_path) as studio:
        reaper = studio.app.state.session_reaper
        sid = studio.new_session("annotator")
        time.sleep(0.2)
        assert not reaper.running  # no thread runs
        assert reaper.check() == [] and _live(studio, sid)  # and a pass by hand closes nothing


def test_a_bad_idle_setting_is_one_line_and_exit_2(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "UFG_SESSION_IDLE_MIN": "-5", "UFG_DATA_DIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--no-viewer", "--port", "1"],
                          check=False, capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("ufg: error: bad setting UFG_SESSION_IDLE_MIN='-5'"), proc.stderr
