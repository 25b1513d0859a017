"""Repository functions: everything the server, the CLI and the importers do to the database.

Every function takes an open :class:`sqlalchemy.orm.Session` (from :func:`annotation_db.engine.session_scope`, one
transaction) and leaves committing to it, so a capture, a review or an import is all-or-nothing. Bad input raises a
:class:`server.errors.UserError` subclass; a stale row version raises :class:`server.errors.ConflictError`.

Grasp records come in as plain mappings (or any dataclass, e.g. ``server.grasp.record.GraspRecord``; this package
never imports it). Keys (units: m, rad, N; quaternions wxyz):

``hand`` (name), ``hand_version``, ``calibration_version``, ``object`` (name), ``object_scale``, ``base_pos`` (3,),
``base_quat_wxyz`` (4,), ``pose_frame`` (default ``"palm"``), ``joint_names`` + ``joint_values`` (n,),
``actuator_names`` + ``actuator_values`` (m,), ``human_keypoints`` (21, 3) and ``human_angles`` (20,) (optional),
``handedness``, ``contacts`` (a (k, 10) array ``[pos 3, normal 3, normal_force, tangent_force 2, penetration]`` with
``contact_bodies`` / ``contact_fingers`` / ``contact_parts`` (the object's functional part per contact, ``""`` on
none; optional), or a list of contact mappings/objects with ``pos, normal, normal_force, tangent_force, penetration,
hand_body, finger`` and optionally ``part``), ``force_closure``, ``epsilon``, ``torque_length``, ``mu``, ``rays``
(or a nested ``quality`` mapping with those names), ``penetration`` (max depth, m), ``lift_passed``,
``lift_translation_m``, ``lift_rotation_deg``, ``lift_params`` (or a nested ``lift`` mapping ``passed,
translation_m, rotation_deg, params``), ``status`` (default ``pending``), ``annotator`` / ``annotator_id``,
``session_id``, ``source``, ``source_ref`` (unique per source: a re-import is refused), ``meta``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.arrays import ArrayEncodingError, as_float_array, encode_array
from annotation_db.models import (
    GRASP_STATUSES,
    Grasp,
    GraspObject,
    Hand,
    User,
    utcnow,
)
from annotation_db.queries.grasp_copy import _GraspCopy
from annotation_db.queries.hands import get_hand
from annotation_db.queries.objects import get_object
from server.errors import NotFoundError, UserError

CONTACT_COLUMNS = (
    "pos_x",
    "pos_y",
    "pos_z",
    "normal_x",
    "normal_y",
    "normal_z",
    "normal_force",
    "tangent_force_1",
    "tangent_force_2",
    "penetration",
)


class GraspRecordError(UserError):
    """A grasp record cannot be stored as given (missing field, wrong shape, unknown hand/object)."""

    code = "grasp_record"


# --------------------------------------------------------------------------------------------------- grasps


def _record_mapping(record: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(record) and not isinstance(record, type):
        return {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}
    if isinstance(record, Mapping):
        return dict(record)
    raise GraspRecordError(f"a grasp record must be a mapping or a dataclass, got {type(record).__name__}")


def _field(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


_SPLIT_CONTACTS = (
    "contact_positions",
    "contact_normals",
    "contact_normal_forces",
    "contact_tangent_forces",
    "contact_penetrations",
)


def _contacts(rec: Mapping[str, Any]) -> tuple[np.ndarray, list[str], list[str], list[str]]:
    """Contacts as the stored (k, 10) matrix + body, finger and functional part names, from any of the accepted
    spellings (no parts given: ``""`` for every contact)."""
    contacts = rec.get("contacts")
    if contacts is None and rec.get("contact_positions") is not None:
        k = len(np.asarray(rec["contact_positions"]).reshape(-1, 3))
        columns = [
            as_float_array(rec.get("contact_positions"), "contact_positions", shape=(k, 3)),
            as_float_array(rec.get("contact_normals"), "contact_normals", shape=(k, 3)),
            as_float_array(
                rec.get("contact_normal_forces", np.zeros(k)), "contact_normal_forces", shape=(k,)
            )[:, None],
            as_float_array(
                rec.get("contact_tangent_forces", np.zeros((k, 2))), "contact_tangent_forces", shape=(k, 2)
            ),
            as_float_array(rec.get("contact_penetrations", np.zeros(k)), "contact_penetrations", shape=(k,))[
                :, None
            ],
        ]
        contacts = np.concatenate(columns, axis=1)
    if contacts is None:
        return np.zeros((0, len(CONTACT_COLUMNS))), [], [], []
    if isinstance(contacts, np.ndarray):
        arr = as_float_array(contacts, "contacts", shape=(None, len(CONTACT_COLUMNS)))
        bodies = [str(b) for b in rec.get("contact_bodies") or [""] * len(arr)]
        fingers = [str(f) if f is not None else "" for f in rec.get("contact_fingers") or [""] * len(arr)]
        parts = [str(p) if p is not None else "" for p in rec.get("contact_parts") or [""] * len(arr)]
    else:
        rows, bodies, fingers, parts = [], [], [], []
        for c in contacts:
            tangent = _field(c, "tangent_force", (0.0, 0.0))
            values = [
                *np.asarray(_field(c, "pos"), dtype=float).reshape(3),
                *np.asarray(_field(c, "normal"), dtype=float).reshape(3),
                float(_field(c, "normal_force", 0.0)),
                *np.asarray(tangent, dtype=float).reshape(2),
                float(_field(c, "penetration", 0.0)),
            ]
            rows.append(values)
            bodies.append(str(_field(c, "hand_body", "")))
            fingers.append(str(_field(c, "finger", "") or ""))
            parts.append(str(_field(c, "part", "") or ""))
        arr = as_float_array(np.array(rows).reshape(-1, len(CONTACT_COLUMNS)), "contacts")
    if len(bodies) != len(arr) or len(fingers) != len(arr) or len(parts) != len(arr):
        raise GraspRecordError(
            f"{len(arr)} contacts but {len(bodies)} body names, {len(fingers)} finger names and {len(parts)} "
            "part names"
        )
    return arr, bodies, fingers, parts


def _timestamp(value: Any) -> dt.datetime | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = dt.datetime.fromisoformat(value)
    if not isinstance(value, dt.datetime):
        raise GraspRecordError(
            f"grasp record: created_at must be a datetime or ISO 8601 string, got {value!r}"
        )
    return value if value.tzinfo else value.replace(tzinfo=dt.UTC)


def _opt_float(value: Any, name: str) -> float | None:
    if value is None:
        return None
    value = float(value)
    if not np.isfinite(value):
        raise GraspRecordError(f"{name} must be finite, got {value}")
    return value


def grasp_row(
    record: Any,
    *,
    hand: Hand,
    obj: GraspObject,
    annotator_id: int | None = None,
    session_id: int | None = None,
) -> dict[str, Any]:
    """Validate one grasp record and turn it into the column values of a ``grasps`` row (nothing is written)."""
    rec = _record_mapping(record)
    try:
        joint_names = [str(n) for n in rec.get("joint_names") or []]
        joint_values = as_float_array(rec.get("joint_values"), "joint_values", shape=(len(joint_names),))
        actuator_names = [str(n) for n in rec.get("actuator_names") or []]
        actuator_values = as_float_array(
            rec.get("actuator_values", np.zeros(len(actuator_names))),
            "actuator_values",
            shape=(len(actuator_names),),
        )
        base_pos = as_float_array(rec.get("base_pos"), "base_pos", shape=(3,))
        quat = as_float_array(rec.get("base_quat_wxyz"), "base_quat_wxyz", shape=(4,))
        keypoints = as_float_array(
            rec.get("human_keypoints"), "human_keypoints", shape=(21, 3), allow_none=True
        )
        angles = as_float_array(rec.get("human_angles"), "human_angles", shape=(20,), allow_none=True)
        contacts, bodies, fingers, contact_parts = _contacts(rec)
    except ArrayEncodingError as exc:
        raise GraspRecordError(f"grasp record: {exc}") from None
    if not joint_names:
        raise GraspRecordError(
            "grasp record: joint_names is required (names are stored with every joint array)"
        )
    if len(set(joint_names)) != len(joint_names):
        raise GraspRecordError("grasp record: joint_names contains duplicates")
    unknown = sorted(set(joint_names) - set(hand.joint_names)) if hand.joint_names else []
    if unknown:
        raise GraspRecordError(f"grasp record: joints {unknown} are not joints of hand {hand.name!r}")
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-6:
        raise GraspRecordError(f"grasp record: base_quat_wxyz must be a unit quaternion (norm {norm:.6g})")
    status = rec.get("status") or "pending"
    if status not in GRASP_STATUSES:
        raise GraspRecordError(f"grasp record: status must be one of {GRASP_STATUSES}, got {status!r}")
    quality = rec.get("quality") or {}
    lift = rec.get("lift") or {}
    q = lambda key: rec.get(key, _field(quality, key))
    lift_value = lambda key, nested: rec.get(key, _field(lift, nested))
    params = {k: _field(quality, k) if rec.get(k) is None else rec.get(k) for k in ("mu", "rays")}
    params = {k: v for k, v in params.items() if v is not None}
    lift_params = rec.get("lift_params", _field(lift, "params")) or {}
    if dataclasses.is_dataclass(lift_params) and not isinstance(lift_params, type):
        lift_params = dataclasses.asdict(lift_params)
    force_closure = q("force_closure")
    lift_passed = lift_value("lift_passed", "passed")
    scale = _opt_float(rec.get("object_scale", obj.scale), "object_scale")
    meta = dict(rec.get("meta") or {})
    if rec.get("review_note"):
        meta.setdefault("review_note", str(rec["review_note"]))
    if angles is not None and rec.get("human_angle_names") and len(rec["human_angle_names"]) != 20:
        raise GraspRecordError("grasp record: human_angle_names must name the 20 K2J angles")
    now = utcnow()
    penetration = rec.get("penetration")
    if penetration is None and len(contacts):
        penetration = float(contacts[:, -1].max())
    return {
        "session_id": session_id if session_id is not None else rec.get("session_id"),
        "hand_id": hand.id,
        "hand_version": int(rec.get("hand_version") or hand.version),
        "calibration_version": int(rec.get("calibration_version") or 0),
        "object_id": obj.id,
        "object_scale": scale,
        "source": str(rec.get("source") or "capture"),
        "source_ref": None if rec.get("source_ref") is None else str(rec["source_ref"]),
        "pose_frame": str(rec.get("pose_frame") or "palm"),
        "base_pos": encode_array(base_pos),
        "base_quat_wxyz": encode_array(quat),
        "joint_names": joint_names,
        "joint_values": encode_array(joint_values),
        "actuator_names": actuator_names,
        "actuator_values": encode_array(actuator_values),
        "human_keypoints": None if keypoints is None else encode_array(keypoints),
        "human_angles": None if angles is None else encode_array(angles),
        "human_angle_names": [str(n) for n in rec.get("human_angle_names") or []],
        "handedness": rec.get("handedness"),
        "contacts": encode_array(contacts),
        "contact_bodies": bodies,
        "contact_fingers": fingers,
        "contact_parts": contact_parts,
        "force_closure": None if force_closure is None else bool(force_closure),
        "epsilon": _opt_float(q("epsilon"), "epsilon"),
        "torque_length": _opt_float(q("torque_length"), "torque_length"),
        "quality_params": {k: (float(v) if k == "mu" else int(v)) for k, v in params.items()},
        "penetration": _opt_float(penetration, "penetration"),
        "lift_passed": None if lift_passed is None else bool(lift_passed),
        "lift_translation_m": _opt_float(
            lift_value("lift_translation_m", "translation_m"), "lift_translation_m"
        ),
        "lift_rotation_deg": _opt_float(lift_value("lift_rotation_deg", "rotation_deg"), "lift_rotation_deg"),
        "lift_params": {str(k): v for k, v in dict(lift_params).items()},
        "status": status,
        "annotator_id": annotator_id if annotator_id is not None else rec.get("annotator_id"),
        "meta": meta,
        "created_at": _timestamp(rec.get("created_at")) or now,
        "updated_at": now,
    }


def _resolve(session: Session, rec: Mapping[str, Any], cache: dict) -> tuple[Hand, GraspObject]:
    hand_name = rec.get("hand")
    obj_name = rec.get("object") or rec.get("object_name")
    if not hand_name or not (obj_name or rec.get("object_id") is not None):
        raise GraspRecordError(
            "grasp record: 'hand' and 'object' (or 'object_name' / 'object_id') are required"
        )
    hand_key = ("hand", hand_name)  # hands and objects cached apart: one hand's many objects ask for it once
    hand = cache.get(hand_key)
    if hand is None:
        hand = cache[hand_key] = get_hand(session, hand_name)
    obj_key = ("object", obj_name) if obj_name else ("object_id", rec.get("object_id"))
    obj = cache.get(obj_key)
    if obj is None:
        if obj_name:
            obj = get_object(session, obj_name)
        else:
            obj = session.get(GraspObject, int(rec["object_id"]))
            if obj is None:
                raise NotFoundError(f"no object with id {rec['object_id']}")
        cache[obj_key] = obj
    return hand, obj


def _user_id(session: Session, rec: Mapping[str, Any], key: str, cache: dict) -> int | None:
    """``<key>_id`` or the user named by ``<key>`` (GraspRecord carries names)."""
    if rec.get(f"{key}_id") is not None:
        return int(rec[f"{key}_id"])
    name = rec.get(key)
    if name is None:
        return None
    if isinstance(name, User):
        return name.id
    if ("user", name) not in cache:
        user_id = session.scalar(sa.select(User.id).where(User.name == str(name)))
        if user_id is None:
            raise GraspRecordError(f"grasp record: no user {name!r} ({key})")
        cache[("user", name)] = user_id
    return cache[("user", name)]


def add_grasp(
    session: Session, record: Any, annotator: User | None = None, session_id: int | None = None
) -> Grasp:
    """Store one grasp (validated first; nothing is written if any field is bad). Returns the new row."""
    rec = _record_mapping(record)
    cache: dict = {}
    hand, obj = _resolve(session, rec, cache)
    annotator_id = annotator.id if annotator else _user_id(session, rec, "annotator", cache)
    values = grasp_row(rec, hand=hand, obj=obj, annotator_id=annotator_id, session_id=session_id)
    values["reviewer_id"] = _user_id(session, rec, "reviewer", cache)
    grasp = Grasp(**values)
    session.add(grasp)
    session.flush()
    return grasp


def add_grasps(
    session: Session, records: Iterable[Any], annotator: User | None = None, batch: int = 1000
) -> int:
    """Store many grasps in the caller's transaction (all or nothing with it); returns how many.

    Every record is validated like :func:`add_grasp`; ``batch`` validated rows at a time are written, on
    PostgreSQL with one ``COPY grasps FROM STDIN (FORMAT BINARY)`` each (the same constraints, defaults and stored
    bytes as INSERTs, see :class:`_GraspCopy`), elsewhere with a batched INSERT (executemany).
    """
    cache: dict = {}
    pending: list[dict[str, Any]] = []
    count = 0
    table = Grasp.__table__
    copy = _GraspCopy(session) if session.connection().dialect.name == "postgresql" else None
    for record in records:
        rec = _record_mapping(record)
        hand, obj = _resolve(session, rec, cache)
        annotator_id = annotator.id if annotator else _user_id(session, rec, "annotator", cache)
        row = grasp_row(rec, hand=hand, obj=obj, annotator_id=annotator_id)
        row.update(version=1, reviewer_id=_user_id(session, rec, "reviewer", cache), reviewed_at=None)
        pending.append(row)
        if len(pending) >= batch:
            copy.write(pending) if copy else session.execute(table.insert(), pending)
            count += len(pending)
            pending = []
    if pending:
        copy.write(pending) if copy else session.execute(table.insert(), pending)
        count += len(pending)
    return count
