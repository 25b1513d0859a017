"""Grasps: list (filters + paging), counts, get, accept / reject with a note and the row version (stale -> 409)."""

from __future__ import annotations

from typing import Annotated, cast

from fastapi import APIRouter, Query

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.models import User
from server.api.deps import (
    AnnotatorUser,
    Offset,
    OptionalRowId,
    ReviewerUser,
    RowId,
    Studio,
)
from server.api.replies import DatasetStats, GraspDetail, GraspPage, GraspStats, TemplateAccepted
from server.api.schemas import ReviewDecision, TemplateAccept
from server.dataset.stats import collect
from server.dataset.templates import TemplateError, get_template
from server.errors import NotFoundError
from server.studio.review import grasp_view, review
from server.studio.views import grasp_summary

router = APIRouter(tags=["grasps"])


@router.get("/api/grasps", response_model=GraspPage, response_model_exclude_unset=True)
def list_grasps(
    studio: Studio,
    user: AnnotatorUser,
    status: Annotated[
        list[str] | None, Query(description="pending, accepted, rejected, imported (repeatable)")
    ] = None,
    hand: str | None = None,
    object: str | None = None,
    category: str | None = None,
    annotator_name: Annotated[str | None, Query(alias="annotator")] = None,
    session_id: OptionalRowId = None,
    part: Annotated[
        str | None, Query(description="only grasps with a contact on this functional part")
    ] = None,
    lift_passed: Annotated[
        bool | None, Query(description="only grasps whose stored lift test passed (true) or failed (false)")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    offset: Offset = 0,
) -> dict:
    """Newest first. Annotators see their own grasps only; reviewers and admins see everyone's."""
    with session_scope(studio.engine, readonly=True) as s:
        annotator_id = None
        if not user.at_least("reviewer"):
            annotator_id = user.id
            if annotator_name not in (None, user.name):
                return {"items": [], "total": 0, "offset": offset, "limit": limit, "next_offset": None}
        elif annotator_name:
            annotator_id = queries.get_user(s, annotator_name).id
        page = queries.list_grasps(
            s,
            hand=hand,
            obj=object,
            category=category,
            status=status,
            annotator_id=annotator_id,
            session_id=session_id,
            part=part,
            lift_passed=lift_passed,
            limit=limit,
            offset=offset,
        )
        return {
            "items": [grasp_summary(g) for g in page.items],
            "total": page.total,
            "offset": page.offset,
            "limit": page.limit,
            "next_offset": page.next_offset,
        }


@router.get("/api/grasps/stats", response_model=GraspStats, response_model_exclude_unset=True)
def grasp_stats(studio: Studio, user: AnnotatorUser) -> dict:
    """Grasp counts by status, hand, category, annotator and source (one grouped query: what the dashboard shows),
    and model proposals by model. Annotators count their own grasps only; reviewers and admins everyone's."""
    own = None if user.at_least("reviewer") else user.id
    with session_scope(studio.engine, readonly=True) as s:
        return {**queries.grasp_counts(s, annotator_id=own), "by_model": queries.proposal_counts(s, annotator_id=own)}


@router.get("/api/dataset/stats", response_model=DatasetStats, response_model_exclude_unset=True)
def dataset_stats(studio: Studio, user: ReviewerUser) -> dict:
    """Reviewer: ``ufg dataset stats`` over every grasp (all annotators, all sources): counts per category, hand,
    source and status, template pass rates from the generator's runs, the disturbance test per hand, diversity."""

    return collect(studio.engine)


@router.get("/api/grasps/{grasp_id}", response_model=GraspDetail, response_model_exclude_unset=True)
def get_grasp(
    grasp_id: RowId,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    """Every stored field (GraspRecord names, metres/radians, contacts in the record's frame) and the reviews."""
    view = grasp_view(studio.engine, grasp_id)
    if not user.at_least("reviewer") and view.get("annotator") != user.name:
        raise queries.ForbiddenError(f"grasp {grasp_id} is another annotator's")
    return view


@router.post(
    "/api/grasps/accept-template",
    response_model=TemplateAccepted,
    response_model_exclude_unset=True,
)
def accept_template(
    body: TemplateAccept,
    studio: Studio,
    user: ReviewerUser,
) -> dict:
    """Reviewer: accept every pending generated grasp of a grasp template (``hand`` / ``object``: only those) in one
    transaction; 404 for an unknown template, hand or object; 409 if one of them was decided meanwhile (nothing
    accepted: repeat)."""
    try:
        get_template(body.template)
    except TemplateError as exc:  # the message lists the known templates
        raise NotFoundError(str(exc), code="unknown_template") from None
    with session_scope(studio.engine) as s:
        if body.hand is not None:
            queries.get_hand(s, body.hand)
        if body.object is not None:
            queries.get_object(s, body.object)
        ids = queries.accept_template(
            s, cast(User, s.get(User, user.id)), body.template, hand=body.hand, obj=body.object, note=body.note
        )
    return {"template": body.template, "accepted": len(ids), "ids": ids}


@router.post("/api/grasps/{grasp_id}/accept", response_model=GraspDetail, response_model_exclude_unset=True)
def accept(
    grasp_id: RowId,
    body: ReviewDecision,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    """Reviewer: accept the grasp at ``version``."""
    return review(studio, grasp_id, user, "accept", body.version, body.note)


@router.post("/api/grasps/{grasp_id}/reject", response_model=GraspDetail, response_model_exclude_unset=True)
def reject(
    grasp_id: RowId,
    body: ReviewDecision,
    studio: Studio,
    user: AnnotatorUser,
) -> dict:
    """Reviewer: reject the grasp at ``version``; an annotator may reject their own pending grasp."""
    return review(studio, grasp_id, user, "reject", body.version, body.note)
