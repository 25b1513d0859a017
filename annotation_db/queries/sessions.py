"""Annotation sessions: one user on one hand + object with the hand's active calibration.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sqlalchemy.orm import Session

from annotation_db.models import (
    AnnotationSession,
    GraspObject,
    Hand,
    User,
    utcnow,
)
from annotation_db.queries.calibrations import active_calibration
from annotation_db.queries.hands import get_hand
from annotation_db.queries.objects import get_object
from server.errors import NotFoundError

# --------------------------------------------------------------------------------------------------- sessions


def create_session(
    session: Session,
    user: User,
    hand: Hand | str,
    obj: GraspObject | str,
    mode: str = "webcam",
    meta: Mapping[str, Any] | None = None,
) -> AnnotationSession:
    """Start an annotation session for ``user`` on ``hand`` + ``obj`` with the hand's active calibration."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    obj = get_object(session, obj) if isinstance(obj, str) else obj
    cal = active_calibration(session, hand)
    row = AnnotationSession(
        user_id=user.id,
        hand_id=hand.id,
        object_id=obj.id,
        calibration_id=cal.id if cal else None,
        mode=mode,
        meta=dict(meta or {}),
    )
    session.add(row)
    session.flush()
    return row


def end_session(session: Session, session_id: int) -> AnnotationSession:
    row = session.get(AnnotationSession, session_id)
    if row is None:
        raise NotFoundError(f"no annotation session {session_id}")
    if row.ended_at is None:
        row.ended_at = utcnow()
    return row
