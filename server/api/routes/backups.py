"""Backups over REST (admin): ``GET /api/backups`` lists the periodic backups and the schedule, ``POST /api/backups``
starts one now (202; 409 while one runs, or when ``UFG_BACKUP_DIR`` is not set). The work is
``server.studio.backup_schedule.BackupSchedule``; ``ufg db backup DEST`` works without any of this."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.api.deps import AdminUser, Studio
from server.api.replies import BackupList, BackupStarted
from server.errors import ConflictError

router = APIRouter(tags=["backups"])


def _schedule(studio: Studio) -> Any:
    return getattr(studio, "backups", None)


@router.get("/api/backups", response_model=BackupList, response_model_exclude_unset=True)
def list_backups(studio: Studio, _: AdminUser) -> dict:
    schedule = _schedule(studio)
    if schedule is None:
        return {"schedule": {"enabled": False}, "items": []}
    return {"schedule": schedule.status(), "items": schedule.backups()}


@router.post("/api/backups", status_code=202, response_model=BackupStarted, response_model_exclude_unset=True)
def back_up_now(studio: Studio, _: AdminUser) -> dict:
    schedule = _schedule(studio)
    if schedule is None:
        raise ConflictError(
            "backups are off on this server: start it with UFG_BACKUP_DIR set to back up from here "
            "(`ufg db backup DEST` on the server works any time)",
            code="backups_off",
        )
    if not schedule.start_now():
        raise ConflictError("a backup is running: wait for it (GET /api/backups)", code="backup_running")
    return {"started": True, "schedule": schedule.status()}
