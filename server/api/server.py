"""Run the studio app under uvicorn: in the foreground (``ufg serve``) or in a background thread (tests, benchmarks).

``ServerThread(app, host, port)`` starts a real uvicorn server on its own event loop in a daemon thread; use it as a
context manager (``with ServerThread(create_app(settings)) as srv: srv.url``). ``port=0`` picks a free port.
"""

from __future__ import annotations

import socket
import threading
import time
from typing import Any, Self

import uvicorn


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def uvicorn_config(app: Any, host: str, port: int, log_level: str = "warning") -> uvicorn.Config:
    """The uvicorn settings the studio runs with (WebSocket messages up to 16 MiB reach the stream, which answers
    oversize frames with an error instead of dropping the connection)."""
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        ws_max_size=16 * 1024 * 1024,
        ws_ping_interval=20.0,
        ws_ping_timeout=20.0,
        lifespan="on",
        access_log=False,
    )


class ServerThread:
    """A uvicorn server in a daemon thread; ``url`` / ``ws_url`` once started."""

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning") -> None:
        self.app = app
        self.host = host
        self.port = port or free_port(host)
        self.server = uvicorn.Server(uvicorn_config(app, host, self.port, log_level))
        self.server.install_signal_handlers = lambda: None  # type: ignore[attr-defined]  # uvicorn: a method of Server in some versions
        self._thread = threading.Thread(target=self.server.run, name="ufg-uvicorn", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self, timeout: float = 60.0) -> Self:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive():
                raise RuntimeError("the studio server failed to start (see the log above)")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the studio server did not start within {timeout} s")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 20.0) -> None:
        self.server.should_exit = True
        self._thread.join(timeout)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
