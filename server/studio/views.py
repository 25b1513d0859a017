"""Database rows and live objects -> the JSON the API returns (numpy arrays as lists, times as ISO 8601 UTC).

Each view's keys are described by a reply model in :mod:`server.api.replies` (named below), which the routes
declare as their ``response_model``: a key added here must be added there too (a closed model refuses it).
"""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any

import numpy as np

from annotation_db.models import ApiToken, ExportJob, Grasp, Review, User
from annotation_db.queries import grasp_to_record
from server.studio.lifts import lift_state

if TYPE_CHECKING:
    from annotation_db.models import AnnotationSession
    from server.studio.sessions import LiveSession


def jsonable(value: Any) -> Any:
    """numpy arrays/scalars -> lists/floats, datetimes -> ISO 8601, recursively; non-finite floats -> None."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biu" or (value.dtype.kind == "f" and bool(np.isfinite(value).all())):
            return value.tolist()  # Python ints/floats/bools already: no element to change
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if np.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, dt.datetime):
        return value.isoformat()
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def user_view(user: User) -> dict[str, Any]:
    """``replies.UserView``."""
    return {
        "id": user.id,
        "name": user.name,
        "role": user.role,
        "active": bool(user.active),
        "created_at": user.created_at.isoformat(),
    }


def token_view(token: ApiToken) -> dict[str, Any]:
    """``replies.TokenView``."""
    return {
        "id": token.id,
        "label": token.label,
        "created_at": token.created_at.isoformat(),
        "revoked_at": token.revoked_at.isoformat() if token.revoked_at else None,
    }


def grasp_summary(grasp: Grasp) -> dict[str, Any]:
    """The list view of a grasp (no arrays): ``replies.GraspSummary``."""
    return {
        "id": grasp.id,
        "hand": grasp.hand.name,
        "object": grasp.object.name,
        "category": grasp.object.category.name if grasp.object.category else None,
        "session_id": grasp.session_id,
        "status": grasp.status,
        "version": grasp.version,
        "source": grasp.source,
        "force_closure": grasp.force_closure,
        "epsilon": grasp.epsilon,
        "penetration": grasp.penetration,
        "lift_passed": grasp.lift_passed,
        "lift_state": lift_state(grasp.meta, grasp.lift_passed),
        "annotator": grasp.annotator.name if grasp.annotator else None,
        "reviewer": grasp.reviewer.name if grasp.reviewer else None,
        "created_at": grasp.created_at.isoformat(),
        "reviewed_at": grasp.reviewed_at.isoformat() if grasp.reviewed_at else None,
    }


def review_view(review: Review, reviewer_name: str | None = None) -> dict[str, Any]:
    """``replies.ReviewView``."""
    return {
        "id": review.id,
        "decision": review.decision,
        "note": review.note,
        "grasp_version": review.grasp_version,
        "reviewer_id": review.reviewer_id,
        "reviewer": reviewer_name,
        "created_at": review.created_at.isoformat(),
    }


def grasp_detail(grasp: Grasp, reviews: list[tuple[Review, str | None]] | None = None) -> dict[str, Any]:
    """Every stored field of a grasp (``annotation_db.queries.grasp_to_record``, GraspRecord names) + its reviews: ``replies.GraspDetail``."""

    record = grasp_to_record(grasp)
    record.pop("contacts", None)
    out = jsonable(record)
    out["category"] = grasp.object.category.name if grasp.object.category else None
    out["lift_state"] = lift_state(grasp.meta, grasp.lift_passed)  # pending until a lift worker's verdict
    out["lift_error"] = str((grasp.meta or {}).get("lift_error") or "")
    out["reviews"] = [review_view(r, name) for r, name in (reviews or [])]
    return out


def job_view(job: ExportJob) -> dict[str, Any]:
    """An export job: ``replies.ExportJob``."""
    return {
        "id": job.id,
        "status": job.status,
        "progress": job.progress,
        "rows_done": job.rows_done,
        "rows_total": job.rows_total,
        "params": {k: v for k, v in (job.params or {}).items() if k != "out_dir"},
        "manifest_sha256": job.manifest_sha256,
        "error": job.error,
        "created_at": job.created_at.isoformat(),
        "started_at": job.started_at.isoformat() if job.started_at else None,
        "finished_at": job.finished_at.isoformat() if job.finished_at else None,
    }


def live_session_view(live: LiveSession, row: AnnotationSession | None = None) -> dict[str, Any]:
    """A live session: ``replies.LiveSession`` (``last_frame`` once a frame was accepted, ``started_at`` / ``ended_at``
    with its ``row``)."""
    info = live.info()
    out = {
        "id": info.id,
        "owner": info.owner,
        "owner_id": info.owner_id,
        "hand": info.hand,
        "object": info.object,
        "calibration_version": info.calibration_version,
        "handedness": info.handedness,
        "live": not live.closed,
        "streaming": info.streaming,
        "idle_s": round(info.idle_s, 1),
        "frames_processed": info.frames_processed,
        "frames_dropped": info.frames_dropped,
        "stream_url": f"/api/sessions/{info.id}/stream",
        "fixes": getattr(live, "fixes", None),
    }
    last = live.last_good
    if last is not None:
        out["last_frame"] = {
            "seq": last.frame.seq,
            "force_closure": bool(last.result.force_closure),
            "epsilon": float(last.result.epsilon),
            "n_contacts": len(last.result.contacts),
        }
    if row is not None:
        out["started_at"] = row.started_at.isoformat()
        out["ended_at"] = row.ended_at.isoformat() if row.ended_at else None
    return out
