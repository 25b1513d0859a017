"""A Python client of the studio: REST calls and the live keypoint stream (``ufg replay``, ``ufg capture``, benches).

    client = StudioClient("http://127.0.0.1:8000", token)
    session = client.create_session("inspire", "bottle_small")
    with client.stream(session["id"]) as stream:
        reply = stream.round_trip(0, keypoints)          # (21, 3) metres -> the server's reply dict
        stats = replay(stream, frames[1:], rate=30, start_seq=1,
                       reopen=lambda: client.stream(session["id"]))   # reopened after a network drop

Latency in :class:`ReplayStats` is the client's round trip (send -> reply received, ms); ``server_ms`` is the server's
own receive -> result time (``latency_ms`` in each reply).
"""

from __future__ import annotations

import contextlib
import json
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Self

import httpx
import numpy as np

from server import stream_codes
from server.errors import UserError

BINARY_FRAME = struct.Struct("<I63f")

try:  # msgspec writes/reads the same JSON ~10x faster than json (the capture venv may not have it: json then)
    import msgspec as _msgspec

    _json_encode = _msgspec.json.Encoder().encode
    _json_decode = _msgspec.json.Decoder().decode

    def _dumps(msg: dict) -> str:
        text = _json_encode(msg)
        # msgspec writes NaN/inf as null; json.dumps writes NaN, which the server answers with its "nan" error
        return text.decode() if b"null" not in text else json.dumps(msg)

    def _loads(text: str | bytes) -> Any:
        return _json_decode(text)

except ImportError:  # pragma: no cover (the studio venv has msgspec)
    _dumps = json.dumps  # type: ignore[assignment]  # the same call; json names its argument obj
    _loads = json.loads  # type: ignore[assignment]  # the same call; json names its argument s


class StudioError(UserError):
    """The studio answered with an error (``status`` = HTTP status, ``code`` = the server's error code)."""

    def __init__(self, message: str, code: str = "studio", status: int = 0) -> None:
        super().__init__(message, code=code)
        self.status = status


class StudioClient:
    """REST client with a bearer token. Every method returns the decoded JSON or raises :class:`StudioError`."""

    def __init__(self, url: str, token: str, timeout: float = 60.0) -> None:
        if not url.startswith(("http://", "https://")):
            raise StudioError(f"--url must start with http:// or https://, got {url!r}", code="bad_url")
        self.url = url.rstrip("/")
        self.token = token
        self.http = httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs: Any) -> Any:
        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise StudioError(f"cannot reach the studio at {self.url}: {exc}", code="unreachable") from None
        if response.status_code >= 400:
            try:
                err = response.json()["error"]
                code, message = err.get("code", "studio"), err.get("message", response.text)
            except (ValueError, KeyError, TypeError):
                code, message = "studio", response.text[:500]
            raise StudioError(
                f"{method} {path}: {response.status_code} {message}", code=code, status=response.status_code
            )
        if response.headers.get("content-type", "").startswith("application/json"):
            return response.json()
        return response.content

    def create_session(
        self,
        hand: str,
        obj: str,
        calibration: int | str = "active",
        handedness: str = "right",
        mode: str = "replay",
    ) -> dict:
        return self.request(
            "POST",
            "/api/sessions",
            json={
                "hand": hand,
                "object": obj,
                "calibration": calibration,
                "handedness": handedness,
                "mode": mode,
            },
        )

    def close_session(self, session_id: int) -> dict:
        return self.request("DELETE", f"/api/sessions/{session_id}")

    def capture(self, session_id: int, note: str = "", wait: bool = False) -> dict:
        """Capture the session's grasp: the stored grasp, its lift verdict still ``pending`` unless ``wait``."""
        params = {"wait": "true"} if wait else None
        return self.request("POST", f"/api/sessions/{session_id}/captures", json={"note": note}, params=params)

    def stream(self, session_id: int, frame: str = "camera", handedness: str = "right") -> StreamConnection:
        ws = self.url.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
        return StreamConnection(
            f"{ws}/api/sessions/{session_id}/stream?token={self.token}&frame={frame}&handedness={handedness}"
        )


def _closed(exc: Any) -> StudioError:
    return StudioError(f"stream closed by the server ({exc.code}: {exc.reason})", code=f"closed_{exc.code}")


class StreamConnection:
    """One WebSocket to a session's stream, read in the calling thread (:mod:`server.ws_socket`: no reader thread
    between the socket and the caller). ``hello`` is the server's first message. Not thread-safe."""

    def __init__(self, url: str, open_timeout: float = 30.0) -> None:
        from server.ws_socket import HandshakeError, connect

        try:
            self.ws = connect(url, open_timeout=open_timeout, max_size=16 * 1024 * 1024)
        except (OSError, HandshakeError) as exc:
            raise StudioError(f"cannot open the stream: {exc}", code="unreachable") from None
        first = self.recv(open_timeout)
        if "hello" not in first:
            raise StudioError(f"the stream did not say hello: {first}", code="protocol")
        self.hello: dict = first["hello"]

    def send(
        self,
        seq: int,
        keypoints: np.ndarray,
        t: float | None = None,
        frame: str | None = None,
        handedness: str | None = None,
        binary: bool = False,
    ) -> None:
        kp = np.asarray(keypoints, dtype=float).reshape(21, 3)
        if binary:
            self.send_raw(BINARY_FRAME.pack(int(seq), *kp.astype(np.float32).ravel().tolist()))
            return
        msg: dict[str, Any] = {"seq": int(seq), "keypoints": kp.tolist()}
        if t is not None:
            msg["t"] = float(t)
        if frame is not None:
            msg["frame"] = frame
        if handedness is not None:
            msg["handedness"] = handedness
        self.send_raw(_dumps(msg))

    def send_raw(self, data: str | bytes) -> None:
        from server.ws_socket import ConnectionClosedError

        try:
            self.ws.send(data)
        except ConnectionClosedError as exc:
            raise _closed(exc) from None
        except OSError as exc:
            raise StudioError(f"stream lost: {exc}", code="closed_None") from None

    def recv(self, timeout: float | None = 30.0) -> dict:
        """The next message from the server (a reply, an error or hello). Raises :class:`StudioError` when the
        server closed the stream (its close code and reason in the message) or nothing came within ``timeout``."""
        msg = self.poll(timeout)
        if msg is None:
            raise StudioError(f"no message from the stream within {timeout} s", code="timeout")
        return msg

    def poll(self, timeout: float | None) -> dict | None:
        """Like :meth:`recv`, but ``None`` when nothing came within ``timeout`` seconds."""
        from server.ws_socket import ConnectionClosedError

        try:
            return _loads(self.ws.recv(timeout=timeout))
        except TimeoutError:
            return None
        except ConnectionClosedError as exc:
            raise _closed(exc) from None

    def round_trip(self, seq: int, keypoints: np.ndarray, timeout: float = 30.0, **kw: Any) -> dict:
        """Send one frame and return the server's reply (or error) for that ``seq``."""
        self.send(seq, keypoints, **kw)
        while True:
            msg = self.recv(timeout)
            if msg.get("seq") == seq or (msg.get("seq") is None and "error" in msg):
                return msg

    @property
    def close_code(self) -> int | None:
        return self.ws.close_code

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- a dropped stream, reopened ---------------------------------------------------------------------------------
FINAL_CLOSES = tuple(f"closed_{code}" for code in stream_codes.FINAL)
"""Stream errors after which connecting again cannot help (:data:`server.stream_codes.FINAL`: stopped, the session
was closed, is not live, is someone else's, the token is refused). Any other loss (a network drop, 1006; 4409 while
the server still holds the dropped connection; no reply within the timeout) is worth reopening the stream for."""

RETRY_S = (1.0, 2.0, 4.0, 8.0, 10.0)
"""Seconds before each new try after the stream dropped (then every 10 s), as the webcam page does."""


def reopen_after_loss(
    exc: StudioError,
    reopen: Callable[[], StreamConnection],
    give_up_s: float,
    log: Callable[[str], None],
    sleep: Callable[[float], None] = time.sleep,
) -> StreamConnection:
    """A new stream after ``exc`` ended the last one: tries ``reopen`` after 1, 2, 4, 8, then every 10 s
    (:data:`RETRY_S`), saying so through ``log``. Raises ``exc`` at once when it is final (:data:`FINAL_CLOSES`),
    and the last error once the stream has been down for ``give_up_s`` seconds."""
    if exc.code in FINAL_CLOSES:
        raise exc
    down_since = time.monotonic()
    attempt, waited = 0, 0.0
    while True:
        wait = RETRY_S[min(attempt, len(RETRY_S) - 1)]
        attempt += 1
        down = max(time.monotonic() - down_since, waited)
        if down + wait > give_up_s:
            raise StudioError(
                f"the stream has been down for {down:.0f} s, giving up (last error: {exc})", code=exc.code
            )
        log(f"stream lost ({exc}): reconnecting in {wait:g} s (attempt {attempt})")
        sleep(wait)
        waited += wait
        try:
            return reopen()
        except StudioError as again:
            if again.code in FINAL_CLOSES:
                raise
            exc = again


@dataclass
class ReplayStats:
    """One replay: frames sent, replies, errors, frames in force closure, round-trip latency percentiles (ms);
    ``reconnects``: how often a dropped stream was reopened, ``resent``: frames sent again after a reopen (sent
    before the drop, no reply yet)."""

    sent: int = 0
    replies: int = 0
    errors: int = 0
    force_closure: int = 0
    max_epsilon: float = 0.0
    dropped: int = 0
    wall_s: float = 0.0
    reconnects: int = 0
    resent: int = 0
    latency_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)

    def percentile(self, q: float, server: bool = False) -> float:
        values = self.server_ms if server else self.latency_ms
        return float(np.percentile(values, q)) if values else float("nan")

    @property
    def rate(self) -> float:
        return self.replies / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "sent": self.sent,
            "replies": self.replies,
            "errors": self.errors,
            "force_closure_frames": self.force_closure,
            "max_epsilon": self.max_epsilon,
            "dropped": self.dropped,
            "reconnects": self.reconnects,
            "resent": self.resent,
            "wall_s": round(self.wall_s, 4),
            "frames_per_s": round(self.rate, 2),
            "latency_ms_p50": self.percentile(50),
            "latency_ms_p99": self.percentile(99),
            "server_ms_p50": self.percentile(50, True),
            "server_ms_p99": self.percentile(99, True),
        }


def replay(
    stream: StreamConnection,
    frames: Iterable[np.ndarray],
    rate: float | None = 30.0,
    on_reply: Callable[[dict], None] | None = None,
    binary: bool = False,
    start_seq: int = 0,
    reopen: Callable[[], StreamConnection] | None = None,
    give_up_s: float = 60.0,
    log: Callable[[str], None] = lambda line: None,
) -> ReplayStats:
    """Stream ``frames`` ((21, 3) metres each). ``rate`` frames/s paces the frames; replies are read as they come
    in between (one thread); ``rate=None`` sends each frame after the previous reply (as fast as the server answers).
    ``on_reply`` gets every reply or error message.

    With ``reopen`` (a function that opens a new stream to the same session), a stream that drops is reopened
    (:func:`reopen_after_loss`: backoff, ``log`` says so, :data:`FINAL_CLOSES` and ``give_up_s`` seconds down
    raise) and the replay goes on from the first frame after the last one answered: a recording is data, so the
    frames in flight at the drop are sent again (``resent``) and the pacing restarts from there. The streams it
    opens itself it closes; ``stream`` stays the caller's."""
    if rate is not None and not rate > 0:
        raise StudioError(f"--rate must be > 0 frames/s, got {rate}", code="bad_rate")
    frames = [np.asarray(f, dtype=float) for f in frames]
    stats = ReplayStats()
    sent_at: dict[int, float] = {}
    answered = [start_seq - 1]  # the highest seq with a reply or an error of its own
    t_start = time.perf_counter()

    def account(msg: dict) -> None:
        seq = msg.get("seq")
        if isinstance(seq, int):
            answered[0] = max(answered[0], seq)
        if "error" in msg:
            stats.errors += 1
        elif "q" in msg:
            stats.replies += 1
            stats.force_closure += bool(msg.get("force_closure"))
            stats.max_epsilon = max(stats.max_epsilon, float(msg.get("epsilon") or 0.0))
            stats.dropped = int(msg.get("dropped", 0))
            stats.server_ms.append(float(msg.get("latency_ms", 0.0)))
            if seq in sent_at:
                stats.latency_ms.append((time.perf_counter() - sent_at.pop(seq)) * 1e3)
        if on_reply is not None:
            on_reply(msg)

    def send(st: StreamConnection, i: int) -> None:
        seq = start_seq + i
        sent_at[seq] = time.perf_counter()
        st.send(seq, frames[i], binary=binary)
        stats.sent += 1

    def run(st: StreamConnection, first: int) -> None:
        """Frames ``first`` on, to the last reply (raises :class:`StudioError` when the stream is lost)."""
        msg: dict | None  # a reply; st.poll gives None when none came in time
        if rate is None:
            for i in range(first, len(frames)):
                seq = start_seq + i
                send(st, i)
                while True:
                    msg = st.recv()
                    account(msg)
                    if msg.get("seq") == seq or (msg.get("seq") is None and "error" in msg):
                        break
            return
        period = 1.0 / rate
        last_seq = start_seq + len(frames) - 1
        t0 = time.perf_counter() - first * period
        i = first
        # One thread sends on schedule and reads replies in between (waiting in poll() until the next send is
        # due), so a reply is read by the thread that measures it, without a hand-off.
        while True:
            now = time.perf_counter()
            if i < len(frames):
                due = t0 + i * period
                if now >= due:
                    send(st, i)
                    i += 1
                    continue
                msg = st.poll(due - now)
                if msg is None:
                    continue
            else:
                msg = st.poll(2.0)
                if msg is None:
                    return  # the last frames were dropped as stale: nothing more will come
            account(msg)
            if i >= len(frames) and msg.get("seq") == last_seq:
                return

    current, own = stream, None
    try:
        while True:
            first = answered[0] - start_seq + 1
            try:
                run(current, max(0, first))
                break
            except StudioError as exc:
                if reopen is None:
                    raise
                if own is not None:
                    with contextlib.suppress(Exception):  # already broken
                        own.close()
                    own = None
                current = own = reopen_after_loss(exc, reopen, give_up_s, log)
                stats.reconnects += 1
                resume = answered[0] - start_seq + 1
                stats.resent += sum(1 for seq in sent_at if seq >= start_seq + resume)
                sent_at.clear()
                log(f"stream open again: replaying from frame {resume} of {len(frames)}")
    finally:
        if own is not None:
            own.close()
    stats.wall_s = time.perf_counter() - t_start
    return stats
