"""Live sessions in worker processes (``UFG_SESSION_WORKERS`` / ``ufg serve --workers N``; issue 31).

With the pipelines in the server's own threads every live session shares one GIL: four sessions at 60 Hz in step
reach a stream p99 of 8-10 ms on two cores, against ~5-6 ms as processes. :class:`SessionWorkerPool` runs each new
session's :class:`~server.pipeline.FramePipeline` (K2J -> JAM -> RTJ -> MuJoCo -> contacts -> force closure) in one
of ``N`` worker processes (forked from one ``forkserver`` that imported the pipeline once, started and warmed in
the background when the server starts; a session goes to the worker with the fewest sessions;
``UFG_SESSION_WORKERS_HERE`` > 0 makes the server process one more slot, see
:meth:`SessionWorkerPool.place_here`). The server process keeps the session's scene (its compiled model, for the
viewer, the capture record and the hello message), never the worker's ``MjData``.

The frame path crosses the process boundary twice, over one duplex pipe per worker (``multiprocessing.Pipe``: a
Unix socket pair; measured against shared memory with a one-byte doorbell on this machine, ~19 vs ~18 us round
trip p50, both dominated by the wake-up, so the simpler pipe, which also needs no slot bookkeeping after a
SIGKILL):

- in: ``F`` + :data:`FRAME_HEAD` (session, seq, client time, handedness) + the 63 keypoint values as float64 (the
  binary stream layout's numbers, kept at full precision so a worker's result is the in-process one bit for bit);
  sent by the thread that submits the frame (the stream's event loop) as soon as the session has none in flight;
- out: ``R`` + :data:`RESULT_HEAD` + the reply's JSON text (written in the worker with
  ``server.studio.stream_text.encode``; the server appends ``latency_ms`` and ``dropped``) + the **state
  snapshot** the force-closure check used (:func:`pack_result`: K2J angles, theta, u, palm poses, the
  ``SimState`` with its qpos/qvel/ctrl, the contacts, the closure and epsilon, the palm placement) as float64
  arrays. The server's event loop reads it (:meth:`SessionWorkerPool.attach`: ``add_reader`` on the pipe, a
  non-blocking :class:`_Reader`; a reader thread per worker only before the loop runs, or with
  ``UFG_SESSION_WORKER_THREADS`` set, to measure against), publishes a :class:`RemoteFrameUpdate` (its ``result``
  decoded only when someone reads it: the viewer, a capture), so the stream's subscriber queues the reply in that
  same loop with no thread hop, and sends the session's next waiting frame.

Nothing per frame is pickled; session creation, parts edits and restores (rare) are.

Capture reads ``pipeline.snapshot()``: the snapshot of the newest accepted frame (its state, contacts, closure),
the same one the viewer draws; the lift test runs on it (``server.studio.lifts``). The viewer poses its bodies with
``mj_kinematics`` of the snapshot's ``qpos`` on its scene view's own ``MjData`` (``SceneView.show_state``, in its
render thread, only for the frames it draws) rather than the worker sending every body's pose with every frame.

A worker that dies: its reader sees the pipe close; every session it served gets one error message on its stream
(``{"seq": <the frame in flight or null>, "error": {"code": "worker_lost"}}``), loses only the frame that was in
flight, and is rebuilt on the least loaded live worker (or a fresh one in the dead one's place) from its last
snapshot (state and palm placement), then goes on with its newest waiting frame. Nothing stored is lost: captures
are committed in the server process.

Public: :class:`SessionWorkerPool`, :class:`RemotePipeline`, :class:`RemoteFrameUpdate`, :func:`pack_result`,
:func:`unpack_result`, :func:`pool_from_settings`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import multiprocessing
import os
import pickle
import select
import socket
import struct
import threading
import time
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from server.errors import UnavailableError, UserError
from server.grasp.quality import warm_up
from server.pipeline import FramePipeline, FrameResult, GraspQualitySummary, PalmPlacement
from server.retarget import Retargeter
from server.robots import load_hand
from server.sim import build_scene, lift_jobs
from server.sim.contacts import Contact, refresh_parts
from server.sim.session import SimSession, SimState
from server.studio.sessions import FramePool, FrameUpdate, KeypointFrame, LiveSession, build_pipeline
from server.studio.stream_text import encode, error_message

if TYPE_CHECKING:
    from server.core.config import Settings

log = logging.getLogger("ufg.session_workers")

FRAME_HEAD = struct.Struct("<cIqdB")  # b"F", session id, seq, client t, handedness (0 right, 1 left)
RESULT_HEAD = struct.Struct("<cIqBII")  # b"R", session id, seq, kind (OK/REJECTED/FAILED), text bytes, snapshot bytes
OK, REJECTED, FAILED, NONFINITE = 0, 1, 2, 3  # NONFINITE: accepted, but its reply is the non_finite error
HANDS = ("right", "left")
START_TIMEOUT_S = 120.0
WORKER_LOST = "worker_lost"


class WorkerError(UnavailableError):
    code = "session_worker"


# -- the snapshot's binary layout -----------------------------------------------------------------------------------
_PARTS = 21  # float64 arrays in a snapshot, in this order (see pack_result)


def _f(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64).ravel())


def pack_result(result: FrameResult, placement: PalmPlacement | None) -> bytes:
    """An accepted frame's :class:`FrameResult` (and the pipeline's palm placement) as bytes: ``int32`` count and
    lengths of :data:`_PARTS` float64 arrays, their values, then the contacts' names as JSON (``[[hand_body,
    finger, part], ...], fingers``). A rejected frame: its error text (UTF-8)."""
    if not result.ok:
        return result.error.encode()
    st, q = result.state, result.quality
    assert st is not None and result.u is not None
    has_q = q is not None
    scalars = [
        result.residual, result.max_penetration, result.calibration_version, st.time, float(st.object_held),
        float(has_q), float(bool(q and q.force_closure)), q.epsilon if q else 0.0, q.n_contacts if q else 0,
        q.torque_length if q else 0.0, q.mu if q else 0.5, q.rays if q else 6,
    ]  # fmt: skip
    cs = result.contacts
    contacts = np.array(
        [[*c.pos, *c.normal, c.normal_force, *c.tangent_force, c.penetration, c.hand_geom, c.object_geom] for c in cs],
        dtype=np.float64,
    ).ravel()
    t = result.timings_ms
    pl = placement
    place = [] if pl is None else [*pl.rotation.ravel(), *pl.offset, pl.scale, *pl.reference]
    parts = [
        _f(result.angles if result.angles is not None else []), _f(result.theta if result.theta is not None else []),
        _f(result.u), _f(scalars), _f(result.human_palm_R), _f(result.human_palm_T), _f(result.palm_R),
        _f(result.palm_T), _f(list(st.q.values())), _f(st.base_pose[0]), _f(st.base_pose[1]), _f(st.object_pose[0]),
        _f(st.object_pose[1]), _f(st.qpos), _f(st.qvel), _f(st.ctrl), _f(st.u), _f(st.base_target),
        _f([t.get(k, 0.0) for k in _TIMINGS]), _f(place), contacts,
    ]  # fmt: skip
    names = encode({"c": [[c.hand_body, c.finger, c.part] for c in cs], "f": list(result.fingers)})
    lengths = np.array([len(parts), *(p.size for p in parts)], dtype=np.int32)
    return b"".join([lengths.tobytes(), *(p.tobytes() for p in parts), names.encode()])


_TIMINGS = ("retarget", "sim", "contacts", "quality", "total")


def unpack_result(payload: bytes, kind: int, index: int, joint_names: list[str]) -> FrameResult:
    """:func:`pack_result`'s bytes -> the :class:`FrameResult` (``joint_names``: the hand's, for ``state.q``);
    the palm placement is :func:`unpack_placement`'s."""
    if kind not in (OK, NONFINITE):
        return FrameResult(index=index, ok=False, error=payload.decode(errors="replace"))
    arrays, names = _split(payload)
    (angles, theta, u, sc, hR, hT, pR, pT, qv, bp, bq, op, oq, qpos, qvel, ctrl, su, bt, tm, _, cv) = arrays
    state = SimState(
        q=dict(zip(joint_names, qv.tolist(), strict=True)), base_pose=(bp, bq), object_pose=(op, oq),
        time=float(sc[3]), qpos=qpos, qvel=qvel, ctrl=ctrl, u=su, base_target=bt, object_held=bool(sc[4]),
    )  # fmt: skip

    meta = msgspec.json.decode(names)
    contacts = []
    for row, (body, finger, part) in zip(cv.reshape(-1, 12), meta["c"], strict=True):
        contacts.append(
            Contact(pos=row[0:3], normal=row[3:6], normal_force=float(row[6]), tangent_force=row[7:9],
                    hand_body=body, finger=finger, penetration=float(row[9]), hand_geom=int(row[10]),
                    object_geom=int(row[11]), part=part)
        )
    quality = (
        GraspQualitySummary(bool(sc[6]), float(sc[7]), int(sc[8]), float(sc[9]), float(sc[10]), int(sc[11]))
        if sc[5]
        else None
    )
    return FrameResult(
        index=index, ok=True, angles=angles if angles.size else None, theta=theta if theta.size else None, u=u,
        residual=float(sc[0]), human_palm_R=hR.reshape(3, 3), human_palm_T=hT, palm_R=pR.reshape(3, 3), palm_T=pT,
        state=state, contacts=contacts, quality=quality, max_penetration=float(sc[1]), fingers=list(meta["f"]),
        timings_ms=dict(zip(_TIMINGS, tm.tolist(), strict=True)), calibration_version=int(sc[2]),
    )  # fmt: skip


def unpack_placement(payload: bytes) -> PalmPlacement | None:
    """The palm placement a :func:`pack_result` snapshot carries (None before the first accepted frame)."""
    arrays, _ = _split(payload)
    pl = arrays[19]
    if pl.size != 16:
        return None
    return PalmPlacement(rotation=pl[:9].reshape(3, 3), offset=pl[9:12], scale=float(pl[12]), reference=pl[13:16])


def _split(payload: bytes) -> tuple[list[np.ndarray], bytes]:
    head = np.frombuffer(payload, dtype=np.int32, count=1)
    n = int(head[0])
    lengths = np.frombuffer(payload, dtype=np.int32, count=n + 1)[1:]
    offset = 4 * (n + 1)
    values = np.frombuffer(payload, dtype=np.float64, count=int(lengths.sum()), offset=offset).copy()
    arrays, at = [], 0
    for size in lengths.tolist():
        arrays.append(values[at : at + size])
        at += size
    return arrays, payload[offset + 8 * at :]


# -- the worker process -------------------------------------------------------------------------------------------
def worker_main(conn: Connection, env: dict[str, str], nice: int = 0) -> None:
    """A session worker: serves ``conn`` until it closes (the server went away) or a ``Q`` message."""

    lift_jobs.init_worker(env, nice)  # the server's UFG_* settings, one math thread, exit with the server

    warm_up()
    pipes: dict[int, FramePipeline] = {}
    conn.send_bytes(b"h" + pickle.dumps({"pid": os.getpid()}))
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            os._exit(0)  # the server went away: nothing here to flush or keep
        kind = msg[:1]
        if kind == b"F":
            _, sid, seq, t, hd = FRAME_HEAD.unpack_from(msg)
            kp = np.frombuffer(msg, dtype=np.float64, count=63, offset=FRAME_HEAD.size).reshape(21, 3).copy()
            pipe = pipes.get(sid)
            handedness = HANDS[hd]
            try:
                if pipe is None:
                    raise WorkerError(f"session {sid} is not on this worker")
                result = pipe.process(kp, index=seq, handedness=handedness)
                status = OK if result.ok else REJECTED
            except Exception as exc:  # noqa: BLE001 (a bug in one frame must not kill the worker)
                reason = str(exc) if isinstance(exc, UserError) else f"internal error: {type(exc).__name__}: {exc}"
                result, status = FrameResult(index=seq, ok=False, error=reason), FAILED
            message = FrameUpdate(sid, KeypointFrame(seq=seq, keypoints=kp, t=t, handedness=handedness), result, 0.0, 0).to_message()
            if status == OK:
                message.pop("latency_ms", None)
                message.pop("dropped", None)
            text = encode(message).encode()
            if status == OK and text.startswith(b'{"seq"') and b'"non_finite"' in text:
                status = NONFINITE
            snap = pack_result(result, pipe.placement if pipe is not None else None)
            conn.send_bytes(b"".join([RESULT_HEAD.pack(b"R", sid, seq, status, len(text), len(snap)), text, snap]))
        elif kind == b"C":
            spec = pickle.loads(msg[1:])
            reply: dict[str, Any] = {"sid": spec["sid"]}
            try:
                pipe = build_pipeline(spec["hand"], spec["object"], spec["calibration"], spec["handedness"],
                                      spec["refine"])  # fmt: skip
                if spec.get("state") is not None:
                    pipe.session.restore(spec["state"])
                    pipe._teleported = True  # the palm goes on from the snapshot, not put there again
                if spec.get("placement") is not None:
                    pipe.placement = spec["placement"]
                if spec.get("parts") is not None:
                    refresh_parts(pipe.scene, spec["parts"])
                pipes[spec["sid"]] = pipe
                reply["calibration_version"] = pipe.calibration_version
            except Exception as exc:  # noqa: BLE001 (answered: the server raises it in the request)
                reply["error"] = str(exc) if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
            conn.send_bytes(b"c" + pickle.dumps(reply))
        elif kind in (b"S", b"A", b"P", b"X"):
            try:
                _control(pipes, kind, msg)
            except Exception:  # a bad control message must not end the worker (and every session on it)
                logging.getLogger("ufg.session_worker").exception("session worker: %r failed", kind)
        elif kind == b"Q":
            os._exit(0)  # a worker holds no state worth an interpreter shutdown (seconds under load)


def _control(pipes: dict[int, FramePipeline], kind: bytes, msg: bytes) -> None:
    """A worker's rare messages: ``S`` restore a session's state (started from a stored grasp), ``A`` anchor its
    tracked palm there (``FramePipeline.start_at``: the fix blend), ``P`` an object's edited functional parts, ``X``
    forget a closed session."""

    if kind == b"S":
        sid, state = pickle.loads(msg[1:])
        if sid in pipes:
            pipes[sid].session.restore(state)
    elif kind == b"A":
        sid, palm_R, palm_T, u = pickle.loads(msg[1:])
        if sid in pipes:
            pipes[sid].start_at(palm_R, palm_T, u)
    elif kind == b"P":
        name, description = pickle.loads(msg[1:])
        for pipe in pipes.values():
            if pipe.scene.obj.name == name:
                refresh_parts(pipe.scene, description)
    elif kind == b"X":
        pipes.pop(struct.unpack_from("<I", msg, 1)[0], None)


# -- the server side ----------------------------------------------------------------------------------------------
class _ShadowSession(SimSession):
    """The server's copy of a worker session's simulation (never stepped here): a restore (a session started from
    a stored grasp) is applied here and sent to the worker."""

    forward: Any = None

    def restore(self, state: SimState) -> None:
        super().restore(state)
        if self.forward is not None:
            self.forward(state)


class RemotePipeline(FramePipeline):
    """A session's pipeline as the server process sees it when it runs in a worker: the scene (compiled here too,
    for the viewer, capture and the hello message), a :class:`_ShadowSession`, and the newest accepted frame's
    snapshot (:meth:`snapshot`). Frames go through :class:`SessionWorkerPool`, never :meth:`process`."""

    remote = True

    def __init__(self, scene: Any, retargeter: Retargeter, handedness: str, pool: SessionWorkerPool, sid: int):
        super().__init__(scene, retargeter=retargeter, handedness=handedness, session=_ShadowSession(scene))
        self.pool = pool
        self.sid = int(sid)
        self.spec: dict[str, Any] = {}
        self.last_update: RemoteFrameUpdate | None = None  # the newest accepted frame (its snapshot)
        self.restored: SimState | None = None  # a state restored since (start from a stored grasp)
        assert isinstance(self.session, _ShadowSession)
        self.session.forward = self._forward_restore

    def process(self, keypoints: np.ndarray, index: int | None = None, handedness: str | None = None) -> FrameResult:
        raise RuntimeError("a worker session's frames go through its SessionWorkerPool (LiveSession.submit)")

    def snapshot(self) -> tuple[SimState, list[Contact], GraspQualitySummary]:
        """The newest accepted frame's ``(state, contacts, quality)``, as its force-closure check computed them in
        the worker (the viewer drew the same); a state restored since (no frame after it) is evaluated here."""
        last = None if self.last_update is None else self.last_update.result
        if self.restored is not None or last is None or last.state is None or last.quality is None:
            return super().snapshot()  # the shadow session holds the restored state
        return last.state, list(last.contacts), last.quality

    def start_at(self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray) -> None:
        super().start_at(palm_R, palm_T, u)
        self.pool._send_to(self.sid, b"A" + pickle.dumps((self.sid, np.asarray(palm_R), np.asarray(palm_T),
                                                          np.asarray(u))))  # fmt: skip

    def refresh_parts(self, description: Any) -> None:
        self.spec["parts"] = description
        self.pool._send_to(self.sid, b"P" + pickle.dumps((self.scene.obj.name, description)))

    def _forward_restore(self, state: SimState) -> None:
        self.restored = state
        self.pool._send_to(self.sid, b"S" + pickle.dumps((self.sid, state)))

    def rebuild_spec(self) -> dict[str, Any]:
        """What a fresh worker needs to go on from this session's last snapshot."""
        spec = dict(self.spec)
        upd = self.last_update
        last = None if upd is None else upd.result
        if self.restored is not None:
            spec["state"] = self.restored
        elif last is not None and last.state is not None:
            spec["state"] = last.state
        if upd is not None:
            spec["placement"] = unpack_placement(upd._snap)
        return spec


class RemoteFrameUpdate(FrameUpdate):
    """A frame processed in a session worker: the reply text written there (``latency_ms`` and ``dropped``
    appended here) and its snapshot, decoded into :attr:`result` on first use."""

    def __init__(self, live: LiveSession, frame: KeypointFrame, kind: int, text: str, snap: bytes,
                 latency_ms: float, dropped: int) -> None:  # fmt: skip
        self.session_id = live.id
        self.frame = frame
        self.latency_ms = latency_ms
        self.dropped = dropped
        self.error_code = "keypoints"  # as a frame rejected or failed in process
        self.kind = kind
        self._text = text
        self._snap = snap
        self._joints = list(live.pipeline.scene.hand.joint_names)
        self._result: FrameResult | None = None

    @property  # a dataclass field of FrameUpdate, decoded lazily here
    def result(self) -> FrameResult:
        if self._result is None:
            self._result = unpack_result(self._snap, self.kind, self.frame.seq, self._joints)
        return self._result

    @result.setter
    def result(self, value: FrameResult) -> None:
        self._result = value

    def encoded(self) -> str:
        if self.kind != OK:
            return self._text
        return f'{self._text[:-1]},"latency_ms":{round(self.latency_ms, 4)},"dropped":{self.dropped}}}'

    def to_message(self) -> dict[str, Any]:
        return json.loads(self.encoded())


class _Reader:
    """The server's end of one worker's pipe, read without blocking: :meth:`feed` takes what the socket holds
    (``MSG_DONTWAIT``, so the fd's own blocking mode, which the sends use, is untouched), splits it into
    ``multiprocessing.Connection`` messages (``!i`` length, ``-1`` + ``!Q`` past 2 GiB) and hands each to
    ``handle``. Driven by a thread (:meth:`run_thread`, before the pool is attached to an event loop) or by the
    event loop itself (``loop.add_reader``: the result is published in the loop that writes the reply to the
    WebSocket, with no thread wake-up between)."""

    def __init__(self, fd: int, handle: Any) -> None:
        self.sock = socket.socket(fileno=os.dup(fd))
        self.fd = self.sock.fileno()
        self.handle = handle
        self.buf = bytearray()
        self._flags = socket.MSG_DONTWAIT

    def feed(self) -> bool:
        """Read what is there and handle every whole message; False at the end of the pipe (the worker is gone)."""
        while True:
            try:
                chunk = self.sock.recv(1 << 18, self._flags)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                return False
            if not chunk:
                self._drain()
                return False
            self.buf += chunk
            if len(chunk) < 1 << 18:
                break
        self._drain()
        return True

    def _drain(self) -> None:
        buf = self.buf
        at = 0
        while len(buf) - at >= 4:
            (n,) = struct.unpack_from("!i", buf, at)
            head = 4
            if n == -1:
                if len(buf) - at < 12:
                    break
                (n,) = struct.unpack_from("!Q", buf, at + 4)
                head = 12
            if len(buf) - at - head < n:
                break
            msg = bytes(buf[at + head : at + head + n])
            at += head + n
            self.handle(msg)
        if at:
            del buf[:at]

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class _Worker:
    """One worker process and its pipe (see the module docstring)."""

    def __init__(self, pool: SessionWorkerPool, slot: int) -> None:
        self.pool = pool
        self.slot = slot
        ctx = _context()
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=worker_main, args=(child, pool.env, pool.nice), daemon=True,
                                   name=f"ufg-session-worker-{slot}")  # fmt: skip
        with _one_math_thread():
            self.process.start()
        child.close()
        self.pid = int(self.process.pid or 0)
        self.ready = threading.Event()
        self.alive = True
        self.sessions: set[int] = set()
        self.send_lock = threading.Lock()
        self.replies: dict[int, dict[str, Any]] = {}
        self.replied = threading.Condition()
        self.reader = _Reader(self.conn.fileno(), self._handle)
        self._ended = False
        self._mode_lock = threading.Lock()
        self._loop: Any = None  # the event loop reading the pipe (None: the reader thread)
        self._stop_r, self._stop_w = os.pipe()  # wakes the reader thread to hand the pipe to the loop
        self.thread: threading.Thread | None = None
        loop = pool._loop
        if loop is not None and not loop.is_closed():
            self.attach(loop)
        else:
            self.thread = threading.Thread(target=self._run_thread, name=f"ufg-session-worker-{slot}-reader",
                                           daemon=True)  # fmt: skip
            self.thread.start()

    def send(self, data: bytes) -> bool:
        try:
            with self.send_lock:
                self.conn.send_bytes(data)
            return True
        except (OSError, ValueError):
            return False

    # -- reading ------------------------------------------------------------------------------------------------
    def _handle(self, msg: bytes) -> None:
        kind = msg[:1]
        if kind == b"R":
            self.pool._on_result(msg)
        elif kind == b"c":
            reply = pickle.loads(msg[1:])
            with self.replied:
                self.replies[int(reply["sid"])] = reply
                self.replied.notify_all()
        elif kind == b"h":
            self.ready.set()

    def _run_thread(self) -> None:
        try:
            while True:
                readable, _, _ = select.select([self.reader.fd, self._stop_r], [], [])
                if self._stop_r in readable:
                    return  # the event loop reads the pipe from now on (attach)
                if not self.reader.feed():
                    break
        except Exception:  # a bug here must not leave the sessions hanging: treat it as the worker's end
            log.exception("session worker %s: its reader failed", self.slot)
        self._end()

    def attach(self, loop: Any) -> None:
        """Read the pipe in ``loop`` (``add_reader``) from now on; the reader thread, if any, stops first (what
        it had read but not handled stays in the buffer)."""
        thread = self.thread
        if thread is not None and thread is not threading.current_thread():
            os.write(self._stop_w, b"x")
            thread.join()
        with self._mode_lock:
            if self._ended:
                return
            self._loop = loop

        def add() -> None:
            with self._mode_lock:
                if self._ended:
                    return
            loop.add_reader(self.reader.fd, self._on_readable)
            self._on_readable()  # bytes that came while the thread stopped

        if _in_loop(loop):
            add()
        else:
            loop.call_soon_threadsafe(add)

    def _on_readable(self) -> None:
        try:
            if self.reader.feed():
                return
        except Exception:
            log.exception("session worker %s: its reader failed", self.slot)
        self._end()

    def _end(self) -> None:
        with self._mode_lock:
            if self._ended:
                return
            self._ended = True
            loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                if _in_loop(loop):
                    loop.remove_reader(self.reader.fd)
                else:
                    loop.call_soon_threadsafe(loop.remove_reader, self.reader.fd)
            except (RuntimeError, ValueError):
                pass
        self.alive = False
        self.ready.set()
        with self.replied:
            self.replied.notify_all()
        self.pool._on_lost(self)

    def pump(self, done: Any, timeout: float) -> bool:
        """Wait until ``done()`` for at most ``timeout`` s. Called in the event loop that reads this pipe (a
        session built from a coroutine), the loop cannot read it meanwhile: the pipe is read here."""
        loop = self._loop
        if loop is None or not _in_loop(loop):
            return False

        deadline = time.monotonic() + timeout
        while not done() and not self._ended:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            if select.select([self.reader.fd], [], [], min(left, 0.5))[0] and not self.reader.feed():
                self._end()
        return True

    def wait_ready(self, timeout: float) -> bool:
        self.pump(self.ready.is_set, timeout)
        return self.ready.wait(timeout)

    def wait_reply(self, sid: int, timeout: float) -> dict[str, Any]:
        self.pump(lambda: sid in self.replies, timeout)
        deadline = time.monotonic() + timeout
        with self.replied:
            while sid not in self.replies:
                left = deadline - time.monotonic()
                if not self.alive or left <= 0:
                    raise WorkerError(f"session worker {self.slot} did not build session {sid}")
                self.replied.wait(min(left, 0.5))
            return self.replies.pop(sid)

    def ask_to_stop(self) -> None:
        """``Q`` to a worker that is serving; one still starting (importing) is killed: it holds nothing."""
        if not (self.ready.is_set() and self.send(b"Q")):
            self.process.kill()

    def stop(self, timeout: float = 5.0) -> None:
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout)
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout)
        self._end()
        for fd in (self._stop_r, self._stop_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self.reader.close()
        try:
            self.conn.close()
        except OSError:
            pass


def _context() -> Any:
    """How workers start: ``forkserver`` (default) forks each from one server process that imported the pipeline
    once (``set_forkserver_preload``), so N workers cost one import of the simulator stack, and a fresh worker
    after one died costs a fork, not the imports again; ``UFG_SESSION_WORKER_START=spawn``: each imports it all
    itself (the way before, measured against)."""
    method = os.environ.get("UFG_SESSION_WORKER_START", "forkserver")
    if method not in multiprocessing.get_all_start_methods():
        method = "spawn"
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload([__name__])  # read when the fork server starts (the first worker)
    return ctx


@contextlib.contextmanager
def _one_math_thread() -> Any:
    """One BLAS/OpenMP thread in the process started now (the fork server imports numpy before any worker's
    ``init_worker`` could say so; a worker's small matrices gain nothing from more)."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    before = {k: os.environ.get(k) for k in names}
    for k in names:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)


def _in_loop(loop: Any) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


class SessionWorkerPool(FramePool):
    """``workers`` session worker processes (default: the cores). Hands a :class:`~server.studio.sessions
    .LiveSession`'s frames to its worker (:meth:`schedule`, called by ``LiveSession.submit``; never inline) and
    publishes the results. ``start()`` spawns and warms them in the background; ``close()`` stops them."""

    inline = False

    def __init__(self, workers: int | None = None, env: dict[str, str] | None = None, nice: int = 0,
                 here: int = 0) -> None:  # fmt: skip
        super().__init__(threads=1)
        self.workers = int(workers) if workers else max(1, os.cpu_count() or 1)
        #: sessions the serving process itself may hold (one more slot of the pool; see :meth:`place_here`)
        self.here_limit = max(0, int(here))
        self.here: set[int] = set()
        self.env = dict(env or {})
        self.nice = int(nice)
        self._lock = threading.RLock()
        self._slots: list[_Worker | None] = [None] * self.workers
        self._where: dict[int, _Worker | None] = {}  # session id -> its worker (None: being rebuilt)
        self._lives: dict[int, LiveSession] = {}
        self._inflight: dict[int, KeypointFrame] = {}
        self._waiters: dict[tuple[int, int], tuple[threading.Event, list[FrameUpdate]]] = {}
        self._closed = False
        self._loop: Any = None  # the event loop that reads the workers' pipes (attach); None: reader threads
        self.restarts = 0  # workers started again after one died
        self.rebuilt = 0  # sessions rebuilt on another worker after theirs died

    # -- workers ------------------------------------------------------------------------------------------------
    def start(self, wait: bool = False) -> SessionWorkerPool:
        """Spawn every worker (each imports the simulator and warms the force-closure path, ~2-4 s here);
        ``wait``: until they are ready."""
        with self._lock:
            for i in range(self.workers):
                if self._slots[i] is None:
                    self._slots[i] = _Worker(self, i)
            slots = [w for w in self._slots if w is not None]
        if wait:
            for w in slots:
                w.wait_ready(START_TIMEOUT_S)
        return self

    def attach(self, loop: Any) -> None:
        """Read every worker's pipe in ``loop`` (the server's event loop, ``loop.add_reader``) instead of one
        thread per worker: a result is published, and its reply written to the WebSocket, in the loop that reads
        it, with no thread wake-up between. Workers started later are read there too. ``UFG_SESSION_WORKER_THREADS``
        set (to measure against): the reader threads stay."""
        if os.environ.get("UFG_SESSION_WORKER_THREADS"):
            return
        with self._lock:
            self._loop = loop
            workers = [w for w in self._slots if w is not None]
        for w in workers:
            w.attach(loop)

    def place_here(self, session_id: int) -> bool:
        """Whether a new session runs in the serving process (its pipeline on the in-process frame pool, inline in
        the event loop while its stream is the only one there) rather than in a worker: the serving process is one
        slot of the pool, taken while it holds fewer than :attr:`here_limit` sessions and no worker holds fewer
        (ties go to it: the first session of a quiet server runs as fast as in process by construction). A session
        stays where it was placed until it closes (or, in a worker, until that worker dies)."""
        with self._lock:
            if self._closed or len(self.here) >= self.here_limit:
                return False
            loads = [len(w.sessions) for w in self._slots if w is not None and w.alive]
            if loads and len(self.here) > min(loads):
                return False
            self.here.add(int(session_id))
            return True

    def left_here(self, session_id: int) -> None:
        """A session :meth:`place_here` took was closed (or could not be built)."""
        with self._lock:
            self.here.discard(int(session_id))

    def sessions_per_worker(self) -> dict[str, Any]:
        """What ``GET /api/health`` shows: the workers, their sessions and the restarts."""
        with self._lock:
            slots = [
                {"slot": w.slot, "pid": w.pid, "ready": w.ready.is_set() and w.alive, "sessions": len(w.sessions)}
                for w in self._slots
                if w is not None
            ]
            return {
                "workers": self.workers,
                "in_server": len(self.here),
                "in_server_limit": self.here_limit,
                "per_worker": slots,
                "restarts": self.restarts,
                "rebuilt": self.rebuilt,
                "reader": "event loop" if self._loop is not None else "threads",
            }

    def pids(self) -> list[int]:
        with self._lock:
            return [w.pid for w in self._slots if w is not None and w.alive]

    def worker_of(self, session_id: int) -> int | None:
        """The pid of the worker serving ``session_id`` (None: being rebuilt or not here)."""
        with self._lock:
            w = self._where.get(int(session_id))
            return None if w is None else w.pid

    def _least_loaded(self, ready_first: bool = False) -> _Worker:
        """The worker with the fewest sessions (a dead one's place gets a fresh worker first); ``ready_first``
        (a rebuild): a started one before one still starting."""
        with self._lock:
            if self._closed:
                raise WorkerError("the session workers are stopped")
            for i, w in enumerate(self._slots):
                if w is None or not w.alive:
                    self._slots[i] = _Worker(self, i)
                    if w is not None:
                        self.restarts += 1
            alive = [w for w in self._slots if w is not None and w.alive]
            if ready_first:
                return min(alive, key=lambda w: (not w.ready.is_set(), len(w.sessions), w.slot))
            return min(alive, key=lambda w: (len(w.sessions), not w.ready.is_set(), w.slot))

    def _place(self, sid: int, spec: dict[str, Any], rebuild: bool = False,
               meanwhile: Any = None) -> tuple[_Worker, dict]:  # fmt: skip
        """Build session ``sid`` (``spec``) on the least loaded worker; returns it and the worker's reply.
        ``meanwhile()`` runs once, while the worker builds (this process's own copy of the scene)."""
        for _ in range(3):
            w = self._least_loaded(ready_first=rebuild)
            if not w.wait_ready(START_TIMEOUT_S) or not w.alive:
                continue
            with self._lock:
                w.sessions.add(sid)
            if w.send(b"C" + pickle.dumps({**spec, "sid": sid})):
                if meanwhile is not None:
                    meanwhile()
                    meanwhile = None
                try:
                    return w, w.wait_reply(sid, START_TIMEOUT_S)
                except WorkerError:
                    pass
            with self._lock:
                w.sessions.discard(sid)
        raise WorkerError(f"no session worker could build session {sid}")

    # -- sessions -----------------------------------------------------------------------------------------------
    def create_pipeline(
        self, session_id: int, hand: str, obj: str, calibration: int | str, handedness: str, refine: bool
    ) -> FramePipeline:
        spec = {"hand": hand, "object": obj, "calibration": calibration, "handedness": handedness, "refine": refine}
        desc = load_hand(hand)  # an unknown hand or object fails here, before a worker is asked
        built: list[RemotePipeline] = []

        def local() -> None:  # this process's copy (viewer, capture, hello), compiled while the worker compiles
            scene = build_scene(desc, obj)
            retargeter = Retargeter.for_hand(desc, calibration=calibration, refine=refine)
            built.append(RemotePipeline(scene, retargeter, handedness, self, session_id))

        sid = int(session_id)
        try:
            w, reply = self._place(sid, spec, meanwhile=local)
        except BaseException:
            self._drop(sid)  # the local build failed (the worker's copy, if built, goes too)
            raise
        if "error" in reply:
            self._drop(sid)
            raise WorkerError(f"session {sid} could not be built in its worker: {reply['error']}")
        if not built:
            local()
        pipe = built[0]
        pipe.spec = spec
        with self._lock:
            self._where[sid] = w
        return pipe

    def _drop(self, sid: int) -> None:
        with self._lock:
            holders = [w for w in self._slots if w is not None and sid in w.sessions]
            for w in holders:
                w.sessions.discard(sid)
        for w in holders:
            w.send(b"X" + struct.pack("<I", sid))

    def bind(self, live: LiveSession) -> None:
        with self._lock:
            self._lives[live.id] = live

    def forget(self, live: LiveSession) -> None:
        with self._lock:
            w = self._where.pop(live.id, None)
            self._lives.pop(live.id, None)
            self._inflight.pop(live.id, None)
            if w is not None:
                w.sessions.discard(live.id)
        if w is not None:
            w.send(b"X" + struct.pack("<I", live.id))

    def _send_to(self, sid: int, data: bytes) -> None:
        with self._lock:
            w = self._where.get(sid)
        if w is not None:
            w.send(data)

    def schedule(self, live: LiveSession) -> None:
        """``live`` has a frame waiting and none in flight: send it to its worker (the result's reader sends the
        next one)."""
        with live._cv:
            frame, live._mailbox = live._mailbox, None
            if frame is None or live._closed:
                live._scheduled = False
                live._cv.notify_all()
                return
        with self._lock:
            w = self._where.get(live.id)
            if w is None:  # being rebuilt: the frame waits (newest wins) and goes when the session is back
                with live._cv:
                    if live._mailbox is None:
                        live._mailbox = frame
                return
            self._inflight[live.id] = frame
        hd = 1 if frame.handedness == "left" else 0
        kp = np.ascontiguousarray(frame.keypoints, dtype=np.float64)
        w.send(FRAME_HEAD.pack(b"F", live.id, frame.seq, frame.t, hd) + kp.tobytes())  # a dead one: see _on_lost

    def process_now(self, live: LiveSession, frame: KeypointFrame) -> FrameUpdate:
        """Submit ``frame`` and wait for its update (tests, benchmarks)."""
        done, got = threading.Event(), list[FrameUpdate]()
        with self._lock:
            self._waiters[(live.id, frame.seq)] = (done, got)
        try:
            live.submit(frame)
            if not done.wait(START_TIMEOUT_S):
                raise WorkerError(f"session {live.id}: frame {frame.seq} got no result")
            return got[0]
        finally:
            with self._lock:
                self._waiters.pop((live.id, frame.seq), None)

    def _on_result(self, msg: bytes) -> None:
        _, sid, seq, kind, n_text, n_snap = RESULT_HEAD.unpack_from(msg)
        at = RESULT_HEAD.size
        text = msg[at : at + n_text].decode()
        snap = msg[at + n_text : at + n_text + n_snap]
        with self._lock:
            live = self._lives.get(sid)
            frame = self._inflight.pop(sid, None)
            waiter = self._waiters.get((sid, seq))
        if live is None or frame is None or frame.seq != seq:
            return
        update = RemoteFrameUpdate(live, frame, kind, text, snap, (time.perf_counter() - frame.received) * 1e3,
                                   live.frames_dropped)  # fmt: skip
        pipe = live.pipeline
        with live.lock:
            live.frames_processed += 1
            live.touch()
            live.last_update = update
            if kind in (OK, NONFINITE):
                live.last_good = update
                if isinstance(pipe, RemotePipeline):
                    pipe.last_update = update  # its snapshot, decoded when a capture or a rebuild reads it
                    pipe.restored = None
        live._publish(update)
        if waiter is not None:
            waiter[1].append(update)
            waiter[0].set()
        self._next(live)

    def _next(self, live: LiveSession) -> None:
        with live._cv:
            live._finished_at = time.perf_counter()
            again = live._mailbox is not None and not live._closed
            live._scheduled = again
            live._cv.notify_all()
        if again:
            self.schedule(live)

    def _on_lost(self, dead: _Worker) -> None:
        """``dead``'s pipe closed: tell its sessions' streams, rebuild them elsewhere from their last snapshot."""
        with self._lock:
            if self._closed:
                return
            sids = sorted(dead.sessions)
            dead.sessions.clear()
            lost = {}
            for sid in sids:
                self._where[sid] = None
                lost[sid] = self._inflight.pop(sid, None)
        if not sids:
            return
        log.warning("session worker %s (pid %s) died: rebuilding sessions %s", dead.slot, dead.pid, sids)
        threading.Thread(target=self._rebuild, args=(dead, sids, lost), name="ufg-session-rebuild", daemon=True).start()

    def _rebuild(self, dead: _Worker, sids: list[int], lost: dict[int, KeypointFrame | None]) -> None:
        for sid in sids:
            with self._lock:
                live = self._lives.get(sid)
            if live is None:
                continue
            frame = lost.get(sid)
            live.publish_event(error_message(
                WORKER_LOST,
                f"the worker process of session {sid} stopped; the session goes on from its last frame "
                + (f"(frame {frame.seq} was lost)" if frame is not None else "(no frame was lost)"),
                None if frame is None else frame.seq,
            ))  # fmt: skip
            pipe = live.pipeline
            spec = pipe.rebuild_spec() if isinstance(pipe, RemotePipeline) else {}
            try:
                w, reply = self._place(sid, spec, rebuild=True)
                if "error" in reply:
                    raise WorkerError(str(reply["error"]))
            except Exception:  # nowhere to build it: the session is closed, its row stays
                log.exception("session %s could not be rebuilt after its worker died", sid)
                with live._cv:
                    live._closed = True
                continue
            with self._lock:
                self._where[sid] = w
                self.rebuilt += 1
            with live._cv:  # frames that came meanwhile: the newest waits in the mailbox
                pending = live._mailbox is not None and not live._closed
                live._scheduled = pending
            if pending:
                self.schedule(live)
        with self._lock:  # the dead one's place: a fresh worker for the next sessions
            for i, slot in enumerate(self._slots):
                if slot is dead and not self._closed:
                    self._slots[i] = _Worker(self, i)
                    self.restarts += 1

    def close(self) -> None:
        with self._lock:
            self._closed = True
            workers = [w for w in self._slots if w is not None]
        for w in workers:
            w.ask_to_stop()
        for w in workers:
            w.stop()


def pool_from_settings(settings: Settings) -> SessionWorkerPool | None:
    """The session worker pool ``UFG_SESSION_WORKERS`` asks for (None for 0: the in-process frame pool), started
    in the background (the first session waits only for what is left of the start)."""
    n = int(settings.session_workers)
    if n <= 0:
        return None
    env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
    env["UFG_DATA_DIR"] = str(settings.resolved_data_dir)
    if settings.database_url:
        env["UFG_DATABASE_URL"] = settings.database_url
    return SessionWorkerPool(n, env=env, here=int(settings.session_workers_here)).start()
