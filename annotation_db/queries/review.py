"""Grasp review: accept / reject compare-and-set on the row version, lift verdicts, the review history.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.models import (
    REVIEW_DECISIONS,
    Grasp,
    Review,
    User,
    utcnow,
)
from annotation_db.queries.audit import audit
from annotation_db.queries.listing import grasp_filter, joined_grasps
from annotation_db.queries.users import ForbiddenError, require_role
from server.errors import ConflictError, NotFoundError, UserError


def review_grasp(
    session: Session, grasp_id: int, reviewer: User, decision: str, expected_version: int, note: str = ""
) -> Review:
    """Accept or reject a grasp, compare-and-set on its row ``version``.

    Exactly one of two reviewers deciding the same version wins; the other gets :class:`ConflictError` (reload and
    decide again). Every decision is kept in ``reviews``; the grasp's ``status``/``reviewer_id`` show the latest.
    """
    require_role(reviewer, "reviewer", "admin")
    return _decide(session, grasp_id, reviewer.id, decision, expected_version, note)


def accept_template(
    session: Session,
    reviewer: User,
    template: str,
    *,
    hand: str | None = None,
    obj: str | None = None,
    note: str = "",
) -> list[int]:
    """Accept, in one transaction, every *pending* generated grasp of the grasp template ``template`` (its
    ``meta["generated"]["template"]``; ``hand`` / ``obj``: only those), each compare-and-set at the version read
    here and reviewed like a single accept (a review row each), with one audit entry ``grasp.accept_template``.
    A grasp decided meanwhile by someone else fails the whole batch with :class:`ConflictError` (nothing is
    written: load again and repeat). Returns the accepted ids (none is not an error)."""
    require_role(reviewer, "reviewer", "admin")
    where = grasp_filter(hand=hand, obj=obj, status="pending", source="generated")
    rows = session.execute(joined_grasps([Grasp.id, Grasp.version, Grasp.meta]).where(*where).order_by(Grasp.id))
    ids = []
    for grasp_id, version, meta in rows.all():
        if ((meta or {}).get("generated") or {}).get("template") == template:
            _decide(session, grasp_id, reviewer.id, "accept", int(version), note)
            ids.append(int(grasp_id))
    audit(session, reviewer, "grasp.accept_template", "template", template,
          {"hand": hand, "object": obj, "accepted": len(ids), "first_id": ids[0] if ids else None,
           "last_id": ids[-1] if ids else None})  # fmt: skip
    return ids


def reject_own_grasp(
    session: Session, grasp_id: int, annotator: User, expected_version: int, note: str = ""
) -> Review:
    """An annotator withdraws their own *pending* grasp (a rejection with history, like a review).

    Ownership, the pending status and the row version are checked in the same UPDATE, so a reviewer deciding at
    the same moment and the annotator cannot both win.
    """
    where = (Grasp.annotator_id == annotator.id, Grasp.status == "pending")
    try:
        return _decide(session, grasp_id, annotator.id, "reject", expected_version, note, where)
    except ConflictError:
        grasp = session.get(Grasp, grasp_id)
        if grasp is not None and grasp.annotator_id != annotator.id:
            raise ForbiddenError(f"grasp {grasp_id} is not yours: only a reviewer may review it") from None
        if grasp is not None and grasp.status != "pending":
            raise ConflictError(
                f"grasp {grasp_id} is {grasp.status}, not pending: only a reviewer may change it"
            ) from None
        raise


def _compare_and_set(
    session: Session,
    grasp_id: int,
    expected_version: int,
    values: Mapping[str, Any],
    now: dt.datetime,
    where: tuple = (),
) -> None:
    """Update a grasp's ``values`` only if its row is still at ``expected_version`` (plus ``where``), bumping the
    version and ``updated_at``; :class:`NotFoundError` / :class:`ConflictError` otherwise."""
    result = session.execute(
        sa.update(Grasp)
        .where(Grasp.id == grasp_id, Grasp.version == expected_version, *where)
        .values(**values, updated_at=now, version=Grasp.version + 1)
        .execution_options(synchronize_session=False)
    )
    if result.rowcount != 1:  # type: ignore[attr-defined]  # sqlalchemy: an UPDATE gives a CursorResult
        current = session.scalar(sa.select(Grasp.version).where(Grasp.id == grasp_id))
        if current is None:
            raise NotFoundError(f"no grasp {grasp_id}")
        raise ConflictError(
            f"grasp {grasp_id} changed since you loaded it (version {expected_version}, now {current}): reload it"
        )
    # the UPDATE went past the ORM: a Grasp this session already loaded would go on showing the old values and
    # version (to a caller that updates, then reads, in one transaction); it reloads on its next access instead
    loaded = session.identity_map.get(session.identity_key(Grasp, grasp_id))
    if loaded is not None:
        session.expire(loaded)


def store_lift_result(
    session: Session,
    grasp_id: int,
    expected_version: int,
    lift: Mapping[str, Any],
    actor: User | int | None = None,
    detail: Mapping[str, Any] | None = None,
) -> None:
    """Replace a grasp's lift-test result (a judged-again verdict, ``ufg sim relift --apply``), compare-and-set on
    its row ``version`` like a review, with an audit entry ``grasp.relift`` holding the stored and the new result.

    ``lift``: ``passed``, ``translation_m`` (m), ``rotation_deg``, ``params`` (the lift parameters it was judged
    with) and ``reason`` (why it failed; kept in ``meta["lift_reason"]``, where a capture keeps its own), as
    ``server.sim.lift.LiftResult.to_dict()`` gives them; ``detail``: more for the audit entry (e.g. the simulator
    version). The status stays: a reviewer's decision is theirs to revise. A grasp changed since it was read
    (``expected_version``) raises :class:`ConflictError` and nothing is written."""
    translation, rotation = float(lift["translation_m"]), float(lift["rotation_deg"])
    new = {
        "lift_passed": bool(lift["passed"]),
        # a diverged simulation measures inf, which JSON and the database cannot hold: stored as unknown
        "lift_translation_m": translation if np.isfinite(translation) else None,
        "lift_rotation_deg": rotation if np.isfinite(rotation) else None,
        "lift_params": dict(lift.get("params") or {}),
    }
    old = session.execute(
        sa.select(Grasp.lift_passed, Grasp.lift_translation_m, Grasp.lift_rotation_deg, Grasp.meta)
        .where(Grasp.id == grasp_id)
    ).first()
    if old is not None:  # the stored reason goes with the verdict (a missing grasp fails the compare-and-set below)
        meta = {**dict(old[3] or {}), "lift_reason": str(lift.get("reason") or "")}
        if "lift_state" in meta:  # a capture whose own verdict was pending or failed (server.studio.lifts) has one now
            meta["lift_state"] = "done"
            meta.pop("lift_error", None)
        new["meta"] = meta
    _compare_and_set(session, grasp_id, expected_version, new, utcnow())
    before = None if old is None else dict(zip(("passed", "translation_m", "rotation_deg"), old[:3], strict=True))
    after = {"passed": new["lift_passed"], "translation_m": new["lift_translation_m"],
             "rotation_deg": new["lift_rotation_deg"]}  # fmt: skip
    audit(session, actor, "grasp.relift", "grasp", grasp_id,
          {"before": before, "after": after, "params": new["lift_params"], **dict(detail or {})})  # fmt: skip


def store_capture_verdict(
    session: Session, grasp_id: int, lift: Mapping[str, Any] | None, error: str = ""
) -> int:
    """Write a capture's own lift verdict, which came after the capture was committed (``server.studio.lifts``):
    ``lift`` as ``LiftResult.to_dict()`` gives it, and ``meta.lift_state`` ``done`` (with ``lift["disturbance"]``,
    the disturbance test's ``DisturbResult.to_dict()``, in ``meta.disturbance``, where the exports read it); or,
    with ``lift`` None,
    ``lift_state`` ``error`` and ``meta.lift_error`` = ``error`` (the lift columns stay empty).

    The row's ``version`` stays: the verdict completes the capture (version 1 is the grasp as captured, with its
    own lift test, as when the test ran before the commit), so a review made meanwhile, or one about to be made on
    the version just read, stands; the status is the reviewer's and is not touched. Returns the row's version."""
    old = session.execute(sa.select(Grasp.version, Grasp.meta).where(Grasp.id == grasp_id)).first()
    if old is None:
        raise NotFoundError(f"no grasp {grasp_id}")
    meta = dict(old[1] or {})
    values: dict[str, Any] = {}
    if lift is not None:
        translation, rotation = float(lift["translation_m"]), float(lift["rotation_deg"])
        values.update(
            lift_passed=bool(lift["passed"]),
            lift_translation_m=translation if np.isfinite(translation) else None,
            lift_rotation_deg=rotation if np.isfinite(rotation) else None,
            lift_params=dict(lift.get("params") or {}),
        )
        meta.update(lift_state="done", lift_reason=str(lift.get("reason") or ""))
        meta.pop("lift_error", None)
        if lift.get("disturbance") is not None:  # the capture's disturbance test, run after a passing lift test
            meta["disturbance"] = dict(lift["disturbance"])
    else:
        meta.update(lift_state="error", lift_error=str(error or "no verdict"))
    values["meta"] = meta
    session.execute(
        sa.update(Grasp).where(Grasp.id == grasp_id).values(**values).execution_options(synchronize_session=False)
    )
    loaded = session.identity_map.get(session.identity_key(Grasp, grasp_id))
    if loaded is not None:
        session.expire(loaded)
    return int(old[0])


def _decide(
    session: Session,
    grasp_id: int,
    actor_id: int,
    decision: str,
    expected_version: int,
    note: str,
    where: tuple = (),
) -> Review:
    """Compare-and-set a grasp's status at ``expected_version`` (plus ``where``) and append the review row."""
    if decision not in REVIEW_DECISIONS:
        raise UserError(f"decision must be one of {REVIEW_DECISIONS}, got {decision!r}", code="bad_decision")
    now = utcnow()
    values = {"status": "accepted" if decision == "accept" else "rejected", "reviewer_id": actor_id, "reviewed_at": now}
    _compare_and_set(session, grasp_id, expected_version, values, now, where)
    review = Review(
        grasp_id=grasp_id,
        reviewer_id=actor_id,
        decision=decision,
        note=note or "",
        grasp_version=expected_version,
        created_at=now,
    )
    session.add(review)
    session.flush()
    return review


def grasp_reviews(session: Session, grasp_id: int) -> list[Review]:
    return list(session.scalars(sa.select(Review).where(Review.grasp_id == grasp_id).order_by(Review.id)))
