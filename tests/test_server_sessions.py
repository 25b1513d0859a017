"""The live session registry without a server: one worker per session, newest frame wins, subscribers, hooks,
limits, and a worker that survives a failing frame (real pipeline on the real recording)."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from api_harness import recorded_frames

from server.errors import ConflictError, NotFoundError
from server.objects import load_object
from server.studio.sessions import KeypointFrame, SessionClosedError, SessionRegistry


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


def _wait_for(updates: list, n: int, event: threading.Event) -> None:
    assert event.wait(30), f"only {len(updates)} updates arrived"


def test_registry_lifecycle_hooks_and_limits(frames):
    reg = SessionRegistry(max_sessions=1)
    created, closed = [], []
    reg.on_create(created.append)
    reg.on_close(closed.append)
    reg.on_create(lambda live: 1 / 0)  # a failing watcher does not fail the session
    live = reg.create(7, 1, "ann", "inspire", "bottle_small")
    assert created == [live] and reg.get(7) is live and len(reg) == 1
    with pytest.raises(ConflictError) as info:
        reg.create(8, 1, "ann", "inspire", "bottle_small")
    assert info.value.code == "too_many_sessions"
    got, done = [], threading.Event()

    def on_update(update):
        got.append(update)
        if update.frame.seq == 2:
            done.set()

    unsubscribe = reg.subscribe(7, on_update)
    live.subscribe(lambda update: 1 / 0)  # a broken subscriber does not stop the others
    for seq in range(3):
        live.process_now(KeypointFrame(seq=seq, keypoints=frames[seq]))
    _wait_for(got, 3, done)
    assert [u.frame.seq for u in got] == [0, 1, 2] and all(u.result.ok for u in got)
    assert live.last_good.frame.seq == 2 and live.frames_processed == 3
    unsubscribe()
    live.process_now(KeypointFrame(seq=3, keypoints=frames[3]))
    assert len(got) == 3
    assert reg.close(7) and not reg.close(7) and closed == [live]
    with pytest.raises(NotFoundError):
        reg.get(7)
    with pytest.raises(SessionClosedError):
        live.submit(KeypointFrame(seq=4, keypoints=frames[4]))


def test_worker_survives_a_failing_frame_and_keeps_the_newest(frames):
    reg = SessionRegistry()
    live = reg.create(1, 1, "ann", "inspire", "bottle_small")
    real = live.pipeline.process
    calls = {"n": 0}
    gate = threading.Event()

    def process(kp, index=None, handedness=None):
        calls["n"] += 1
        if index == 0:
            gate.wait(10)  # hold the worker while more frames arrive
            raise RuntimeError("boom")
        return real(kp, index=index, handedness=handedness)

    live.pipeline.process = process
    got, done = [], threading.Event()

    def on_update(update):
        got.append(update)
        if update.frame.seq == 9:
            done.set()

    live.subscribe(on_update)
    live.submit(KeypointFrame(seq=0, keypoints=frames[0]))
    for _ in range(200):  # the worker takes frame 0 and blocks in it
        if calls["n"] == 1:
            break
        threading.Event().wait(0.01)
    accepted = [live.submit(KeypointFrame(seq=s, keypoints=frames[s])) for s in range(1, 10)]
    assert accepted == [True] + [False] * 8  # each newer frame replaced the waiting one
    gate.set()
    _wait_for(got, 2, done)
    assert [u.frame.seq for u in got] == [0, 9]
    assert not got[0].result.ok and "internal error" in got[0].result.error
    assert got[1].result.ok and live.frames_dropped == 8
    assert np.isfinite(got[1].latency_ms) and got[1].dropped == 8
    reg.close_all()
    assert len(reg) == 0


def test_parts_changed_event_tells_the_watchers_not_the_caller():
    """``refresh_object_parts`` gives the object's live sessions new parts and then tells every
    ``on_parts_changed`` watcher (the viewer drops its cached review scenes) the object's name; a failing watcher
    does not stop the others or the caller. The registry knows no watcher by name (docs/architecture.md)."""
    reg = SessionRegistry()
    heard: list[str] = []
    reg.on_parts_changed(lambda name: 1 / 0)
    reg.on_parts_changed(heard.append)
    live = reg.create(1, 7, "ann", "inspire", "mug_small")
    try:
        desc = load_object("mug_small")
        assert desc.functional_parts, "mug_small has functional parts"
        name, region = next(iter(desc.functional_parts.items()))
        edited = dataclasses.replace(desc, functional_parts={name: region})
        assert reg.refresh_object_parts(edited) == 1
        assert reg.refresh_object_parts(load_object("bottle_small")) == 0  # no session on it: still told
        assert heard == ["mug_small", "bottle_small"]
        assert set(live.pipeline.scene.object_description.functional_parts) == {name}
    finally:
        reg.close_all()
