"""Training-set exports: create a background job (admin), poll it, download its files (reviewer and up).

A job runs in its own thread (``annotation_db.export.jobs.start_export_job``) with a read-only snapshot, so a big
export never blocks the server or the annotators; progress is in the job row.
"""

from __future__ import annotations

import secrets
import time
import zipfile
from pathlib import Path

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from annotation_db.engine import read_connection, session_scope
from annotation_db.export import ExportQuery
from annotation_db.export.jobs import create_export_job, get_export_job, list_export_jobs, start_export_job
from annotation_db.export.source import plan_export
from annotation_db.models import User
from server.api.deps import AdminUser, ReviewerUser, RowId, Studio
from server.api.replies import ExportCreated, ExportJob, ExportList, binary
from server.api.schemas import ExportCreate
from server.errors import ConflictError, NotFoundError
from server.studio.views import job_view

router = APIRouter(tags=["exports"])


@router.post("/api/exports", status_code=202, response_model=ExportCreated, response_model_exclude_unset=True)
def create_export(
    body: ExportCreate,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    query = ExportQuery.from_dict(body.model_dump())
    # an unknown hand or category, or nothing to export: answered now (404 / 400), not as a failed job to poll
    with read_connection(studio.engine) as conn:
        plan_export(conn, query)
    out_dir = studio.settings.export_dir / f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(4)}"
    with session_scope(studio.engine) as s:
        job = create_export_job(s, query, out_dir, s.get(User, actor.id))
        job_id = job.id
    studio.export_threads[job_id] = start_export_job(studio.engine, job_id)
    with session_scope(studio.engine, readonly=True) as s:
        return {**job_view(get_export_job(s, job_id)), "url": f"/api/exports/{job_id}"}


@router.get("/api/exports", response_model=ExportList, response_model_exclude_unset=True)
def list_exports(studio: Studio, _: ReviewerUser) -> dict:
    with session_scope(studio.engine, readonly=True) as s:
        return {"items": [job_view(j) for j in list_export_jobs(s)]}


@router.get("/api/exports/{job_id}", response_model=ExportJob, response_model_exclude_unset=True)
def get_export(job_id: RowId, studio: Studio, _: ReviewerUser) -> dict:
    with session_scope(studio.engine, readonly=True) as s:
        job = get_export_job(s, job_id)
        view = job_view(job)
        if job.status == "done":
            view["files"] = [str(p) for p in _files(Path(job.out_dir))]
            view["download_url"] = f"/api/exports/{job_id}/download"
        return view


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file()) if root.is_dir() else []


def _done_dir(studio: Studio, job_id: int) -> Path:
    with session_scope(studio.engine, readonly=True) as s:
        job = get_export_job(s, job_id)
        if job.status != "done":
            raise ConflictError(f"export job {job_id} is {job.status}: poll /api/exports/{job_id} until done")
        return Path(job.out_dir)


@router.get(
    "/api/exports/{job_id}/files/{path:path}",
    response_class=FileResponse,
    responses=binary("application/octet-stream", "one file of the export"),
)
def download_file(
    job_id: RowId,
    path: str,
    studio: Studio,
    _: ReviewerUser,
) -> FileResponse:
    root = _done_dir(studio, job_id).resolve()
    if "\x00" in path or len(path) > 1024 or any(len(part) > 255 for part in path.split("/")):
        # no file has such a name (and the OS refuses it: ValueError, OSError "File name too long")
        raise NotFoundError(f"export {job_id} has no file {path[:80]!r}")
    target = (root / path).resolve()
    if not target.is_relative_to(root) or not target.is_file():
        raise NotFoundError(f"export {job_id} has no file {path!r}")
    return FileResponse(target, filename=target.name)


@router.get(
    "/api/exports/{job_id}/download",
    response_class=FileResponse,
    responses=binary("application/zip", "every file of the export, zipped"),
)
async def download_archive(
    job_id: RowId,
    studio: Studio,
    _: ReviewerUser,
) -> FileResponse:
    """All files of a finished export as one zip (built once, in a worker thread)."""
    root = await run_in_threadpool(_done_dir, studio, job_id)
    archive = root.with_name(root.name + ".zip")

    def build() -> None:
        if archive.is_file():
            return
        tmp = archive.with_suffix(f".{secrets.token_hex(4)}.tmp")
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for rel in _files(root):
                zf.write(root / rel, arcname=f"{root.name}/{rel.as_posix()}")
        tmp.replace(archive)

    await run_in_threadpool(build)
    return FileResponse(archive, media_type="application/zip", filename=f"ufg-export-{job_id}.zip")
