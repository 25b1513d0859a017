"""The grasp record: every field a stored grasp carries (DESIGN.md "Every stored grasp carries").

A :class:`GraspRecord` is a plain dataclass of numpy arrays, names and metadata: what the studio captured (robot
hand configuration, base pose, contacts, the human hand it came from), how it was judged (force closure, epsilon,
penetration, lift test with its parameters) and where it is in review. ``to_dict()`` gives JSON-safe builtins
(lists of Python floats, ISO 8601 timestamps) and ``from_dict()`` reads them back: float64 arrays round-trip bit
for bit through ``json.dumps``/``json.loads``.

Frames: with ``pose_frame = "palm"`` (the default, as in ``annotation_db``) ``base_pos``/``base_quat_wxyz`` are the
pose of the palm frame (the contract's palm convention) in the object frame, and contact positions and normals are
in the object frame too. Units: metres, radians, newtons; quaternions ``wxyz``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.grasp.errors import GraspRecordError
from server.human.k2j import HUMAN_JOINT_NAMES

RECORD_SCHEMA = 1
"""Version of the ``to_dict`` layout (key ``"schema"``)."""

GRASP_STATUSES = ("pending", "accepted", "rejected", "imported")
"""Review states, as in ``annotation_db.models.GRASP_STATUSES``."""

CONTACT_COLUMNS = (
    "pos_x", "pos_y", "pos_z", "normal_x", "normal_y", "normal_z",
    "normal_force", "tangent_force_1", "tangent_force_2", "penetration",
)  # fmt: skip
"""Columns of :meth:`GraspRecord.contacts_matrix` (the ``(k, 10)`` layout of ``annotation_db``'s ``contacts``)."""

# Array fields: name -> trailing shape (leading dimension free where marked -1), optional?
_ARRAYS: dict[str, tuple[tuple[int, ...], bool]] = {
    "base_pos": ((3,), False),
    "base_quat_wxyz": ((4,), False),
    "joint_values": ((-1,), False),
    "actuator_values": ((-1,), False),
    "human_keypoints": ((21, 3), True),
    "human_angles": ((20,), True),
    "contact_positions": ((-1, 3), False),
    "contact_normals": ((-1, 3), False),
    "contact_normal_forces": ((-1,), False),
    "contact_tangent_forces": ((-1, 2), False),
    "contact_penetrations": ((-1,), False),
}
_TIMESTAMPS = ("created_at", "updated_at", "reviewed_at")


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass(eq=False)
class GraspRecord:
    """One grasp of one robot hand on one object.

    Identity: ``hand`` + ``hand_version`` (the hand description's version), ``calibration_version`` (the JAM/RTJ
    calibration used; 0 = built-in default mapping), ``object_name`` (+ ``object_id`` in the database, if
    stored) + ``object_scale``.

    Hand state: ``base_pos`` (3,) m and ``base_quat_wxyz`` (4,) (see ``pose_frame``), ``joint_names`` +
    ``joint_values`` (n,) rad (the robot joint vector, theta_RH), ``actuator_names`` + ``actuator_values`` (m,)
    (the actuator vector u, = J+ theta_RH).

    Human hand it came from (optional): ``human_keypoints`` (21, 3) m in MediaPipe order, ``human_angles`` (20,)
    rad (K2J's theta_HH) with ``human_angle_names``, ``handedness``.

    Contacts (k of them, ``pose_frame`` frame): ``contact_positions`` (k, 3) m, ``contact_normals`` (k, 3) unit
    into the object, ``contact_normal_forces`` (k,) N, ``contact_tangent_forces`` (k, 2) N (contact frame),
    ``contact_penetrations`` (k,) m, ``contact_bodies`` (hand link) and ``contact_fingers`` per contact, and
    ``contact_parts``: the object's functional part each contact lies on (the paper's functional regions: trigger,
    handle, cap, ...), ``""`` on none of them; a record that never had parts (stored before they were labelled,
    imported) reads as all ``""``.

    Quality: ``force_closure``, ``epsilon`` (Ferrari-Canny L1, torques / ``torque_length`` m), ``mu``, ``rays``
    (the friction cones), ``penetration`` (max depth, m). Lift test: ``lift_passed``, ``lift_translation_m``,
    ``lift_rotation_deg`` (object relative to the palm) and ``lift_params`` (how it was run and judged).
    ``None`` = not evaluated.

    Review: ``annotator``, ``reviewer``, ``status`` (one of :data:`GRASP_STATUSES`), ``review_note``, ``source``
    (``capture``, ``replay``, ``import``, ``proposal``, ...) with ``source_ref`` (e.g. the recording and frame),
    ``session_id`` (the annotation session), ``meta`` (free JSON), ``id`` and ``version`` (the database row), ``created_at``/``updated_at``/``reviewed_at`` (timezone-aware UTC; naive values are taken as
    UTC).
    """

    hand: str
    hand_version: int
    object_name: str
    joint_names: list[str]
    joint_values: np.ndarray
    base_pos: np.ndarray = field(default_factory=lambda: np.zeros((3,)))
    base_quat_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    calibration_version: int = 0
    object_id: int | None = None
    object_scale: float = 1.0
    pose_frame: str = "palm"
    actuator_names: list[str] = field(default_factory=list)
    actuator_values: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    handedness: str | None = None
    human_keypoints: np.ndarray | None = None
    human_angles: np.ndarray | None = None
    human_angle_names: list[str] = field(default_factory=list)
    contact_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    contact_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    contact_normal_forces: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    contact_tangent_forces: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    contact_penetrations: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    contact_bodies: list[str] = field(default_factory=list)
    contact_fingers: list[str] = field(default_factory=list)
    contact_parts: list[str] = field(default_factory=list)
    force_closure: bool | None = None
    epsilon: float | None = None
    torque_length: float | None = None
    mu: float = 0.5
    rays: int = 6
    penetration: float | None = None
    lift_passed: bool | None = None
    lift_translation_m: float | None = None
    lift_rotation_deg: float | None = None
    lift_params: dict[str, Any] = field(default_factory=dict)
    annotator: str | None = None
    reviewer: str | None = None
    status: str = "pending"
    review_note: str = ""
    source: str = "capture"
    source_ref: str | None = None
    session_id: int | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    id: int | None = None
    version: int = 1
    created_at: dt.datetime = field(default_factory=_utcnow)
    updated_at: dt.datetime = field(default_factory=_utcnow)
    reviewed_at: dt.datetime | None = None

    def __post_init__(self) -> None:
        for name, (shape, optional) in _ARRAYS.items():
            setattr(self, name, _check_array(name, getattr(self, name), shape, optional))
        for name in (
            "joint_names",
            "actuator_names",
            "human_angle_names",
            "contact_bodies",
            "contact_fingers",
            "contact_parts",
        ):
            setattr(self, name, _check_names(name, getattr(self, name)))
        for name in ("hand", "object_name", "pose_frame", "status", "source"):
            _check_str(name, getattr(self, name))
        for name in ("handedness", "annotator", "reviewer", "source_ref"):
            if getattr(self, name) is not None:
                _check_str(name, getattr(self, name))
        if not isinstance(self.review_note, str):
            raise GraspRecordError("review_note must be a string", code="type")
        if not self.hand or not self.object_name:
            raise GraspRecordError("a grasp record needs a hand name and an object name", code="missing")
        self.hand_version = _check_int("hand_version", self.hand_version, minimum=0)
        self.calibration_version = _check_int("calibration_version", self.calibration_version, minimum=0)
        self.rays = _check_int("rays", self.rays, minimum=3)
        self.version = _check_int("version", self.version, minimum=1)
        if self.object_id is not None:
            self.object_id = _check_int("object_id", self.object_id, minimum=0)
        for name in ("id", "session_id"):
            if getattr(self, name) is not None:
                setattr(self, name, _check_int(name, getattr(self, name), minimum=0))
        self.object_scale = _check_float("object_scale", self.object_scale, positive=True)
        self.mu = _check_float("mu", self.mu, positive=True)
        for name in ("epsilon", "penetration", "lift_translation_m", "lift_rotation_deg"):
            if getattr(self, name) is not None:
                setattr(self, name, _check_float(name, getattr(self, name), nonnegative=True))
        if self.torque_length is not None:
            self.torque_length = _check_float("torque_length", self.torque_length, positive=True)
        for name in ("force_closure", "lift_passed"):
            value = getattr(self, name)
            if value is not None:
                if not isinstance(value, (bool, np.bool_)):
                    raise GraspRecordError(f"{name} must be true, false or null, got {value!r}", code="type")
                setattr(self, name, bool(value))
        if self.status not in GRASP_STATUSES:
            raise GraspRecordError(
                f"status must be one of {', '.join(GRASP_STATUSES)}, got {self.status!r}", code="status"
            )
        if self.handedness is not None and self.handedness not in ("right", "left"):
            raise GraspRecordError(
                f"handedness must be 'right' or 'left', got {self.handedness!r}", code="type"
            )
        for name in ("lift_params", "meta"):
            _check_json(name, getattr(self, name))
        for name in _TIMESTAMPS:
            value = getattr(self, name)
            if value is None and name != "reviewed_at":
                raise GraspRecordError(f"{name} is required", code="missing")
            if value is not None:
                setattr(self, name, _check_time(name, value))
        self._check_consistency()

    def _check_consistency(self) -> None:
        q = float(np.linalg.norm(self.base_quat_wxyz))
        if abs(q - 1.0) > 1e-6:
            raise GraspRecordError(
                f"base_quat_wxyz must be a unit quaternion (norm {q:.6g})", code="quaternion"
            )
        _same_length("joint_names", self.joint_names, "joint_values", self.joint_values)
        _same_length("actuator_names", self.actuator_names, "actuator_values", self.actuator_values)
        if self.human_angles is not None and len(self.human_angle_names) != 20:
            raise GraspRecordError("human_angles need their 20 human_angle_names (K2J order)", code="shape")
        if self.human_angles is None and self.human_angle_names:
            raise GraspRecordError("human_angle_names given without human_angles", code="shape")
        k = self.contact_positions.shape[0]
        for name in (
            "contact_normals",
            "contact_normal_forces",
            "contact_tangent_forces",
            "contact_penetrations",
        ):
            if getattr(self, name).shape[0] != k:
                raise GraspRecordError(
                    f"{name} has {getattr(self, name).shape[0]} rows but there are {k} contact positions",
                    code="shape",
                )
        if not self.contact_parts:
            self.contact_parts = [""] * k  # not labelled: on no known part
        for name in ("contact_bodies", "contact_fingers", "contact_parts"):
            if len(getattr(self, name)) != k:
                raise GraspRecordError(f"{name} needs one name per contact ({k})", code="shape")
        if len(set(self.joint_names)) != len(self.joint_names):
            raise GraspRecordError("joint_names contains duplicates", code="shape")

    # ------------------------------------------------------------------ views and builders

    @property
    def n_contacts(self) -> int:
        return int(self.contact_positions.shape[0])

    @property
    def joints(self) -> dict[str, float]:
        """Joint values by name (rad)."""
        return dict(zip(self.joint_names, self.joint_values.tolist(), strict=True))

    def contacts_matrix(self) -> np.ndarray:
        """The contacts as one ``(k, 10)`` array, columns :data:`CONTACT_COLUMNS`."""
        return np.hstack(
            [
                self.contact_positions,
                self.contact_normals,
                self.contact_normal_forces[:, None],
                self.contact_tangent_forces,
                self.contact_penetrations[:, None],
            ]
        )

    def with_contacts(self, contacts: Iterable[Any]) -> GraspRecord:
        """A copy with the contacts of objects shaped like ``server.sim.contacts.Contact`` (``pos``, ``normal``,
        ``normal_force``, ``tangent_force``, ``penetration``, ``hand_body``, ``finger``, optionally ``part``: the
        functional part, None or ``""`` for none); ``penetration`` becomes the deepest one."""
        items = list(contacts)
        try:
            pos = np.array([np.asarray(c.pos, float) for c in items]).reshape(-1, 3)
            nrm = np.array([np.asarray(c.normal, float) for c in items]).reshape(-1, 3)
            fn = np.array([float(c.normal_force) for c in items])
            ft = np.array([np.asarray(c.tangent_force, float) for c in items]).reshape(-1, 2)
            pen = np.array([float(c.penetration) for c in items])
            bodies = [str(c.hand_body) for c in items]
            fingers = [str(c.finger) for c in items]
            parts = [str(getattr(c, "part", None) or "") for c in items]
        except (AttributeError, ValueError, TypeError) as exc:
            raise GraspRecordError(f"contacts are not shaped like sim contacts: {exc}", code="type") from None
        return dataclasses.replace(
            self,
            contact_positions=pos,
            contact_normals=nrm,
            contact_normal_forces=fn,
            contact_tangent_forces=ft,
            contact_penetrations=pen,
            contact_bodies=bodies,
            contact_fingers=fingers,
            contact_parts=parts,
            penetration=float(pen.max()) if pen.size else 0.0,
        )

    def with_quality(self, quality: Any) -> GraspRecord:
        """A copy with the fields of a :class:`server.grasp.quality.GraspQuality`."""
        return dataclasses.replace(
            self,
            force_closure=bool(quality.force_closure),
            epsilon=float(quality.epsilon),
            torque_length=float(quality.torque_length),
            mu=float(quality.mu),
            rays=int(quality.rays),
        )

    def with_lift(self, result: Any) -> GraspRecord:
        """A copy with a lift-test result (``passed``, ``translation_m``, ``rotation_deg``, ``params`` with
        ``to_dict()`` or a mapping), e.g. ``server.sim.lift.LiftResult``."""
        params = result.params
        params = params.to_dict() if hasattr(params, "to_dict") else dict(params)
        return dataclasses.replace(
            self,
            lift_passed=bool(result.passed),
            lift_translation_m=float(result.translation_m),
            lift_rotation_deg=float(result.rotation_deg),
            lift_params=params,
        )

    # ------------------------------------------------------------------ serialisation

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict: arrays as nested lists of floats (exact), timestamps as ISO 8601 with offset."""
        out: dict[str, Any] = {"schema": RECORD_SCHEMA}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                out[f.name] = value.tolist()
            elif isinstance(value, dt.datetime):
                out[f.name] = value.isoformat()
            elif isinstance(value, list):
                out[f.name] = list(value)
            elif isinstance(value, dict):
                out[f.name] = json.loads(json.dumps(value))
            else:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], strict: bool = True) -> GraspRecord:
        """Read a :meth:`to_dict` dict (e.g. after ``json.loads``); raises :class:`GraspRecordError`.

        Arrays may be lists or numpy arrays, timestamps ISO strings or datetimes. ``strict=False`` ignores keys
        that are not fields (e.g. the extra keys of ``annotation_db.queries.grasp_to_record``).
        """
        if not isinstance(data, Mapping):
            raise GraspRecordError("a grasp record must be a JSON object", code="type")
        schema = data.get("schema", RECORD_SCHEMA)
        if schema != RECORD_SCHEMA:
            raise GraspRecordError(f"unsupported grasp record schema {schema!r} (this is {RECORD_SCHEMA})")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names - {"schema"})
        if unknown and strict:
            raise GraspRecordError(f"unknown grasp record fields: {', '.join(unknown)}", code="unknown_field")
        missing = [
            n for n in ("hand", "hand_version", "object_name", "joint_names", "joint_values") if n not in data
        ]
        if missing:
            raise GraspRecordError(f"grasp record is missing {', '.join(missing)}", code="missing")
        kwargs: dict[str, Any] = {}
        for name in names & set(data):
            value = data[name]
            if name in _ARRAYS and value is not None:
                value = _array_from_json(name, value, _ARRAYS[name][0])
            elif name in _TIMESTAMPS and value is not None:
                value = _parse_time(name, value)
            kwargs[name] = value
        return cls(**kwargs)

    @classmethod
    def from_mapping(
        cls, data: Any, defaults: Mapping[str, Any] | Callable[[Mapping[str, Any]], Mapping[str, Any]] | None = None
    ) -> GraspRecord:
        """A record from a grasp as outside data spells it: the one reader of the older spellings (an importer's
        dict, a stored row, ``ufg`` JSON), so every other layer, the database included, sees only this schema.

        ``data``: a :class:`GraspRecord` (returned as it is), another dataclass, or a mapping with the field names
        or these older spellings: ``object`` for ``object_name``; ``contacts`` as the ``(k, 10)`` matrix
        (:data:`CONTACT_COLUMNS`, with ``contact_bodies`` / ``contact_fingers`` / ``contact_parts``) or as a list
        of contact mappings or objects (``pos, normal, normal_force, tangent_force, penetration, hand_body,
        finger``, optionally ``part``); a nested ``quality`` mapping (``force_closure, epsilon, torque_length, mu,
        rays``) and a nested ``lift`` mapping (``passed, translation_m, rotation_deg, params``; ``params`` may be a
        dataclass). None means "not given" for every field with a default; ``human_angles`` without names are in
        K2J order (:data:`server.human.k2j.HUMAN_JOINT_NAMES`); a missing ``penetration`` is the deepest
        contact's. Keys that are no field (``annotator_id``, ``quality_params``, ...) are ignored. ``defaults``:
        values for fields ``data`` does not give, or a function of the translated fields that returns them (the
        database looks up the hand and object they name and passes the hand's version and the object's scale).
        """
        if isinstance(data, GraspRecord):
            return data
        fields = _outside_fields(data)
        if callable(defaults):
            defaults = defaults(fields)
        for name, value in (defaults or {}).items():
            if fields.get(name) is None:
                fields[name] = value
        missing = [n for n in ("hand", "hand_version", "object_name", "joint_names", "joint_values")
                   if fields.get(n) is None]  # fmt: skip
        if missing:
            raise GraspRecordError(f"grasp record is missing {', '.join(missing)}", code="missing")
        for name in _TIMESTAMPS:
            if fields.get(name) is not None:
                fields[name] = _parse_time(name, fields[name])
        return cls(**fields)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GraspRecord):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


# ---------------------------------------------------------------------- validation helpers


def _check_array(name: str, value: Any, shape: tuple[int, ...], optional: bool) -> np.ndarray | None:
    if value is None:
        if optional:
            return None
        raise GraspRecordError(f"{name} is required", code="missing")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GraspRecordError(f"{name} must be an array of numbers", code="type") from None
    if arr.size == 0 and shape[0] == -1:
        arr = arr.reshape((0, *shape[1:]))
    if arr.ndim != len(shape) or any(
        want not in (-1, got) for want, got in zip(shape, arr.shape, strict=True)
    ):
        want = (
            "("
            + ", ".join("k" if s == -1 else str(s) for s in shape)
            + ("," if len(shape) == 1 else "")
            + ")"
        )
        raise GraspRecordError(f"{name} must have shape {want}, got {arr.shape}", code="shape")
    if not np.all(np.isfinite(arr)):
        raise GraspRecordError(f"{name} contains NaN or infinite values", code="nan")
    return arr


def _array_from_json(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise GraspRecordError(f"{name} must be a list of numbers", code="type")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GraspRecordError(f"{name} must be a (nested) list of numbers", code="type") from None
    if arr.size == 0 and shape[0] == -1:
        arr = arr.reshape((0, *shape[1:]))
    return arr


def _check_names(name: str, value: Any) -> list[str]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise GraspRecordError(f"{name} must be a list of strings", code="type")
    if not all(isinstance(v, str) for v in value):
        raise GraspRecordError(f"{name} must contain only strings", code="type")
    return list(value)


def _check_str(name: str, value: Any) -> None:
    if not isinstance(value, str):
        raise GraspRecordError(f"{name} must be a string, got {type(value).__name__}", code="type")


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise GraspRecordError(f"{name} must be an integer, got {value!r}", code="type")
    if value < minimum:
        raise GraspRecordError(f"{name} must be >= {minimum}, got {value}", code="type")
    return int(value)


def _check_float(name: str, value: Any, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise GraspRecordError(f"{name} must be a number, got {value!r}", code="type")
    out = float(value)
    if not np.isfinite(out):
        raise GraspRecordError(f"{name} must be finite, got {value!r}", code="nan")
    if positive and out <= 0:
        raise GraspRecordError(f"{name} must be > 0, got {value!r}", code="type")
    if nonnegative and out < 0:
        raise GraspRecordError(f"{name} must be >= 0, got {value!r}", code="type")
    return out


def _check_json(name: str, value: Any) -> None:
    if not isinstance(value, dict):
        raise GraspRecordError(f"{name} must be a JSON object (dict)", code="type")
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise GraspRecordError(f"{name} is not JSON-safe: {exc}", code="type") from None


def _check_time(name: str, value: Any) -> dt.datetime:
    if not isinstance(value, dt.datetime):
        raise GraspRecordError(f"{name} must be a datetime, got {type(value).__name__}", code="timestamp")
    if value.tzinfo is None or value.utcoffset() is None:
        return value.replace(tzinfo=dt.UTC)
    return value


def _parse_time(name: str, value: Any) -> dt.datetime:
    if isinstance(value, dt.datetime):
        return value
    if not isinstance(value, str):
        raise GraspRecordError(f"{name} must be an ISO 8601 timestamp string", code="timestamp")
    try:
        return dt.datetime.fromisoformat(value)
    except ValueError:
        raise GraspRecordError(f"{name} is not an ISO 8601 timestamp: {value!r}", code="timestamp") from None


def _same_length(names_field: str, names: list[str], values_field: str, values: np.ndarray) -> None:
    if len(names) != values.shape[0]:
        raise GraspRecordError(
            f"{names_field} has {len(names)} names but {values_field} has {values.shape[0]} values",
            code="shape",
        )


# ---------------------------------------------------------------------- the older spellings (from_mapping only)

_FIELDS = frozenset(f.name for f in dataclasses.fields(GraspRecord))
_QUALITY = ("force_closure", "epsilon", "torque_length", "mu", "rays")
_LIFT = {"lift_passed": "passed", "lift_translation_m": "translation_m", "lift_rotation_deg": "rotation_deg",
         "lift_params": "params"}  # fmt: skip
_CONTACT_ARRAYS = ("contact_positions", "contact_normals", "contact_normal_forces", "contact_tangent_forces",
                   "contact_penetrations")  # fmt: skip


def _get(obj: Any, name: str, default: Any = None) -> Any:
    return obj.get(name, default) if isinstance(obj, Mapping) else getattr(obj, name, default)


def _names(values: Any, k: int) -> list[str]:
    """One name per contact (None: ``""``; none given: ``""`` each)."""
    return [str(v) if v is not None else "" for v in values] if values else [""] * k


def _outside_fields(data: Any) -> dict[str, Any]:
    """:meth:`GraspRecord.from_mapping`'s translation of the older spellings to field names (checks come after,
    in ``GraspRecord.__post_init__``)."""
    if dataclasses.is_dataclass(data) and not isinstance(data, type):
        data = {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}
    if not isinstance(data, Mapping):
        raise GraspRecordError(f"a grasp record must be a mapping or a dataclass, got {type(data).__name__}",
                               code="type")  # fmt: skip
    rec = dict(data)
    out = {k: v for k, v in rec.items() if k in _FIELDS and v is not None}
    if "object_name" not in out and rec.get("object"):
        out["object_name"] = rec["object"]
    quality, lift = rec.get("quality") or {}, rec.get("lift") or {}
    for name in _QUALITY:
        if name not in out and _get(quality, name) is not None:
            out[name] = _get(quality, name)
    for name, nested in _LIFT.items():
        if name not in out and _get(lift, nested) is not None:
            out[name] = _get(lift, nested)
    params = out.get("lift_params", {})
    if dataclasses.is_dataclass(params) and not isinstance(params, type):
        params = dataclasses.asdict(params)
    out["lift_params"] = {str(k): v for k, v in dict(params).items()}
    if isinstance(out.get("rays"), (float, np.floating)) and float(out["rays"]).is_integer():
        out["rays"] = int(out["rays"])
    for name in ("hand_version", "calibration_version"):  # 0 / "" = not given (the hand's own / the default)
        if not out.get(name):
            out.pop(name, None)
    if not out.get("status"):
        out.pop("status", None)
    if "actuator_values" not in out:
        out["actuator_values"] = np.zeros(len(out.get("actuator_names") or []))
    if out.get("human_angles") is not None and not out.get("human_angle_names"):
        out["human_angle_names"] = list(HUMAN_JOINT_NAMES)
    _outside_contacts(rec, out)
    if out.get("penetration") is None and len(out.get("contact_penetrations", ())):
        out["penetration"] = float(np.max(out["contact_penetrations"]))
    return out


def _outside_contacts(rec: Mapping[str, Any], out: dict[str, Any]) -> None:
    """Contacts given as the ``(k, 10)`` matrix, as a list of contacts, or as split columns with defaults."""
    contacts = rec.get("contacts")
    if out.get("contact_positions") is not None:
        k = len(np.asarray(out["contact_positions"]).reshape(-1, 3))
        out.setdefault("contact_normal_forces", np.zeros(k))
        out.setdefault("contact_tangent_forces", np.zeros((k, 2)))
        out.setdefault("contact_penetrations", np.zeros(k))
    elif contacts is not None:
        if isinstance(contacts, np.ndarray):
            checked = _check_array("contacts", contacts, (-1, len(CONTACT_COLUMNS)), False)
            assert checked is not None  # not optional: a given array is checked, never dropped
            arr = checked
        else:
            items = list(contacts)
            try:
                arr = np.array([[*np.asarray(_get(c, "pos"), float).reshape(3),
                                 *np.asarray(_get(c, "normal"), float).reshape(3),
                                 float(_get(c, "normal_force", 0.0)),
                                 *np.asarray(_get(c, "tangent_force", (0.0, 0.0)), float).reshape(2),
                                 float(_get(c, "penetration", 0.0))] for c in items]).reshape(-1, 10)  # fmt: skip
            except (TypeError, ValueError) as exc:
                raise GraspRecordError(f"contacts are not shaped like sim contacts: {exc}", code="type") from None
            out.setdefault("contact_bodies", [str(_get(c, "hand_body", "")) for c in items])
            out.setdefault("contact_fingers", [str(_get(c, "finger", "") or "") for c in items])
            out.setdefault("contact_parts", [str(_get(c, "part", "") or "") for c in items])
        k = len(arr)
        out.update(contact_positions=arr[:, 0:3], contact_normals=arr[:, 3:6], contact_normal_forces=arr[:, 6],
                   contact_tangent_forces=arr[:, 7:9], contact_penetrations=arr[:, 9])  # fmt: skip
    else:
        return
    for name in ("contact_bodies", "contact_fingers", "contact_parts"):
        out[name] = _names(out.get(name), k)
