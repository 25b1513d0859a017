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
import hashlib
import re
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session, selectinload

from annotation_db.arrays import ArrayEncodingError, as_float_array, decode_array, encode_array
from annotation_db.filestore import FileStore
from annotation_db.models import (
    GRASP_STATUSES,
    REVIEW_DECISIONS,
    ROLES,
    SPLITS,
    AnnotationSession,
    ApiToken,
    AuditEntry,
    Calibration,
    Category,
    Grasp,
    GraspObject,
    Hand,
    HandFile,
    Review,
    StoredFile,
    User,
    utcnow,
)
from server.errors import ConflictError, NotFoundError, UserError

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
TOKEN_BYTES = 32


class AuthError(UserError):
    """Missing, unknown or revoked API token."""

    code = "unauthorized"


class ForbiddenError(UserError):
    """The user's role does not allow the action."""

    code = "forbidden"


class GraspRecordError(UserError):
    """A grasp record cannot be stored as given (missing field, wrong shape, unknown hand/object)."""

    code = "grasp_record"


# --------------------------------------------------------------------------------------------------- users, tokens


def hash_token(token: str) -> str:
    """SHA-256 hex of an API token: what the database keeps (tokens are 256-bit random, so no salt is needed)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


USER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""Allowed user names: a letter or digit, then up to 63 of letters, digits, ``.``, ``_``, ``-``."""


def create_user(session: Session, name: str, role: str, actor: User | None = None) -> tuple[User, str]:
    """Create a user with a first API token; returns ``(user, token)``. The token is not stored, only its hash."""
    name = (name or "").strip()
    if not name:
        raise UserError("user name must not be empty", code="bad_name")
    if not USER_NAME.fullmatch(name):
        raise UserError(
            f"bad user name {name!r}: use 1-64 letters, digits, '.', '_' or '-' (it appears in logs and URLs)",
            code="bad_name",
        )
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}: use one of {', '.join(ROLES)}", code="bad_role")
    if session.scalar(sa.select(User.id).where(User.name == name)) is not None:
        raise ConflictError(f"user {name!r} already exists")
    user = User(name=name, role=role)
    session.add(user)
    session.flush()
    token = issue_token(session, user, label="initial", actor=actor, _audit=False)
    audit(session, actor, "user.create", "user", user.id, {"name": name, "role": role})
    return user, token


def issue_token(
    session: Session, user: User, label: str = "", actor: User | None = None, _audit: bool = True
) -> str:
    token = "ufg_" + secrets.token_urlsafe(TOKEN_BYTES)
    session.add(ApiToken(user_id=user.id, token_hash=hash_token(token), label=label))
    session.flush()
    if _audit:
        audit(session, actor, "token.issue", "user", user.id, {"label": label})
    return token


def revoke_tokens(session: Session, user: User, actor: User | None = None) -> int:
    """Revoke every live token of ``user``; returns how many."""
    result = session.execute(
        sa.update(ApiToken)
        .where(ApiToken.user_id == user.id, ApiToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )
    audit(session, actor, "token.revoke", "user", user.id, {"count": result.rowcount})
    return result.rowcount


def authenticate(session: Session, token: str | None) -> User:
    """The active user owning ``token``; :class:`AuthError` otherwise."""
    if not token:
        raise AuthError("an API token is required")
    row = session.execute(
        sa.select(User, ApiToken.revoked_at)
        .join(ApiToken, ApiToken.user_id == User.id)
        .where(ApiToken.token_hash == hash_token(token))
    ).first()
    if row is None:
        raise AuthError("unknown API token")
    user, revoked_at = row
    if revoked_at is not None:
        raise AuthError("this API token was revoked")
    if not user.active:
        raise AuthError(f"user {user.name!r} is disabled")
    return user


def get_user(session: Session, name_or_id: str | int) -> User:
    column = User.id if isinstance(name_or_id, int) else User.name
    user = session.scalar(sa.select(User).where(column == name_or_id))
    if user is None:
        raise NotFoundError(f"no user {name_or_id!r}")
    return user


def list_users(session: Session) -> list[User]:
    return list(session.scalars(sa.select(User).order_by(User.name)))


def require_role(user: User, *roles: str) -> None:
    if user.role not in roles:
        raise ForbiddenError(
            f"user {user.name!r} ({user.role}) may not do this; needs role {' or '.join(roles)}"
        )


# --------------------------------------------------------------------------------------------------- audit


def audit(
    session: Session,
    actor: User | int | None,
    action: str,
    target_type: str = "",
    target_id: Any = "",
    detail: Mapping[str, Any] | None = None,
) -> AuditEntry:
    """Append one audit-log entry (same transaction as the action it records)."""
    actor_id = actor.id if isinstance(actor, User) else actor
    entry = AuditEntry(
        actor_id=actor_id,
        action=action,
        target_type=target_type,
        target_id=str(target_id),
        detail=dict(detail or {}),
    )
    session.add(entry)
    session.flush()
    return entry


def list_audit(
    session: Session, action: str | None = None, limit: int = 100, offset: int = 0
) -> list[AuditEntry]:
    query = sa.select(AuditEntry).order_by(AuditEntry.id.desc()).limit(limit).offset(offset)
    if action:
        query = query.where(AuditEntry.action == action)
    return list(session.scalars(query))


# --------------------------------------------------------------------------------------------------- files


def store_file(
    session: Session,
    store: FileStore,
    data: bytes | str | Path,
    name: str = "",
    media_type: str = "application/octet-stream",
) -> StoredFile:
    """Put bytes (or a file path) in the content-addressed store and register them; idempotent per checksum."""
    if isinstance(data, (str, Path)):
        path = Path(data)
        sha = store.put_file(path)
        size = path.stat().st_size
        name = name or path.name
    else:
        sha = store.put_bytes(bytes(data))
        size = len(data)
    row = session.get(StoredFile, sha)
    if row is None:
        row = StoredFile(sha256=sha, size=size, media_type=media_type, original_name=name)
        session.add(row)
        session.flush()
    return row


def verify_files(session: Session, store: FileStore) -> list[str]:
    """SHA-256 of every registered file that is missing from the store or whose bytes no longer match."""
    return [
        sha
        for sha in session.scalars(sa.select(StoredFile.sha256).order_by(StoredFile.sha256))
        if not store.verify(sha)
    ]


# --------------------------------------------------------------------------------------------------- usage


@dataclass(frozen=True)
class LibraryUsage:
    """What in the database uses a hand or an object: ``grasps``, ``sessions`` (all, also ended ones: their rows
    reference it) and ``open_sessions`` (not ended: a live session may still be simulating it)."""

    grasps: int = 0
    sessions: int = 0
    open_sessions: int = 0

    @property
    def needs_model(self) -> bool:
        """Whether removing the hand's/object's files would break something: stored grasps (the reviewer poses
        them from the model) or sessions not ended. Ended sessions only keep a row that names it."""
        return bool(self.grasps or self.open_sessions)

    def text(self) -> str:
        return f"{self.grasps} grasp(s) and {self.sessions} session(s) ({self.open_sessions} not ended)"


def library_usage(session: Session, *, hand: str | None = None, obj: str | None = None) -> LibraryUsage:
    """The grasps and sessions of hand ``hand`` or of object ``obj`` (exactly one; nothing when it was never
    registered in the database)."""
    if (hand is None) == (obj is None):
        raise ValueError("library_usage: give hand or obj")
    model, column = (Hand, "hand_id") if hand is not None else (GraspObject, "object_id")
    row_id = session.scalar(sa.select(model.id).where(model.name == (hand if hand is not None else obj)))
    if row_id is None:
        return LibraryUsage()
    count = sa.func.count()
    grasps = session.scalar(sa.select(count).select_from(Grasp).where(getattr(Grasp, column) == row_id))
    sessions = session.execute(
        sa.select(count, sa.func.count(AnnotationSession.id).filter(AnnotationSession.ended_at.is_(None)))
        .select_from(AnnotationSession)
        .where(getattr(AnnotationSession, column) == row_id)
    ).one()
    return LibraryUsage(int(grasps or 0), int(sessions[0] or 0), int(sessions[1] or 0))


# --------------------------------------------------------------------------------------------------- hands


def register_hand(
    session: Session,
    name: str,
    *,
    joint_names: Sequence[str],
    actuator_names: Sequence[str] = (),
    version: int = 1,
    handedness: str = "right",
    description: Mapping[str, Any] | None = None,
    files: Mapping[str, bytes | str | Path] | None = None,
    model_path: str | None = None,
    store: FileStore | None = None,
    actor: User | None = None,
) -> Hand:
    """Register (or update to a newer ``version``) a robot hand.

    ``description``: the hand.toml content as JSON-able data. ``files``: relative path -> bytes or file path (the
    model and its meshes), kept in ``store``; ``model_path`` names the model among them. Registering the same name
    and version again with the same description is a no-op; a different description needs a higher version.
    """
    if not name or "/" in name:
        raise UserError(f"bad hand name {name!r}", code="bad_name")
    joint_names = [str(j) for j in joint_names]
    if len(set(joint_names)) != len(joint_names) or not joint_names:
        raise UserError(f"hand {name!r}: joint names must be non-empty and unique", code="bad_joints")
    if handedness not in ("right", "left"):
        raise UserError(f"handedness must be 'right' or 'left', got {handedness!r}", code="bad_handedness")
    if files and store is None:
        raise UserError("a file store is needed to keep the hand's files")
    if model_path is not None and model_path not in (files or {}):
        raise UserError(f"model {model_path!r} is not among the hand's files", code="bad_model")
    description = dict(description or {})
    hand = session.scalar(sa.select(Hand).where(Hand.name == name))
    if hand is not None:
        if hand.version == version and hand.description == description and hand.joint_names == joint_names:
            return hand
        if version <= hand.version:
            raise ConflictError(
                f"hand {name!r} version {hand.version} is already registered; bump [hand].version to change it"
            )
        hand.files.clear()
        session.flush()
        action = "hand.update"
    else:
        hand = Hand(name=name)
        session.add(hand)
        action = "hand.register"
    hand.version = version
    hand.handedness = handedness
    hand.joint_names = joint_names
    hand.actuator_names = [str(a) for a in actuator_names]
    hand.description = description
    hand.updated_at = utcnow()
    model_sha = None
    for rel, data in sorted((files or {}).items()):
        stored = store_file(session, store, data, name=Path(rel).name)
        hand.files.append(HandFile(path=rel, sha256=stored.sha256))
        if rel == model_path:
            model_sha = stored.sha256
    hand.model_sha256 = model_sha
    session.flush()
    audit(
        session, actor, action, "hand", hand.id, {"name": name, "version": version, "files": len(files or {})}
    )
    return hand


def get_hand(session: Session, name: str) -> Hand:
    hand = session.scalar(sa.select(Hand).where(Hand.name == name))
    if hand is None:
        raise NotFoundError(f"no hand {name!r} in the database (register it first)")
    return hand


def list_hands(session: Session) -> list[Hand]:
    return list(session.scalars(sa.select(Hand).order_by(Hand.name)))


# --------------------------------------------------------------------------------------------------- calibrations


def add_calibration(
    session: Session,
    hand: Hand | str,
    payload: Mapping[str, Any],
    *,
    version: int | None = None,
    sample_count: int = 0,
    residual: float | None = None,
    author: User | None = None,
    activate: bool = False,
) -> Calibration:
    """Store a calibration (JAM's W blocks + b, RTJ's J; ``payload`` = the Calibration JSON). ``version`` defaults
    to the next free one for the hand."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    if version is None:
        version = (
            session.scalar(sa.select(sa.func.max(Calibration.version)).where(Calibration.hand_id == hand.id))
            or 0
        ) + 1
    if version < 1:
        raise UserError(
            "calibration versions start at 1 (0 is the built-in default mapping)", code="bad_version"
        )
    exists = session.scalar(
        sa.select(Calibration.id).where(Calibration.hand_id == hand.id, Calibration.version == version)
    )
    if exists is not None:
        raise ConflictError(f"hand {hand.name!r} already has calibration version {version}")
    cal = Calibration(
        hand_id=hand.id,
        version=version,
        payload=dict(payload),
        sample_count=int(sample_count),
        residual=None if residual is None else float(residual),
        author_id=author.id if author else None,
    )
    session.add(cal)
    session.flush()
    audit(session, author, "calibration.add", "hand", hand.id, {"hand": hand.name, "version": version})
    if activate:
        activate_calibration(session, hand, version, actor=author)
    return cal


def activate_calibration(
    session: Session, hand: Hand | str, version: int, actor: User | None = None
) -> Calibration:
    """Make ``version`` the hand's one active calibration (the others are deactivated in the same transaction)."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    cal = session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.version == version)
    )
    if cal is None:
        raise NotFoundError(f"hand {hand.name!r} has no calibration version {version}")
    session.execute(
        sa.update(Calibration)
        .where(Calibration.hand_id == hand.id, Calibration.active.is_(True), Calibration.id != cal.id)
        .values(active=False)
    )
    session.execute(sa.update(Calibration).where(Calibration.id == cal.id).values(active=True))
    session.refresh(cal)
    audit(session, actor, "calibration.activate", "hand", hand.id, {"hand": hand.name, "version": version})
    return cal


def list_calibrations(session: Session, hand: Hand | str) -> list[Calibration]:
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    return list(
        session.scalars(
            sa.select(Calibration).where(Calibration.hand_id == hand.id).order_by(Calibration.version)
        )
    )


def active_calibration(session: Session, hand: Hand | str) -> Calibration | None:
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    return session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.active.is_(True))
    )


# --------------------------------------------------------------------------------------------------- objects


def get_or_create_category(session: Session, name: str) -> Category:
    name = (name or "").strip()
    if not name:
        raise UserError("category name must not be empty", code="bad_name")
    cat = session.scalar(sa.select(Category).where(Category.name == name))
    if cat is None:
        cat = Category(name=name)
        session.add(cat)
        session.flush()
    return cat


def register_object(
    session: Session,
    name: str,
    category: str,
    *,
    scale: float = 1.0,
    mesh: bytes | str | Path | None = None,
    mesh_name: str | None = None,
    store: FileStore | None = None,
    split: str | None = None,
    meta: Mapping[str, Any] | None = None,
    actor: User | None = None,
) -> GraspObject:
    """Register an object of ``category``; its mesh goes to the file store. Same name again: ConflictError."""
    if not name or "/" in name:
        raise UserError(f"bad object name {name!r}", code="bad_name")
    if not np.isfinite(scale) or scale <= 0:
        raise UserError(f"object scale must be a positive number, got {scale}", code="bad_scale")
    if split is not None and split not in SPLITS:
        raise UserError(f"split must be one of {SPLITS} or empty, got {split!r}", code="bad_split")
    if session.scalar(sa.select(GraspObject.id).where(GraspObject.name == name)) is not None:
        raise ConflictError(f"object {name!r} already exists")
    mesh_sha = None
    if mesh is not None:
        if store is None:
            raise UserError("a file store is needed to keep the object's mesh")
        stored = store_file(session, store, mesh, name=mesh_name or "")
        mesh_sha = stored.sha256
        mesh_name = mesh_name or stored.original_name
    obj = GraspObject(
        name=name,
        category_id=get_or_create_category(session, category).id,
        scale=float(scale),
        mesh_sha256=mesh_sha,
        mesh_name=mesh_name,
        split=split,
        meta=dict(meta or {}),
    )
    session.add(obj)
    session.flush()
    audit(session, actor, "object.register", "object", obj.id, {"name": name, "category": category})
    return obj


def list_objects(session: Session, category: str | None = None) -> list[GraspObject]:
    query = (
        sa.select(GraspObject)
        .join(Category, Category.id == GraspObject.category_id)
        .order_by(GraspObject.name)
    )
    if category:
        query = query.where(Category.name == category)
    return list(session.scalars(query.options(selectinload(GraspObject.category))))


def list_categories(session: Session) -> list[Category]:
    return list(session.scalars(sa.select(Category).order_by(Category.name)))


def get_object(session: Session, name: str) -> GraspObject:
    obj = session.scalar(sa.select(GraspObject).where(GraspObject.name == name))
    if obj is None:
        raise NotFoundError(f"no object {name!r} in the database (register it first)")
    return obj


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


class _GraspCopy:
    """Write validated ``grasps`` rows with a binary ``COPY grasps (...) FROM STDIN`` in the session's transaction.

    Values pass through the columns' own SQLAlchemy bind processors (UTC timestamps; JSON through the engine's
    serializer), so the stored bytes equal an INSERT's; the binary wire types are the table's column types read
    from the catalog (a length, CHECK, foreign key or unique violation fails the COPY as it fails an INSERT). A
    psycopg error is raised as the ``sqlalchemy.exc.DBAPIError`` subclass an INSERT gives (``IntegrityError``, ...).
    """

    def __init__(self, session: Session) -> None:
        import psycopg
        from psycopg import sql

        session.flush()  # rows the session still holds (an object added just before) go in first
        self._session = session
        self._error = psycopg.Error
        conn = session.connection()
        table = Grasp.__table__
        columns = [c for c in table.columns if c.name != "id"]
        self._keys = [c.name for c in columns]
        # LargeBinary's processor only wraps bytes in psycopg.Binary, which COPY's bytea type does not need
        self._processors = [
            None if isinstance(c.type, sa.LargeBinary) else c.type._cached_bind_processor(conn.dialect)
            for c in columns
        ]
        with conn.connection.driver_connection.cursor() as cur:
            oids = dict(
                cur.execute(
                    "SELECT attname, atttypid::int FROM pg_attribute "
                    "WHERE attrelid = %s::regclass AND attnum > 0 AND NOT attisdropped",
                    (table.name,),
                ).fetchall()
            )
            self._statement = (
                sql.SQL("COPY {} ({}) FROM STDIN (FORMAT BINARY)")
                .format(sql.Identifier(table.name), sql.SQL(", ").join(map(sql.Identifier, self._keys)))
                .as_string(cur)
            )
        self._oids = [oids[k] for k in self._keys]

    def write(self, rows: list[dict[str, Any]]) -> None:
        procs = list(zip(self._keys, self._processors))
        values = [[p(row[k]) if p else row[k] for k, p in procs] for row in rows]
        raw = self._session.connection().connection.driver_connection
        try:
            with raw.cursor() as cur, cur.copy(self._statement) as copy:
                copy.set_types(self._oids)
                for row in values:
                    copy.write_row(row)
        except self._error as exc:
            raise sa.exc.DBAPIError.instance(self._statement, None, exc, self._error) from exc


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
    if result.rowcount != 1:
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
        if "lift_state" in meta:  # a capture whose own verdict was pending or failed (server.api.lifts) has one now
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
    """Write a capture's own lift verdict, which came after the capture was committed (``server.api.lifts``):
    ``lift`` as ``LiftResult.to_dict()`` gives it, and ``meta.lift_state`` ``done``; or, with ``lift`` None,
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
    import statistics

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


def grasp_to_record(grasp: Grasp) -> dict[str, Any]:
    """Decode a stored grasp into a dict with numpy arrays whose keys are ``server.grasp.record.GraspRecord``'s
    field names (``GraspRecord(**grasp_to_record(g))`` rebuilds the record), plus ``session_id``, ``source_ref``,
    ``quality_params`` and the stored ``contacts`` matrix."""
    contacts = decode_array(grasp.contacts)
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
        "quality_params": dict(grasp.quality_params or {}),
        "contacts": contacts,
    }


def register_hand_folder(
    session: Session, folder: str | Path, store: FileStore | None = None, actor: User | None = None
) -> Hand:
    """Register a hand from its folder (``hand.toml`` + model + meshes, the layout of ``assets/hands/<name>/``).

    The description JSON is the parsed hand.toml; joint order from ``[hand].joints``, actuators from
    ``[actuators].names``. With a ``store``, every file of the folder is kept in the content-addressed store.
    """
    import tomllib

    folder = Path(folder)
    toml_path = folder / "hand.toml" if folder.is_dir() else folder
    if not toml_path.is_file():
        raise NotFoundError(f"no hand.toml at {toml_path}")
    try:
        description = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{toml_path}: invalid TOML: {exc}", code="bad_hand") from None
    head = description.get("hand") or {}
    name, joints = head.get("name"), head.get("joints")
    if not name or not joints:
        raise UserError(f"{toml_path}: [hand] needs name and joints", code="bad_hand")
    files: dict[str, Path] = {}
    if store is not None:
        root = toml_path.parent
        files = {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}
    model = head.get("model")
    return register_hand(
        session,
        name,
        joint_names=joints,
        actuator_names=(description.get("actuators") or {}).get("names") or [],
        version=int(head.get("version", 1)),
        handedness=head.get("handedness", "right"),
        description=description,
        files=files,
        model_path=model if model in files else None,
        store=store,
        actor=actor,
    )
