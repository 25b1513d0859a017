"""The running studio: :class:`StudioState`, what one server process holds, and :func:`open_studio` /
:func:`close_studio` that start and stop it.

The HTTP API (``server.api.app``: its lifespan makes the state ``app.state``, so routes and tests read
``app.state.sessions`` as before; ``server.api.deps.get_studio`` hands it to a route) and the 3-D viewer
(``server.viewer.start_viewer(state, settings)``) are two adapters on the same state: neither calls the other.

``open_studio`` opens the database (``server.studio.core.prepare_database``: the embedded SQLite is migrated, any
other database must be), registers the loadable hands and objects and the first admin (``bootstrap``), adopts
legacy calibration files once and makes the database the process's calibration source
(``server.studio.calibrations``), warms the
force-closure path, creates the live-session registry, starts the lift workers, the parts watcher, the idle-session
reaper and the periodic backups. ``close_studio`` stops them in the reverse order, every live session included.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from typing import Protocol

from sqlalchemy.engine import Engine

from server.core.config import Settings
from server.grasp.quality import warm_up
from server.studio.backup_schedule import BackupSchedule, schedule_from_settings
from server.studio.calibrations import CalibrationBook, adopt_legacy_files, install, uninstall
from server.studio.core import StartupReport, bootstrap, prepare_database
from server.studio.lifts import LiftRunner, runner_from_settings
from server.studio.parts_watch import PartsWatcher
from server.studio.proposal_jobs import ProposalJobs, StatusFor
from server.studio.session_reaper import SessionReaper
from server.studio.session_workers import SessionWorkerPool, pool_from_settings
from server.studio.sessions import LiveSession, SessionRegistry
from server.studio.signin_codes import SignInCodes


class Adapter(Protocol):
    """An adapter started on the state (the viser viewer): it serves from its own threads until ``stop()``."""

    def stop(self) -> None: ...


@dataclass(eq=False)
class StudioState:
    """Everything one studio process holds (the FastAPI ``app.state`` while it serves).

    ``viewer`` / ``viewer_url`` are set by the viewer adapter when it starts (None without one); ``export_threads``
    are the running export jobs' threads by job id (``POST /api/exports``)."""

    settings: Settings
    engine: Engine
    startup: StartupReport
    calibrations: CalibrationBook
    sessions: SessionRegistry
    lifts: LiftRunner
    parts_watch: PartsWatcher
    session_reaper: SessionReaper
    proposal_jobs: ProposalJobs
    signin_codes: SignInCodes
    backups: BackupSchedule | None = None
    session_workers: SessionWorkerPool | None = None  # UFG_SESSION_WORKERS > 0: where the live pipelines run
    admin_token: str | None = None
    export_threads: dict[int, threading.Thread] = field(default_factory=dict)
    viewer: Adapter | None = None
    viewer_url: str | None = None


def open_studio(
    settings: Settings, *, bootstrap_db: bool = True, status_for: StatusFor | None = None
) -> StudioState:
    """Start a studio for ``settings`` (see the module docstring). ``bootstrap_db=False`` skips registering hands,
    objects and the first admin; ``status_for`` is what a failed background proposal run reports as its status
    (the HTTP adapter's ``server.api.errors.status_for``)."""
    report = StartupReport()
    engine = prepare_database(settings, report)
    if bootstrap_db:
        bootstrap(engine, settings, report)
    calibrations = CalibrationBook.for_settings(engine, settings)
    adopt_legacy_files(calibrations)  # once: legacy calibration files and inline arrays into the database
    install(calibrations)  # the live path's Retargeter.for_hand and the scripted grasps read the same rows
    # the force-closure path's first-use costs (~15 ms) at startup, not in an annotator's first contact frame
    warm_up()
    workers = pool_from_settings(settings)  # spawned now, warming in the background (None: in process)
    sessions = SessionRegistry(
        max_sessions=settings.max_sessions, max_per_user=settings.max_sessions_per_user or None, workers=workers
    )
    lifts = runner_from_settings(engine, sessions, settings)
    lifts.recover()  # captures a server that died left without a verdict
    lifts.start()  # the lift workers spawned and warmed (~1-2 s each)

    state = StudioState(
        settings=settings,
        engine=engine,
        startup=report,
        calibrations=calibrations,
        sessions=sessions,
        lifts=lifts,
        parts_watch=PartsWatcher(sessions, settings.parts_watch_s).start(),
        session_reaper=SessionReaper(sessions, engine, settings.session_idle_min * 60.0).start(),
        proposal_jobs=ProposalJobs(status_for),
        signin_codes=SignInCodes(),
        backups=schedule_from_settings(engine, settings),
        session_workers=workers,
        admin_token=report.admin_token,
    )

    def warm(live: LiveSession) -> None:  # the runner of the moment (a test may swap state.lifts)
        state.lifts.warm_scene(live.hand, live.object, bool(live.pipeline.scene.table))

    sessions.on_create(warm)
    if state.backups is not None:
        state.backups.start()
    return state


def close_studio(state: StudioState) -> None:
    """Stop what :func:`open_studio` started: backups, watchers, every live session, the lift workers (pending
    verdicts finished, or marked error), the viewer, the database engine."""
    if state.backups is not None:
        state.backups.stop()
    state.parts_watch.stop()
    state.session_reaper.stop()
    state.sessions.close_all()
    if state.session_workers is not None:
        state.session_workers.close()
    state.lifts.close()
    stop = getattr(state.viewer, "stop", None)
    if callable(stop):
        with contextlib.suppress(Exception):
            stop()
    uninstall(state.calibrations)
    state.engine.dispose()
