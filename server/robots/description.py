"""The robot hand description: typed dataclasses, ``hand.toml`` parsing and writing, JSON dicts.

A hand is data, not code: ``hand.toml`` names the model file (MJCF or URDF), the robot joint vector order, the
fingers with their joints and fingertip, the palm frame, the actuators, the coupling matrix ``J`` of the paper's
RTJ step (``joints = J @ actuators``) and the per-finger blocks ``W`` of the paper's JAM step
(``theta_robot = W theta_human + b``). The format is documented for users in ``docs/hands.md``.

Everything here is pure data (numpy + tomllib): :mod:`server.robots.loader` compiles the model and fills the values
read from it (limits, actuator ranges, ``J`` when it comes from the model).

Frames and units: metres and radians. The palm frame follows the human palm convention of ``server.human``: origin at
the palm centre, ``x`` distal (towards the middle finger), ``z`` out of the *back* of the hand, ``y = z x x``; it is
given as an offset (``pos``, ``quat_wxyz``) in the frame of the palm body.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from server.robots.errors import HandFormatError

FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
"""The fingers a description may name, in the human order of K2J (MediaPipe order)."""

_HUMAN_JOINT_SUFFIXES = {
    "thumb": ("cmc_abd", "cmc_flex", "mcp_flex", "ip_flex"),
    **{f: ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex") for f in ("index", "middle", "ring", "little")},
}
HUMAN_JOINT_NAMES: tuple[str, ...] = tuple(f"{f}_{s}" for f in FINGER_NAMES for s in _HUMAN_JOINT_SUFFIXES[f])
"""The 20 human joint angles produced by K2J (``server.human.k2j.HUMAN_JOINT_NAMES``, see docs/contracts.md)."""

HAND_TOML = "hand.toml"
Handedness = Literal["right", "left"]
ModelFormat = Literal["mjcf", "urdf"]
TipKind = Literal["site", "body"]


@dataclass(frozen=True)
class FingerSpec:
    """One finger: its robot joints proximal -> distal and the site or body at the fingertip pad."""

    joints: list[str]
    tip: str
    tip_kind: TipKind = "body"


@dataclass(frozen=True, eq=False)
class PalmFrame:
    """The palm frame as an offset in the palm body's frame: ``pos`` (3,) metres, ``quat_wxyz`` (4,) unit."""

    body: str
    pos: np.ndarray
    quat_wxyz: np.ndarray

    def rotation(self) -> np.ndarray:
        """The (3, 3) rotation of the palm frame in the palm body's frame (columns x, y, z)."""
        return quat_to_matrix(self.quat_wxyz)


@dataclass(frozen=True, eq=False)
class MappingBlock:
    """JAM's block for one finger: ``theta[robot] = W @ theta_human[human] + b`` (``W`` (r, h), ``b`` (r,))."""

    human: list[str]
    robot: list[str]
    W: np.ndarray
    b: np.ndarray


@dataclass(frozen=True, eq=False)
class GeneratedActuators:
    """Position servos that ``hand_spec`` adds for a model without actuators (typical of URDF files).

    ``joints[i]`` is driven by ``HandDescription.actuator_names[i]``; ``kp`` in N m/rad (or N/m), ``kv`` damping in
    N m s/rad, ``forcerange`` (2,) the servo's torque limits, ``armature`` (kg m^2) the reflected motor inertia set
    on driven joints that have none (URDF has no armature; without it light finger links make stiff servos
    unstable at MuJoCo's default 2 ms step).
    """

    joints: list[str]
    kp: float = 2.0
    kv: float = 0.1
    forcerange: np.ndarray = field(default_factory=lambda: np.array([-5.0, 5.0]))
    armature: float = 1e-3


@dataclass(frozen=True, eq=False)
class HandDescription:
    """A robot hand, fully resolved against its model (see docs/contracts.md, "Robot hands").

    ``limits`` (n, 2) radians (metres for slide joints) in ``joint_names`` order; ``actuator_ranges`` (m, 2) in
    ``actuator_names`` order; ``coupling`` is RTJ's ``J`` (n, m) with ``theta = J @ u``; ``mapping`` holds JAM's
    ``W`` blocks per finger (empty: the retargeting module derives a default). ``mirrored_from`` names the right
    hand this left variant was mirrored from: its ``model_path`` is the source model, mirrored when the spec is built.
    """

    name: str
    version: int
    handedness: Handedness
    model_path: Path
    model_format: ModelFormat
    joint_names: list[str]
    fingers: dict[str, FingerSpec]
    palm: PalmFrame
    limits: np.ndarray
    actuator_names: list[str]
    actuator_ranges: np.ndarray
    coupling: np.ndarray
    mapping: dict[str, MappingBlock] = field(default_factory=dict)
    calibration_version: int = 0
    mirrored_from: str | None = None
    description: str = ""
    coupling_source: Literal["matrix", "model", "identity"] = "matrix"
    generated_actuators: GeneratedActuators | None = None
    limit_overrides: dict[str, tuple[float, float]] = field(default_factory=dict)
    range_overrides: np.ndarray | None = None
    warnings: tuple[str, ...] = ()

    # -- sizes ------------------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_actuators(self) -> int:
        return len(self.actuator_names)

    @property
    def dof(self) -> int:
        """Degrees of freedom of the hand (movable joints, the paper's robot joint vector length)."""
        return len(self.joint_names)

    @property
    def root(self) -> Path:
        """The folder the model file lives in (meshes are resolved from here)."""
        return self.model_path.parent

    def joint_index(self, name: str) -> int:
        return self.joint_names.index(name)

    def finger_of_joint(self) -> dict[str, str]:
        """Map robot joint name -> finger name, for the joints that belong to a finger."""
        return {j: f for f, spec in self.fingers.items() for j in spec.joints}

    def fingertips(self) -> dict[str, tuple[str, TipKind]]:
        return {f: (s.tip, s.tip_kind) for f, s in self.fingers.items()}

    def with_changes(self, **changes: Any) -> HandDescription:
        return replace(self, **changes)

    # -- serialisation ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of every field (arrays as nested lists, ``model_path`` as a string)."""
        return {
            "name": self.name,
            "version": self.version,
            "handedness": self.handedness,
            "model_path": str(self.model_path),
            "model_format": self.model_format,
            "joint_names": list(self.joint_names),
            "fingers": {
                f: {"joints": list(s.joints), "tip": s.tip, "tip_kind": s.tip_kind}
                for f, s in self.fingers.items()
            },
            "palm": {
                "body": self.palm.body,
                "pos": _floats(self.palm.pos),
                "quat_wxyz": _floats(self.palm.quat_wxyz),
            },
            "limits": _floats(self.limits),
            "actuator_names": list(self.actuator_names),
            "actuator_ranges": _floats(self.actuator_ranges),
            "coupling": _floats(self.coupling),
            "mapping": {
                f: {"human": list(b.human), "robot": list(b.robot), "W": _floats(b.W), "b": _floats(b.b)}
                for f, b in self.mapping.items()
            },
            "calibration_version": self.calibration_version,
            "mirrored_from": self.mirrored_from,
            "description": self.description,
            "coupling_source": self.coupling_source,
            "generated_actuators": None
            if self.generated_actuators is None
            else {
                "joints": list(self.generated_actuators.joints),
                "kp": self.generated_actuators.kp,
                "kv": self.generated_actuators.kv,
                "forcerange": _floats(self.generated_actuators.forcerange),
                "armature": self.generated_actuators.armature,
            },
            "limit_overrides": {k: list(v) for k, v in self.limit_overrides.items()},
            "range_overrides": None if self.range_overrides is None else _floats(self.range_overrides),
            "warnings": list(self.warnings),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HandDescription:
        """Inverse of :meth:`to_dict` (no model is compiled: the dict is trusted to be a resolved description)."""
        try:
            gen = data.get("generated_actuators")
            return cls(
                name=str(data["name"]),
                version=int(data["version"]),
                handedness=data["handedness"],
                model_path=Path(data["model_path"]),
                model_format=data["model_format"],
                joint_names=list(data["joint_names"]),
                fingers={
                    f: FingerSpec(list(s["joints"]), s["tip"], s.get("tip_kind", "body"))
                    for f, s in data["fingers"].items()
                },
                palm=PalmFrame(
                    data["palm"]["body"],
                    np.asarray(data["palm"]["pos"], float),
                    np.asarray(data["palm"]["quat_wxyz"], float),
                ),
                limits=np.asarray(data["limits"], float).reshape(-1, 2),
                actuator_names=list(data["actuator_names"]),
                actuator_ranges=np.asarray(data["actuator_ranges"], float).reshape(-1, 2),
                coupling=np.asarray(data["coupling"], float).reshape(len(data["joint_names"]), -1),
                mapping={
                    f: MappingBlock(
                        list(b["human"]),
                        list(b["robot"]),
                        np.asarray(b["W"], float).reshape(len(b["robot"]), len(b["human"])),
                        np.asarray(b["b"], float),
                    )
                    for f, b in data.get("mapping", {}).items()
                },
                calibration_version=int(data.get("calibration_version", 0)),
                mirrored_from=data.get("mirrored_from"),
                description=data.get("description", ""),
                coupling_source=data.get("coupling_source", "matrix"),
                generated_actuators=None
                if gen is None
                else GeneratedActuators(
                    list(gen["joints"]),
                    float(gen["kp"]),
                    float(gen["kv"]),
                    np.asarray(gen["forcerange"], float),
                    float(gen.get("armature", 1e-3)),
                ),
                limit_overrides={
                    k: (float(v[0]), float(v[1])) for k, v in data.get("limit_overrides", {}).items()
                },
                range_overrides=None
                if data.get("range_overrides") is None
                else np.asarray(data["range_overrides"], float).reshape(-1, 2),
                warnings=tuple(data.get("warnings", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise HandFormatError(f"not a hand description dict: {exc!r}") from exc

    def to_toml(self, model_relpath: str | None = None, explicit_coupling: bool | None = None) -> str:
        """The ``hand.toml`` text for this description.

        ``model_relpath`` is the model file relative to the hand.toml (default: the model file's name).
        ``explicit_coupling`` writes ``J`` as a matrix even when it comes from the model (the importer does, so
        an admin sees and can edit it); default: as the description says (matrix / ``source = "model"`` / omitted).
        """
        model = model_relpath or self.model_path.name
        hand: dict[str, Any] = {
            "name": self.name,
            "version": self.version,
            "handedness": self.handedness,
            "model": model,
            "format": self.model_format,
            "joints": list(self.joint_names),
            "description": self.description,
        }
        if self.mirrored_from:
            hand["mirrored_from"] = self.mirrored_from
        doc: dict[str, Any] = {
            "hand": hand,
            "palm": {
                "body": self.palm.body,
                "pos": _floats(self.palm.pos),
                "quat_wxyz": _floats(self.palm.quat_wxyz),
            },
            "fingers": {
                f: {"joints": list(s.joints), "tip": s.tip, "tip_kind": s.tip_kind}
                for f, s in _ordered_fingers(self.fingers).items()
            },
        }
        if self.limit_overrides:
            doc["limits"] = {k: list(v) for k, v in self.limit_overrides.items()}
        act: dict[str, Any] = {"names": list(self.actuator_names)}
        if self.range_overrides is not None:
            act["ranges"] = _floats(self.range_overrides)
        if self.generated_actuators is not None:
            g = self.generated_actuators
            act["generate"] = {
                "joints": list(g.joints),
                "kp": g.kp,
                "kv": g.kv,
                "forcerange": _floats(g.forcerange),
                "armature": g.armature,
            }
        doc["actuators"] = act
        explicit = explicit_coupling if explicit_coupling is not None else self.coupling_source == "matrix"
        if explicit:
            doc["coupling"] = {"matrix": _floats(self.coupling)}
        elif self.coupling_source == "model":
            doc["coupling"] = {"source": "model"}
        if self.mapping:
            doc["mapping"] = {
                f: {"human": list(b.human), "robot": list(b.robot), "W": _floats(b.W), "b": _floats(b.b)}
                for f, b in _ordered_fingers(self.mapping).items()
            }
        doc["calibration"] = {"version": self.calibration_version}
        return dumps_toml(doc)


# ---------------------------------------------------------------------------------------------------------------
# hand.toml -> HandSource (what the file says; the loader completes it from the model)
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class HandSource:
    """The content of a ``hand.toml`` before the model is read (limits/ranges/J may still be missing)."""

    path: Path
    name: str
    version: int
    handedness: Handedness
    model_path: Path
    model_format: ModelFormat
    joint_names: list[str]
    description: str
    palm: PalmFrame
    fingers: dict[str, FingerSpec]
    limit_overrides: dict[str, tuple[float, float]]
    actuator_names: list[str]
    range_overrides: np.ndarray | None
    generated_actuators: GeneratedActuators | None
    coupling_matrix: np.ndarray | None
    coupling_source: Literal["matrix", "model", "identity"]
    mapping: dict[str, MappingBlock]
    calibration_version: int
    mirrored_from: str | None


def read_hand_toml(path: Path) -> HandSource:
    """Parse and type-check ``hand.toml`` (no model access). Raises :class:`HandFormatError` with the key at fault."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise HandFormatError(f"{path}: no such file") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise HandFormatError(f"{path}: not valid TOML: {exc}") from exc
    return parse_hand_table(data, path)


def parse_hand_table(data: dict[str, Any], path: Path) -> HandSource:
    """Type-check the parsed TOML tables of a hand description; ``path`` is the hand.toml (for relative paths)."""
    where = str(path)
    hand = _table(data, "hand", where)
    name = _str(hand, "name", where + " [hand]")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise HandFormatError(f"{where} [hand] name {name!r}: use letters, digits, '_', '-', '.'")
    version = _int(hand, "version", where + " [hand]", default=1)
    handedness = hand.get("handedness", "right")
    if handedness not in ("right", "left"):
        raise HandFormatError(f"{where} [hand] handedness must be 'right' or 'left', got {handedness!r}")
    model_rel = _str(hand, "model", where + " [hand]")
    model_path = (path.parent / model_rel).resolve()
    fmt: ModelFormat = hand.get("format") or ("urdf" if model_rel.lower().endswith(".urdf") else "mjcf")
    if fmt not in ("mjcf", "urdf"):
        raise HandFormatError(f"{where} [hand] format must be 'mjcf' or 'urdf', got {fmt!r}")
    joints = _str_list(hand, "joints", where + " [hand]")
    if len(set(joints)) != len(joints):
        raise HandFormatError(f"{where} [hand] joints lists a joint twice: {_dupes(joints)}")
    if not joints:
        raise HandFormatError(f"{where} [hand] joints is empty: a hand needs at least one movable joint")

    palm_t = _table(data, "palm", where)
    palm = PalmFrame(
        body=_str(palm_t, "body", where + " [palm]"),
        pos=_vector(palm_t.get("pos", [0.0, 0.0, 0.0]), 3, where + " [palm] pos"),
        quat_wxyz=_unit_quat(palm_t.get("quat_wxyz", [1.0, 0.0, 0.0, 0.0]), where + " [palm] quat_wxyz"),
    )

    fingers: dict[str, FingerSpec] = {}
    for fname, ft in _table(data, "fingers", where, default={}).items():
        w = f"{where} [fingers.{fname}]"
        if fname not in FINGER_NAMES:
            raise HandFormatError(f"{w}: unknown finger {fname!r}; use {', '.join(FINGER_NAMES)}")
        if not isinstance(ft, dict):
            raise HandFormatError(f"{w} must be a table")
        kind = ft.get("tip_kind", "body")
        if kind not in ("site", "body"):
            raise HandFormatError(f"{w} tip_kind must be 'site' or 'body', got {kind!r}")
        fingers[fname] = FingerSpec(_str_list(ft, "joints", w), _str(ft, "tip", w), kind)

    limits: dict[str, tuple[float, float]] = {}
    for jname, pair in _table(data, "limits", where, default={}).items():
        lo, hi = _vector(pair, 2, f"{where} [limits] {jname}")
        limits[jname] = (float(lo), float(hi))

    act = _table(data, "actuators", where, default={})
    actuator_names = _str_list(act, "names", where + " [actuators]", default=[])
    ranges = None
    if "ranges" in act:
        ranges = _matrix(act["ranges"], (len(actuator_names), 2), where + " [actuators] ranges")
    generated = None
    if "generate" in act:
        g = act["generate"]
        w = where + " [actuators.generate]"
        if not isinstance(g, dict):
            raise HandFormatError(f"{w} must be a table")
        gj = _str_list(g, "joints", w)
        if len(gj) != len(actuator_names):
            raise HandFormatError(
                f"{w} joints has {len(gj)} names but [actuators] names has {len(actuator_names)}"
            )
        generated = GeneratedActuators(
            gj,
            _float(g, "kp", w, 2.0),
            _float(g, "kv", w, 0.1),
            _vector(g.get("forcerange", [-5.0, 5.0]), 2, w + " forcerange"),
            _float(g, "armature", w, 1e-3),
        )

    coupling = _table(data, "coupling", where, default=None)
    matrix = None
    source: Literal["matrix", "model", "identity"]
    if coupling is None:
        source = "identity"
    elif coupling.get("source") == "model":
        source = "model"
    elif "source" in coupling and coupling["source"] not in ("matrix", "model"):
        raise HandFormatError(
            f"{where} [coupling] source must be 'model' (or omitted), got {coupling['source']!r}"
        )
    elif "matrix" in coupling:
        source = "matrix"
        matrix = _matrix(coupling["matrix"], (len(joints), len(actuator_names)), where + " [coupling] matrix")
    else:
        raise HandFormatError(f'{where} [coupling] needs matrix = [[...]] or source = "model"')

    mapping: dict[str, MappingBlock] = {}
    for fname, mt in _table(data, "mapping", where, default={}).items():
        w = f"{where} [mapping.{fname}]"
        if fname not in FINGER_NAMES:
            raise HandFormatError(f"{w}: unknown finger {fname!r}")
        human = _str_list(mt, "human", w)
        robot = _str_list(mt, "robot", w)
        W = _matrix(mt.get("W"), (len(robot), len(human)), w + " W")
        b = _vector(mt.get("b", [0.0] * len(robot)), len(robot), w + " b")
        mapping[fname] = MappingBlock(human, robot, W, b)

    calib = _table(data, "calibration", where, default={})
    return HandSource(
        path=path.resolve(),
        name=name,
        version=version,
        handedness=handedness,
        model_path=model_path,
        model_format=fmt,
        joint_names=joints,
        description=str(hand.get("description", "")),
        palm=palm,
        fingers=fingers,
        limit_overrides=limits,
        actuator_names=actuator_names,
        range_overrides=ranges,
        generated_actuators=generated,
        coupling_matrix=matrix,
        coupling_source=source,
        mapping=mapping,
        calibration_version=_int(calib, "version", where + " [calibration]", default=0),
        mirrored_from=hand.get("mirrored_from") or None,
    )


# ---------------------------------------------------------------------------------------------------------------
# small math helpers (numpy only)
# ---------------------------------------------------------------------------------------------------------------


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``wxyz`` ``(..., 4)`` (normalised here): one ``(4,)`` gives
    one ``(3, 3)``, a batch ``(B, 4)`` gives ``(B, 3, 3)``."""
    q = np.asarray(q, float)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``wxyz`` (w >= 0) of a rotation matrix (3, 3)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# ---------------------------------------------------------------------------------------------------------------
# TOML writing (the subset hand.toml uses: tables, strings, numbers, booleans, arrays of those)
# ---------------------------------------------------------------------------------------------------------------


def dumps_toml(doc: dict[str, Any]) -> str:
    """Write a nested dict as TOML: scalars and arrays first in each table, sub-tables after (``[a.b]``)."""
    lines: list[str] = []
    _emit_table(doc, [], lines)
    return "\n".join(lines).strip() + "\n"


def _emit_table(table: dict[str, Any], path: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    if path and (scalars or not subs):
        lines.append("")
        lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
    for k, v in scalars.items():
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in subs.items():
        _emit_table(v, [*path, k], lines)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else '"' + _escape(k) + '"'


def _escape(s: str) -> str:
    return s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        text = repr(round(f, 10))
        return text if ("." in text or "e" in text) else text + ".0"
    if isinstance(v, str):
        return '"' + _escape(v) + '"'
    if isinstance(v, list | tuple | np.ndarray):
        items = [_toml_value(x) for x in v]
        one_line = "[" + ", ".join(items) + "]"
        if len(one_line) <= 100 or not items:
            return one_line
        return "[\n    " + ",\n    ".join(items) + ",\n]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


# ---------------------------------------------------------------------------------------------------------------
# typed accessors that raise HandFormatError with the key at fault
# ---------------------------------------------------------------------------------------------------------------

_MISSING = object()


def _table(data: dict, key: str, where: str, default: Any = _MISSING) -> Any:
    if key not in data:
        if default is _MISSING:
            raise HandFormatError(f"{where}: missing table [{key}]")
        return default
    value = data[key]
    if not isinstance(value, dict):
        raise HandFormatError(f"{where}: [{key}] must be a table")
    return value


def _str(data: dict, key: str, where: str) -> str:
    value = data.get(key)
    if not isinstance(value, str) or not value:
        raise HandFormatError(f"{where}: {key} must be a non-empty string, got {value!r}")
    return value


def _int(data: dict, key: str, where: str, default: int) -> int:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise HandFormatError(f"{where}: {key} must be an integer, got {value!r}")
    return value


def _float(data: dict, key: str, where: str, default: float) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise HandFormatError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _str_list(data: dict, key: str, where: str, default: Any = _MISSING) -> list[str]:
    if key not in data:
        if default is _MISSING:
            raise HandFormatError(f"{where}: missing {key}")
        return list(default)
    value = data[key]
    if not isinstance(value, list) or not all(isinstance(x, str) and x for x in value):
        raise HandFormatError(f"{where}: {key} must be a list of names, got {value!r}")
    return list(value)


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise HandFormatError(f"{where}: must be {n} numbers, got {value!r}") from exc
    if arr.shape != (n,):
        raise HandFormatError(f"{where}: must be {n} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise HandFormatError(f"{where}: must be finite, got {value!r}")
    return arr


def _unit_quat(value: Any, where: str) -> np.ndarray:
    q = _vector(value, 4, where)
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise HandFormatError(f"{where}: zero quaternion")
    return q / norm


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    if value is None:
        raise HandFormatError(f"{where}: missing")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise HandFormatError(f"{where}: not a numeric matrix ({exc})") from exc
    if shape[0] == 0 and arr.size == 0:
        return np.zeros(shape)
    if arr.shape != shape:
        raise HandFormatError(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise HandFormatError(f"{where}: must be finite")
    return arr


def _dupes(names: list[str]) -> list[str]:
    seen: set[str] = set()
    # set.add returns None: `or seen.add(n)` records a first sighting and keeps it out
    return sorted({n for n in names if n in seen or seen.add(n)})  # type: ignore[func-returns-value]


def _floats(a: Any) -> Any:
    return np.asarray(a, dtype=float).tolist()


def _ordered_fingers(d: dict[str, Any]) -> dict[str, Any]:
    return {f: d[f] for f in FINGER_NAMES if f in d}
