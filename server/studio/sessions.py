"""The in-memory registry of live annotation sessions (one ``FramePipeline`` each, run by a shared frame pool).

A live session is the running half of a ``sessions`` database row: the MuJoCo scene of its hand and object, the
K2J -> JAM -> RTJ -> MuJoCo -> force-closure pipeline (``server.pipeline.FramePipeline``) and a one-slot mailbox of
keypoint frames. Frames are *submitted* into the mailbox: while the session's previous frame is being processed a
newer frame replaces the waiting one (the stale frame is dropped and counted), so the annotator always sees the
newest hand pose and latency never grows under load. The frames of all sessions are processed by one
:class:`FramePool` of worker threads (as many as CPU cores, at most 2), sessions taking turns, one frame each: the
pipeline is mostly Python under the GIL, so one thread per session only interleaved the sessions' frames (four
sessions at 60 Hz on 2 cores: p99 ~16.6 ms with 4 threads, ~10.7 ms with 2 workers, ``bench/stream.py``).
``mj_step`` releases the GIL, so the workers never block the event loop.

Each processed frame is published to the session's subscribers (the stream's owner connection, the viewer, ...) as
a :class:`FrameUpdate` from the pool worker that processed it; subscribers must return quickly (hand the update to
their own loop): a slow one delays every session's frames.

One owner per session: :meth:`LiveSession.claim_stream` lets exactly one WebSocket feed a session at a time.

Public: :class:`SessionRegistry` (``app.state.sessions``), :class:`LiveSession`, :class:`FrameUpdate`,
:class:`KeypointFrame`, :class:`FramePool` / :func:`shared_pool`.
"""

from __future__ import annotations

import builtins
import collections
import itertools
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from server.errors import ConflictError, NotFoundError, UserError
from server.pipeline import FramePipeline, FrameResult
from server.retarget import Retargeter
from server.robots import load_hand
from server.sim import build_scene
from server.sim.contacts import Contact, functional_contacts, refresh_parts
from server.studio.stream_text import encode

if TYPE_CHECKING:
    from server.objects.description import ObjectDescription

Subscriber = Callable[["FrameUpdate"], None]
log = logging.getLogger("ufg.sessions")


class SessionClosedError(ConflictError):
    code = "session_closed"


@dataclass(frozen=True)
class KeypointFrame:
    """One frame from a client: ``keypoints`` (21, 3) metres in ``frame`` (``camera|world|wrist``), the client's
    ``seq`` (strictly increasing per stream) and time ``t`` (seconds, the client's clock), ``handedness``
    (``right|left``), and ``received`` (``time.perf_counter()`` when the server got it, for latency)."""

    seq: int
    keypoints: np.ndarray
    t: float = 0.0
    frame: str = "camera"
    handedness: str = "right"
    received: float = field(default_factory=time.perf_counter)


@dataclass
class FrameUpdate:
    """A processed frame: the pipeline's ``result`` (``server.pipeline.FrameResult``), the frame it came from,
    ``latency_ms`` (server receive -> result ready) and ``dropped`` (frames dropped so far in this session)."""

    session_id: int
    frame: KeypointFrame
    result: FrameResult
    latency_ms: float
    dropped: int
    error_code: str = "keypoints"  # the code of the error reply when ``result`` is not ok

    def encoded(self) -> str:
        """:meth:`to_message` as the stream's JSON text (``server.studio.stream_text.encode``); a frame run in a
        session worker (``server.studio.session_workers``) comes with its text, written there."""
        return encode(self.to_message())

    def to_message(self) -> dict[str, Any]:
        """The stream's reply (``docs/api.md``): seq, joint values by name, actuator targets u, base (palm) pose,
        contacts, force closure, epsilon, latency; or an ``error`` for a frame the pipeline rejected."""
        r = self.result
        if not r.ok:
            return {"seq": self.frame.seq, "error": {"code": self.error_code, "reason": r.error}}
        st = r.state
        if st is None:
            raise RuntimeError(f"frame {self.frame.seq}: an ok pipeline result without a state")
        # built straight from the arrays (``tolist`` is one C call per array): this runs for every frame, in the
        # worker thread, holding the GIL
        return {
            "seq": self.frame.seq,
            "t": self.frame.t,
            "q": {k: float(v) for k, v in st.q.items()},
            "u": np.asarray(r.u, dtype=float).tolist(),
            "base_pose": _pose(st.base_pose),
            "object_pose": _pose(st.object_pose),
            "contacts": [_contact(c) for c in r.contacts],
            "fingers": list(r.fingers),
            "functional": functional_contacts(r.contacts),
            "force_closure": bool(r.force_closure),
            "epsilon": float(r.epsilon),
            "penetration": float(r.max_penetration),
            "latency_ms": round(self.latency_ms, 4),
            "dropped": self.dropped,
        }


def _pose(pose: tuple[np.ndarray, np.ndarray]) -> dict[str, list[float]]:
    """``(pos (3,), quat_wxyz (4,))`` -> the reply's ``{"pos", "quat_wxyz"}`` (world frame, metres)."""
    return {
        "pos": np.asarray(pose[0], dtype=float).ravel().tolist(),
        "quat_wxyz": np.asarray(pose[1], dtype=float).ravel().tolist(),
    }


def _contact(c: Contact) -> dict[str, Any]:
    """One ``server.sim.contacts.Contact`` as in the reply: the keys and values of ``Contact.to_dict()``."""
    return {
        "pos": np.asarray(c.pos, dtype=float).tolist(),
        "normal": np.asarray(c.normal, dtype=float).tolist(),
        "normal_force": float(c.normal_force),
        "tangent_force": np.asarray(c.tangent_force, dtype=float).tolist(),
        "hand_body": c.hand_body,
        "finger": c.finger,
        "penetration": float(c.penetration),
        "part": c.part,
    }


@dataclass(frozen=True)
class SessionInfo:
    """What the API says about a live session."""

    id: int
    owner_id: int
    owner: str
    hand: str
    object: str
    calibration_version: int
    handedness: str
    frames_processed: int
    frames_dropped: int
    streaming: bool
    created_at: float
    idle_s: float = 0.0


class LiveSession:
    """A running session: ``pipeline`` (guarded by ``lock``) and the newest-frame mailbox, served by ``pool``
    (default: the process's :func:`shared_pool`).

    ``owner_id`` is the annotator who created it (only they, or an admin, may stream to it or capture from it).
    """

    def __init__(
        self,
        session_id: int,
        owner_id: int,
        owner_name: str,
        pipeline: FramePipeline,
        hand: str,
        obj: str,
        calibration_version: int,
        handedness: str = "right",
        pool: FramePool | None = None,
    ) -> None:
        self.id = int(session_id)
        self.owner_id = int(owner_id)
        self.owner_name = owner_name
        self.pipeline = pipeline
        self.hand = hand
        self.object = obj
        self.calibration_version = int(calibration_version)
        self.handedness = handedness
        self.fixes: int | None = None  # the stored grasp (a model proposal) this session corrects, if any
        self.created_at = time.time()
        self.lock = threading.RLock()  # held while the pipeline steps or a capture snapshots it
        self.last_update: FrameUpdate | None = None  # the newest processed frame (ok or not)
        self.last_good: FrameUpdate | None = None  # the newest frame the pipeline accepted
        self.frames_processed = 0
        self.frames_dropped = 0
        self._mailbox: KeypointFrame | None = None
        self._cv = threading.Condition()
        self._subscribers: dict[int, Subscriber] = {}
        self._sub_ids = itertools.count(1)
        self._sub_lock = threading.Lock()
        self._event_subs: dict[int, Callable[[dict[str, Any]], None]] = {}
        self._closed = False
        self._stream_owner: object | None = None
        self._scheduled = False  # queued in the pool or being processed (never by two workers at once)
        self._busy_thread: threading.Thread | None = None  # the pool worker processing a frame now
        self._finished_at = -math.inf  # when the last frame's processing ended (perf_counter s)
        self._active_at = time.monotonic()  # the last frame, capture, or stream opened or closed (see idle_s)
        self._pool = pool if pool is not None else shared_pool()
        #: a session worker pool whose streams count too (a session the pool placed in this process, see
        #: ``SessionWorkerPool.place_here``): while one of them streams, this one's frames leave the event loop
        self.peers: FramePool | None = None

    # -- frames -------------------------------------------------------------------------------------------------
    def submit(self, frame: KeypointFrame, inline: bool = False) -> bool:
        """Queue ``frame`` for the worker pool. Returns False when it replaced a frame still waiting (that one is
        dropped: newest wins).

        ``inline=True``: process ``frame`` here, in the calling thread, before returning, when none of this
        session's frames is waiting or in progress and the session was idle before it came (it came more than
        :data:`INLINE_IDLE_S` after the last frame was done). The stream's event loop does so for a lone stream,
        paced (60 Hz) or from a client that sends each frame when the reply to the last one came (full speed):
        ~0.2 ms less round trip than the pool's two thread hand-offs (bench/stream.py). A stream sending faster
        than frames are processed goes to the pool, whose mailbox drops stale frames: the frames that came while
        one ran inline waited in the socket, so the event loop reads the next one right after that frame is done,
        with no idle time before it."""
        with self._cv:
            if self._closed:
                raise SessionClosedError(f"session {self.id} is closed")
            idle = frame.received - self._finished_at
            here = inline and self._pool.inline and not self._scheduled and idle > INLINE_IDLE_S
            if here:
                self._scheduled = True
                self._busy_thread = threading.current_thread()
            else:
                replaced = self._mailbox is not None
                if replaced:
                    self.frames_dropped += 1
                self._mailbox = frame
                schedule = not self._scheduled
                self._scheduled = True
        if here:
            if self._finish(frame):
                self._pool.schedule(self)
            return True
        if schedule:
            self._pool.schedule(self)
        return not replaced

    def process_now(self, frame: KeypointFrame) -> FrameUpdate:
        """Process ``frame`` in the calling thread (tests, benchmarks, ``ufg sim``-like tools); publishes it too.
        A session in a worker process (``server.studio.session_workers``): sent there, and waited for."""
        if not self._pool.inline:
            return self._pool.process_now(self, frame)
        return self._process(frame)

    def _run_once(self) -> bool:
        """Process the waiting frame (in a pool worker); True when a newer frame came meanwhile (schedule again)."""
        with self._cv:
            frame, self._mailbox = self._mailbox, None
            if frame is None or self._closed:
                self._scheduled = False
                self._cv.notify_all()
                return False
            self._busy_thread = threading.current_thread()
        return self._finish(frame)

    def _finish(self, frame: KeypointFrame) -> bool:
        """Process ``frame`` (``_busy_thread`` is this thread); True when a newer frame came meanwhile."""
        try:
            self._process(frame)
        except Exception as exc:  # noqa: BLE001 (a bug in one frame must not kill the session or the pool)
            self._publish_error(frame, exc)
        finally:
            with self._cv:
                self._busy_thread = None
                self._finished_at = time.perf_counter()
                again = self._mailbox is not None and not self._closed
                self._scheduled = again
                self._cv.notify_all()
        return again

    def _process(self, frame: KeypointFrame) -> FrameUpdate:
        with self.lock:
            result = self.pipeline.process(frame.keypoints, index=frame.seq, handedness=frame.handedness)
            self.frames_processed += 1
            self.touch()
            update = FrameUpdate(
                self.id, frame, result, (time.perf_counter() - frame.received) * 1e3, self.frames_dropped
            )
            self.last_update = update
            if result.ok:
                self.last_good = update
        self._publish(update)
        return update

    def _publish(self, update: FrameUpdate) -> None:
        with self._sub_lock:
            subs = list(self._subscribers.values())
        for fn in subs:
            try:
                fn(update)
            except Exception:
                log.exception("session %s: a frame subscriber failed", self.id)

    def _publish_error(self, frame: KeypointFrame, exc: Exception) -> None:
        reason = str(exc) if isinstance(exc, UserError) else f"internal error: {type(exc).__name__}: {exc}"
        self._publish(
            FrameUpdate(
                self.id, frame, FrameResult(index=frame.seq, ok=False, error=reason), 0.0, self.frames_dropped
            )
        )

    # -- subscribers ----------------------------------------------------------------------------------------------
    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        """Call ``callback(FrameUpdate)`` (from the pool worker that processed it) for every processed frame;
        returns the function that unsubscribes."""
        with self._sub_lock:
            sid = next(self._sub_ids)
            self._subscribers[sid] = callback

        def unsubscribe() -> None:
            with self._sub_lock:
                self._subscribers.pop(sid, None)

        return unsubscribe

    def subscribe_events(self, callback: Callable[[dict[str, Any]], None]) -> Callable[[], None]:
        """Call ``callback(message)`` for every message the session publishes besides its frames (a capture's lift
        verdict, ``server.studio.lifts``; from the thread that publishes it); returns the function that unsubscribes."""
        with self._sub_lock:
            sid = next(self._sub_ids)
            self._event_subs[sid] = callback

        def unsubscribe() -> None:
            with self._sub_lock:
                self._event_subs.pop(sid, None)

        return unsubscribe

    def publish_event(self, message: dict[str, Any]) -> None:
        with self._sub_lock:
            subs = list(self._event_subs.values())
        for fn in subs:
            try:
                fn(message)
            except Exception:
                log.exception("session %s: an event subscriber failed", self.id)

    # -- the one stream owner -----------------------------------------------------------------------------------
    def claim_stream(self, token: object) -> bool:
        """Make ``token`` (any object identifying a connection) the stream owner; False if another one holds it."""
        with self._cv:
            if self._closed or (self._stream_owner is not None and self._stream_owner is not token):
                return False
            if self._stream_owner is None:
                self._pool.stream_opened()
            self._stream_owner = token
            self.touch()
            return True

    def release_stream(self, token: object) -> None:
        with self._cv:
            if self._stream_owner is token:
                self._stream_owner = None
                self._pool.stream_closed()
                self.touch()

    # -- idle sessions ------------------------------------------------------------------------------------------
    def touch(self) -> None:
        """Count now as use of the session (a frame, a capture, a stream opened or closed): see :attr:`idle_s`."""
        self._active_at = time.monotonic()

    @property
    def idle_s(self) -> float:
        """Seconds since the last frame, capture, or stream opened or closed; 0 while a stream is open."""
        return 0.0 if self._stream_owner is not None else max(0.0, time.monotonic() - self._active_at)

    def expire(self, idle_s: float) -> bool:
        """Mark the session closed if it has been idle (:attr:`idle_s`) for ``idle_s`` seconds or more (True);
        checked and marked under the stream lock, so a stream opening at that moment either keeps it alive or is
        refused. :meth:`SessionRegistry.close_idle` then closes it as any other."""
        with self._cv:
            if self._closed or self._stream_owner is not None or time.monotonic() - self._active_at < idle_s:
                return False
            self._closed = True
            self._mailbox = None
            return True

    @property
    def alone(self) -> bool:
        """This session's stream is the only open stream on its frame pool (its frames may run inline)."""
        peers = 0 if self.peers is None else self.peers.open_streams
        return self._pool.open_streams + peers <= 1

    @property
    def streaming(self) -> bool:
        return self._stream_owner is not None

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, timeout: float = 5.0) -> None:
        """Stop taking frames (a frame in progress finishes first) and drop the subscribers."""
        deadline = time.monotonic() + timeout
        with self._cv:
            self._closed = True
            self._mailbox = None
            while self._busy_thread is not None and self._busy_thread is not threading.current_thread():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
        with self._sub_lock:
            self._subscribers.clear()
            self._event_subs.clear()
        self._pool.forget(self)

    def info(self) -> SessionInfo:
        return SessionInfo(
            id=self.id,
            owner_id=self.owner_id,
            owner=self.owner_name,
            hand=self.hand,
            object=self.object,
            calibration_version=self.calibration_version,
            handedness=self.handedness,
            frames_processed=self.frames_processed,
            frames_dropped=self.frames_dropped,
            streaming=self.streaming,
            created_at=self.created_at,
            idle_s=self.idle_s,
        )


INLINE_IDLE_S = 0.2e-3
"""A frame runs inline (see :meth:`LiveSession.submit`) only when it came more than this many seconds after the
session's last frame was done. Measured in the real server (bench/stream.py's frames, a frame ~1.2-1.5 ms): a
client that sends each frame when the reply to the last one came, 0.26-0.34 ms after (1st percentile; the reply's
send, the client's wake-up and its send); a frame read from the socket's backlog of a client sending faster than
that, 0.05-0.07 ms after (5th percentile; one event-loop turn). Before, the rule compared the gap between two
frames' arrivals with 1.5x the last frame's cost, and a full-speed client's frames often went through the pool
(py-spy on the server at full speed: 45 % of its samples in the pool's worker, 7 % with this rule)."""


class FramePool:
    """The worker threads that run every live session's pipeline (``threads`` of them, default: as many as CPU
    cores, at most 2). Sessions with a waiting frame are served in the order their frames came (one frame per turn,
    so one busy stream cannot starve the others); a session is never processed by two workers at once.

    Fewer threads than sessions on purpose: the pipeline is mostly Python (the GIL runs one thread at a time), so
    four session threads on two cores only interleave each other's frames (all four finish late) where two workers
    finish them in turn; two, not one, so that one session's ``mj_step`` (which releases the GIL) overlaps another's
    Python. Threads start on first use and sleep when there is no frame.
    """

    #: frames may run in the thread that submits them (a lone stream's, see :meth:`LiveSession.submit`)
    inline = True

    def __init__(self, threads: int | None = None) -> None:
        self.threads = int(threads) if threads else max(1, min(2, os.cpu_count() or 1))
        self._ready: collections.deque[LiveSession] = collections.deque()
        self._cv = threading.Condition()
        self._workers: list[threading.Thread] = []
        self._idle = 0  # workers waiting for a session
        self._streams = 0  # open streams of the sessions it serves (see LiveSession.claim_stream)

    @property
    def open_streams(self) -> int:
        return self._streams

    def stream_opened(self) -> None:
        with self._cv:
            self._streams += 1

    def stream_closed(self) -> None:
        with self._cv:
            self._streams = max(0, self._streams - 1)

    def forget(self, live: LiveSession) -> None:
        """``live`` was closed (nothing to do here: its pipeline is its own)."""

    def place_here(self, session_id: int) -> bool:
        """Whether a new session runs on the serving process's own frame pool (a worker pool may say no)."""
        return True

    def left_here(self, session_id: int) -> None:
        """A session :meth:`place_here` took was closed."""

    def process_now(self, live: LiveSession, frame: KeypointFrame) -> FrameUpdate:
        return live._process(frame)

    def create_pipeline(
        self, session_id: int, hand: str, obj: str, calibration: int | str, handedness: str, refine: bool
    ) -> FramePipeline:
        """The pipeline of a new session (a worker pool's runs in one of its processes)."""
        return build_pipeline(hand, obj, calibration, handedness, refine)

    def bind(self, live: LiveSession) -> None:
        """``live`` (built by :meth:`create_pipeline`) is served by this pool from now on."""

    def schedule(self, live: LiveSession) -> None:
        """``live`` has a frame waiting (called once per turn: :meth:`LiveSession.submit` tracks it)."""
        with self._cv:
            self._ready.append(live)
            if len(self._workers) < self.threads and len(self._ready) > self._idle:
                worker = threading.Thread(
                    target=self._run, name=f"ufg-frames-{len(self._workers) + 1}", daemon=True
                )
                self._workers.append(worker)
                worker.start()
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                self._idle += 1
                while not self._ready:
                    self._cv.wait()
                self._idle -= 1
                live = self._ready.popleft()
            if live._run_once():
                with self._cv:
                    self._ready.append(live)
                    self._cv.notify()


_SHARED_POOL: FramePool | None = None
_SHARED_POOL_LOCK = threading.Lock()


def shared_pool() -> FramePool:
    """The process's :class:`FramePool` (created on first use)."""
    global _SHARED_POOL
    with _SHARED_POOL_LOCK:
        if _SHARED_POOL is None:
            _SHARED_POOL = FramePool()
        return _SHARED_POOL


def build_pipeline(
    hand: str, obj: str, calibration: int | str = "active", handedness: str = "right", refine: bool = False
) -> FramePipeline:
    """The live pipeline for ``hand`` (name; ``<name>_left`` for the mirrored variant) on ``obj`` (name):
    scene in annotation mode (object held by the weld until the lift test), the store's active calibration
    (or version ``calibration``; 0 = the description's mapping), 8 MuJoCo substeps per frame; ``refine`` adds the
    per-frame fingertip refinement after JAM (off by default)."""
    desc = load_hand(hand)
    scene = build_scene(desc, obj)
    retargeter = Retargeter.for_hand(desc, calibration=calibration, refine=refine)
    pipeline = FramePipeline(scene, retargeter=retargeter, handedness=handedness)
    pipeline.approach()  # ~3 ms here rather than in the stream's first frame (where the first palm is anchored)
    return pipeline


class SessionRegistry:
    """All live sessions of a server process (``app.state.sessions``). Thread-safe.

    ``create`` builds the pipeline (MuJoCo compile, ~0.3 s) and hands its frames to the shared frame pool; ``get`` / ``close`` by id;
    ``subscribe(id, callback)`` for the viewer; its events tell a watcher (the viewer, the lift workers) what
    happened without the caller knowing who listens: ``on_create(callback)`` / ``on_close(callback)`` (a
    :class:`LiveSession`), ``on_parts_changed(callback)`` (an object's name). ``max_sessions`` bounds the memory a server can be made to spend; ``max_per_user`` (None: no bound)
    how much of it one user may take, so one annotator cannot lock everyone out; an admin (``create(...,
    admin=True)``) is never refused by the server-wide cap, only by the per-user one.
    """

    def __init__(
        self, max_sessions: int = 64, max_per_user: int | None = None, workers: FramePool | None = None
    ) -> None:
        self.max_sessions = int(max_sessions)
        #: the session worker pool (``server.studio.session_workers``, ``UFG_SESSION_WORKERS`` > 0): new sessions'
        #: pipelines run in its processes; None: in this process, on the shared frame pool
        self.workers = workers
        self.max_per_user = None if max_per_user is None else int(max_per_user)
        self._building: list[tuple[int, int]] = []  # (session id, owner id) of sessions being built: they count
        self._sessions: dict[int, LiveSession] = {}
        self._lock = threading.Lock()
        self._create_hooks: list[Callable[[LiveSession], None]] = []
        self._close_hooks: list[Callable[[LiveSession], None]] = []
        self._parts_hooks: list[Callable[[str], None]] = []

    def create(
        self,
        session_id: int,
        owner_id: int,
        owner_name: str,
        hand: str,
        obj: str,
        calibration: int | str = "active",
        handedness: str = "right",
        pipeline: FramePipeline | None = None,
        admin: bool = False,
        refine: bool = False,
    ) -> LiveSession:
        with self._lock:
            if session_id in self._sessions or any(sid == session_id for sid, _ in self._building):
                raise ConflictError(f"session {session_id} is already live")
            owned = sum(1 for live in self._sessions.values() if live.owner_id == owner_id)
            owned += sum(1 for _, owner in self._building if owner == owner_id)
            if self.max_per_user is not None and owned >= self.max_per_user:
                raise ConflictError(
                    f"{owner_name} already runs {owned} live sessions, the most one user may "
                    f"(UFG_MAX_SESSIONS_PER_USER={self.max_per_user}): stop one first",
                    code="too_many_sessions_per_user",
                )
            if not admin and len(self._sessions) + len(self._building) >= self.max_sessions:
                raise ConflictError(
                    f"the server already runs {self.max_sessions} live sessions: close one first",
                    code="too_many_sessions",
                )
            self._building.append((session_id, owner_id))  # held while the scene compiles (~0.3 s, lock free)
        here = False
        try:
            remote = self.workers is not None and pipeline is None
            if remote and self.workers is not None and self.workers.place_here(session_id):
                remote, here = False, True  # the serving process's own slot (session_workers.place_here)
            if pipeline is not None:
                pipe = pipeline
            elif remote and self.workers is not None:  # built in a worker process; this process keeps the scene only
                pipe = self.workers.create_pipeline(session_id, hand, obj, calibration, handedness, refine)
            else:
                pipe = build_pipeline(hand, obj, calibration, handedness, refine)
            cal_version = int(getattr(pipe, "calibration_version", 0) or 0)
            live = LiveSession(session_id, owner_id, owner_name, pipe, hand, obj, cal_version, handedness,
                               pool=self.workers if remote else None)  # fmt: skip
            if here:
                live.peers = self.workers  # its frames inline in the loop only while no worker session streams
            if remote and self.workers is not None:
                self.workers.bind(live)
        except BaseException:
            if here and self.workers is not None:
                self.workers.left_here(session_id)
            with self._lock:
                self._building.remove((session_id, owner_id))
            raise
        with self._lock:
            self._building.remove((session_id, owner_id))
            self._sessions[session_id] = live
            hooks = list(self._create_hooks)
        for hook in hooks:
            try:
                hook(live)
            except Exception:
                log.exception("session %s: an on_create hook failed", session_id)
        return live

    def get(self, session_id: int) -> LiveSession:
        with self._lock:
            live = self._sessions.get(int(session_id))
        if live is None:
            raise NotFoundError(
                f"no live session {session_id} (closed, or the server restarted: create a new one)"
            )
        return live

    def find(self, session_id: int) -> LiveSession | None:
        with self._lock:
            return self._sessions.get(int(session_id))

    def list(self) -> list[LiveSession]:
        with self._lock:
            return list(self._sessions.values())

    def refresh_object_parts(self, description: ObjectDescription) -> int:
        """An admin edited the functional parts of object ``description.name``: every live session on it labels
        its contacts with the new parts from its next frame on (the viewer redraws the boxes), then the
        :meth:`on_parts_changed` hooks hear the object's name (the viewer drops its cached review scenes: the next
        review builds its scene with them). Returns how many sessions were told."""
        told = 0
        for live in self.list():
            if live.object == description.name:
                with live.lock:
                    refresh_parts(live.pipeline.scene, description)
                forward = getattr(live.pipeline, "refresh_parts", None)  # a worker's pipeline: tell it too
                if callable(forward):
                    forward(description)
                told += 1
        with self._lock:
            hooks = list(self._parts_hooks)
        for hook in hooks:
            try:
                hook(description.name)
            except Exception:
                log.exception("object %s: an on_parts_changed hook failed", description.name)
        return told

    def close(self, session_id: int) -> bool:
        """Stop and forget a live session; False when it was not live."""
        with self._lock:
            live = self._sessions.pop(int(session_id), None)
            hooks = list(self._close_hooks)
        if live is None:
            return False
        live.close()
        if self.workers is not None:
            self.workers.left_here(live.id)
        for hook in hooks:
            try:
                hook(live)
            except Exception:
                log.exception("session %s: an on_close hook failed", session_id)
        return True

    def subscribe(self, session_id: int, callback: Subscriber) -> Callable[[], None]:
        return self.get(session_id).subscribe(callback)

    def on_create(self, callback: Callable[[LiveSession], None]) -> None:
        with self._lock:
            self._create_hooks.append(callback)

    def on_close(self, callback: Callable[[LiveSession], None]) -> None:
        with self._lock:
            self._close_hooks.append(callback)

    def on_parts_changed(self, callback: Callable[[str], None]) -> None:
        """``callback(object_name)`` after :meth:`refresh_object_parts` gave an object's sessions new parts (from
        ``PUT /api/objects/{name}/parts/{part}`` or the parts watcher), whether or not a session uses it."""
        with self._lock:
            self._parts_hooks.append(callback)

    def close_idle(self, idle_s: float) -> builtins.list[LiveSession]:  # `list` here is the method above
        """Close every live session idle for ``idle_s`` seconds or more (:meth:`LiveSession.expire`: no stream open,
        no frame or capture meanwhile), as :meth:`close` does (the close hooks run); returns them."""
        expired = [live for live in self.list() if live.expire(idle_s)]
        for live in expired:
            self.close(live.id)
        return expired

    def close_all(self) -> None:
        for live in self.list():
            self.close(live.id)

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)
