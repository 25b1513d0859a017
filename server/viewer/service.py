"""The viser server of the studio: one per API process, on its own port, one :class:`ViewerClient` per browser tab.

``start_viewer(app_state, settings)`` is what ``ufg serve``'s lifespan calls (in a thread): it starts viser on
``settings.host:settings.viewer_port`` (viser silently takes the next free port when that one is busy: the port in use
is ``StudioViewer.port`` / ``app_state.viewer_url``), creates a studio for every tab that connects, and runs one
render thread that draws each tab's newest frame at most ``fps`` times a second. viser has no authentication: every
action of a tab is authorised from the token signed in on that tab (:mod:`server.viewer.actions`). A page embedding
the viewer signs its tab in with a one-time code in the websocket's path (:data:`SIGNIN_PATH`).

Public: :func:`start_viewer`, :class:`StudioViewer`, :func:`signin_code_of`, :data:`SIGNIN_PATH`.
"""

from __future__ import annotations

import logging
import threading
import time
import urllib.parse
from typing import TYPE_CHECKING, Any

from server.core.config import Settings
from server.studio.sessions import LiveSession
from server.studio.signin_codes import looks_like_code
from server.studio.state import StudioState
from server.viewer.client import ViewerClient
from server.viewer.stored import forget_scenes

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)


SIGNIN_PATH = "/signin/"
"""A viewer tab opened at ``?websocket=ws://<viewer>/signin/<code>`` connects its websocket to that path: the
one-time sign-in code (``POST /api/me/viewer-code``) of the page that embeds it, which signs the tab in as that
page's user without a token ever typed or shown (``web/studio.html``)."""


def signin_code_of(server: Any, client_id: int) -> str:
    """The sign-in code in a connection's websocket path (:data:`SIGNIN_PATH`), or ``""``. viser keeps the
    websocket connections by client id (``_websock_server._live_connections``, set before the connect callbacks run);
    without them (another viser) nothing is read and the tab signs in by hand as before."""
    try:
        conn = server._websock_server._live_connections[client_id]
        path = str(conn.request.path)
    except (AttributeError, KeyError, TypeError):
        return ""
    path = path.split("?", 1)[0]
    if not path.startswith(SIGNIN_PATH):
        return ""
    code = urllib.parse.unquote(path[len(SIGNIN_PATH):]).strip("/")
    return code if looks_like_code(code) else ""


class StudioViewer:
    """The running viewer: ``server`` (``viser.ViserServer``), ``clients`` (client id -> :class:`ViewerClient`),
    ``port``, ``url``. :meth:`stop` shuts viser and the render thread down."""

    def __init__(
        self, app_state: StudioState, host: str = "127.0.0.1", port: int = 8080, api_url: str = "", fps: float = 30.0
    ) -> None:
        import viser  # lazily: ~0.5-1.4 s, paid only by a process that starts the viewer

        self.app_state = app_state
        self.fps = float(fps)
        self.server = viser.ViserServer(host=host, port=int(port), label="UFG Studio", verbose=False)
        self.host = host
        self.port = int(self.server.get_port())
        self.url = f"http://{host}:{self.port}"
        self.api_url = api_url
        self.clients: dict[int, ViewerClient] = {}
        self._clients_lock = threading.Lock()
        self._stop = threading.Event()
        self.render_cpu_s = 0.0  # CPU time the render thread spent drawing (seconds), for benchmarks
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        sessions = getattr(app_state, "sessions", None)
        if sessions is not None:
            sessions.on_create(self._session_created)
            sessions.on_close(self._session_closed)
            sessions.on_parts_changed(self._parts_changed)
        self._thread = threading.Thread(target=self._render_loop, name="ufg-viewer-render", daemon=True)
        self._thread.start()

    def _connect(self, client: viser.ClientHandle) -> None:
        studio = ViewerClient(self.app_state, client, links={"api": self.api_url, "viewer": self.url})
        with self._clients_lock:
            self.clients[client.client_id] = studio
        code = signin_code_of(self.server, client.client_id)
        if code:  # a page that embeds the viewer signed it in with its own session (the one-screen page)
            studio.sign_in_with_code(code)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._clients_lock:
            studio = self.clients.pop(client.client_id, None)
        if studio is not None:
            studio.close()

    def _studios(self) -> list[ViewerClient]:
        with self._clients_lock:
            return list(self.clients.values())

    def _session_created(self, live: LiveSession) -> None:
        """A session was opened anywhere (REST, ``ufg replay``, the capture page, another tab): every tab of its
        owner that follows new sessions switches to it; other signed-in tabs list it."""
        for studio in self._studios():
            threading.Thread(
                target=studio.session_opened, args=(live,), daemon=True, name="ufg-viewer-follow"
            ).start()

    def _session_closed(self, live: LiveSession) -> None:
        for studio in self._studios():
            studio.session_closed(live)

    def _parts_changed(self, _object_name: str) -> None:
        """An object's functional parts were edited: the cached review scenes are dropped (the next review builds
        its scene with the new parts); live sessions redraw their boxes from their next frame on."""
        forget_scenes()

    def _render_loop(self) -> None:
        while not self._stop.is_set():
            period = 1.0 / max(self.fps, 1e-3)
            start = time.perf_counter()
            cpu = time.thread_time()
            with self._clients_lock:
                studios = list(self.clients.values())
            for studio in studios:
                try:
                    studio.tick()
                except Exception:
                    log.exception("viewer: drawing a frame failed")
            self.render_cpu_s += time.thread_time() - cpu
            self._stop.wait(max(0.0, period - (time.perf_counter() - start)))

    def wait_for_clients(self, n: int = 1, timeout: float = 30.0) -> list[ViewerClient]:
        """Block until ``n`` tabs are connected (tests, tools); returns them."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._clients_lock:
                if len(self.clients) >= n:
                    return list(self.clients.values())
            time.sleep(0.05)
        raise TimeoutError(f"{n} viewer client(s) did not connect within {timeout} s")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with self._clients_lock:
            studios = list(self.clients.values())
            self.clients.clear()
        for studio in studios:
            studio.close()
        self.server.stop()


def start_viewer(app_state: StudioState, settings: Settings) -> StudioViewer:
    """Start the studio's viser server on ``app_state`` (the :class:`~server.studio.StudioState` the API serves as
    ``app.state``); it learns of sessions and part edits from the registry's events (``on_create``, ``on_close``,
    ``on_parts_changed``), never from a call by the API. Sets
    ``app_state.viewer`` (the :class:`StudioViewer`) and ``app_state.viewer_url``. Returns at once (viser serves from
    its own threads); call ``app_state.viewer.stop()`` on shutdown."""
    viewer = StudioViewer(
        app_state,
        host=settings.host,
        port=int(settings.viewer_port),
        api_url=settings.api_public_url,
    )
    app_state.viewer = viewer
    app_state.viewer_url = settings.viewer_url_for(viewer.port)
    return viewer
