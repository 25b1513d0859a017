"""Find and load hands: bundled ``assets/hands/<name>/`` first, then ``settings.hand_store/<name>/``.

``load_hand`` parses ``hand.toml``, compiles the model, reads what the file leaves to the model (joint limits,
actuator ctrlranges, ``J`` when ``[coupling]`` is absent or ``source = "model"``), validates, and returns a
:class:`HandDescription`. ``<name>_left`` (or ``_right``) of a hand that has no such file is its mirrored variant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from server.core.config import ASSETS_DIR, get_settings
from server.robots.coupling import coupling_from_model
from server.robots.description import HAND_TOML, HandDescription, HandSource, read_hand_toml
from server.robots.errors import HandFormatError, HandNotFoundError, HandValidationError
from server.robots.model import compile_hand
from server.robots.validate import validate_description

BUNDLED_HANDS_DIR = ASSETS_DIR / "hands"


def bundled_hands_dir() -> Path:
    return BUNDLED_HANDS_DIR


def list_hands() -> list[str]:
    """Names of the bundled and imported hands (bundled first; a left variant ``<name>_left`` is always loadable)."""
    names: list[str] = []
    for folder in (BUNDLED_HANDS_DIR, get_settings().hand_store):
        if folder.is_dir():
            for d in sorted(folder.iterdir()):
                if (d / HAND_TOML).is_file() and not d.name.startswith(".") and d.name not in names:
                    names.append(d.name)
    return names


def hand_toml_path(name_or_path: str | Path) -> Path:
    """The ``hand.toml`` for a hand name, a hand folder or a hand.toml path; raises :class:`HandNotFoundError`."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p.resolve()
    if p.is_dir() and (p / HAND_TOML).is_file():
        return (p / HAND_TOML).resolve()
    name = str(name_or_path)
    if "/" not in name and "\\" not in name:
        for folder in (BUNDLED_HANDS_DIR, get_settings().hand_store):
            candidate = folder / name / HAND_TOML
            if candidate.is_file():
                return candidate.resolve()
    known = ", ".join(list_hands()) or "none"
    raise HandNotFoundError(f"no hand named {name!r} (known: {known}; a path to a hand folder also works)")


def load_hand(name_or_path: str | Path, validate: bool = True) -> HandDescription:
    """Load, complete from the model and validate a hand; ``<name>_left`` gives the mirrored left variant."""
    try:
        path = hand_toml_path(name_or_path)
    except HandNotFoundError:
        name = str(name_or_path)
        for side in ("left", "right"):
            if name.endswith("_" + side):
                from server.robots.mirror import mirror_hand

                base = load_hand(name[: -len(side) - 1], validate=validate)
                if base.handedness != side:
                    mirrored = mirror_hand(base)
                    if validate:
                        _raise_if_invalid(mirrored, compile_hand(mirrored))
                    return mirrored
        raise
    source = read_hand_toml(path)
    model = compile_hand(source)
    desc = describe(source, model)
    if validate:
        _raise_if_invalid(desc, model)
    return desc


def describe(source: HandSource, model: mujoco.MjModel) -> HandDescription:
    """Complete a parsed hand.toml with what it leaves to the model (limits, ranges, J)."""
    limits = joint_limits(model, source.joint_names, source.limit_overrides)
    ranges = actuator_ranges(model, source.actuator_names, source.joint_names, limits, source.range_overrides)
    warnings: list[str] = []
    source_kind: Literal["matrix", "model"]
    if source.coupling_source == "matrix":
        J = np.asarray(source.coupling_matrix, float)
        source_kind = "matrix"
    else:
        J = coupling_from_model(model, source.joint_names, source.actuator_names)
        source_kind = "model"
    return HandDescription(
        name=source.name,
        version=source.version,
        handedness=source.handedness,
        model_path=source.model_path,
        model_format=source.model_format,
        joint_names=list(source.joint_names),
        fingers=dict(source.fingers),
        palm=source.palm,
        limits=limits,
        actuator_names=list(source.actuator_names),
        actuator_ranges=ranges,
        coupling=J,
        mapping=dict(source.mapping),
        calibration_version=source.calibration_version,
        mirrored_from=source.mirrored_from,
        description=source.description,
        coupling_source=source_kind,
        generated_actuators=source.generated_actuators,
        limit_overrides=dict(source.limit_overrides),
        range_overrides=source.range_overrides,
        warnings=tuple(warnings),
    )


def joint_limits(
    model: mujoco.MjModel, joints: list[str], overrides: dict[str, tuple[float, float]]
) -> np.ndarray:
    """(n, 2) limits: ``[limits]`` overrides, else the model's range; unlimited joints get NaN (a validation error)."""
    out = np.full((len(joints), 2), np.nan)
    for i, name in enumerate(joints):
        if name in overrides:
            out[i] = overrides[name]
            continue
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid >= 0 and model.jnt_limited[jid]:
            out[i] = model.jnt_range[jid]
    return out


def actuator_ranges(
    model: mujoco.MjModel,
    actuators: list[str],
    joints: list[str],
    limits: np.ndarray,
    overrides: np.ndarray | None,
) -> np.ndarray:
    """(m, 2) control ranges: overrides, else ``ctrlrange``; an unlimited joint servo borrows its joint's limits."""
    if overrides is not None:
        return np.asarray(overrides, float).copy()
    out = np.full((len(actuators), 2), np.nan)
    for i, name in enumerate(actuators):
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if aid < 0:
            continue
        if model.actuator_ctrllimited[aid]:
            out[i] = model.actuator_ctrlrange[aid]
        elif int(model.actuator_trntype[aid]) == int(mujoco.mjtTrn.mjTRN_JOINT):
            jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[aid, 0])
            if jname in joints:
                out[i] = limits[joints.index(jname)]
    return out


def _raise_if_invalid(desc: HandDescription, model: mujoco.MjModel) -> None:
    report = validate_description(desc, model)
    if report.errors:
        raise HandValidationError(
            f"hand {desc.name!r} ({desc.model_path.name}) is invalid: " + "; ".join(report.errors),
            report.errors,
        )


__all__ = [
    "BUNDLED_HANDS_DIR",
    "HandFormatError",
    "actuator_ranges",
    "describe",
    "hand_toml_path",
    "joint_limits",
    "list_hands",
    "load_hand",
]
