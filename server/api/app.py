"""The studio's FastAPI application: ``create_app(settings=None)``.

The lifespan opens the database (``server.api.core.prepare_database``: the embedded SQLite is migrated, any other
database must be), registers the loadable hands and objects and the first admin (``bootstrap``), creates the live
session registry (``app.state.sessions``), and starts the viser viewer when ``server.viewer.start_viewer(app_state,
settings)`` exists (viser serves its own port from its own thread). On shutdown every live session is stopped.

``app.state``: ``settings``, ``engine``, ``sessions`` (:class:`server.api.sessions.SessionRegistry`), ``startup``
(:class:`server.api.core.StartupReport`), ``admin_token`` (the first admin's token on a fresh database, else None),
``viewer`` (what ``start_viewer`` returned) and ``viewer_url``, ``export_threads``, ``signin_codes`` (the viewer's
one-time sign-in codes, :class:`server.api.signin_codes.SignInCodes`), ``backups`` (the periodic backups,
:class:`server.api.backup_schedule.BackupSchedule`, when ``UFG_BACKUP_DIR`` is set; else None).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import sys
import threading
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool

from server import __version__
from server.api import errors, logredact
from server.api.backup_schedule import schedule_from_settings
from server.api.core import StartupReport, bootstrap, prepare_database
from server.api.parts_watch import PartsWatcher
from server.api.session_reaper import SessionReaper
from server.api.sessions import SessionRegistry
from server.api.signin_codes import SignInCodes
from server.core.config import Settings, get_settings
from server.grasp.quality import warm_up

API_DESCRIPTION = """UFG Studio: annotate functional dexterous grasps for many robot hands (UniFucGrasp: K2J -> JAM ->
RTJ -> MuJoCo -> force closure). Authenticate with `Authorization: Bearer <token>`; roles admin ⊇ reviewer ⊇
annotator. The live keypoint stream is the WebSocket `/api/sessions/{id}/stream` (see docs/api.md)."""


def _start_viewer(app: FastAPI, settings: Settings) -> None:
    """Call ``server.viewer.start_viewer(app.state, settings)`` in a daemon thread when the viewer provides it."""
    if importlib.util.find_spec("server.viewer") is None:
        return
    module = importlib.import_module("server.viewer")
    start = getattr(module, "start_viewer", None)
    if start is None:
        return
    ready = threading.Event()

    def run() -> None:
        try:
            viewer = start(app.state, settings)
            app.state.viewer = viewer if viewer is not None else getattr(app.state, "viewer", None)
            if not getattr(app.state, "viewer_url", None):
                port = getattr(viewer, "port", None)
                if port:
                    app.state.viewer_url = settings.viewer_url_for(port)
        except Exception as exc:  # noqa: BLE001 (the API keeps working without the 3-D viewer)
            app.state.startup.warnings.append(f"viewer not started: {type(exc).__name__}: {exc}")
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
    start_viewer = settings.viewer if viewer is None else viewer
    logredact.install()  # no API token in any log line (uvicorn logs a stream's ?token= query)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from annotation_db.datalock import hold

        # shared while serving: `ufg db restore` (exclusive) refuses to swap the files under a running server
        data_lock = hold(settings.resolved_data_dir, exclusive=False, what="start the server")
        report = StartupReport()
        app.state.settings = settings
        app.state.startup = report
        switch_before = sys.getswitchinterval()
        sys.setswitchinterval(settings.gil_switch_ms / 1e3)  # frames get the GIL back sooner from request threads
        try:
            app.state.engine = await run_in_threadpool(prepare_database, settings, report)
        except BaseException:
            data_lock.close()
            raise
        if bootstrap_db:
            await run_in_threadpool(bootstrap, app.state.engine, settings, report)
        app.state.admin_token = report.admin_token
        # the force-closure path's first-use costs (~15 ms) at startup, not in an annotator's first contact frame
        await run_in_threadpool(warm_up)
        app.state.sessions = SessionRegistry(
            max_sessions=settings.max_sessions, max_per_user=settings.max_sessions_per_user or None
        )
        from server.api.lifts import runner_from_settings

        app.state.lifts = runner_from_settings(app.state.engine, app.state.sessions, settings)
        await run_in_threadpool(app.state.lifts.recover)  # captures a server that died left without a verdict
        await run_in_threadpool(app.state.lifts.start)  # the lift workers spawned and warmed (~1-2 s each)
        app.state.sessions.on_create(
            lambda live: app.state.lifts.warm_scene(live.hand, live.object, bool(live.pipeline.scene.table))
        )
        app.state.parts_watch = PartsWatcher(app.state.sessions, settings.parts_watch_s).start()
        app.state.session_reaper = SessionReaper(
            app.state.sessions, app.state.engine, settings.session_idle_min * 60.0
        ).start()
        app.state.export_threads = {}
        from server.api.proposal_jobs import ProposalJobs

        app.state.proposal_jobs = ProposalJobs()
        app.state.signin_codes = SignInCodes()
        app.state.backups = schedule_from_settings(app.state.engine, settings)
        if app.state.backups is not None:
            app.state.backups.start()
        app.state.viewer = None
        app.state.viewer_url = None
        if start_viewer:
            await run_in_threadpool(_start_viewer, app, settings)
        try:
            yield
        finally:
            if app.state.backups is not None:
                app.state.backups.stop()
            app.state.parts_watch.stop()
            app.state.session_reaper.stop()
            app.state.sessions.close_all()
            await run_in_threadpool(app.state.lifts.close)  # pending verdicts finished, or marked error
            stop: Any = getattr(app.state.viewer, "stop", None)
            if callable(stop):
                with contextlib.suppress(Exception):
                    stop()
            app.state.engine.dispose()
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
    from server.api.uploads import BodyLimitMiddleware

    app.add_middleware(BodyLimitMiddleware)
    app.add_middleware(errors.LastResortMiddleware)  # a bug answers 500, the connection lives
    from server.api.headers import SecurityHeadersMiddleware, page_csp

    # outermost of ours: every reply, the 500s too; the pages may frame the viewer (the one-screen page)
    csp = page_csp(settings.viewer_port if start_viewer else None, settings.viewer_public_url)
    app.add_middleware(SecurityHeadersMiddleware, csp=csp)
    from server.api import stream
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

    routers = (health, users, hands, calibrations, objects, sessions, grasps, models, exports, backups, stream)
    for module in routers:
        app.include_router(module.router)
    _mount_web(app)
    return app


def _mount_web(app: FastAPI) -> None:
    """Serve the browser pages in ``web/`` (issue 6) at ``/`` when they exist."""
    from server.core.config import REPO_ROOT

    web = REPO_ROOT / "web"
    if web.is_dir() and any(web.iterdir()):
        from fastapi.staticfiles import StaticFiles

        app.mount("/", StaticFiles(directory=web, html=True), name="web")
