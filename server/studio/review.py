"""Review: accept or reject a grasp with a note, compare-and-set on its row version (a stale version is 409).

Reviewers and admins may accept or reject any grasp. An annotator may *reject* their own *pending* grasp (taking a
bad capture back); nothing else. The decision and the status change are one transaction
(``annotation_db.queries.review_grasp`` / ``reject_own_grasp``), committed before the reply; the reply (the
grasp with its reviews) is read in that same transaction, in two queries.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, joinedload

from annotation_db.engine import session_scope
from annotation_db.models import Grasp, GraspObject, Review, User
from annotation_db.queries import ForbiddenError, get_grasp, reject_own_grasp, review_grasp
from server.errors import NotFoundError, UserError
from server.studio.auth import CurrentUser
from server.studio.views import grasp_detail

if TYPE_CHECKING:
    from server.studio.state import StudioState


def review(
    app_state: StudioState, grasp_id: int, user: CurrentUser, decision: str, version: int, note: str = ""
) -> dict[str, Any]:
    """Accept/reject grasp ``grasp_id`` at row ``version``; returns the updated grasp (API view)."""
    if decision not in ("accept", "reject"):
        raise UserError(f"decision must be 'accept' or 'reject', got {decision!r}", code="bad_decision")
    engine = app_state.engine
    with session_scope(engine) as s:
        if user.at_least("reviewer"):
            review_grasp(s, grasp_id, cast(User, s.get(User, user.id)), decision, int(version), note=note or "")
        elif decision != "reject":
            get_grasp(s, grasp_id)  # 404 before 403 for a grasp that does not exist
            raise ForbiddenError("an annotator may only reject their own pending grasp; a reviewer accepts")
        else:
            get_grasp(s, grasp_id)
            reject_own_grasp(s, grasp_id, cast(User, s.get(User, user.id)), int(version), note=note or "")
        return stored_grasp_view(s, grasp_id)  # as committed: read in the deciding transaction


def grasp_view(engine: Engine, grasp_id: int) -> dict[str, Any]:
    """``GET /api/grasps/{id}``: the grasp with its reviews (``replies.GraspDetail``); 404 when there is none."""
    with session_scope(engine, readonly=True) as s:
        return stored_grasp_view(s, grasp_id)


def stored_grasp_view(s: Session, grasp_id: int) -> dict[str, Any]:
    """The grasp ``grasp_id`` as ``session`` sees it, in two queries: the row with its hand, object (and category)
    and people joined, and its reviews with their reviewers' names."""
    grasp = s.scalars(
        sa.select(Grasp)
        .where(Grasp.id == grasp_id)
        .options(joinedload(Grasp.hand), joinedload(Grasp.object).joinedload(GraspObject.category))
        .options(joinedload(Grasp.annotator), joinedload(Grasp.reviewer))
        .execution_options(populate_existing=True)
    ).first()
    if grasp is None:
        raise NotFoundError(f"no grasp {grasp_id}")
    rows = s.execute(
        sa.select(Review, User.name)
        .outerjoin(User, User.id == Review.reviewer_id)
        .where(Review.grasp_id == grasp_id)
        .order_by(Review.id)
    ).all()
    return grasp_detail(grasp, [(r, name) for r, name in rows])
