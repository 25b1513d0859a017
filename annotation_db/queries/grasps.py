"""Storing grasps: a :class:`server.grasp.record.GraspRecord` in, a ``grasps`` row out.

``GraspRecord`` is the one schema of a grasp (fields, units, checks: ``server/grasp/record.py``). The functions here
take one, or anything :meth:`GraspRecord.from_mapping` reads (an importer's dict, ``ufg`` JSON, the older spellings
such as ``object`` or a ``(k, 10)`` ``contacts`` matrix): that reader is the only place those spellings are known.
What the database adds to the record: the hand and object rows it names (the hand's version and the object's scale
where the record gives none), the hand's joints (a record's joints must be among them), the users it names
(``annotator`` / ``reviewer``; a mapping may give ``annotator_id`` / ``reviewer_id`` instead) and the session.
Reading goes the other way in :mod:`annotation_db.queries.listing` (``grasp_record``).

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, cast

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.arrays import encode_array
from annotation_db.models import Grasp, GraspObject, Hand, User, utcnow
from annotation_db.queries.grasp_copy import _GraspCopy
from annotation_db.queries.hands import get_hand
from annotation_db.queries.objects import get_object
from server.errors import NotFoundError
from server.grasp.errors import GraspRecordError
from server.grasp.record import CONTACT_COLUMNS, GraspRecord

__all__ = ["CONTACT_COLUMNS", "GraspRecordError", "add_grasp", "add_grasps", "as_grasp_record", "grasp_row",
           "insert_grasp"]


def _library_defaults(hand: Hand, obj: GraspObject) -> dict[str, Any]:
    return {"hand_version": hand.version, "object_scale": obj.scale, "object_name": obj.name}


def as_grasp_record(session: Session, record: Any, cache: dict | None = None) -> tuple[GraspRecord, Hand, GraspObject]:
    """``record`` as a :class:`GraspRecord` (:meth:`GraspRecord.from_mapping`, the hand's version and the object's
    scale filling what it leaves out) with the hand and object rows it names; ``cache`` keeps rows across calls."""
    cache = {} if cache is None else cache
    found: dict[str, Any] = {}

    def defaults(fields: Mapping[str, Any]) -> dict[str, Any]:
        found["rows"] = _resolve(session, fields.get("hand"), fields.get("object_name"), fields.get("object_id"),
                                 cache)  # fmt: skip
        return _library_defaults(*found["rows"])

    rec = GraspRecord.from_mapping(record, defaults=defaults)
    if "rows" not in found:  # a GraspRecord as it is
        found["rows"] = _resolve(session, rec.hand, rec.object_name, rec.object_id, cache)
    hand, obj = found["rows"]
    return rec, hand, obj


def grasp_row(
    record: GraspRecord | Mapping[str, Any],
    *,
    hand: Hand,
    obj: GraspObject,
    annotator_id: int | None = None,
    session_id: int | None = None,
) -> dict[str, Any]:
    """The column values of a ``grasps`` row for one grasp record (nothing is written); a mapping is read with
    :meth:`GraspRecord.from_mapping` first."""
    rec = GraspRecord.from_mapping(record, defaults=_library_defaults(hand, obj))
    unknown = sorted(set(rec.joint_names) - set(hand.joint_names)) if hand.joint_names else []
    if unknown:
        raise GraspRecordError(f"grasp record: joints {unknown} are not joints of hand {hand.name!r}")
    contacts = rec.contacts_matrix()
    penetration = rec.penetration
    if penetration is None and len(contacts):
        penetration = float(contacts[:, -1].max())
    meta = dict(rec.meta)
    if rec.review_note:
        meta.setdefault("review_note", rec.review_note)
    return {
        "session_id": session_id if session_id is not None else rec.session_id,
        "hand_id": hand.id,
        "hand_version": rec.hand_version or hand.version,
        "calibration_version": rec.calibration_version,
        "object_id": obj.id,
        "object_scale": rec.object_scale,
        "source": rec.source,
        "source_ref": rec.source_ref,
        "pose_frame": rec.pose_frame,
        "base_pos": encode_array(rec.base_pos),
        "base_quat_wxyz": encode_array(rec.base_quat_wxyz),
        "joint_names": list(rec.joint_names),
        "joint_values": encode_array(rec.joint_values),
        "actuator_names": list(rec.actuator_names),
        "actuator_values": encode_array(rec.actuator_values),
        "human_keypoints": None if rec.human_keypoints is None else encode_array(rec.human_keypoints),
        "human_angles": None if rec.human_angles is None else encode_array(rec.human_angles),
        "human_angle_names": list(rec.human_angle_names),
        "handedness": rec.handedness,
        "contacts": encode_array(np.ascontiguousarray(contacts)),
        "contact_bodies": list(rec.contact_bodies),
        "contact_fingers": list(rec.contact_fingers),
        "contact_parts": list(rec.contact_parts),
        "force_closure": rec.force_closure,
        "epsilon": rec.epsilon,
        "torque_length": rec.torque_length,
        "quality_params": {"mu": float(rec.mu), "rays": int(rec.rays)},
        "penetration": penetration,
        "lift_passed": rec.lift_passed,
        "lift_translation_m": rec.lift_translation_m,
        "lift_rotation_deg": rec.lift_rotation_deg,
        "lift_params": dict(rec.lift_params),
        "status": rec.status,
        "annotator_id": annotator_id,
        "meta": meta,
        "created_at": rec.created_at,
        "updated_at": utcnow(),
    }


def _resolve(
    session: Session, hand_name: Any, obj_name: Any, object_id: Any, cache: dict
) -> tuple[Hand, GraspObject]:
    if not hand_name or not (obj_name or object_id is not None):
        raise GraspRecordError("grasp record: 'hand' and 'object_name' (or 'object_id') are required",
                               code="missing")  # fmt: skip
    hand_key = ("hand", hand_name)  # hands and objects cached apart: one hand's many objects ask for it once
    hand = cache.get(hand_key)
    if hand is None:
        hand = cache[hand_key] = get_hand(session, hand_name)
    obj_key = ("object", obj_name) if obj_name else ("object_id", object_id)
    obj = cache.get(obj_key)
    if obj is None:
        if obj_name:
            obj = get_object(session, obj_name)
        else:
            obj = session.get(GraspObject, int(object_id))
            if obj is None:
                raise NotFoundError(f"no object with id {object_id}")
        cache[obj_key] = obj
    return hand, obj


def _user_id(session: Session, record: Any, rec: GraspRecord, key: str, cache: dict) -> int | None:
    """A mapping's ``<key>_id``, or the user the record names (``annotator`` / ``reviewer``)."""
    if isinstance(record, Mapping) and record.get(f"{key}_id") is not None:
        return int(record[f"{key}_id"])
    name = getattr(rec, key)
    if name is None:
        return None
    if ("user", name) not in cache:
        user_id = session.scalar(sa.select(User.id).where(User.name == str(name)))
        if user_id is None:
            raise GraspRecordError(f"grasp record: no user {name!r} ({key})")
        cache[("user", name)] = user_id
    return cache[("user", name)]


def _row(session: Session, record: Any, annotator: User | None, session_id: int | None, cache: dict) -> dict:
    rec, hand, obj = as_grasp_record(session, record, cache)
    annotator_id = annotator.id if annotator else _user_id(session, record, rec, "annotator", cache)
    row = grasp_row(rec, hand=hand, obj=obj, annotator_id=annotator_id, session_id=session_id)
    row["reviewer_id"] = _user_id(session, record, rec, "reviewer", cache)
    return row


def add_grasp(
    session: Session, record: GraspRecord | Mapping[str, Any], annotator: User | None = None,
    session_id: int | None = None,
) -> Grasp:  # fmt: skip
    """Store one grasp (validated first; nothing is written if any field is bad). Returns the new row."""
    grasp = Grasp(**_row(session, record, annotator, session_id, {}))
    session.add(grasp)
    session.flush()
    return grasp


def insert_grasps(
    session: Session, records: Iterable[GraspRecord | Mapping[str, Any]], annotator: User | None = None
) -> list[int]:
    """Store a few grasps in the caller's transaction with one INSERT ... RETURNING (validated as
    :func:`add_grasp`, their hand, object and users looked up once); their new ids, in the records' order. For a
    handful of rows whose ids the caller needs (a model proposal run's, ``server.studio.proposals``): about a fifth of
    :func:`add_grasp`'s CPU time each, in the process that also serves the live streams."""
    cache: dict = {}
    rows = []
    for record in records:
        row = _row(session, record, annotator, None, cache)
        row.update(version=1, reviewed_at=None)
        rows.append(row)
    if not rows:
        return []
    insert = sa.insert(Grasp).returning(Grasp.id, sort_by_parameter_order=True)
    return [int(i) for i in session.execute(insert, rows).scalars().all()]


def insert_grasp(
    session: Session, record: GraspRecord, hand: Hand, obj: GraspObject, annotator_id: int | None,
    session_id: int | None = None,
) -> tuple[int, dict[str, Any]]:  # fmt: skip
    """:func:`add_grasp` for a caller that already holds the hand and object rows the record names (a live
    session's captures read them once per session) and the annotator's id: the record validated and checked
    against the hand's joints as there, then one INSERT (no ORM object, nothing read back). Returns the new row's
    id and the column values as written (every one the database would otherwise fill in: ``version`` 1, the
    timestamps), from which the caller can show the stored grasp without reading it again. A hand, object or
    user removed meanwhile fails on its foreign key (``sqlalchemy.exc.IntegrityError``)."""
    row = grasp_row(record, hand=hand, obj=obj, annotator_id=annotator_id, session_id=session_id)
    row.update(version=1, reviewer_id=None, reviewed_at=None)
    if row["created_at"] is None:
        row["created_at"] = row["updated_at"]
    key = session.connection().execute(sa.insert(Grasp), row).inserted_primary_key
    if key is None:
        raise RuntimeError("the grasp INSERT gave no primary key")
    return int(key[0]), row


def add_grasps(
    session: Session, records: Iterable[GraspRecord | Mapping[str, Any]], annotator: User | None = None, batch: int = 1000
) -> int:
    """Store many grasps in the caller's transaction (all or nothing with it); returns how many.

    Every record is validated like :func:`add_grasp`; ``batch`` validated rows at a time are written, on
    PostgreSQL with one ``COPY grasps FROM STDIN (FORMAT BINARY)`` each (the same constraints, defaults and stored
    bytes as INSERTs, see :class:`_GraspCopy`), elsewhere with a batched INSERT (executemany).
    """
    cache: dict = {}
    pending: list[dict[str, Any]] = []
    count = 0
    table = cast(sa.Table, Grasp.__table__)
    copy = _GraspCopy(session) if session.connection().dialect.name == "postgresql" else None
    for record in records:
        row = _row(session, record, annotator, None, cache)
        row.update(version=1, reviewed_at=None)
        pending.append(row)
        if len(pending) >= batch:
            copy.write(pending) if copy else session.execute(table.insert(), pending)
            count += len(pending)
            pending = []
    if pending:
        copy.write(pending) if copy else session.execute(table.insert(), pending)
        count += len(pending)
    return count
