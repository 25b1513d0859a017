"""Background export jobs with progress (``export_jobs`` table), for the API and ``ufg export --job``.

``create_export_job(session, query, out_dir, user)`` records a queued job (audited); ``run_export_job(engine, id)``
runs it in the calling thread, updating ``rows_done`` / ``rows_total`` in short separate transactions as batches
are written, and ends in ``done`` (with the manifest's SHA-256) or ``failed`` (with the error message);
``start_export_job(engine, id)`` does that in a daemon thread and returns it. Progress = ``job.progress``.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from annotation_db.engine import session_scope
from annotation_db.export import MANIFEST_NAME, ExportQuery, export_dataset
from annotation_db.filestore import FileStore, sha256_file
from annotation_db.models import ExportJob, User, utcnow
from annotation_db.queries import audit
from server.errors import ConflictError, NotFoundError

PROGRESS_EVERY_S = 0.5


def create_export_job(
    session: Session, query: ExportQuery, out_dir: str | Path, user: User | None = None
) -> ExportJob:
    job = ExportJob(
        user_id=user.id if user else None,
        params={**query.as_dict(), "allow_empty": query.allow_empty, "out_dir": str(out_dir)},
        status="queued",
        out_dir=str(out_dir),
    )
    session.add(job)
    session.flush()
    audit(session, user, "export.create", "export_job", job.id, job.params)
    return job


def get_export_job(session: Session, job_id: int) -> ExportJob:
    job = session.get(ExportJob, job_id)
    if job is None:
        raise NotFoundError(f"no export job {job_id}")
    return job


def list_export_jobs(session: Session, limit: int = 50) -> list[ExportJob]:
    return list(session.scalars(sa.select(ExportJob).order_by(ExportJob.id.desc()).limit(limit)))


def run_export_job(
    engine: Engine, job_id: int, overwrite: bool = False, store: FileStore | None = None
) -> ExportJob:
    """Run a queued job to completion in this thread; returns the finished job row. ``store``: object meshes."""
    with session_scope(engine) as s:
        claimed = s.execute(  # type: ignore[attr-defined]  # sqlalchemy: an UPDATE gives a CursorResult
            sa.update(ExportJob)
            .where(ExportJob.id == job_id, ExportJob.status == "queued")
            .values(status="running", started_at=utcnow())
        ).rowcount
        if not claimed:
            job = get_export_job(s, job_id)
            raise ConflictError(f"export job {job_id} is {job.status}, not queued")
        params = dict(get_export_job(s, job_id).params)
    last = [0.0]

    def on_progress(done: int, total: int) -> None:
        now = time.monotonic()
        if done < total and now - last[0] < PROGRESS_EVERY_S:
            return
        last[0] = now
        with session_scope(engine) as s:
            s.execute(
                sa.update(ExportJob).where(ExportJob.id == job_id).values(rows_done=done, rows_total=total)
            )

    try:
        result = export_dataset(
            engine,
            params["out_dir"],
            ExportQuery.from_dict(params),
            on_progress=on_progress,
            overwrite=overwrite,
            store=store,
        )
    except Exception as exc:  # noqa: BLE001 (the job records any failure; the caller reads it from the row)
        with session_scope(engine) as s:
            s.execute(
                sa.update(ExportJob)
                .where(ExportJob.id == job_id)
                .values(status="failed", error=f"{type(exc).__name__}: {exc}", finished_at=utcnow())
            )
    else:
        with session_scope(engine) as s:
            s.execute(
                sa.update(ExportJob)
                .where(ExportJob.id == job_id)
                .values(
                    status="done",
                    rows_done=result.rows,
                    rows_total=result.rows,
                    manifest_sha256=sha256_file(result.out_dir / MANIFEST_NAME),
                    out_dir=str(result.out_dir),
                    finished_at=utcnow(),
                )
            )
    with session_scope(engine, readonly=True) as s:
        return get_export_job(s, job_id)


def start_export_job(engine: Engine, job_id: int) -> threading.Thread:
    """Run the job in a background daemon thread."""
    thread = threading.Thread(
        target=run_export_job, args=(engine, job_id), name=f"export-job-{job_id}", daemon=True
    )
    thread.start()
    return thread
