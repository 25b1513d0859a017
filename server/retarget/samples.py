"""Calibration samples: paired human and robot hand postures, read from JSON or CSV.

A sample is one posture held by both hands (the paper's fingertip-alignment procedure: the same fingertip contact or
pressing posture on the human and the robot hand). It carries the human side as the 20 K2J angles (radians) and/or
the 21 keypoints (metres, MediaPipe order; K2J turns them into angles), the robot side as joint angles (radians, by
robot joint name), and optionally fingertip targets (metres, robot palm frame). Values that a sample does not set are
NaN: a thumb-index pinch sample may set only the thumb and index joints; fitting a finger uses the samples that set
all of that finger's joints.

JSON (``docs/calibration.md``)::

    {"format": "ufg-calibration-samples", "version": 1, "hand": "inspire", "handedness": "right",
     "human_joint_names": [...20 names, optional...], "robot_joint_names": ["joint_r_index_proximal", ...],
     "samples": [{"frame": 12, "note": "index pinch", "human": [...] | {"index_mcp_flex": 0.4, ...},
                  "keypoints": [[x, y, z] x 21], "robot": [...] | {"joint_r_index_proximal": 0.7, ...},
                  "fingertips": {"index": [x, y, z]}}]}

CSV: one row per sample, columns ``frame``, ``note``, ``human.<name>``, ``robot.<name>``, ``kp.<i>.<x|y|z>``,
``tip.<finger>.<x|y|z>``; an empty cell is "not set".
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.human.k2j import HUMAN_JOINT_NAMES, k2j
from server.retarget.errors import RetargetError
from server.retarget.mapping import FINGERS, HUMAN_INDEX

SAMPLES_FORMAT = "ufg-calibration-samples"


class SamplesError(RetargetError):
    """A samples file is malformed: codes ``samples_format``, ``shape``, ``unknown_joint``, ``nan``, ``limits``."""

    code = "samples_format"


@dataclass
class CalibrationSamples:
    """Paired postures for fitting JAM.

    ``human`` ``(S, 20)`` radians in ``HUMAN_JOINT_NAMES`` order (NaN = not set); ``robot`` ``(S, n)`` radians in
    ``robot_joint_names`` order (NaN = not set); ``keypoints`` ``(S, 21, 3)`` metres or None; ``fingertips`` finger ->
    ``(S, 3)`` metres in the robot palm frame (NaN rows = not set); ``frames`` ``(S,)`` source frame numbers (-1 when
    unknown); ``notes`` free text per sample.
    """

    human: np.ndarray
    robot: np.ndarray
    robot_joint_names: list[str]
    keypoints: np.ndarray | None = None
    fingertips: dict[str, np.ndarray] = field(default_factory=dict)
    frames: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    hand: str | None = None
    handedness: str = "right"

    def __post_init__(self) -> None:
        self.human = np.asarray(self.human, dtype=float)
        self.robot = np.asarray(self.robot, dtype=float)
        S = self.human.shape[0] if self.human.ndim == 2 else -1
        if self.human.ndim != 2 or self.human.shape[1] != len(HUMAN_JOINT_NAMES):
            raise SamplesError(
                f"human angles have shape {self.human.shape}, expected (samples, {len(HUMAN_JOINT_NAMES)})", code="shape"
            )
        if self.robot.shape != (S, len(self.robot_joint_names)):
            raise SamplesError(
                f"robot joint values have shape {self.robot.shape}, expected ({S}, {len(self.robot_joint_names)}) "
                f"for {S} samples and robot joints {self.robot_joint_names}",
                code="shape",
            )
        if len(set(self.robot_joint_names)) != len(self.robot_joint_names):
            raise SamplesError("robot joint names repeat", code="duplicate_joint")
        if self.keypoints is not None:
            self.keypoints = np.asarray(self.keypoints, dtype=float)
            if self.keypoints.shape != (S, 21, 3):
                raise SamplesError(f"keypoints have shape {self.keypoints.shape}, expected ({S}, 21, 3)", code="shape")
        for finger, tips in list(self.fingertips.items()):
            tips = np.asarray(tips, dtype=float)
            if finger not in FINGERS:
                raise SamplesError(f"fingertip targets for unknown finger {finger!r}; fingers: {list(FINGERS)}")
            if tips.shape != (S, 3):
                raise SamplesError(f"fingertip targets for {finger} have shape {tips.shape}, expected ({S}, 3)", code="shape")
            self.fingertips[finger] = tips
        self.frames = np.full(S, -1, dtype=int) if self.frames is None else np.asarray(self.frames, dtype=int)
        if self.frames.shape != (S,):
            raise SamplesError(f"frames have shape {self.frames.shape}, expected ({S},)", code="shape")
        self.notes = list(self.notes) if self.notes else [""] * S
        if np.any(np.isinf(self.human)) or np.any(np.isinf(self.robot)):
            raise SamplesError("samples contain inf", code="nan")

    def __len__(self) -> int:
        return int(self.human.shape[0])

    def robot_columns(self, names: Sequence[str]) -> np.ndarray:
        """Robot values ``(S, len(names))`` for the named joints (NaN where a sample does not set them)."""
        index = {n: i for i, n in enumerate(self.robot_joint_names)}
        out = np.full((len(self), len(names)), np.nan)
        for k, name in enumerate(names):
            if name in index:
                out[:, k] = self.robot[:, index[name]]
        return out

    def check_against(self, joint_names: Sequence[str], limits: np.ndarray, hand: str = "", tolerance: float = 0.01) -> None:
        """Raise when a robot joint name is not the hand's or a set value lies outside the joint's limits by more than
        ``tolerance`` radians (encoder readings a hair past a stop are clipped onto it, in place)."""
        index = {n: i for i, n in enumerate(joint_names)}
        unknown = [n for n in self.robot_joint_names if n not in index]
        if unknown:
            raise SamplesError(
                f"samples name robot joints {unknown} that hand {hand!r} does not have; hand joints: {list(joint_names)}",
                code="unknown_joint",
            )
        limits = np.asarray(limits, dtype=float)
        for k, name in enumerate(self.robot_joint_names):
            lo, hi = limits[index[name]]
            col = self.robot[:, k]
            bad = np.flatnonzero(np.isfinite(col) & ((col < lo - tolerance) | (col > hi + tolerance)))
            if bad.size:
                s = int(bad[0])
                raise SamplesError(
                    f"sample {s} sets {name} = {col[s]:.4f} rad, outside its limits [{lo:.4f}, {hi:.4f}]", code="limits"
                )
            finite = np.isfinite(col)
            col[finite] = np.clip(col[finite], lo, hi)

    # -- writing ---------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        rows = []
        frames = self.frames if self.frames is not None else np.full(len(self), -1)  # __post_init__ set it
        for s in range(len(self)):
            row: dict[str, Any] = {"frame": int(frames[s])}
            if self.notes[s]:
                row["note"] = self.notes[s]
            row["human"] = {n: float(v) for n, v in zip(HUMAN_JOINT_NAMES, self.human[s]) if np.isfinite(v)}
            if self.keypoints is not None:
                row["keypoints"] = self.keypoints[s].tolist()
            row["robot"] = {n: float(v) for n, v in zip(self.robot_joint_names, self.robot[s]) if np.isfinite(v)}
            tips = {f: t[s].tolist() for f, t in self.fingertips.items() if np.all(np.isfinite(t[s]))}
            if tips:
                row["fingertips"] = tips
            rows.append(row)
        return {
            "format": SAMPLES_FORMAT,
            "version": 1,
            "hand": self.hand,
            "handedness": self.handedness,
            "units": {"angles": "rad", "positions": "m"},
            "human_joint_names": list(HUMAN_JOINT_NAMES),
            "robot_joint_names": list(self.robot_joint_names),
            "samples": rows,
        }

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path


# -- reading ---------------------------------------------------------------------------------------------------------
def _number(value: Any, where: str) -> float:
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return math.nan
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise SamplesError(f"{where}: {value!r} is not a number") from None
    if math.isnan(x):
        raise SamplesError(f"{where}: NaN is not allowed (leave the value out to mean 'not set')", code="nan")
    return x


def _vector(value: Any, names: Sequence[str], where: str, kind: str) -> np.ndarray:
    """A list aligned with ``names`` or a dict name -> value, as an array over ``names`` (NaN = not set)."""
    out = np.full(len(names), np.nan)
    if isinstance(value, Mapping):
        index = {n: i for i, n in enumerate(names)}
        unknown = [k for k in value if k not in index]
        if unknown:
            known = "HUMAN_JOINT_NAMES" if kind == "human" else "robot_joint_names"
            raise SamplesError(f"{where}: unknown {kind} joint names {unknown} (not in {known})", code="unknown_joint")
        for k, v in value.items():
            out[index[k]] = _number(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        if len(value) != len(names):
            raise SamplesError(
                f"{where}: {len(value)} {kind} values but {len(names)} {kind} joint names", code="shape"
            )
        return np.array([_number(v, f"{where}[{i}]") for i, v in enumerate(value)])
    raise SamplesError(f"{where}: expected a list or an object of {kind} joint values, got {type(value).__name__}")


def _points(value: Any, count: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SamplesError(f"{where}: not a numeric array") from None
    shape = (count, 3) if count > 1 else (3,)
    if arr.shape != shape:
        raise SamplesError(f"{where}: shape {arr.shape}, expected {shape}", code="shape")
    if not np.all(np.isfinite(arr)):
        raise SamplesError(f"{where}: contains NaN or inf", code="nan")
    return arr


def _human_names(names: Sequence[str] | None) -> list[str]:
    if names is None:
        return list(HUMAN_JOINT_NAMES)
    unknown = [n for n in names if n not in HUMAN_INDEX]
    if unknown:
        raise SamplesError(f"unknown human joint names {unknown}; known: {list(HUMAN_JOINT_NAMES)}", code="unknown_joint")
    return list(names)


def _assemble(
    human_rows: list[np.ndarray | None],
    human_names: list[str],
    robot: list[np.ndarray],
    robot_names: list[str],
    keypoints: list[np.ndarray | None],
    tips: list[dict[str, np.ndarray]],
    frames: list[int],
    notes: list[str],
    hand: str | None,
    handedness: str,
) -> CalibrationSamples:
    S = len(robot)
    if S == 0:
        raise SamplesError("the samples file has no samples", code="too_few_samples")
    human = np.full((S, len(HUMAN_JOINT_NAMES)), np.nan)
    cols = [HUMAN_INDEX[n] for n in human_names]
    have_kp = [k is not None for k in keypoints]
    if any(have_kp) and not all(have_kp):
        raise SamplesError("either every sample or no sample gives keypoints", code="shape")
    kp = np.stack([k for k in keypoints if k is not None]) if all(have_kp) else None
    need_k2j = [s for s in range(S) if human_rows[s] is None]
    if need_k2j:
        if kp is None:
            raise SamplesError(f"sample {need_k2j[0]} gives neither human angles nor keypoints", code="shape")

        angles = k2j(kp[need_k2j], handedness=handedness).angles
        human[need_k2j] = angles
    for s, row in enumerate(human_rows):
        if row is not None:
            human[s, cols] = row
    finger_tips: dict[str, np.ndarray] = {}
    for s, t in enumerate(tips):
        for finger, p in t.items():
            finger_tips.setdefault(finger, np.full((S, 3), np.nan))[s] = p
    return CalibrationSamples(
        human=human,
        robot=np.stack(robot),
        robot_joint_names=robot_names,
        keypoints=kp,
        fingertips=finger_tips,
        frames=np.asarray(frames, dtype=int),
        notes=notes,
        hand=hand,
        handedness=handedness,
    )


def parse_samples_json(data: Any) -> CalibrationSamples:
    """Samples from the parsed JSON object (see the module docstring)."""
    if not isinstance(data, Mapping) or "samples" not in data:
        raise SamplesError("a samples JSON file is an object with a 'samples' list (format ufg-calibration-samples)")
    rows = data["samples"]
    if not isinstance(rows, list):
        raise SamplesError("'samples' must be a list")
    human_names = _human_names(data.get("human_joint_names"))
    robot_names = data.get("robot_joint_names")
    if robot_names is None:  # collect from dict-valued rows
        robot_names = []
        for row in rows:
            if isinstance(row, Mapping) and isinstance(row.get("robot"), Mapping):
                robot_names += [n for n in row["robot"] if n not in robot_names]
        if not robot_names:
            raise SamplesError("no robot joint values: give 'robot_joint_names' or per-sample 'robot' objects")
    robot_names = [str(n) for n in robot_names]
    handedness = str(data.get("handedness", "right"))
    if handedness not in ("right", "left"):
        raise SamplesError(f"handedness must be 'right' or 'left', got {handedness!r}")
    human_rows: list[np.ndarray | None] = []
    robot: list[np.ndarray] = []
    keypoints: list[np.ndarray | None] = []
    tips: list[dict[str, np.ndarray]] = []
    frames: list[int] = []
    notes: list[str] = []
    for s, row in enumerate(rows):
        where = f"samples[{s}]"
        if not isinstance(row, Mapping):
            raise SamplesError(f"{where} is not an object")
        if "robot" not in row:
            raise SamplesError(f"{where} has no 'robot' joint values")
        human_rows.append(_vector(row["human"], human_names, f"{where}.human", "human") if "human" in row else None)
        robot.append(_vector(row["robot"], robot_names, f"{where}.robot", "robot"))
        keypoints.append(_points(row["keypoints"], 21, f"{where}.keypoints") if "keypoints" in row else None)
        t = row.get("fingertips") or {}
        if not isinstance(t, Mapping):
            raise SamplesError(f"{where}.fingertips must be an object finger -> [x, y, z]")
        tips.append({str(f): _points(p, 1, f"{where}.fingertips.{f}") for f, p in t.items()})
        frames.append(int(row.get("frame", -1)))
        notes.append(str(row.get("note", "")))
    return _assemble(human_rows, human_names, robot, robot_names, keypoints, tips, frames, notes, data.get("hand"),
                     handedness)


def parse_samples_csv(text: str, handedness: str = "right") -> CalibrationSamples:
    """Samples from CSV text (see the module docstring)."""
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    if not header:
        raise SamplesError("the CSV file has no header row")
    human_names: list[str] = []
    robot_names: list[str] = []
    kp_cols: dict[str, tuple[int, int]] = {}
    tip_cols: dict[str, tuple[str, int]] = {}
    for col in header:
        kind, _, rest = col.strip().partition(".")
        if col in ("frame", "note"):
            continue
        if kind == "human" and rest:
            human_names.append(rest)
        elif kind == "robot" and rest:
            robot_names.append(rest)
        elif kind == "kp" and rest:
            i, _, axis = rest.partition(".")
            if not i.isdigit() or int(i) > 20 or axis not in "xyz" or not axis:
                raise SamplesError(f"CSV column {col!r}: keypoint columns are kp.<0-20>.<x|y|z>")
            kp_cols[col] = (int(i), "xyz".index(axis))
        elif kind == "tip" and rest:
            finger, _, axis = rest.partition(".")
            if finger not in FINGERS or axis not in ("x", "y", "z"):
                raise SamplesError(f"CSV column {col!r}: fingertip columns are tip.<finger>.<x|y|z>")
            tip_cols[col] = (finger, "xyz".index(axis))
        else:
            raise SamplesError(
                f"unknown CSV column {col!r}: columns are frame, note, human.<name>, robot.<name>, kp.<i>.<x|y|z>, "
                f"tip.<finger>.<x|y|z>",
                code="unknown_joint",
            )
    human_names = _human_names(human_names)
    if not robot_names:
        raise SamplesError("the CSV file has no robot.<joint> columns")
    if kp_cols and len(kp_cols) != 63:
        raise SamplesError(f"keypoint columns: {len(kp_cols)} found, 63 (kp.0.x ... kp.20.z) needed", code="shape")
    human_rows: list[np.ndarray | None] = []
    robot: list[np.ndarray] = []
    keypoints: list[np.ndarray | None] = []
    tips: list[dict[str, np.ndarray]] = []
    frames: list[int] = []
    notes: list[str] = []
    for s, row in enumerate(reader):
        where = f"CSV row {s + 2}"
        if None in row:
            raise SamplesError(f"{where} has more cells than the header", code="shape")
        if any(v is None for v in row.values()):
            raise SamplesError(f"{where} has fewer cells than the header", code="shape")
        h = np.array([_number(row[f"human.{n}"], f"{where} human.{n}") for n in human_names])
        human_rows.append(h if human_names and np.any(np.isfinite(h)) else None)
        robot.append(np.array([_number(row[f"robot.{n}"], f"{where} robot.{n}") for n in robot_names]))
        if kp_cols:
            kp = np.full((21, 3), np.nan)
            for col, (point, a) in kp_cols.items():
                kp[point, a] = _number(row[col], f"{where} {col}")
            if not np.all(np.isfinite(kp)):
                raise SamplesError(f"{where}: keypoint cells are empty", code="nan")
            keypoints.append(kp)
        else:
            keypoints.append(None)
        t: dict[str, np.ndarray] = {}
        for col, (finger, a) in tip_cols.items():
            t.setdefault(finger, np.full(3, np.nan))[a] = _number(row[col], f"{where} {col}")
        tips.append({f: p for f, p in t.items() if np.all(np.isfinite(p))})
        frames.append(int(_number(row.get("frame"), f"{where} frame")) if row.get("frame") not in (None, "") else -1)
        notes.append(row.get("note") or "")
    return _assemble(human_rows, human_names, robot, robot_names, keypoints, tips, frames, notes, None, handedness)


def read_samples(path: str | Path, handedness: str | None = None) -> CalibrationSamples:
    """Read a samples file (``.json`` or ``.csv``). ``handedness`` overrides the file's (CSV default: right)."""
    path = Path(path)
    if not path.is_file():
        raise SamplesError(f"samples file {path} does not exist", code="not_found")
    text = path.read_text()
    if path.suffix.lower() == ".csv":
        return parse_samples_csv(text, handedness or "right")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SamplesError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if handedness is not None and isinstance(data, dict):
        data = {**data, "handedness": handedness}
    return parse_samples_json(data)
