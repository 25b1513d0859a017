"""What an export reads: the query, the split plan, and the grasp rows streamed in a fixed order.

Rows come from one read-only transaction (a consistent snapshot), ordered by category, object name and grasp id,
fetched ``batch`` at a time through a streaming cursor (a binary-format server-side cursor on PostgreSQL): memory
stays flat however many grasps there are. Each batch is decoded column by column (the array blobs of one shape in one
``numpy.frombuffer``, JSON columns read as their stored text and parsed once per distinct value) into
:class:`ExportRow` objects with numpy arrays, joints and actuators reordered to the hand's registered order (a grasp
whose names are not a permutation of the hand's is skipped and listed in the manifest).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, cast, overload

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import aliased

from annotation_db.arrays import decode_array
from annotation_db.engine import json_dumps, json_loads
from annotation_db.models import GRASP_STATUSES, Category, Grasp, GraspObject, Hand, User
from annotation_db.queries import grasp_filter, joined_grasps, stored_contact_parts
from annotation_db.splits import DEFAULT_RATIO, DEFAULT_SEED, ObjectRef, split_objects, validate_ratio
from server.errors import NotFoundError, UserError

FORMATS = ("parquet", "npz", "jsonl", "unifucgrasp")
DEFAULT_BATCH = 2000


@dataclass(frozen=True)
class ExportQuery:
    """Which grasps to export and how: one hand, optional category, statuses, split ratio and seed, format;
    ``part``: only grasps with a contact on that functional part (e.g. the trigger); ``lift_passed``: only grasps
    whose stored lift test passed (True) or failed (False); None: any, including those never judged."""

    hand: str
    fmt: str = "parquet"
    category: str | None = None
    statuses: tuple[str, ...] = ("accepted",)
    ratio: float = DEFAULT_RATIO
    seed: int = DEFAULT_SEED
    # False: no matching grasp is an error (EmptyExportError), not an empty training set
    allow_empty: bool = False
    part: str | None = None
    lift_passed: bool | None = None
    source: str | None = None  # a SOURCE_GROUPS name: human, generated, imported, model; None: any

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
            "part": self.part,
            "lift_passed": self.lift_passed,
            **({"source": self.source} if self.source else {}),  # only when chosen: older manifests unchanged
            "statuses": list(self.statuses),
            "train_ratio": self.ratio,
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, params: dict) -> ExportQuery:
        """The query of :meth:`as_dict`'s keys (a stored job's parameters, the REST body), plus ``allow_empty``."""
        lift = params.get("lift_passed")
        return cls(
            hand=params["hand"],
            fmt=params["format"],
            category=params.get("category"),
            statuses=tuple(params.get("statuses") or ("accepted",)),
            ratio=float(params.get("train_ratio", DEFAULT_RATIO)),
            seed=int(params.get("seed", DEFAULT_SEED)),
            allow_empty=bool(params.get("allow_empty", False)),
            part=params.get("part"),
            lift_passed=None if lift is None else bool(lift),
            source=params.get("source"),
        )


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


def disturbance_of(meta: Any) -> dict | None:
    """The optional disturbance test's result stored in a grasp's ``meta`` (``meta.generated.disturbance`` for a
    generated grasp, ``meta.disturbance`` for another: ``{passed, params, translation_m, rotation_deg, reason}``),
    or None when it was not run."""
    meta = meta if isinstance(meta, dict) else {}
    gen = meta.get("generated")
    found = gen.get("disturbance") if isinstance(gen, dict) else None
    found = found if found is not None else meta.get("disturbance")
    return found if isinstance(found, dict) and "passed" in found else None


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
    contact_parts: list[str]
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

    @property
    def disturbance(self) -> dict | None:
        """The optional disturbance test's result stored with the grasp (:func:`disturbance_of`)."""
        return disturbance_of(self.meta)

    @property
    def disturbance_passed(self) -> bool | None:
        d = self.disturbance
        return None if d is None else bool(d["passed"])

    def _disturbance_max(self, key: str) -> float | None:
        d = self.disturbance
        found = list((d or {}).get(key, {}).values())
        if any(v is None for v in found):  # a push that diverged (a capture's stores it as unknown)
            return None
        values = [float(v) for v in found]
        return max(values) if values else None

    @property
    def disturbance_translation_m(self) -> float | None:
        """The largest object translation relative to the palm over the six pushes (m)."""
        return self._disturbance_max("translation_m")

    @property
    def disturbance_rotation_deg(self) -> float | None:
        """The largest object rotation relative to the palm over the six pushes (deg)."""
        return self._disturbance_max("rotation_deg")


@overload
def _iso(value: dt.datetime) -> str: ...
@overload
def _iso(value: None) -> None: ...
@overload
def _iso(value: dt.datetime | None) -> str | None: ...
def _iso(value: dt.datetime | None) -> str | None:
    if value is None:
        return None
    if value.tzinfo is not None:
        value = value.astimezone(dt.UTC).replace(tzinfo=None)
    return value.isoformat(timespec="microseconds") + "Z"


def _filters(query: ExportQuery, statuses: bool = True) -> list[sa.ColumnElement[bool]]:
    """The WHERE clauses of the grasps ``query`` selects (``statuses=False``: in any status)."""
    return grasp_filter(hand=query.hand, category=query.category, status=query.statuses if statuses else None,
                        part=query.part, lift_passed=query.lift_passed, source=query.source)  # fmt: skip


def plan_export(conn: sa.Connection, query: ExportQuery) -> ExportPlan:
    """Look up the hand, the matching objects (with grasp counts) and assign each object its split."""
    hand = conn.execute(
        sa.select(Hand.version, Hand.joint_names, Hand.actuator_names).where(Hand.name == query.hand)
    ).first()
    if hand is None:
        raise NotFoundError(f"no hand {query.hand!r} in the database")
    if query.category and conn.scalar(sa.select(Category.id).where(Category.name == query.category)) is None:
        raise NotFoundError(f"no category {query.category!r} in the database")
    # per object (its id groups them; the other columns are its own, grouped so every backend accepts them)
    columns = [GraspObject.name, Category.name, GraspObject.split, GraspObject.scale, GraspObject.mesh_name,
               GraspObject.mesh_sha256]  # fmt: skip
    rows = conn.execute(
        joined_grasps([*columns, sa.func.count(Grasp.id)]).where(*_filters(query)).group_by(GraspObject.id, *columns)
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
    total = sum(o.grasps for o in objects.values())
    if total == 0 and not query.allow_empty:
        raise EmptyExportError(_empty_reason(conn, query))
    return ExportPlan(
        query=query,
        hand_version=int(hand[0]),
        joint_names=list(hand[1] or []),
        actuator_names=list(hand[2] or []),
        objects=objects,
        total=total,
    )


class EmptyExportError(UserError):
    """No grasp matches the export's filters (an empty training set is almost always a wrong filter)."""

    code = "empty_export"


def _empty_reason(conn: sa.Connection, query: ExportQuery) -> str:
    """Why nothing matched: what the hand (in the category) does have, by status, and how to go on."""
    where = _filters(query, statuses=False)
    query_counts = joined_grasps([Grasp.status, sa.func.count(Grasp.id)]).where(*where).group_by(Grasp.status)
    counts = {status: n for status, n in conn.execute(query_counts)}
    wanted = "/".join(query.statuses)
    scope = f"{query.hand} in category {query.category}" if query.category else query.hand
    if query.part:
        scope += f" with a contact on a {query.part!r} part"
    if query.lift_passed is not None:
        scope += f" whose lift test {'passed' if query.lift_passed else 'failed'}"
    filtered = query.part is not None or query.lift_passed is not None
    if not counts:
        have = f"{scope}: there are none" if filtered else f"{scope} has no grasps at all yet"
    else:
        have = f"{scope} has " + ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
    hint = (
        " (review the pending ones first)"
        if counts.get("pending") and "pending" not in query.statuses
        else ""
    )
    return (
        f"no {wanted} grasps of {scope} to export: {have}{hint}; choose other statuses, or allow an empty "
        "export (CLI --allow-empty, REST allow_empty)"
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


def _decode_column(blobs: Sequence[bytes | None]) -> list[np.ndarray | None]:
    """Decode one array column of a batch into read-only arrays, one ``numpy.frombuffer`` per blob size.

    Same values and the same checks as :func:`decode_array` on each blob: blobs of one length are decoded together
    when they all carry the first one's header bytes (magic, dtype, shape; that first one is checked by
    ``decode_array``), as one ``(rows, *shape)`` array; otherwise each is decoded alone. ``None`` stays ``None``.
    """
    out: list[np.ndarray | None] = [None] * len(blobs)
    by_size: dict[int, list[int]] = {}
    for i, blob in enumerate(blobs):
        if blob is not None:
            by_size.setdefault(len(blob), []).append(i)
    for size, rows in by_size.items():
        head = decode_array(cast(bytes, blobs[rows[0]]), copy=False)  # rows index non-None blobs only
        if len(rows) == 1:
            out[rows[0]] = head
            continue
        offset = size - head.nbytes
        raw = np.frombuffer(b"".join([cast(bytes, blobs[i]) for i in rows]), dtype=np.uint8).reshape(len(rows), size)
        if not (raw[:, :offset] == raw[0, :offset]).all():
            for i in rows:
                out[i] = _view(blobs[i])
            continue
        values = raw[:, offset:].copy().view(head.dtype).reshape((len(rows), *head.shape))
        values.flags.writeable = False
        for j, i in enumerate(rows):
            out[i] = values[j]
    return out


_SCALARS = (str, int, float, bool, type(None))


def _json_column(texts: Sequence[str | None]) -> list:
    """Parse one JSON column of a batch (stored text); a flat list/object repeated in the batch is parsed once.

    Callers copy each value (``list(...)``/``dict(...)``), so a shared flat value is never shared by two rows;
    nested values are parsed per row.
    """
    memo: dict[str, object] = {}
    out: list[Any] = []
    for text in texts:
        if text is None:
            out.append(None)
            continue
        value = memo.get(text)
        if value is None:
            value = json_loads(text)
            items = value.values() if type(value) is dict else value if type(value) is list else ()
            if all(type(v) in _SCALARS for v in items):
                memo[text] = value
        out.append(value)
    return out


def _bytewise(conn: sa.Connection, column):
    """Order names by code point on every backend (PostgreSQL's default collation depends on the locale)."""
    return column.collate("C") if conn.dialect.name == "postgresql" else column


def _fetch_batches(
    conn: sa.Connection, select: sa.Select, batch: int
) -> Iterator[tuple[dict[str, int], Sequence[Sequence[Any]]]]:
    """Run ``select`` and yield ``(column index by name, rows as tuples)`` ``batch`` rows at a time.

    PostgreSQL: a server-side cursor of the transaction's own psycopg connection (same snapshot) in *binary* format
    (bytea arrives as raw bytes, not hex text; floats and timestamps as binary), ``batch`` rows per FETCH. Values are
    what SQLAlchemy would give except timestamps, which stay naive UTC (``_iso`` reads both the same). SQLite: a
    streaming SQLAlchemy result.
    """
    if conn.dialect.name == "postgresql":
        compiled = select.compile(dialect=conn.dialect, compile_kwargs={"render_postcompile": True})
        raw = conn.connection.driver_connection
        if raw is None:
            raise RuntimeError("export: the PostgreSQL connection has no driver connection")
        with raw.cursor(f"ufg_export_{id(select):x}", binary=True) as cur:
            cur.itersize = batch
            cur.execute(str(compiled), compiled.params)
            index = {d.name: i for i, d in enumerate(cur.description)}
            while rows := cur.fetchmany(batch):
                yield index, rows
        return
    result = conn.execution_options(stream_results=True, yield_per=batch).execute(select)
    index = {name: i for i, name in enumerate(result.keys())}
    for rows in result.partitions(batch):
        yield index, rows


def _json_text(conn: sa.Connection, column):
    """A JSON column as its stored text (name lists are compared with the hand's as text: no parse per row)."""
    if conn.dialect.name == "postgresql":
        return sa.cast(column, sa.Text)  # psycopg would parse a json column whatever SQLAlchemy's type says
    return sa.type_coerce(column, sa.Text)


_JSON_COLUMNS = (
    "contact_bodies",
    "contact_fingers",
    "contact_parts",
    "quality_params",
    "lift_params",
    "meta",
)
_ARRAY_COLUMNS = (
    "base_pos",
    "base_quat_wxyz",
    "joint_values",
    "actuator_values",
    "human_keypoints",
    "human_angles",
    "contacts",
)


def stream_rows(
    conn: sa.Connection, plan: ExportPlan, batch: int = DEFAULT_BATCH
) -> Iterator[list[ExportRow]]:
    """Yield lists of up to ``batch`` decoded rows, in (category, object, grasp id) order."""
    annotator = aliased(User)
    reviewer = aliased(User)
    q = plan.query
    raw_names = [
        _json_text(conn, Grasp.joint_names).label("joint_names_text"),
        _json_text(conn, Grasp.actuator_names).label("actuator_names_text"),
        *(_json_text(conn, Grasp.__table__.c[name]).label(name) for name in _JSON_COLUMNS),
    ]
    skip = _UNUSED_COLUMNS | set(_JSON_COLUMNS)
    columns = [c for c in Grasp.__table__.columns if c.name not in skip]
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
        .where(*_filters(q))
        .order_by(_bytewise(conn, Category.name), _bytewise(conn, GraspObject.name), Grasp.id)
    )
    joint_text = json_dumps(plan.joint_names) if plan.joint_names else None
    act_text = json_dumps(plan.actuator_names) if plan.actuator_names else None
    for index, partition in _fetch_batches(conn, select, batch):
        col = list(zip(*partition))
        c: dict[str, Sequence[Any]] = {name: col[i] for name, i in index.items()}
        # Any: the NOT NULL columns decode to arrays, the nullable ones to an array or None
        arrays: dict[str, list[Any]] = {name: _decode_column(c[name]) for name in _ARRAY_COLUMNS}
        c.update({name: _json_column(c[name]) for name in _JSON_COLUMNS})
        out: list[ExportRow] = []
        for i in range(len(partition)):
            grasp_id = int(c["id"][i])
            joints = arrays["joint_values"][i]
            names = c["joint_names_text"][i]
            if names != joint_text:  # stored in another order (or the hand lists no joints)
                names = _names(names)
                joints = _reorder(joints, names, plan.joint_names or names)
            acts = arrays["actuator_values"][i]
            names = c["actuator_names_text"][i]
            if names != act_text:
                names = _names(names)
                if not names and acts.size == 0 and plan.actuator_names:
                    # no actuator values recorded (grasps imported from another dataset): unknown, not skipped
                    acts = np.full(len(plan.actuator_names), np.nan)
                else:
                    acts = _reorder(acts, names, plan.actuator_names or names)
            if joints is None or acts is None:
                what = "joint" if joints is None else "actuator"
                plan.skipped.append(
                    {"grasp_id": grasp_id, "reason": f"{what} names differ from hand {q.hand!r}"}
                )
                continue
            params = c["quality_params"][i] or {}
            object_name = c["object_name"][i]
            lift_params = c["lift_params"][i]
            meta = c["meta"][i]
            out.append(
                ExportRow(
                    grasp_id=grasp_id,
                    object=object_name,
                    category=c["category_name"][i],
                    split=plan.objects[object_name].split,
                    object_scale=float(c["object_scale"][i]),
                    hand=q.hand,
                    hand_version=int(c["hand_version"][i]),
                    calibration_version=int(c["calibration_version"][i]),
                    pose_frame=c["pose_frame"][i],
                    base_pos=arrays["base_pos"][i],
                    base_quat_wxyz=arrays["base_quat_wxyz"][i],
                    joint_values=joints,
                    actuator_values=acts,
                    human_keypoints=arrays["human_keypoints"][i],
                    human_angles=arrays["human_angles"][i],
                    handedness=c["handedness"][i],
                    contacts=arrays["contacts"][i],
                    contact_bodies=list(c["contact_bodies"][i]),
                    contact_fingers=list(c["contact_fingers"][i]),
                    contact_parts=stored_contact_parts(c["contact_parts"][i], len(arrays["contacts"][i])),
                    force_closure=c["force_closure"][i],
                    epsilon=c["epsilon"][i],
                    torque_length=c["torque_length"][i],
                    mu=params.get("mu"),
                    rays=params.get("rays"),
                    penetration=c["penetration"][i],
                    lift_passed=c["lift_passed"][i],
                    lift_translation_m=c["lift_translation_m"][i],
                    lift_rotation_deg=c["lift_rotation_deg"][i],
                    lift_params=dict(lift_params or {}),
                    status=c["status"][i],
                    source=c["source"][i],
                    annotator=c["annotator_name"][i],
                    reviewer=c["reviewer_name"][i],
                    created_at=_iso(c["created_at"][i]),
                    reviewed_at=_iso(c["reviewed_at"][i]),
                    meta=dict(meta or {}),
                )
            )
        if out:
            yield out
