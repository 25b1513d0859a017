"""``ufg calibrate record``: pair recorded human keypoint frames with robot joint targets set by an admin.

The paper's fingertip-alignment procedure (docs/calibration.md): the person holds a posture (e.g. thumb tip pressed on
the index tip, a flat hand, a fist); the admin sets the robot hand to the same fingertip contact / pressing posture
and writes down its joint angles. A *target* is ``(frame, robot joint values, note, optional fingertips)``; the frame
is a keypoint frame of the recording showing the person in that posture. Each target becomes one calibration sample:
the keypoints (averaged over a small window of frames around it to damp tracking jitter), their K2J angles and the
robot values. Joints a target does not name stay "not set" for that sample.

Targets come from a JSON file (``{"units": "rad"|"deg", "targets": [{"frame": 120, "robot": {...}, "note": "..."}]}``
or ``{"frames": {"120": {...}}}``), a CSV file (``frame``, ``note``, one column per robot joint, named ``<joint>`` or
``robot.<joint>``), or an interactive prompt (:func:`prompt_targets`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.human.k2j import k2j
from server.retarget.samples import CalibrationSamples, SamplesError


@dataclass
class Target:
    """One robot posture: ``robot`` joint name -> radians, for keypoint frame ``frame``."""

    frame: int
    robot: dict[str, float]
    note: str = ""
    fingertips: dict[str, list[float]] = field(default_factory=dict)


def _scale(units: str) -> float:
    if units in ("rad", "radians"):
        return 1.0
    if units in ("deg", "degrees"):
        return math.pi / 180.0
    raise SamplesError(f"units must be 'rad' or 'deg', got {units!r}")


def _values(raw: Any, where: str, scale: float) -> dict[str, float]:
    if not isinstance(raw, Mapping):
        raise SamplesError(f"{where}: expected an object joint name -> value")
    out = {}
    for k, v in raw.items():
        if v is None or v == "":
            continue
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise SamplesError(f"{where}.{k}: {v!r} is not a number") from None
        if not math.isfinite(x):
            raise SamplesError(f"{where}.{k}: not a finite number", code="nan")
        out[str(k).removeprefix("robot.")] = x * scale
    return out


def parse_targets(text: str, suffix: str = ".json") -> list[Target]:
    """Targets from JSON or CSV text (see the module docstring)."""
    if suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames or "frame" not in reader.fieldnames:
            raise SamplesError("a targets CSV needs a 'frame' column and one column per robot joint")
        units = "rad"
        targets = []
        for i, row in enumerate(reader):
            if None in row or any(v is None for v in row.values()):
                raise SamplesError(f"targets CSV row {i + 2} does not have as many cells as the header", code="shape")
            frame = row.pop("frame")
            note = row.pop("note", "") or ""
            u = row.pop("units", None)
            if u:
                units = u
            try:
                f = int(frame)
            except ValueError:
                raise SamplesError(f"targets CSV row {i + 2}: frame {frame!r} is not an integer") from None
            targets.append(Target(f, _values(row, f"row {i + 2}", _scale(units)), note))
        return targets
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SamplesError(f"targets file is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if isinstance(data, list):
        data = {"targets": data}
    if not isinstance(data, Mapping):
        raise SamplesError("a targets JSON file is an object with 'targets' (a list) or 'frames' (an object)")
    scale = _scale(str(data.get("units", "rad")))
    targets = []
    if "frames" in data:
        for key, raw in data["frames"].items():
            try:
                frame = int(key)
            except ValueError:
                raise SamplesError(f"frames key {key!r} is not a frame number") from None
            targets.append(Target(frame, _values(raw, f"frames[{key}]", scale)))
    for i, raw in enumerate(data.get("targets", [])):
        if not isinstance(raw, Mapping) or "frame" not in raw or "robot" not in raw:
            raise SamplesError(f"targets[{i}] needs 'frame' and 'robot'")
        tips = raw.get("fingertips") or {}
        targets.append(Target(int(raw["frame"]), _values(raw["robot"], f"targets[{i}].robot", scale),
                              str(raw.get("note", "")), {str(k): list(v) for k, v in tips.items()}))
    if not targets:
        raise SamplesError("the targets file names no frames", code="too_few_samples")
    return targets


def read_targets(path: str | Path) -> list[Target]:
    path = Path(path)
    if not path.is_file():
        raise SamplesError(f"targets file {path} does not exist", code="not_found")
    return parse_targets(path.read_text(), path.suffix)


def prompt_targets(
    frames: Sequence[int],
    joint_names: Sequence[str],
    read_line: Callable[[str], str] | None = None,
    write: Callable[[str], None] | None = None,
    degrees: bool = False,
) -> list[Target]:
    """Ask for the robot posture of each frame: a line ``joint=value joint=value ... [# note]``; empty = skip.

    Unknown joint names and non-numbers are reported and asked again. ``read_line`` / ``write`` default to
    ``input`` / ``print`` (stdin / stdout).
    """
    read_line = read_line or input
    write = write or print
    scale = math.pi / 180.0 if degrees else 1.0
    known = set(joint_names)
    targets: list[Target] = []
    write(f"robot joints: {' '.join(joint_names)}  (values in {'degrees' if degrees else 'radians'})")
    for frame in frames:
        while True:
            try:
                line = read_line(f"frame {frame}> ")
            except EOFError:
                return targets
            text, _, note = line.partition("#")
            if not text.strip():
                break
            values: dict[str, float] = {}
            problem = None
            for item in text.split():
                name, sep, value = item.partition("=")
                if not sep or name not in known:
                    problem = f"{item!r}: expected joint=value with a joint of this hand"
                    break
                try:
                    values[name] = float(value) * scale
                except ValueError:
                    problem = f"{item!r}: {value!r} is not a number"
                    break
            if problem:
                write(problem)
                continue
            targets.append(Target(int(frame), values, note.strip()))
            break
    return targets


def record_samples(
    keypoints: np.ndarray,
    targets: Sequence[Target],
    joint_names: Sequence[str],
    handedness: str = "right",
    window: int = 1,
    hand: str | None = None,
) -> CalibrationSamples:
    """Calibration samples from a keypoint recording ``(T, 21, 3)`` metres and robot ``targets``.

    ``window`` (odd, >= 1) frames centred on each target frame are averaged before K2J. Raises on a target frame
    outside the recording, an unknown robot joint, or an invalid keypoint frame.
    """
    kp = np.asarray(keypoints, dtype=float)
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise SamplesError(f"keypoints have shape {kp.shape}, expected (T, 21, 3)", code="shape")
    if window < 1 or window % 2 == 0:
        raise SamplesError(f"window must be an odd number >= 1, got {window}")
    if not targets:
        raise SamplesError("no robot targets given", code="too_few_samples")
    names = list(joint_names)
    index = {n: i for i, n in enumerate(names)}
    S = len(targets)
    robot = np.full((S, len(names)), np.nan)
    chosen = np.empty((S, 21, 3))
    half = window // 2
    for s, t in enumerate(targets):
        if not 0 <= t.frame < kp.shape[0]:
            raise SamplesError(f"target frame {t.frame} is outside the recording (0 .. {kp.shape[0] - 1})")
        unknown = [k for k in t.robot if k not in index]
        if unknown:
            raise SamplesError(f"target frame {t.frame} names unknown robot joints {unknown}; hand joints: {names}",
                               code="unknown_joint")
        for k, v in t.robot.items():
            robot[s, index[k]] = v
        if not np.all(np.isfinite(kp[t.frame])):
            raise SamplesError(f"target frame {t.frame} has no usable hand in the recording", code="nan")
        lo, hi = max(0, t.frame - half), min(kp.shape[0], t.frame + half + 1)
        window_kp = kp[lo:hi]
        usable = np.all(np.isfinite(window_kp), axis=(1, 2))
        chosen[s] = window_kp[usable].mean(axis=0)
    try:
        human = k2j(chosen, handedness=handedness)
    except SamplesError:
        raise
    except Exception as exc:  # KeypointError names the frame index within `chosen`
        if hasattr(exc, "code"):
            raise SamplesError(f"a target frame has invalid keypoints: {exc}", code=exc.code) from None
        raise
    tips: dict[str, np.ndarray] = {}
    for s, t in enumerate(targets):
        for finger, p in t.fingertips.items():
            tips.setdefault(finger, np.full((S, 3), np.nan))[s] = p
    return CalibrationSamples(
        human=human.angles,
        robot=robot,
        robot_joint_names=names,
        keypoints=chosen,
        fingertips=tips,
        frames=np.array([t.frame for t in targets]),
        notes=[t.note for t in targets],
        hand=hand,
        handedness=handedness,
    )
