"""The studio's FastAPI application: ``create_app(settings=None)``, the HTTP and WebSocket adapter on the studio.

The lifespan starts the application layer (``server.studio.open_studio``: the database, hands and objects, the first
admin, the live-session registry, lift workers, watchers, backups) and makes its :class:`server.studio.StudioState`
``app.state``, which routes and the stream take as ``studio: server.api.deps.Studio``. It then starts
the viser viewer, the other adapter on the same state (``server.viewer.start_viewer(state, settings)``; viser serves
its own port from its own thread). On shutdown ``server.studio.close_studio`` stops every live session and worker.

``app.state`` (a :class:`~server.studio.StudioState`): ``settings``, ``engine``, ``sessions``
(:class:`server.studio.sessions.SessionRegistry`), ``startup`` (:class:`server.studio.core.StartupReport`),
``admin_token`` (the first admin's token on a fresh database, else None), ``lifts``, ``parts_watch``,
``session_reaper``, ``proposal_jobs``, ``viewer`` (what ``start_viewer`` returned) and ``viewer_url``,
``export_threads``, ``signin_codes`` (the viewer's one-time sign-in codes,
:class:`server.studio.signin_codes.SignInCodes`), ``backups`` (the periodic backups,
:class:`server.studio.backup_schedule.BackupSchedule`, when ``UFG_BACKUP_DIR`` is set; else None).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import sys
import threading
from collections.abc import AsyncIterator

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.staticfiles import StaticFiles

from annotation_db.datalock import hold
from server import __version__
from server.api import errors, logredact, stream
from server.api.headers import SecurityHeadersMiddleware, page_csp
from server.api.routes import (
    backups,
    calibrations,
    exports,
    grasps,
    hands,
    health,
    models,
    objects,
    sessions,
    users,
)
from server.api.uploads import BodyLimitMiddleware
from server.core.config import REPO_ROOT, Settings, get_settings
from server.studio import StudioState, close_studio, open_studio
from server.viewer import start_viewer

API_DESCRIPTION = """UFG Studio: annotate functional dexterous grasps for many robot hands (UniFucGrasp: K2J -> JAM ->
RTJ -> MuJoCo -> force closure). Authenticate with `Authorization: Bearer <token>`; roles admin ⊇ reviewer ⊇
annotator. The live keypoint stream is the WebSocket `/api/sessions/{id}/stream` (see docs/api.md)."""


def _start_viewer(state: StudioState, settings: Settings) -> None:
    """Start the viewer adapter (``server.viewer.start_viewer(state, settings)``) in a daemon thread; a viewer that
    fails to start is a start-up warning, the API keeps serving."""
    ready = threading.Event()

    def run() -> None:
        try:
            viewer = start_viewer(state, settings)
            state.viewer = viewer if viewer is not None else state.viewer
            if not state.viewer_url:
                port = getattr(viewer, "port", None)
                if port:
                    state.viewer_url = settings.viewer_url_for(port)
        except Exception as exc:  # noqa: BLE001 (the API keeps working without the 3-D viewer)
            state.startup.warnings.append(f"viewer not started: {type(exc).__name__}: {exc}")
        finally:
            ready.set()

    threading.Thread(target=run, name="ufg-viewer", daemon=True).start()
    ready.wait(30)


def create_app(
    settings: Settings | None = None, *, bootstrap_db: bool = True, viewer: bool | None = None
) -> FastAPI:
    """The studio app. ``settings`` default: ``get_settings()``. ``bootstrap_db=False`` skips registering hands,
    objects and the first admin; ``viewer`` (default ``settings.viewer``) starts the viser viewer if available."""
    settings = settings or get_settings()
    with_viewer = settings.viewer if viewer is None else viewer
    logredact.install()  # no API token in any log line (uvicorn logs a stream's ?token= query)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # shared while serving: `ufg db restore` (exclusive) refuses to swap the files under a running server
        data_lock = hold(settings.resolved_data_dir, exclusive=False, what="start the server")
        switch_before = sys.getswitchinterval()
        sys.setswitchinterval(settings.gil_switch_ms / 1e3)  # frames get the GIL back sooner from request threads
        try:
            state = await run_in_threadpool(
                open_studio, settings, bootstrap_db=bootstrap_db, status_for=errors.status_for
            )
        except BaseException:
            data_lock.close()
            sys.setswitchinterval(switch_before)
            raise
        app.state = state  # type: ignore[assignment]  # the routes' request.app.state is the studio's state
        if state.session_workers is not None:
            state.session_workers.attach(asyncio.get_running_loop())  # results read by this loop, no thread
        if with_viewer:
            await run_in_threadpool(_start_viewer, state, settings)
        frozen = bool(getattr(settings, "gc_freeze", True))
        # what the start loaded (the libraries, the studio: ~235k objects) lives as long as the process: kept out of
        # the cyclic GC's full passes, which otherwise walk it all holding the GIL (~50-300 ms each, a stall of
        # every live stream; issue 33). Objects made later (sessions, requests) are collected as before.
        if frozen:  # UFG_GC_FREEZE: full collections skip what the started server holds (config.py)
            gc.collect()
            gc.freeze()
        try:
            yield
        finally:
            if frozen:
                gc.unfreeze()  # (a test process starts many studios: theirs are collected as before)
            await run_in_threadpool(close_studio, state)
            data_lock.close()
            sys.setswitchinterval(switch_before)

    app = FastAPI(
        title="UFG Studio",
        version=__version__,
        description=API_DESCRIPTION,
        lifespan=lifespan,
        docs_url="/docs",
        openapi_url="/openapi.json",
    )
    errors.install(app)
    app.add_middleware(BodyLimitMiddleware)
    app.add_middleware(errors.LastResortMiddleware)  # a bug answers 500, the connection lives
    # outermost of ours: every reply, the 500s too; the pages may frame the viewer (the one-screen page)
    csp = page_csp(settings.viewer_port if with_viewer else None, settings.viewer_public_url)
    app.add_middleware(SecurityHeadersMiddleware, csp=csp)
    routers = (health, users, hands, calibrations, objects, sessions, grasps, models, exports, backups, stream)
    for module in routers:
        app.include_router(module.router)
    _mount_web(app)
    return app


def _mount_web(app: FastAPI) -> None:
    """Serve the browser pages in ``web/`` (issue 6) at ``/`` when they exist."""
    web = REPO_ROOT / "web"
    if web.is_dir() and any(web.iterdir()):
        app.mount("/", StaticFiles(directory=web, html=True), name="web")
