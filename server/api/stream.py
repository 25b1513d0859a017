"""The live keypoint stream: ``WebSocket /api/sessions/{id}/stream`` (protocol in ``docs/api.md``).

Connect with ``?token=ufg_...`` (or an ``Authorization: Bearer`` header, or send ``{"token": "..."}`` as the first
message within 10 s). The server first sends ``{"hello": {...}}`` (session, hand, joint and actuator names, the
binary layout), then, per processed frame, the pipeline's reply (``FrameUpdate.to_message``). Client frames:

- JSON ``{"seq": int, "t": float, "keypoints": [[x, y, z] x 21], "frame": "camera"|"world"|"wrist",
  "handedness": "right"|"left"}`` (metres, MediaPipe order; ``t``, ``frame`` and ``handedness`` optional);
- binary, little-endian: ``uint32 seq`` + ``63 float32`` (the 21 keypoints' x, y, z): exactly 256 bytes; frame and
  handedness come from the query (``?frame=camera&handedness=right``) or a ``{"config": {...}}`` message.

Rules: ``seq`` must increase; a frame whose ``seq`` is not above the last accepted one is *rejected* with an error
(``out_of_order``) and not processed. A bad frame (not JSON, wrong shape, NaN/inf, over 1 MiB, ...) gets
``{"seq": ..., "error": {"code", "reason"}}`` and the stream goes on. Under load only the newest waiting frame is
processed (``dropped`` in each reply counts the skipped ones). One owner per session: a second connection is closed
with code 4409. Close codes: 4401 no/bad token, 4403 not your session, 4404 no such live session, 4409 already
streamed, 1001 session closed by its owner.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import struct
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool

from server.api.deps import CurrentUser, Studio, user_for_token
from server.errors import UserError
from server.stream_codes import (
    CLOSE_BUSY,
    CLOSE_FORBIDDEN,
    CLOSE_GOING_AWAY,
    CLOSE_NOT_FOUND,
    CLOSE_UNAUTHORIZED,
)
from server.studio.sessions import FrameUpdate, KeypointFrame, LiveSession
from server.studio.stream_text import encode, error_message

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine

    from server.core.config import Settings

router = APIRouter(tags=["stream"])
log = logging.getLogger("ufg.stream")

MAX_FRAME_BYTES = 1 << 20
BINARY_FRAME = struct.Struct("<I63f")  # seq + 21 x (x, y, z), 256 bytes
FRAMES = ("camera", "world", "wrist")
HANDEDNESS = ("right", "left")
AUTH_TIMEOUT_S = 10.0
OUTBOX_LIMIT = 16


class FrameError(UserError):
    """A keypoint frame the stream cannot use (``code`` in the error reply)."""


_decode = msgspec.json.Decoder().decode


def decode_json(text: str) -> Any:
    """A text message -> its JSON value (msgspec: ~5x faster than ``json.loads`` on a keypoint frame; ``json``
    for what msgspec refuses, so ``NaN`` / ``Infinity`` literals still reach the frame check and get the ``nan``
    error); :class:`FrameError` ``bad_json`` when it is not JSON."""
    try:
        try:
            return _decode(text)
        except msgspec.DecodeError:
            pass
        try:
            return json.loads(text)
        except ValueError:
            raise FrameError("not JSON: send a JSON object or a 256-byte binary frame", code="bad_json") from None
    except RecursionError:  # "[" * 1000 + "]" * 1000: 2 KB nested past both decoders' stack
        raise FrameError(
            "JSON nested too deeply: a frame is an object of seq, t and 21 [x, y, z] points", code="bad_json"
        ) from None


def parse_json_frame(data: Any, defaults: dict[str, str]) -> KeypointFrame:
    """A decoded JSON message -> :class:`KeypointFrame`; :class:`FrameError` names what is wrong."""
    if not isinstance(data, dict):
        raise FrameError("a frame must be a JSON object with seq and keypoints", code="bad_frame")
    seq = data.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0 or seq > 2**53:
        raise FrameError(f"seq must be a non-negative integer up to 2^53, got {_short(seq)}", code="bad_seq")
    kp = data.get("keypoints")
    arr = None
    if isinstance(kp, list) and len(kp) == 21:
        try:
            arr = np.array(kp, dtype=float)
        except (TypeError, ValueError, RecursionError):
            arr = None
        except OverflowError:  # an integer of hundreds of digits: no float holds it
            raise FrameError("keypoints hold a number too large for a float (metres)", code="nan") from None
    if arr is None or arr.shape != (21, 3):
        raise FrameError(
            "keypoints must be 21 points of [x, y, z] numbers (metres, MediaPipe order)", code="shape"
        )
    t = data.get("t", 0.0)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not _finite(t):
        raise FrameError(f"t must be a finite number of seconds, got {_short(t)}", code="bad_time")
    frame = data.get("frame", defaults["frame"])
    handedness = data.get("handedness", defaults["handedness"])
    return _frame(seq, arr, float(t), frame, handedness)


def _finite(x: float) -> bool:
    """Whether ``x`` is a finite float (an int of 400 digits is not: ``float()`` overflows)."""
    try:
        return bool(np.isfinite(float(x)))
    except OverflowError:
        return False


def _echoable(seq: Any) -> bool:
    """Whether an error reply may carry ``seq`` back (a plain integer in the stream's range)."""
    return isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= 2**53


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error reply never echoes a client's megabyte back."""
    try:
        text = repr(value)
    except ValueError:  # an int past Python's 4300-digit str limit
        return f"an integer of more than {limit} digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def parse_binary_frame(data: bytes, defaults: dict[str, str]) -> KeypointFrame:
    if len(data) != BINARY_FRAME.size:
        raise FrameError(
            f"a binary frame is {BINARY_FRAME.size} bytes (uint32 seq + 63 float32, little-endian), got {len(data)}",
            code="shape",
        )
    values = BINARY_FRAME.unpack(data)
    return _frame(
        values[0],
        np.array(values[1:], dtype=float).reshape(21, 3),
        0.0,
        defaults["frame"],
        defaults["handedness"],
    )


def _frame(seq: int, kp: np.ndarray, t: float, frame: Any, handedness: Any) -> KeypointFrame:
    if not np.all(np.isfinite(kp)):
        raise FrameError("keypoints contain NaN or infinity", code="nan")
    if frame not in FRAMES:
        raise FrameError(f"frame must be one of {', '.join(FRAMES)}, got {_short(frame)}", code="bad_frame_name")
    if handedness not in HANDEDNESS:
        raise FrameError(f"handedness must be 'right' or 'left', got {_short(handedness)}", code="handedness")
    return KeypointFrame(seq=int(seq), keypoints=kp, t=t, frame=frame, handedness=handedness)


def hello_message(live: LiveSession) -> dict[str, Any]:
    scene = live.pipeline.scene
    return {
        "hello": {
            "session": live.id,
            "hand": live.hand,
            "object": live.object,
            "calibration_version": live.calibration_version,
            "joint_names": list(scene.hand.joint_names),
            "actuator_names": list(scene.hand.actuator_names),
            "binary_frame": {
                "bytes": BINARY_FRAME.size,
                "layout": "<I63f",
                "fields": "seq, 21 x (x, y, z) metres",
            },
            "units": {"length": "m", "angle": "rad", "force": "N", "latency": "ms", "quaternion": "wxyz"},
        }
    }


async def _authenticate(ws: WebSocket, engine: Engine) -> tuple[CurrentUser | None, str]:
    token = ws.query_params.get("token")
    if not token:
        header = ws.headers.get("authorization", "")
        scheme, _, value = header.partition(" ")
        token = value.strip() if scheme.lower() == "bearer" else None
    if not token:
        try:
            first = await asyncio.wait_for(ws.receive_text(), AUTH_TIMEOUT_S)
            token = json.loads(first).get("token")
        except (TimeoutError, ValueError, AttributeError, KeyError, RuntimeError):  # RecursionError included
            token = None
        if not isinstance(token, str):
            token = None
    try:
        return await run_in_threadpool(user_for_token, engine, token), ""
    except UserError as exc:
        return None, str(exc)


@router.websocket("/api/sessions/{session_id}/stream")
async def stream(ws: WebSocket, session_id: int, studio: Studio) -> None:
    await ws.accept()
    user, why = await _authenticate(ws, studio.engine)
    if user is None:
        await ws.close(CLOSE_UNAUTHORIZED, why[:120] or "unauthorized")
        return
    live = studio.sessions.find(session_id)
    if live is None or live.closed:
        await ws.close(CLOSE_NOT_FOUND, f"no live session {session_id}")
        return
    if live.owner_id != user.id and not user.at_least("admin"):
        await ws.close(CLOSE_FORBIDDEN, f"session {session_id} belongs to another annotator")
        return
    if not live.claim_stream(ws):
        await ws.close(CLOSE_BUSY, f"session {session_id} is already being streamed to by another connection")
        return
    try:
        await _serve(ws, live, studio.settings)
    finally:
        live.release_stream(ws)


async def _serve(ws: WebSocket, live: LiveSession, settings: Settings | None) -> None:
    loop = asyncio.get_running_loop()
    outbox: asyncio.Queue[str | None] = asyncio.Queue()  # None: the end of the stream

    def put(message: dict[str, Any] | str | None) -> None:
        if message is not None and outbox.qsize() >= OUTBOX_LIMIT:  # a client that does not read: drop the oldest
            outbox.get_nowait()
        outbox.put_nowait(message if message is None or isinstance(message, str) else encode(message))

    here = threading.get_ident()  # the loop's thread

    def on_update(update: FrameUpdate) -> None:
        text = update.encoded()  # in the thread that processed it, or in this loop (read from a session worker)
        if threading.get_ident() == here:  # a session worker's result read by this loop (SessionWorkerPool.attach),
            loop.call_soon(put, text)  # or an inline frame: no self-pipe wake-up, and after any reply still queued
        else:
            loop.call_soon_threadsafe(put, text)

    def on_event(message: dict[str, Any]) -> None:  # a capture's lift verdict (server/studio/lifts.py)
        loop.call_soon_threadsafe(put, encode(message))

    unsubscribe = live.subscribe(on_update)
    unsubscribe_events = live.subscribe_events(on_event)
    sender = asyncio.create_task(_send_loop(ws, outbox, live))
    watcher = asyncio.create_task(_watch_closed(live, put))
    defaults = {
        "frame": ws.query_params.get("frame", "camera"),
        "handedness": ws.query_params.get("handedness", live.handedness),
    }
    last_seq = -1
    inline = bool(getattr(settings, "stream_inline", True))
    try:
        put(hello_message(live))
        while not live.closed:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            text, data = message.get("text"), message.get("bytes")
            seq = None
            try:
                size = len(text.encode() if text is not None else data or b"")
                if size > MAX_FRAME_BYTES:
                    raise FrameError(
                        f"frame of {size} bytes is over the {MAX_FRAME_BYTES} byte limit", code="too_large"
                    )
                if text is not None:
                    doc = decode_json(text)
                    if isinstance(doc, dict) and "config" in doc and "keypoints" not in doc:
                        _configure(defaults, doc["config"])
                        continue
                    if isinstance(doc, dict) and "token" in doc and "keypoints" not in doc:
                        raise FrameError(
                            "this stream is already signed in: a {\"token\"} message is read only as the first "
                            "message of a connection (to sign in as someone else, connect again)",
                            code="already_signed_in",
                        )
                    seq = doc.get("seq") if isinstance(doc, dict) else None
                    frame = parse_json_frame(doc, defaults)
                else:
                    frame = parse_binary_frame(data or b"", defaults)
                seq = frame.seq
                if frame.seq <= last_seq:
                    raise FrameError(
                        f"seq {frame.seq} is not after the last accepted seq {last_seq}: frame rejected",
                        code="out_of_order",
                    )
                last_seq = frame.seq
                live.submit(frame, inline=inline and live.alone)
            except UserError as exc:
                put(error_message(exc.code, str(exc), seq if _echoable(seq) else None))
            except Exception as exc:  # a bug: answered and logged, the stream goes on (a drop would lose the session's feed)
                log.exception("session %s: a frame failed", live.id)
                put(error_message("internal", f"the frame could not be processed ({type(exc).__name__}): a bug"))
    except WebSocketDisconnect:
        pass
    finally:
        unsubscribe()
        unsubscribe_events()
        watcher.cancel()
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await watcher
    if live.closed:
        try:
            await ws.close(CLOSE_GOING_AWAY, "session closed")
        except RuntimeError:
            pass


def _configure(defaults: dict[str, str], config: Any) -> None:
    if not isinstance(config, dict):
        raise FrameError("config must be an object {frame, handedness}", code="bad_config")
    if "frame" in config:
        if config["frame"] not in FRAMES:
            raise FrameError(f"frame must be one of {', '.join(FRAMES)}", code="bad_frame_name")
        defaults["frame"] = config["frame"]
    if "handedness" in config:
        if config["handedness"] not in HANDEDNESS:
            raise FrameError("handedness must be 'right' or 'left'", code="handedness")
        defaults["handedness"] = config["handedness"]


async def _send_loop(ws: WebSocket, outbox: asyncio.Queue, live: LiveSession) -> None:
    """Send the outbox in order; ``None`` (put by :func:`_watch_closed`) closes the socket (1001, session closed)."""
    while True:
        message = await outbox.get()
        if message is None:
            try:
                await ws.close(CLOSE_GOING_AWAY, "session closed")
            except RuntimeError:
                pass
            return
        await ws.send_text(message)


async def _watch_closed(live: LiveSession, put: Callable[[Any], None], period_s: float = 0.5) -> None:
    """Tell the send loop (``None``) when the session's owner closes it; polled, so replies never wait on a timer."""
    while not live.closed:
        await asyncio.sleep(period_s)
    put(None)
