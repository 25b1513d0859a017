"""What an export reads: the query, the split plan, and the grasp rows streamed in a fixed order.

Rows come from one read-only transaction (a consistent snapshot), ordered by category, object name and grasp id,
fetched ``batch`` at a time through a streaming cursor (a server-side cursor on PostgreSQL): memory stays flat
however many grasps there are. Each row is decoded into an :class:`ExportRow` with numpy arrays, its joints and
actuators reordered to the hand's registered order (a grasp whose names are not a permutation of the hand's is
skipped and listed in the manifest).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import aliased

from annotation_db.arrays import decode_array
from annotation_db.engine import json_dumps, json_loads
from annotation_db.models import GRASP_STATUSES, Category, Grasp, GraspObject, Hand, User
from annotation_db.queries import grasp_filter, joined_grasps
from annotation_db.splits import DEFAULT_RATIO, DEFAULT_SEED, ObjectRef, split_objects, validate_ratio
from server.errors import NotFoundError, UserError

FORMATS = ("parquet", "npz", "jsonl", "unifucgrasp")
DEFAULT_BATCH = 2000


@dataclass(frozen=True)
class ExportQuery:
    """Which grasps to export and how: one hand, optional category, statuses, split ratio and seed, format."""

    hand: str
    fmt: str = "parquet"
    category: str | None = None
    statuses: tuple[str, ...] = ("accepted",)
    ratio: float = DEFAULT_RATIO
    seed: int = DEFAULT_SEED

    def __post_init__(self) -> None:
        if not self.hand:
            raise UserError("--hand is required: an export holds one hand's grasps", code="bad_export")
        if self.fmt not in FORMATS:
            raise UserError(
                f"unknown export format {self.fmt!r}: use {', '.join(FORMATS)}", code="bad_export"
            )
        bad = sorted(set(self.statuses) - set(GRASP_STATUSES))
        if bad or not self.statuses:
            raise UserError(f"unknown status {bad}: use {', '.join(GRASP_STATUSES)}", code="bad_status")
        validate_ratio(self.ratio)
        object.__setattr__(self, "statuses", tuple(sorted(set(self.statuses))))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "ratio", float(self.ratio))

    def as_dict(self) -> dict:
        return {
            "hand": self.hand,
            "format": self.fmt,
            "category": self.category,
            "statuses": list(self.statuses),
            "train_ratio": self.ratio,
            "seed": self.seed,
        }


@dataclass(frozen=True)
class PlannedObject:
    name: str
    category: str
    split: str
    scale: float
    mesh_name: str | None
    mesh_sha256: str | None
    grasps: int


@dataclass
class ExportPlan:
    """The hand's joint/actuator order, the objects with their split, and how many rows will stream."""

    query: ExportQuery
    hand_version: int
    joint_names: list[str]
    actuator_names: list[str]
    objects: dict[str, PlannedObject]
    total: int
    skipped: list[dict] = field(default_factory=list)


@dataclass
class ExportRow:
    """One decoded grasp, arrays in the plan's joint/actuator order. Units: m, rad, N; quaternions wxyz."""

    grasp_id: int
    object: str
    category: str
    split: str
    object_scale: float
    hand: str
    hand_version: int
    calibration_version: int
    pose_frame: str
    base_pos: np.ndarray
    base_quat_wxyz: np.ndarray
    joint_values: np.ndarray
    actuator_values: np.ndarray
    human_keypoints: np.ndarray | None
    human_angles: np.ndarray | None
    handedness: str | None
    contacts: np.ndarray
    contact_bodies: list[str]
    contact_fingers: list[str]
    force_closure: bool | None
    epsilon: float | None
    torque_length: float | None
    mu: float | None
    rays: int | None
    penetration: float | None
    lift_passed: bool | None
    lift_translation_m: float | None
    lift_rotation_deg: float | None
    lift_params: dict
    status: str
    source: str
    annotator: str | None
    reviewer: str | None
    created_at: str
    reviewed_at: str | None
    meta: dict


def _iso(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    if value.tzinfo is not None:
        value = value.astimezone(dt.UTC).replace(tzinfo=None)
    return value.isoformat(timespec="microseconds") + "Z"


def plan_export(conn: sa.Connection, query: ExportQuery) -> ExportPlan:
    """Look up the hand, the matching objects (with grasp counts) and assign each object its split."""
    hand = conn.execute(
        sa.select(Hand.version, Hand.joint_names, Hand.actuator_names).where(Hand.name == query.hand)
    ).first()
    if hand is None:
        raise NotFoundError(f"no hand {query.hand!r} in the database")
    if query.category and conn.scalar(sa.select(Category.id).where(Category.name == query.category)) is None:
        raise NotFoundError(f"no category {query.category!r} in the database")
    where = grasp_filter(hand=query.hand, category=query.category, status=query.statuses)
    rows = conn.execute(
        joined_grasps(
            [
                GraspObject.name,
                Category.name,
                GraspObject.split,
                GraspObject.scale,
                GraspObject.mesh_name,
                GraspObject.mesh_sha256,
                sa.func.count(Grasp.id),
            ]
        )
        .where(*where)
        .group_by(
            GraspObject.id,
            GraspObject.name,
            Category.name,
            GraspObject.split,
            GraspObject.scale,
            GraspObject.mesh_name,
            GraspObject.mesh_sha256,
        )
    ).all()
    refs = [ObjectRef(name=r[0], category=r[1], pinned=r[2]) for r in rows]
    sides = split_objects(refs, ratio=query.ratio, seed=query.seed)
    objects = {
        r[0]: PlannedObject(
            name=r[0],
            category=r[1],
            split=sides[r[0]],
            scale=float(r[3]),
            mesh_name=r[4],
            mesh_sha256=r[5],
            grasps=int(r[6]),
        )
        for r in sorted(rows, key=lambda r: (r[1], r[0]))
    }
    return ExportPlan(
        query=query,
        hand_version=int(hand[0]),
        joint_names=list(hand[1] or []),
        actuator_names=list(hand[2] or []),
        objects=objects,
        total=sum(o.grasps for o in objects.values()),
    )


def _reorder(values: np.ndarray, names: Sequence[str], target: Sequence[str]) -> np.ndarray | None:
    if list(names) == list(target):
        return values
    if len(names) != len(target) or set(names) != set(target):
        return None
    index = {n: i for i, n in enumerate(names)}
    return values[[index[n] for n in target]]


_UNUSED_COLUMNS = {
    "joint_names",
    "actuator_names",
    "updated_at",
    "version",
    "session_id",
    "hand_id",
    "object_id",
    "human_angle_names",
    "source_ref",
}


def _names(value) -> list[str]:
    """A JSON name list as read raw: text on SQLite, already parsed by psycopg on PostgreSQL."""
    return json_loads(value) if isinstance(value, (str, bytes)) else list(value)


def _view(blob: bytes | None) -> np.ndarray | None:
    return decode_array(blob, copy=False)


def _bytewise(conn: sa.Connection, column):
    """Order names by code point on every backend (PostgreSQL's default collation depends on the locale)."""
    return column.collate("C") if conn.dialect.name == "postgresql" else column


def stream_rows(
    conn: sa.Connection, plan: ExportPlan, batch: int = DEFAULT_BATCH
) -> Iterator[list[ExportRow]]:
    """Yield lists of up to ``batch`` decoded rows, in (category, object, grasp id) order."""
    annotator = aliased(User)
    reviewer = aliased(User)
    q = plan.query
    raw_names = [
        sa.type_coerce(Grasp.joint_names, sa.Text).label("joint_names_text"),
        sa.type_coerce(Grasp.actuator_names, sa.Text).label("actuator_names_text"),
    ]
    columns = [c for c in Grasp.__table__.columns if c.name not in _UNUSED_COLUMNS]
    select = (
        joined_grasps(
            [
                *columns,
                *raw_names,
                GraspObject.name.label("object_name"),
                Category.name.label("category_name"),
                annotator.name.label("annotator_name"),
                reviewer.name.label("reviewer_name"),
            ]
        )
        .outerjoin(annotator, annotator.id == Grasp.annotator_id)
        .outerjoin(reviewer, reviewer.id == Grasp.reviewer_id)
        .where(*grasp_filter(hand=q.hand, category=q.category, status=q.statuses))
        .order_by(_bytewise(conn, Category.name), _bytewise(conn, GraspObject.name), Grasp.id)
    )
    result = conn.execution_options(stream_results=True, yield_per=batch).execute(select)
    joint_text = json_dumps(plan.joint_names) if plan.joint_names else None
    act_text = json_dumps(plan.actuator_names) if plan.actuator_names else None
    for partition in result.mappings().partitions(batch):
        out: list[ExportRow] = []
        for m in partition:
            joints = _view(m["joint_values"])
            names = m["joint_names_text"]
            if names != joint_text:  # stored in another order (or the hand lists no joints)
                names = _names(names)
                joints = _reorder(joints, names, plan.joint_names or names)
            acts = _view(m["actuator_values"])
            names = m["actuator_names_text"]
            if names != act_text:
                names = _names(names)
                acts = _reorder(acts, names, plan.actuator_names or names)
            if joints is None or acts is None:
                what = "joint" if joints is None else "actuator"
                plan.skipped.append(
                    {"grasp_id": int(m["id"]), "reason": f"{what} names differ from hand {q.hand!r}"}
                )
                continue
            params = m["quality_params"] or {}
            obj = plan.objects[m["object_name"]]
            out.append(
                ExportRow(
                    grasp_id=int(m["id"]),
                    object=m["object_name"],
                    category=m["category_name"],
                    split=obj.split,
                    object_scale=float(m["object_scale"]),
                    hand=q.hand,
                    hand_version=int(m["hand_version"]),
                    calibration_version=int(m["calibration_version"]),
                    pose_frame=m["pose_frame"],
                    base_pos=_view(m["base_pos"]),
                    base_quat_wxyz=_view(m["base_quat_wxyz"]),
                    joint_values=joints,
                    actuator_values=acts,
                    human_keypoints=_view(m["human_keypoints"]),
                    human_angles=_view(m["human_angles"]),
                    handedness=m["handedness"],
                    contacts=_view(m["contacts"]),
                    contact_bodies=list(m["contact_bodies"]),
                    contact_fingers=list(m["contact_fingers"]),
                    force_closure=m["force_closure"],
                    epsilon=m["epsilon"],
                    torque_length=m["torque_length"],
                    mu=params.get("mu"),
                    rays=params.get("rays"),
                    penetration=m["penetration"],
                    lift_passed=m["lift_passed"],
                    lift_translation_m=m["lift_translation_m"],
                    lift_rotation_deg=m["lift_rotation_deg"],
                    lift_params=dict(m["lift_params"] or {}),
                    status=m["status"],
                    source=m["source"],
                    annotator=m["annotator_name"],
                    reviewer=m["reviewer_name"],
                    created_at=_iso(m["created_at"]),
                    reviewed_at=_iso(m["reviewed_at"]),
                    meta=dict(m["meta"] or {}),
                )
            )
        if out:
            yield out
