"""Annotation sessions (create / list / get / close) and captures (``POST /api/sessions/{id}/captures``).

A session belongs to the annotator who created it: only they (or an admin) may stream to it, capture from it or close
it; reviewers may look at it.
"""

from __future__ import annotations

from typing import Annotated, cast

from fastapi import APIRouter, Query
from sqlalchemy.orm import Session

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import AnnotationSession, User
from annotation_db.queries import ForbiddenError
from server.api.deps import AnnotatorUser, CurrentUser, RowId, Studio
from server.api.replies import (
    CaptureList,
    GraspDetail,
    LiveSession,
    LiveSessionList,
    SessionClosed,
    SessionRecord,
)
from server.api.schemas import CaptureCreate, SessionCreate
from server.errors import NotFoundError
from server.objects import load_object
from server.robots import load_hand
from server.studio.capture import capture_grasp, grasp_to_fix, start_from_grasp
from server.studio.core import ensure_hand, ensure_object
from server.studio.state import StudioState
from server.studio.views import grasp_summary, live_session_view

router = APIRouter(tags=["sessions"])


def owned_session(studio: StudioState, session_id: int, user: CurrentUser):
    """The live session ``session_id`` if ``user`` owns it (or is an admin); 404 / 403 otherwise."""
    live = studio.sessions.get(session_id)
    if live.owner_id != user.id and not user.at_least("admin"):
        raise ForbiddenError(
            f"session {session_id} belongs to {live.owner_name!r}: only they (or an admin) may use it"
        )
    return live


@router.post("/api/sessions", status_code=201, response_model=LiveSession, response_model_exclude_unset=True)
def create_session(
    body: SessionCreate,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    """Start a live session of ``hand`` on ``object`` (builds the MuJoCo scene, ~0.3 s); stream to
    ``/api/sessions/{id}/stream``."""

    desc = load_hand(body.hand)  # 404 / 400 before anything is written
    load_object(body.object)
    calibration = 0 if body.calibration == "default" else body.calibration
    fix = None if body.fix is None else grasp_to_fix(studio.engine, user, body.fix, desc.name, body.object)
    store = FileStore(studio.settings.file_store)
    with session_scope(studio.engine) as s:
        hand = ensure_hand(s, desc.name, store)
        obj = ensure_object(s, body.object, store)
        row = queries.create_session(
            s,
            cast(User, s.get(User, user.id)),  # the authenticated user's row
            hand,
            obj,
            mode=body.mode,
            meta={"handedness": body.handedness, "calibration": body.calibration,
                  **({"fixes": body.fix} if fix else {})},
        )  # fmt: skip
        session_id = row.id
    try:
        live = studio.sessions.create(
            session_id,
            user.id,
            user.name,
            desc.name,
            body.object,
            calibration=calibration,
            handedness=body.handedness,
            admin=user.at_least("admin"),
            refine=body.refine,
        )
        if fix is not None:
            try:
                start_from_grasp(live, fix)
            except BaseException:
                studio.sessions.close(session_id)
                raise
    except BaseException:
        with session_scope(studio.engine) as s:
            queries.end_session(s, session_id)
        raise
    return live_session_view(live)


@router.get("/api/sessions", response_model=LiveSessionList, response_model_exclude_unset=True)
def list_sessions(studio: Studio, user: AnnotatorUser) -> dict:
    """Live sessions: your own; reviewers and admins see all."""
    lives = studio.sessions.list()
    if not user.at_least("reviewer"):
        lives = [live for live in lives if live.owner_id == user.id]
    return {"items": [live_session_view(live) for live in sorted(lives, key=lambda x: x.id)]}


@router.get(
    "/api/sessions/{session_id}",
    response_model=LiveSession | SessionRecord,
    response_model_exclude_unset=True,
)
def get_session(
    session_id: RowId,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    live = studio.sessions.find(session_id)
    with session_scope(studio.engine, readonly=True) as s:
        row = _visible_session(s, session_id, user)
        if live is not None:
            return live_session_view(live, row)
        return {
            "id": row.id,
            "live": False,
            "owner_id": row.user_id,
            "started_at": row.started_at.isoformat(),
            "ended_at": row.ended_at.isoformat() if row.ended_at else None,
            "mode": row.mode,
        }


def _visible_session(s: Session, session_id: int, user: CurrentUser) -> AnnotationSession:
    """The session's row for a user who may see it (its annotator, or a reviewer or admin): 404 when there is none,
    403 when it is another annotator's."""
    row = s.get(AnnotationSession, session_id)
    if row is None:
        raise NotFoundError(f"no session {session_id}")
    if row.user_id != user.id and not user.at_least("reviewer"):
        raise ForbiddenError(f"session {session_id} is another annotator's")
    return row


@router.delete("/api/sessions/{session_id}", response_model=SessionClosed, response_model_exclude_unset=True)
def close_session(
    session_id: RowId,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    """Stop the live session (its stream is closed with code 1001) and mark it ended."""
    owned_session(studio, session_id, user)
    studio.sessions.close(session_id)
    with session_scope(studio.engine) as s:
        row = queries.end_session(s, session_id)
        if row.ended_at is None:
            raise RuntimeError(f"session {session_id}: end_session left ended_at unset")
        return {"id": session_id, "live": False, "ended_at": row.ended_at.isoformat()}


@router.post(
    "/api/sessions/{session_id}/captures",
    status_code=201,
    response_model=GraspDetail,
    response_model_exclude_unset=True,
)
def capture(
    session_id: RowId,
    studio: Studio,
    user: AnnotatorUser,
    body: CaptureCreate | None = None,
    wait: Annotated[bool, Query(description="reply only once the lift verdict is stored")] = False,
) -> dict:
    """Snapshot the session's current grasp into a pending grasp and store it; returns the grasp (force closure,
    epsilon, penetration) once committed, its lift test then running in a lift worker: ``lift_state`` ``pending``
    until the verdict, which comes as a ``verdict`` message on the session's stream and in ``GET
    /api/grasps/{id}``. ``?wait=true``: reply once the verdict is stored (it is in the reply). 409 ``no_frame``
    before the first accepted frame."""
    live = owned_session(studio, session_id, user)
    return capture_grasp(studio, live, user, note=(body.note if body else ""), wait=wait)


@router.get(
    "/api/sessions/{session_id}/captures",
    response_model=CaptureList,
    response_model_exclude_unset=True,
)
def list_captures(
    session_id: RowId,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    with session_scope(studio.engine, readonly=True) as s:
        _visible_session(s, session_id, user)
        page = queries.list_grasps(s, session_id=session_id, limit=1000)
        return {"items": [grasp_summary(g) for g in page.items], "total": page.total}
