"""Review: accept or reject a grasp with a note, compare-and-set on its row version (a stale version is 409).

Reviewers and admins may accept or reject any grasp. An annotator may *reject* their own *pending* grasp (taking a
bad capture back); nothing else. The decision and the status change are one transaction
(``annotation_db.queries.review_grasp`` / ``reject_own_grasp``), committed before the reply.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

from sqlalchemy.engine import Engine

from annotation_db.engine import session_scope
from annotation_db.models import User
from annotation_db.queries import ForbiddenError, get_grasp, grasp_reviews, reject_own_grasp, review_grasp
from server.errors import UserError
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
    return grasp_view(engine, grasp_id)


def grasp_view(engine: Engine, grasp_id: int) -> dict[str, Any]:
    with session_scope(engine, readonly=True) as s:
        grasp = get_grasp(s, grasp_id)
        names = {u.id: u.name for u in s.query(User).all()}
        reviews = [(r, names.get(r.reviewer_id)) for r in grasp_reviews(s, grasp_id)]
        return grasp_detail(grasp, reviews)
