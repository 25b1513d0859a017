"""The studio harness the API, stream and server tests share (this module holds no tests).

``running_studio(data_dir, db_url=None)`` starts the real app under a real uvicorn server on 127.0.0.1 (a free port,
its own thread) on a real SQLite file in ``data_dir`` (or on ``db_url``, migrated first), and creates one user per
role plus a second annotator. ``Studio.http(role)`` is an httpx client with that user's token; ``Studio.feed(id)``
pushes real recorded keypoint frames through a live session's pipeline (in-process, as the stream would).
``start_serve(data, port, log)`` runs ``ufg serve`` itself as a subprocess and waits until it answers.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import require_shared

from server.client import StreamConnection

ROLES = ("annotator", "reviewer", "admin")
RECORDING = ("human", "recorded_keypoints", "human_joint_right.npy")


def recorded_frames() -> np.ndarray:
    """The 621 real recorded right-hand frames (T, 21, 3) metres."""
    return np.load(require_shared(*RECORDING))


@dataclass
class Studio:
    url: str
    ws_url: str
    app: object
    server: object = None  # the ServerThread (uvicorn) serving ``app``
    tokens: dict[str, str] = field(default_factory=dict)
    user_ids: dict[str, int] = field(default_factory=dict)

    def http(self, who: str | None = None, token: str | None = None) -> httpx.Client:
        headers = {}
        if who is not None:
            headers["Authorization"] = f"Bearer {self.tokens[who]}"
        elif token is not None:
            headers["Authorization"] = f"Bearer {token}"
        return httpx.Client(base_url=self.url, headers=headers, timeout=120)

    def new_session(self, who: str = "annotator", hand: str = "inspire", obj: str = "bottle_small") -> int:
        with self.http(who) as c:
            r = c.post("/api/sessions", json={"hand": hand, "object": obj})
            assert r.status_code == 201, r.text
            return r.json()["id"]

    def feed(self, session_id: int, frames: np.ndarray) -> object:
        """Process ``frames`` through the live session in this thread; returns the last update."""
        from server.studio.sessions import KeypointFrame

        live = self.app.state.sessions.get(session_id)
        base = live.frames_processed + 1000 * (live.frames_processed + 1)
        update = None
        for i, kp in enumerate(frames):
            update = live.process_now(KeypointFrame(seq=base + i, keypoints=np.asarray(kp, dtype=float)))
        return update

    def stream(self, session_id: int, who: str = "annotator") -> StreamConnection:
        """The session's keypoint stream, opened with ``who``'s token."""
        return StreamConnection(f"{self.ws_url}/api/sessions/{session_id}/stream?token={self.tokens[who]}")

    def capture(self, session_id: int, who: str = "annotator", wait: bool = True) -> dict:
        """Capture from the session; ``wait`` (default): the reply once the lift verdict is stored, as the tests
        that check it want (``wait=False``: the acknowledged capture, its verdict pending)."""
        with self.http(who) as c:
            params = {"wait": "true"} if wait else None
            r = c.post(f"/api/sessions/{session_id}/captures", json={}, params=params)
            assert r.status_code == 201, r.text
            return r.json()


def start_serve(data: Path, port: int, log: Path, launcher: list[str] | None = None) -> subprocess.Popen:
    """``ufg serve --port PORT --no-viewer --log-level warning`` as a subprocess on the embedded database in ``data``,
    its output appended to ``log``; returns once ``/api/health`` answers (AssertionError with the log when it exits
    or is not up within 120 s). ``launcher``: the command before ``serve`` (default ``python -m server.cli``)."""
    env = {**os.environ, "UFG_DATA_DIR": str(data), "UFG_VIEWER": "0"}
    env.pop("UFG_DATABASE_URL", None)
    cmd = [*(launcher or [sys.executable, "-m", "server.cli"]), "serve", "--port", str(port), "--no-viewer",
           "--log-level", "warning"]  # fmt: skip
    with open(log, "ab") as out:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=Path(__file__).parents[1])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"ufg serve exited with {proc.returncode}:\n{log.read_text()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"ufg serve did not come up:\n{log.read_text()}")


def wait_export(client: httpx.Client, job: int, timeout_s: float = 30.0) -> dict:
    """Poll ``GET /api/exports/{job}`` until the job is done or failed (or ``timeout_s``); its last view."""
    deadline = time.monotonic() + timeout_s
    while True:
        view = client.get(f"/api/exports/{job}").json()
        if view["status"] in ("done", "failed") or time.monotonic() > deadline:
            return view
        time.sleep(0.05)


@contextlib.contextmanager
def running_studio(data_dir: Path, db_url: str | None = None, env: dict[str, str] | None = None) -> Iterator[Studio]:
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.queries import create_user
    from server.api import create_app
    from server.api.server import ServerThread
    from server.core.config import get_settings

    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("UFG_DATA_DIR", str(data_dir))
            mp.setenv("UFG_VIEWER", "0")
            for key, value in (env or {}).items():  # settings of the test's own (UFG_SESSION_WORKERS, ...)
                mp.setenv(key, value)
            if db_url:
                mp.setenv("UFG_DATABASE_URL", db_url)
                from annotation_db.migrate import upgrade

                engine = make_engine(db_url)
                upgrade(engine)
                engine.dispose()
            else:
                mp.delenv("UFG_DATABASE_URL", raising=False)
            settings = get_settings(fresh=True)
            app = create_app(settings, viewer=False)
            with ServerThread(app) as srv:
                studio = Studio(url=srv.url, ws_url=srv.ws_url, app=app, server=srv)
                studio.tokens["admin"] = app.state.admin_token
                with session_scope(app.state.engine) as s:
                    for name, role in (
                        ("annotator", "annotator"),
                        ("annotator2", "annotator"),
                        ("reviewer", "reviewer"),
                    ):
                        user, studio.tokens[name] = create_user(s, name, role)
                        studio.user_ids[name] = user.id
                yield studio
    finally:
        get_settings(
            fresh=True
        )  # after the environment is restored: no later test sees this studio's folders


def drop_stream_connections(server) -> int:
    """Reset every open WebSocket of ``server`` (a ``server.api.server.ServerThread``; ``transport.abort()`` in its
    event loop): what a dropped network looks like to a client (close code 1006, no close frame). Returns how many
    were reset."""
    from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

    conns = [c for c in list(server.server.server_state.connections)
             if isinstance(c, WebSocketsSansIOProtocol) and c.transport is not None]  # fmt: skip
    for c in conns:
        c.loop.call_soon_threadsafe(c.transport.abort)
    return len(conns)
