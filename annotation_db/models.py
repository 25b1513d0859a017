"""SQLAlchemy 2 models: the annotation database schema.

Tables (see ``docs/database.md`` for the full column list with units):

- ``users`` / ``api_tokens``: people and their API tokens (only the SHA-256 of a token is stored).
- ``files``: one row per blob in the content-addressed file store (``annotation_db.filestore``).
- ``hands`` / ``hand_files``: registered robot hands (description JSON from ``hand.toml``, model + mesh files).
- ``calibrations``: versioned JAM/RTJ calibrations (W blocks, b, J) per hand; at most one active per hand
  (partial unique index ``uq_calibrations_one_active``).
- ``categories`` / ``objects``: the object library (mesh in the file store, scale, optional pinned split).
- ``sessions``: one annotation session (annotator + hand + object).
- ``grasps``: captured / imported grasps with every field of a grasp record (base pose, joint and actuator values
  with their names, human keypoints and K2J angles, contacts, force closure, epsilon + torque length, penetration,
  lift-test result with parameters, status, annotator/reviewer, timestamps) and a row ``version`` for
  compare-and-set reviews.
- ``reviews``: every accept/reject with reviewer, time, note (history, never overwritten).
- ``export_jobs``: background training-set exports with progress.
- ``audit_log``: admin actions.

Units: metres, radians, seconds, newtons; quaternions ``wxyz``. Timestamps are stored as naive UTC and read back
as timezone-aware UTC (:class:`UTCDateTime`), identically on SQLite and PostgreSQL.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, ClassVar

import sqlalchemy as sa
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

ROLES = ("admin", "reviewer", "annotator")
GRASP_STATUSES = ("pending", "accepted", "rejected", "imported")
REVIEW_DECISIONS = ("accept", "reject")
JOB_STATUSES = ("queued", "running", "done", "failed")
SPLITS = ("train", "test")

NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(sa.TypeDecorator):
    """Timezone-aware UTC in Python, naive UTC in the database (SQLite has no time zones)."""

    impl = sa.DateTime(timezone=False)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("timestamps must be timezone-aware (UTC)")
        return value.astimezone(dt.UTC).replace(tzinfo=None)

    def process_result_value(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC)


class Base(DeclarativeBase):
    metadata = sa.MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict] = {
        dt.datetime: UTCDateTime(),
        dict[str, Any]: sa.JSON(),
        list[Any]: sa.JSON(),
    }


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class User(Base):
    __tablename__ = "users"
    __table_args__ = (sa.CheckConstraint(_in("role", ROLES), name="role"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(120), unique=True)
    role: Mapped[str] = mapped_column(sa.String(16))
    active: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    tokens: Mapped[list[ApiToken]] = relationship(back_populates="user")


class ApiToken(Base):
    """An API token. ``token_hash`` is the SHA-256 hex of the token; the token itself is shown once and never kept."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    label: Mapped[str] = mapped_column(sa.String(120), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    user: Mapped[User] = relationship(back_populates="tokens")


class StoredFile(Base):
    """A blob in the content-addressed file store, keyed by its SHA-256."""

    __tablename__ = "files"

    sha256: Mapped[str] = mapped_column(sa.String(64), primary_key=True)
    size: Mapped[int] = mapped_column(sa.BigInteger)
    media_type: Mapped[str] = mapped_column(sa.String(100), default="application/octet-stream")
    original_name: Mapped[str] = mapped_column(sa.String(255), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Hand(Base):
    """A registered robot hand. ``description`` is the hand.toml content as JSON; ``version`` its description version."""

    __tablename__ = "hands"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(120), unique=True)
    version: Mapped[int] = mapped_column(default=1)
    handedness: Mapped[str] = mapped_column(sa.String(8), default="right")
    joint_names: Mapped[list[Any]] = mapped_column(default=list)
    actuator_names: Mapped[list[Any]] = mapped_column(default=list)
    description: Mapped[dict[str, Any]] = mapped_column(default=dict)
    model_sha256: Mapped[str | None] = mapped_column(sa.ForeignKey("files.sha256"), default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    files: Mapped[list[HandFile]] = relationship(back_populates="hand", cascade="all, delete-orphan")


class HandFile(Base):
    """One file of a hand's model folder (the model itself, meshes), by relative path."""

    __tablename__ = "hand_files"
    __table_args__ = (sa.UniqueConstraint("hand_id", "path"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    hand_id: Mapped[int] = mapped_column(sa.ForeignKey("hands.id", ondelete="CASCADE"), index=True)
    path: Mapped[str] = mapped_column(sa.String(500))
    sha256: Mapped[str] = mapped_column(sa.ForeignKey("files.sha256"))

    hand: Mapped[Hand] = relationship(back_populates="files")


class Calibration(Base):
    """A versioned calibration of a hand: JAM's W blocks + b and RTJ's J (``payload``, the Calibration JSON)."""

    __tablename__ = "calibrations"
    __table_args__ = (
        sa.UniqueConstraint("hand_id", "version"),
        sa.Index(
            "uq_calibrations_one_active",
            "hand_id",
            unique=True,
            sqlite_where=sa.text("active"),
            postgresql_where=sa.text("active"),
        ),
        sa.CheckConstraint("version >= 1", name="version_positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    hand_id: Mapped[int] = mapped_column(sa.ForeignKey("hands.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column()
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)
    sample_count: Mapped[int] = mapped_column(default=0)
    residual: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    author_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("users.id", ondelete="SET NULL"), default=None
    )
    active: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Category(Base):
    __tablename__ = "categories"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(120), unique=True)


class GraspObject(Base):
    """An object of the library. ``scale`` multiplies the mesh (metres); ``split`` pins it to train/test if set."""

    __tablename__ = "objects"
    __table_args__ = (
        sa.CheckConstraint("scale > 0", name="scale_positive"),
        sa.CheckConstraint(f"split IS NULL OR {_in('split', SPLITS)}", name="split"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200), unique=True)
    category_id: Mapped[int] = mapped_column(sa.ForeignKey("categories.id"), index=True)
    scale: Mapped[float] = mapped_column(sa.Float(53), default=1.0)
    mesh_sha256: Mapped[str | None] = mapped_column(sa.ForeignKey("files.sha256"), default=None)
    mesh_name: Mapped[str | None] = mapped_column(sa.String(255), default=None)
    split: Mapped[str | None] = mapped_column(sa.String(8), default=None)
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    category: Mapped[Category] = relationship()


class AnnotationSession(Base):
    """One annotation session: an annotator capturing grasps of one hand on one object."""

    __tablename__ = "sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(sa.ForeignKey("users.id"), index=True)
    hand_id: Mapped[int] = mapped_column(sa.ForeignKey("hands.id"))
    object_id: Mapped[int] = mapped_column(sa.ForeignKey("objects.id"))
    calibration_id: Mapped[int | None] = mapped_column(sa.ForeignKey("calibrations.id"), default=None)
    mode: Mapped[str] = mapped_column(sa.String(32), default="webcam")
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[dt.datetime | None] = mapped_column(default=None)


class Grasp(Base):
    """One stored grasp: every field of a grasp record (DESIGN.md "Every stored grasp carries").

    Arrays are :mod:`annotation_db.arrays` blobs (float64 unless noted), names beside them in JSON columns:

    - ``base_pos`` (3,) m and ``base_quat_wxyz`` (4,): the base pose, in the frame named by ``pose_frame``
      (``"palm"``: the palm frame of the contract, in the object frame; other values for imported data).
    - ``joint_values`` (n,) rad in ``joint_names`` order; ``actuator_values`` (m,) in ``actuator_names`` order.
    - ``human_keypoints`` (21, 3) m (MediaPipe order) and ``human_angles`` (20,) rad (K2J order, names in
      ``human_angle_names``), optional.
    - ``source`` / ``source_ref``: where the grasp came from (``capture``, ``dexfuncgrasp`` + file and checksum);
      an imported file is imported once (unique per source).
    - ``contacts`` (k, 10): ``[pos xyz (m, object frame), normal xyz (unit, into the object), normal_force (N),
      tangent_force (2, N), penetration (m)]``; ``contact_bodies`` / ``contact_fingers`` name each row, and
      ``contact_parts`` the object's functional part each lies on (``""``: none; empty list: a row stored before
      parts were stored, migration 0004).
    """

    __tablename__ = "grasps"
    __table_args__ = (
        sa.CheckConstraint(_in("status", GRASP_STATUSES), name="status"),
        sa.CheckConstraint("version >= 1", name="version_positive"),
        sa.CheckConstraint("object_scale > 0", name="object_scale_positive"),
        sa.Index("ix_grasps_hand_status", "hand_id", "status"),
        sa.Index("ix_grasps_object", "object_id"),
        sa.Index(
            "uq_grasps_source_ref",
            "source",
            "source_ref",
            unique=True,
            sqlite_where=sa.text("source_ref IS NOT NULL"),
            postgresql_where=sa.text("source_ref IS NOT NULL"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int | None] = mapped_column(sa.ForeignKey("sessions.id"), index=True, default=None)
    hand_id: Mapped[int] = mapped_column(sa.ForeignKey("hands.id"))
    hand_version: Mapped[int] = mapped_column()
    calibration_version: Mapped[int] = mapped_column(default=0)
    object_id: Mapped[int] = mapped_column(sa.ForeignKey("objects.id"))
    object_scale: Mapped[float] = mapped_column(sa.Float(53), default=1.0)
    source: Mapped[str] = mapped_column(sa.String(32), default="capture")
    source_ref: Mapped[str | None] = mapped_column(sa.String(300), default=None)
    pose_frame: Mapped[str] = mapped_column(sa.String(64), default="palm")
    base_pos: Mapped[bytes] = mapped_column(sa.LargeBinary)
    base_quat_wxyz: Mapped[bytes] = mapped_column(sa.LargeBinary)
    joint_names: Mapped[list[Any]] = mapped_column()
    joint_values: Mapped[bytes] = mapped_column(sa.LargeBinary)
    actuator_names: Mapped[list[Any]] = mapped_column(default=list)
    actuator_values: Mapped[bytes] = mapped_column(sa.LargeBinary)
    human_keypoints: Mapped[bytes | None] = mapped_column(sa.LargeBinary, default=None)
    human_angles: Mapped[bytes | None] = mapped_column(sa.LargeBinary, default=None)
    human_angle_names: Mapped[list[Any]] = mapped_column(default=list)
    handedness: Mapped[str | None] = mapped_column(sa.String(8), default=None)
    contacts: Mapped[bytes] = mapped_column(sa.LargeBinary)
    contact_bodies: Mapped[list[Any]] = mapped_column(default=list)
    contact_fingers: Mapped[list[Any]] = mapped_column(default=list)
    contact_parts: Mapped[list[Any]] = mapped_column(default=list)
    force_closure: Mapped[bool | None] = mapped_column(default=None)
    epsilon: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    torque_length: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    quality_params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    penetration: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    lift_passed: Mapped[bool | None] = mapped_column(default=None)
    lift_translation_m: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    lift_rotation_deg: Mapped[float | None] = mapped_column(sa.Float(53), default=None)
    lift_params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(sa.String(16), default="pending")
    annotator_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id"), default=None)
    reviewer_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id"), default=None)
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    version: Mapped[int] = mapped_column(default=1)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    reviewed_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    hand: Mapped[Hand] = relationship(foreign_keys=[hand_id])
    object: Mapped[GraspObject] = relationship(foreign_keys=[object_id])
    annotator: Mapped[User | None] = relationship(foreign_keys=[annotator_id])
    reviewer: Mapped[User | None] = relationship(foreign_keys=[reviewer_id])


class Review(Base):
    """One review decision. History: a new row per decision, ``grasp_version`` is the version that was reviewed."""

    __tablename__ = "reviews"
    __table_args__ = (
        sa.CheckConstraint(_in("decision", REVIEW_DECISIONS), name="decision"),
        sa.UniqueConstraint("grasp_id", "grasp_version"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    grasp_id: Mapped[int] = mapped_column(sa.ForeignKey("grasps.id", ondelete="CASCADE"), index=True)
    reviewer_id: Mapped[int] = mapped_column(sa.ForeignKey("users.id"))
    decision: Mapped[str] = mapped_column(sa.String(8))
    note: Mapped[str] = mapped_column(sa.Text, default="")
    grasp_version: Mapped[int] = mapped_column()
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditEntry(Base):
    """An admin action: who did what to which thing, with details."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    actor_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id", ondelete="SET NULL"), default=None)
    action: Mapped[str] = mapped_column(sa.String(64), index=True)
    target_type: Mapped[str] = mapped_column(sa.String(64), default="")
    target_id: Mapped[str] = mapped_column(sa.String(200), default="")
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ExportJob(Base):
    """A training-set export (``ufg export`` or the API's background job) with its progress."""

    __tablename__ = "export_jobs"
    __table_args__ = (sa.CheckConstraint(_in("status", JOB_STATUSES), name="status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int | None] = mapped_column(sa.ForeignKey("users.id", ondelete="SET NULL"), default=None)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(sa.String(16), default="queued", index=True)
    rows_done: Mapped[int] = mapped_column(default=0)
    rows_total: Mapped[int] = mapped_column(default=0)
    out_dir: Mapped[str] = mapped_column(sa.String(1000), default="")
    manifest_sha256: Mapped[str | None] = mapped_column(sa.String(64), default=None)
    error: Mapped[str | None] = mapped_column(sa.Text, default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    finished_at: Mapped[dt.datetime | None] = mapped_column(default=None)

    @property
    def progress(self) -> float:
        """Fraction done in [0, 1]."""
        if self.status == "done":
            return 1.0
        return min(1.0, self.rows_done / self.rows_total) if self.rows_total else 0.0
