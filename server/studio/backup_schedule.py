"""The server's periodic backups: ``UFG_BACKUP_DIR`` set, ``ufg serve`` backs the studio up every
``UFG_BACKUP_INTERVAL_H`` hours (24) into ``<dir>/ufg-backup-<UTC time>/`` and keeps the newest ``UFG_BACKUP_KEEP``
(7) of them (``annotation_db.backup``: a consistent copy taken while annotators work). File-store blobs the
newest backup already holds are hard-linked from it (``link_dest``), so each backup costs only the new blobs.

The first backup is due one interval after the newest complete backup already in the folder (at once when there is
none), so a server restarted every night still backs up daily. A failed backup is logged, shown in
``GET /api/health`` (``backups.last_ok``) and retried after :data:`RETRY_S` (or the interval, if shorter); the server
goes on serving. The schedule runs in one daemon thread; :meth:`BackupSchedule.stop` waits for a backup in progress.

Public: :class:`BackupSchedule`, :func:`schedule_from_settings`.
"""

from __future__ import annotations

import datetime as dt
import logging
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy.engine import Engine

from annotation_db.backup import SCHEDULED_PREFIX, backup, is_inside, list_backups, prune_backups
from server.errors import UserError

if TYPE_CHECKING:
    from server.core.config import Settings

log = logging.getLogger("ufg.backups")

RETRY_S = 15 * 60.0
"""Seconds before a failed backup is tried again (when the interval is longer)."""


class BackupScheduleError(UserError):
    code = "backup_settings"


class BackupSchedule:
    """Back up ``engine``'s database and ``data_dir``'s stores into ``folder`` every ``interval_s`` seconds, keeping
    the newest ``keep``. ``start()`` / ``stop()``; ``status()`` for the health route; ``run_once()`` backs up now."""

    def __init__(self, engine: Engine, data_dir: Path, folder: Path, interval_s: float, keep: int) -> None:
        self.engine = engine
        self.data_dir = Path(data_dir).expanduser().resolve()
        self.folder = Path(folder).expanduser().resolve()
        self.interval_s = float(interval_s)
        self.keep = int(keep)
        check_settings(self.data_dir, self.folder, self.interval_s, self.keep)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.last_ok: bool | None = None
        self.last_at: str | None = None  # created_at of the newest complete backup
        self.last_error: str | None = None
        self.next_at = 0.0  # time.time() when the next backup is due
        self.runs = 0

    def start(self) -> BackupSchedule:
        self.folder.mkdir(parents=True, exist_ok=True)
        done = list_backups(self.folder)
        if done:
            self.last_at = done[-1][1].get("created_at")
            self.next_at = _epoch(self.last_at) + self.interval_s
        else:
            self.next_at = time.time()
        self._thread = threading.Thread(target=self._run, name="ufg-backups", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 60.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def run_once(self) -> dict:
        """Back up now (``<folder>/ufg-backup-<UTC time>``), then prune to the newest ``keep``; the manifest. A
        failure is recorded for :meth:`status` (``last_ok`` False) and raised."""
        with self._lock:
            return self._backup_locked()

    def _backup_locked(self) -> dict:
        stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        ours = [p for p, _ in list_backups(self.folder) if p.name.startswith(SCHEDULED_PREFIX)]
        try:  # blobs the newest backup holds are hard-linked from it, not copied again
            manifest = backup(
                self.engine,
                self.data_dir,
                self.folder / f"{SCHEDULED_PREFIX}{stamp}",
                link_dest=ours[-1] if ours else None,
            )
            removed = prune_backups(self.folder, self.keep)
        except Exception as exc:
            self.last_ok, self.last_error = False, f"{type(exc).__name__}: {exc}"
            raise
        self.runs += 1
        self.last_ok, self.last_at, self.last_error = True, manifest["created_at"], None
        log.info(
            "backup of %d grasps into %s%s", manifest["counts"]["grasps_total"], self.folder,
            f" (removed {len(removed)} older)" if removed else "",
        )  # fmt: skip
        return manifest

    def start_now(self) -> bool:
        """Back up now in a thread of its own (the admin's "Back up now"); False when a backup is already running."""
        if not self._lock.acquire(blocking=False):
            return False

        def run() -> None:  # holds the lock taken above until the backup is done
            try:
                self._backup_and_reschedule()
            finally:
                self._lock.release()

        threading.Thread(target=run, name="ufg-backup-now", daemon=True).start()
        return True

    @property
    def running(self) -> bool:
        return self._lock.locked()

    def backups(self) -> list[dict]:
        """The complete backups in the folder, newest first: name, time, grasp counts, sizes (no paths)."""
        out = []
        for path, manifest in reversed(list_backups(self.folder)):
            stores = manifest.get("stores", {})
            out.append(
                {
                    "name": path.name,
                    "created_at": manifest.get("created_at"),
                    "grasps": manifest.get("counts", {}).get("grasps", {}),
                    "grasps_total": manifest.get("counts", {}).get("grasps_total", 0),
                    "schema": manifest.get("database", {}).get("revision"),
                    "store_files": sum(v.get("files", 0) for v in stores.values()),
                    "store_bytes": sum(v.get("bytes", 0) for v in stores.values()),
                    "linked_files": sum(v.get("linked", 0) for v in stores.values()),
                }
            )
        return out

    def status(self) -> dict:
        """For ``GET /api/health`` (no token needed there: no paths, no error text)."""
        return {
            "enabled": True,
            "every_h": self.interval_s / 3600.0,
            "keep": self.keep,
            "last": self.last_at,
            "last_ok": self.last_ok,
            "next": dt.datetime.fromtimestamp(self.next_at, dt.UTC).isoformat(timespec="seconds"),
            "running": self.running,
        }

    def _run(self) -> None:
        while not self._stop.wait(max(0.0, self.next_at - time.time())):
            with self._lock:
                self._backup_and_reschedule()

    def _backup_and_reschedule(self) -> None:
        """One backup (the lock held), then the next one due an interval later, or a retry after a failure (which
        must not stop the server: it is recorded for the health and backups routes, and logged)."""
        try:
            self._backup_locked()
            self.next_at = time.time() + self.interval_s
        except Exception:  # noqa: BLE001
            self.next_at = time.time() + min(RETRY_S, self.interval_s)
            log.error("backup into %s failed (retrying in %.0f s): %s", self.folder,
                      self.next_at - time.time(), self.last_error)  # fmt: skip


def check_settings(data_dir: Path, folder: Path, interval_s: float, keep: int) -> None:
    """:class:`BackupScheduleError` for settings a schedule cannot run with (said before the server starts)."""
    data_dir, folder = Path(data_dir).resolve(), Path(folder).resolve()
    if is_inside(folder, data_dir):
        raise BackupScheduleError(
            f"UFG_BACKUP_DIR {folder} is inside the data folder {data_dir}: put backups somewhere else "
            "(another disk, ideally)"
        )
    if not interval_s > 0:
        raise BackupScheduleError(f"UFG_BACKUP_INTERVAL_H must be > 0, got {interval_s / 3600.0:g}")
    if keep < 1:
        raise BackupScheduleError(f"UFG_BACKUP_KEEP must be >= 1, got {keep}")
    try:  # a folder the server cannot write to should stop `ufg serve` now, not fail quietly every day
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".ufg-write-check-"):
            pass
    except OSError as exc:
        raise BackupScheduleError(
            f"UFG_BACKUP_DIR {folder} is not a folder this server can write to: {exc}"
        ) from None


def schedule_from_settings(engine: Engine, settings: Settings) -> BackupSchedule | None:
    """The schedule ``settings`` ask for (``backup_dir`` set), not started; None when backups are off."""
    if settings.backup_dir is None:
        return None
    return BackupSchedule(
        engine, settings.resolved_data_dir, settings.backup_dir, settings.backup_interval_h * 3600.0,
        settings.backup_keep,
    )  # fmt: skip


def _epoch(iso: str | None) -> float:
    try:
        return dt.datetime.fromisoformat(iso or "").timestamp()
    except ValueError:
        return 0.0
