"""``GET /api/health``: liveness and what the server runs (no token needed)."""

from __future__ import annotations

from fastapi import APIRouter

from server import __version__
from server.api.deps import Studio
from server.api.replies import Health

router = APIRouter(tags=["health"])


@router.get("/api/health", response_model=Health, response_model_exclude_unset=True)
def health(studio: Studio) -> dict:
    from annotation_db.migrate import current_revision

    try:
        revision = current_revision(studio.engine)
        db = "ok"
    except Exception as exc:  # noqa: BLE001 (health reports the database's state instead of failing)
        revision, db = None, f"error: {type(exc).__name__}"
    return {
        "status": "ok" if db == "ok" else "degraded",
        "version": __version__,
        "database": {"status": db, "revision": revision, "backend": studio.engine.dialect.name},
        "live_sessions": len(studio.sessions),
        "viewer_url": getattr(studio, "viewer_url", None),
        # the pages link to the viewer on their own host name at this port, unless viewer_public (UFG_VIEWER_PUBLIC_URL)
        "viewer_port": getattr(getattr(studio, "viewer", None), "port", None),
        "viewer_public": bool(getattr(studio.settings, "viewer_public_url", None)),
        "backups": studio.backups.status() if studio.backups is not None else {"enabled": False},
        # the lift test every capture runs (UFG_LIFT_*; LiftParams fields: metres, seconds, degrees)
        "lift_test": studio.settings.lift_params().to_dict(),
        # where captures' lift tests run (UFG_LIFT_WORKERS; 0 = inline) and how many verdicts are still to come
        "lift_workers": _lift_workers(getattr(studio, "lifts", None)),
        # where live sessions' pipelines run (UFG_SESSION_WORKERS; 0 = in this process) and how they fare
        "session_workers": _session_workers(getattr(studio, "session_workers", None), len(studio.sessions)),
    }


def _session_workers(pool, live: int) -> dict:
    if pool is None:
        return {"workers": 0, "in_server": live, "per_worker": [], "restarts": 0, "rebuilt": 0}
    return pool.sessions_per_worker()


def _lift_workers(runner) -> dict:
    if runner is None:
        return {"workers": 0, "pending": 0, "restarts": 0}
    return {"workers": runner.workers, "pending": runner.pending, "restarts": runner.restarts}
