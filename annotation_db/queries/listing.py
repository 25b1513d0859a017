"""Reading grasps: by id, filtered pages, counts, and a stored row decoded to GraspRecord fields.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

import dataclasses
import re
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session, selectinload

from annotation_db.arrays import decode_array
from annotation_db.models import (
    GRASP_STATUSES,
    Category,
    Grasp,
    GraspObject,
    Hand,
    User,
)
from server.errors import NotFoundError, UserError
from server.grasp.record import GraspRecord


def get_grasp(session: Session, grasp_id: int) -> Grasp:
    grasp = session.get(Grasp, grasp_id)
    if grasp is None:
        raise NotFoundError(f"no grasp {grasp_id}")
    return grasp


def _grasp_loads() -> list[Any]:
    """The relationships a listed grasp is shown with (``grasp_to_record`` reads them), loaded with the grasps."""
    return [selectinload(rel) for rel in (Grasp.hand, Grasp.object, Grasp.annotator, Grasp.reviewer)]


def grasps_by_id(session: Session, ids: Sequence[int]) -> list[Grasp]:
    """The grasps ``ids`` in that order, in one query (their hand, object and people with them); a missing id is
    :class:`NotFoundError`."""
    query = sa.select(Grasp).where(Grasp.id.in_(list(ids))).options(*_grasp_loads())
    found = {g.id: g for g in session.scalars(query)}
    missing = [i for i in ids if i not in found]
    if missing:
        raise NotFoundError(f"no grasp {missing[0]}" if len(missing) == 1 else f"no grasps {missing}")
    return [found[i] for i in ids]


@dataclass(frozen=True)
class Page:
    """One page of a listing: ``items``, the ``total`` matching, and the ``offset`` of the next page (or None)."""

    items: list[Any]
    total: int
    offset: int
    limit: int

    @property
    def next_offset(self) -> int | None:
        nxt = self.offset + len(self.items)
        return nxt if nxt < self.total else None


#: Where a grasp came from, by the ``grasps.source`` values of each group: a person's capture; the simulator's
#: (``ufg dataset generate``, a scripted grasp); another dataset's; a synthesis model's.
SOURCE_GROUPS: dict[str, tuple[str, ...]] = {
    "human": ("capture",),
    "generated": ("generated", "scripted"),
    "imported": ("dexfuncgrasp", "unifucgrasp", "imported"),
    "model": ("model",),
}


def source_groups(source: str | Sequence[str]) -> list[str]:
    """The :data:`SOURCE_GROUPS` names in ``source`` (one name, names joined by commas, or a sequence of names),
    each checked (``bad_source``)."""
    names = source.split(",") if isinstance(source, str) else list(source)
    groups = [str(g).strip() for g in names if str(g).strip()]
    bad = [g for g in groups if g not in SOURCE_GROUPS]
    if bad or not groups:
        raise UserError(f"unknown source {', '.join(bad) or repr(source)}: use {', '.join(SOURCE_GROUPS)}",
                        code="bad_source")  # fmt: skip
    return groups


def grasp_filter(
    *,
    hand: str | None = None,
    category: str | None = None,
    obj: str | None = None,
    status: str | Sequence[str] | None = None,
    annotator_id: int | None = None,
    session_id: int | None = None,
    part: str | None = None,
    lift_passed: bool | None = None,
    source: str | None = None,
) -> list[sa.ColumnElement[bool]]:
    """WHERE clauses on ``grasps`` joined with ``hands``, ``objects``, ``categories`` (used by lists and exports).
    ``part``: only grasps with a contact on that functional part of the object (``contact_parts``);
    ``lift_passed``: only grasps whose stored lift test passed (True) or failed (False; never judged: neither);
    ``source``: one of :data:`SOURCE_GROUPS` (``human``, ``generated``, ``imported``, ``model``), or several
    joined by commas (``human,generated,model``)."""
    where: list[sa.ColumnElement[bool]] = []
    if source is not None:
        groups = source_groups(source)
        where.append(Grasp.source.in_([v for g in groups for v in SOURCE_GROUPS[g]]))
    if part is not None:
        where.append(_has_part(part))
    if lift_passed is not None:
        where.append(Grasp.lift_passed.is_(bool(lift_passed)))
    if hand:
        where.append(Hand.name == hand)
    if category:
        where.append(Category.name == category)
    if obj:
        where.append(GraspObject.name == obj)
    if status:
        statuses = [status] if isinstance(status, str) else list(status)
        bad = sorted(set(statuses) - set(GRASP_STATUSES))
        if bad:
            raise UserError(f"unknown status {bad}: use {', '.join(GRASP_STATUSES)}", code="bad_status")
        where.append(Grasp.status.in_(statuses))
    if annotator_id is not None:
        where.append(Grasp.annotator_id == annotator_id)
    if session_id is not None:
        where.append(Grasp.session_id == session_id)
    return where


_PART_NAME = re.compile(r"[a-z0-9][a-z0-9_-]*")


def _has_part(part: str) -> sa.ColumnElement[bool]:
    """``contact_parts`` (a JSON list of names) holds ``part``: its text contains ``"part"`` (names are plain
    lower-case words, so the quoted name cannot be part of another; LIKE's ``_`` is escaped)."""
    if not isinstance(part, str) or not _PART_NAME.fullmatch(part):
        raise UserError(
            f"bad functional part {part!r}: a part name is lower-case letters, digits, '_' or '-'",
            code="bad_part",
        )
    pattern = '%"' + part.replace("_", "\\_") + '"%'
    return sa.cast(Grasp.contact_parts, sa.Text).like(pattern, escape="\\")


def joined_grasps(columns: Sequence[Any]) -> sa.Select:
    return (
        sa.select(*columns)
        .select_from(Grasp)
        .join(Hand, Hand.id == Grasp.hand_id)
        .join(GraspObject, GraspObject.id == Grasp.object_id)
        .join(Category, Category.id == GraspObject.category_id)
    )


def list_grasps(
    session: Session,
    *,
    hand: str | None = None,
    category: str | None = None,
    obj: str | None = None,
    status: str | Sequence[str] | None = None,
    annotator_id: int | None = None,
    session_id: int | None = None,
    limit: int = 50,
    offset: int = 0,
    part: str | None = None,
    oldest_first: bool = False,
    lift_passed: bool | None = None,
) -> Page:
    """Grasps matching the filters (:func:`grasp_filter`), newest first (``oldest_first``: in the order they were
    stored, as a review queue takes them), one page at a time (``limit`` 1..1000)."""
    if not 1 <= limit <= 1000:
        raise UserError(f"limit must be between 1 and 1000, got {limit}", code="bad_limit")
    if offset < 0:
        raise UserError(f"offset must be >= 0, got {offset}", code="bad_offset")
    where = grasp_filter(
        hand=hand,
        category=category,
        obj=obj,
        status=status,
        annotator_id=annotator_id,
        session_id=session_id,
        part=part,
        lift_passed=lift_passed,
    )
    total = session.scalar(joined_grasps([sa.func.count(Grasp.id)]).where(*where))
    order = Grasp.id.asc() if oldest_first else Grasp.id.desc()
    query = joined_grasps([Grasp]).where(*where).order_by(order).limit(limit).offset(offset)
    items = list(session.scalars(query.options(*_grasp_loads())))
    return Page(items=items, total=int(total or 0), offset=offset, limit=limit)


def grasp_counts(session: Session, *, annotator_id: int | None = None) -> dict[str, Any]:
    """How many grasps there are, in one grouped query (``annotator_id``: only that annotator's):
    ``{"total", "by_status": {status: n}, "by_hand": {hand: n}, "by_category": {category: n},
    "by_annotator": {name: {status: n}}, "accepted_lift_failed": n, "lift_by_hand": {hand: {"passed": n, "failed": n,
    "not_run": n}}, "lift_by_annotator": {name: {...}}, "by_source": {group: {status: n}}}`` (``by_source``: by
    :data:`SOURCE_GROUPS` name, human / generated / imported / model; a source outside them under its own name).
    Every status is a key of ``by_status`` and of
    each annotator's counts (zeros included); hands and categories without grasps are left out; grasps without an
    annotator (imported from another dataset) count everywhere but in ``by_annotator``. ``accepted_lift_failed``:
    accepted grasps whose stored lift test failed (e.g. judged again by ``ufg sim relift --apply``), to look at
    again."""
    query = (
        joined_grasps([Grasp.status, Hand.name, Category.name, User.name, Grasp.lift_passed, Grasp.source,
                       sa.func.count(Grasp.id)])
        .outerjoin(User, User.id == Grasp.annotator_id)
        .group_by(Grasp.status, Hand.name, Category.name, User.name, Grasp.lift_passed, Grasp.source)
    )  # fmt: skip
    if annotator_id is not None:
        query = query.where(Grasp.annotator_id == annotator_id)
    by_status = dict.fromkeys(GRASP_STATUSES, 0)
    by_hand: dict[str, int] = {}
    by_category: dict[str, int] = {}
    by_annotator: dict[str, dict[str, int]] = {}
    accepted_lift_failed = 0
    lift_by_hand: dict[str, dict[str, int]] = {}
    lift_by_annotator: dict[str, dict[str, int]] = {}

    def count_lift(table: dict[str, dict[str, int]], key: str, lift_passed: bool | None, n: int) -> None:
        verdict = "not_run" if lift_passed is None else "passed" if lift_passed else "failed"
        table.setdefault(key, {"passed": 0, "failed": 0, "not_run": 0})[verdict] += n

    by_source: dict[str, dict[str, int]] = {}
    group_of = {v: g for g, values in SOURCE_GROUPS.items() for v in values}
    for status, hand, category, annotator, lift_passed, source, n in session.execute(query):
        n = int(n)
        by_status[status] += n
        by_source.setdefault(group_of.get(source, source), dict.fromkeys(GRASP_STATUSES, 0))[status] += n
        count_lift(lift_by_hand, hand, lift_passed, n)
        if status == "accepted" and lift_passed is False:
            accepted_lift_failed += n
        by_hand[hand] = by_hand.get(hand, 0) + n
        by_category[category] = by_category.get(category, 0) + n
        if annotator is not None:
            by_annotator.setdefault(annotator, dict.fromkeys(GRASP_STATUSES, 0))[status] += n
            count_lift(lift_by_annotator, annotator, lift_passed, n)
    return {
        "total": sum(by_status.values()),
        "by_status": by_status,
        "by_hand": dict(sorted(by_hand.items())),
        "by_category": dict(sorted(by_category.items())),
        "by_annotator": dict(sorted(by_annotator.items())),
        "accepted_lift_failed": accepted_lift_failed,
        "lift_by_hand": dict(sorted(lift_by_hand.items())),
        "lift_by_annotator": dict(sorted(lift_by_annotator.items())),
        "by_source": dict(sorted(by_source.items())),
    }


def proposal_counts(session: Session, *, annotator_id: int | None = None) -> dict[str, dict[str, Any]]:
    """Model proposals (``source`` ``model``; ``annotator_id``: only that annotator's) by the model that proposed
    them (the name in their ``source_ref``, ``model:<name>:...``): ``{model: {status: n, ...,
    "median_decision_s": s}}``, ``median_decision_s`` the median time from a proposal to its review decision
    (None while none is reviewed). Reads one row per proposal."""

    query = sa.select(Grasp.source_ref, Grasp.status, Grasp.created_at, Grasp.reviewed_at).where(
        Grasp.source == "model"
    )
    if annotator_id is not None:
        query = query.where(Grasp.annotator_id == annotator_id)
    out: dict[str, dict[str, Any]] = {}
    waits: dict[str, list[float]] = {}
    for ref, status, created, reviewed in session.execute(query):
        parts = (ref or "").split(":")
        name = parts[1] if len(parts) > 2 and parts[0] == "model" else "?"
        out.setdefault(name, dict.fromkeys(GRASP_STATUSES, 0))[status] += 1
        if reviewed is not None and created is not None and status in ("accepted", "rejected"):
            waits.setdefault(name, []).append((reviewed - created).total_seconds())
    for name, row in out.items():
        row["median_decision_s"] = statistics.median(waits[name]) if name in waits else None
    return dict(sorted(out.items()))


def annotators_with(session: Session, *, status: str | None = None, lift_passed: bool | None = None) -> list[str]:
    """The names of the annotators who captured grasps matching the filters (:func:`grasp_filter`), sorted."""
    query = (
        joined_grasps([User.name])
        .join(User, User.id == Grasp.annotator_id)
        .where(*grasp_filter(status=status, lift_passed=lift_passed))
        .distinct()
    )
    return sorted(session.scalars(query))


def stored_contact_parts(parts: list[Any] | None, k: int) -> list[str]:
    """A stored row's contact part names, one per contact: ``""`` each for a row written before parts were stored
    (``[]``, migration 0004)."""
    parts = list(parts or [])
    return parts if len(parts) == k else [""] * k


def grasp_record(grasp: Grasp) -> GraspRecord:
    """A stored grasp as the :class:`server.grasp.record.GraspRecord` it was stored from: the names of its hand,
    object and people, the row's ``id``, ``version`` and timestamps (read with :meth:`GraspRecord.from_mapping`,
    so a row stored before a field existed reads as that field's default: parts ``""``, K2J angle names)."""
    return GraspRecord.from_mapping(_stored_fields(grasp, decode_array(grasp.contacts)))


def grasp_to_record(grasp: Grasp) -> dict[str, Any]:
    """A stored grasp as a dict: :func:`grasp_record`'s fields (numpy arrays; ``GraspRecord(**d)`` without the
    extras rebuilds it) plus ``quality_params`` and the stored ``(k, 10)`` ``contacts`` matrix."""
    contacts = decode_array(grasp.contacts)
    rec = GraspRecord.from_mapping(_stored_fields(grasp, contacts))
    out = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
    out.update(quality_params=dict(grasp.quality_params or {}), contacts=contacts)
    return out


def _stored_fields(grasp: Grasp, contacts: np.ndarray) -> dict[str, Any]:
    meta = dict(grasp.meta or {})
    return {
        "id": grasp.id,
        "hand": grasp.hand.name,
        "hand_version": grasp.hand_version,
        "calibration_version": grasp.calibration_version,
        "object_name": grasp.object.name,
        "object_id": grasp.object_id,
        "object_scale": grasp.object_scale,
        "pose_frame": grasp.pose_frame,
        "base_pos": decode_array(grasp.base_pos),
        "base_quat_wxyz": decode_array(grasp.base_quat_wxyz),
        "joint_names": list(grasp.joint_names),
        "joint_values": decode_array(grasp.joint_values),
        "actuator_names": list(grasp.actuator_names),
        "actuator_values": decode_array(grasp.actuator_values),
        "handedness": grasp.handedness,
        "human_keypoints": decode_array(grasp.human_keypoints),
        "human_angles": decode_array(grasp.human_angles),
        "human_angle_names": list(grasp.human_angle_names or []),
        "contact_positions": contacts[:, 0:3].copy(),
        "contact_normals": contacts[:, 3:6].copy(),
        "contact_normal_forces": contacts[:, 6].copy(),
        "contact_tangent_forces": contacts[:, 7:9].copy(),
        "contact_penetrations": contacts[:, 9].copy(),
        "contact_bodies": list(grasp.contact_bodies),
        "contact_fingers": list(grasp.contact_fingers),
        "contact_parts": stored_contact_parts(grasp.contact_parts, len(contacts)),
        "force_closure": grasp.force_closure,
        "epsilon": grasp.epsilon,
        "torque_length": grasp.torque_length,
        "mu": (grasp.quality_params or {}).get("mu", 0.5),
        "rays": (grasp.quality_params or {}).get("rays", 6),
        "penetration": grasp.penetration,
        "lift_passed": grasp.lift_passed,
        "lift_translation_m": grasp.lift_translation_m,
        "lift_rotation_deg": grasp.lift_rotation_deg,
        "lift_params": dict(grasp.lift_params or {}),
        "annotator": grasp.annotator.name if grasp.annotator else None,
        "reviewer": grasp.reviewer.name if grasp.reviewer else None,
        "status": grasp.status,
        "review_note": meta.pop("review_note", ""),
        "source": grasp.source,
        "meta": meta,
        "version": grasp.version,
        "created_at": grasp.created_at,
        "updated_at": grasp.updated_at,
        "reviewed_at": grasp.reviewed_at,
        "session_id": grasp.session_id,
        "source_ref": grasp.source_ref,
    }
