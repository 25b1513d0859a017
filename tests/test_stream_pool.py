"""The shared frame pool behind live sessions (``server.studio.sessions.FramePool``): more sessions than worker threads,
every session's newest frame is processed, a session is never processed by two workers at once, frames are taken
in turn, and closing a session waits for its frame in progress (real pipelines on the real recording)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from api_harness import recorded_frames

from server.studio.sessions import INLINE_IDLE_S, FramePool, KeypointFrame, SessionRegistry, build_pipeline


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


@pytest.fixture(scope="module")
def pipelines():
    return [build_pipeline("inspire", "bottle_small") for _ in range(3)]


def test_three_sessions_on_two_workers_each_get_their_newest_frame(frames, pipelines):
    pool = FramePool(threads=2)
    reg = SessionRegistry()
    sessions = [reg.create(10 + i, 1, "ann", "inspire", "bottle_small", pipeline=p) for i, p in enumerate(pipelines)]
    for live in sessions:
        live._pool = pool  # a pool of this test's own (the registry's sessions use the process's shared pool)
    lock = threading.Lock()
    busy: set[int] = set()
    overlaps: list[int] = []
    threads: set[str] = set()
    seen: dict[int, list[int]] = {live.id: [] for live in sessions}
    last = 40

    def watch(update):
        # subscribers run in the worker that processed the frame, while it still counts as that session's
        with lock:
            if update.session_id in busy:
                overlaps.append(update.session_id)
            busy.add(update.session_id)
            threads.add(threading.current_thread().name)
            seen[update.session_id].append(update.frame.seq)
        time.sleep(0.001)  # widen the window a second worker would have to process the same session
        with lock:
            busy.discard(update.session_id)

    for live in sessions:
        live.subscribe(watch)

    def feed(live):
        for seq in range(last + 1):
            live.submit(KeypointFrame(seq=seq, keypoints=frames[seq]))
            time.sleep(0.0005)

    feeders = [threading.Thread(target=feed, args=(live,)) for live in sessions]
    for t in feeders:
        t.start()
    for t in feeders:
        t.join()
    deadline = time.monotonic() + 30
    while any(not seen[s.id] or seen[s.id][-1] != last for s in sessions) and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        for live in sessions:
            got = seen[live.id]
            assert got and got[-1] == last, f"session {live.id} never got its newest frame: {got[-3:]}"
            assert got == sorted(set(got)), "frames of one session were processed out of order or twice"
            assert live.frames_processed == len(got)
            assert live.frames_processed + live.frames_dropped == last + 1
            assert live.last_good.frame.seq == last
        assert not overlaps, f"sessions {overlaps} were processed by two workers at once"
        assert threads and threads <= {"ufg-frames-1", "ufg-frames-2"}, threads
        assert len(pool._workers) <= 2
    finally:
        reg.close_all()


def test_a_busy_session_does_not_starve_the_others(frames, pipelines):
    """One session flooded with frames, another sending one: the single one is answered while the flood goes on
    (sessions take turns, one frame each)."""
    pool = FramePool(threads=1)
    reg = SessionRegistry()
    flood, single = (reg.create(20 + i, 1, "ann", "inspire", "bottle_small", pipeline=pipelines[i]) for i in range(2))
    flood._pool = single._pool = pool
    answered = threading.Event()
    flood_frames_before: list[int] = []
    single.subscribe(lambda update: (flood_frames_before.append(flood.frames_processed), answered.set()))
    stop = threading.Event()

    def feed():
        seq = 0
        while not stop.is_set():
            flood.submit(KeypointFrame(seq=seq, keypoints=frames[seq % len(frames)]))
            seq += 1
            time.sleep(0.0002)

    feeder = threading.Thread(target=feed)
    feeder.start()
    try:
        deadline = time.monotonic() + 10
        while flood.frames_processed < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        start = flood.frames_processed
        single.submit(KeypointFrame(seq=0, keypoints=frames[0]))
        assert answered.wait(10), "the single frame was never processed while another session flooded the pool"
        assert flood_frames_before[0] - start <= 3, "the single frame waited behind many flooded frames"
    finally:
        stop.set()
        feeder.join()
        reg.close_all()


def test_close_waits_for_the_frame_in_progress_and_frees_the_pool(frames, pipelines):
    pool = FramePool(threads=1)
    reg = SessionRegistry()
    live = reg.create(30, 1, "ann", "inspire", "bottle_small", pipeline=pipelines[0])
    other = reg.create(31, 1, "ann", "inspire", "bottle_small", pipeline=pipelines[1])
    live._pool = other._pool = pool
    started, finished = threading.Event(), threading.Event()

    def slow(update):
        started.set()
        time.sleep(0.3)
        finished.set()

    live.subscribe(slow)
    live.submit(KeypointFrame(seq=0, keypoints=frames[0]))
    assert started.wait(10)
    reg.close(30)
    assert finished.is_set(), "close returned while its frame was still being processed"
    done = threading.Event()
    other.subscribe(lambda update: done.set())
    other.submit(KeypointFrame(seq=0, keypoints=np.asarray(frames[1])))
    try:
        assert done.wait(10), "the pool's worker did not go on to the next session after a close"
    finally:
        reg.close_all()


def test_paced_frames_of_a_lone_stream_run_inline_bursts_go_to_the_pool(frames, pipelines):
    """``submit(inline=True)``: a paced frame (it came well after the previous one finished) runs in the calling
    thread, and so does the frame of a client that waits for each reply; frames sent back to back go to the pool,
    where stale ones are dropped; a second open stream on the pool turns ``alone`` off."""
    pool = FramePool(threads=1)
    reg = SessionRegistry()
    live = reg.create(40, 1, "ann", "inspire", "bottle_small", pipeline=pipelines[0])
    other = reg.create(41, 1, "ann", "inspire", "bottle_small", pipeline=pipelines[1])
    live._pool = other._pool = pool
    where: list[tuple[int, str]] = []
    live.subscribe(lambda update: where.append((update.frame.seq, threading.current_thread().name)))
    me = threading.current_thread().name
    try:
        assert live.claim_stream("ws-1") and live.alone
        for seq in range(5):  # paced: each frame long after the last one was processed
            time.sleep(0.03)
            live.submit(KeypointFrame(seq=seq, keypoints=frames[seq]), inline=live.alone)
        assert where == [(seq, me) for seq in range(5)]
        where.clear()
        # a client that sends each frame as soon as the reply to the last one came (full speed): the frame comes
        # a reply's round trip after the last one was done, well past the idle bar, so it runs inline too
        for seq in range(50, 60):
            time.sleep(3 * INLINE_IDLE_S)  # the reply's send, the client's wake-up and send
            live.submit(KeypointFrame(seq=seq, keypoints=frames[seq]), inline=live.alone)
        assert where == [(seq, me) for seq in range(50, 60)]
        assert live.frames_dropped == 0
        where.clear()
        for seq in range(5, 45):  # a burst: faster than the pipeline, so through the pool's mailbox
            live.submit(KeypointFrame(seq=seq, keypoints=frames[seq]), inline=live.alone)
        deadline = time.monotonic() + 20
        while (not where or where[-1][0] != 44) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert where[-1][0] == 44
        pooled = [name for _, name in where if name != me]
        assert pooled and set(pooled) == {"ufg-frames-1"}
        assert live.frames_dropped > 0
        assert [seq for seq, _ in where] == sorted(seq for seq, _ in where)
        # a second stream on the same pool: no longer alone, frames go to the pool even when paced
        assert other.claim_stream("ws-2") and not live.alone and pool.open_streams == 2
        where.clear()
        time.sleep(0.05)
        live.submit(KeypointFrame(seq=100, keypoints=frames[100]), inline=live.alone)
        deadline = time.monotonic() + 10
        while not where and time.monotonic() < deadline:
            time.sleep(0.005)
        assert where and where[0][1] == "ufg-frames-1"
        other.release_stream("ws-2")
        live.release_stream("ws-1")
        assert pool.open_streams == 0
    finally:
        reg.close_all()
