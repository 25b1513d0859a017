"""The stored models and which one is active, without torch (the studio lists and activates models where torch is
not installed; only sampling needs it).

A model lives in ``<data dir>/models/<name>/model.json`` (written by :func:`server.learn.train.train`), its weights in
the file store. The **active** model, the one ``POST /api/proposals`` samples from when no model is named, is recorded
the way the active calibration of a hand is (``server.retarget.calibration.activate_calibration``): one small JSON
file, ``<data dir>/models/active.json`` ``{"name", "weights_sha256", "activated_at", "by"}``, replaced atomically; the
database's audit log records who activated what (``model.activate``).
"""

from __future__ import annotations

import json
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal, overload

from annotation_db.filestore import FileStore, sha256_file
from server.core.config import get_settings
from server.errors import ConflictError, NotFoundError, UserError

__all__ = [
    "ACTIVE_FILE",
    "MODEL_FILE",
    "ModelError",
    "NoActiveModelError",
    "activate_model",
    "active_model",
    "check_weights",
    "list_models",
    "model_summary",
    "models_dir",
    "read_info",
]

MODEL_FILE = "model.json"
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A model name (``ufg learn train --out``'s rule)."""
ACTIVE_FILE = "active.json"


class ModelError(UserError):
    code = "learn_model"


class NoActiveModelError(ConflictError):
    """No model is active (or the active one is gone): 409 with ``code`` ``no_model`` (none trained yet) or
    ``no_active_model``."""

    code = "no_active_model"


def models_dir() -> Path:
    return get_settings().resolved_data_dir / "models"


def list_models() -> list[str]:
    root = models_dir()
    return sorted(p.name for p in root.iterdir() if (p / MODEL_FILE).is_file()) if root.is_dir() else []


def read_info(name: str) -> dict:
    """``model.json`` of model ``name``; :class:`NotFoundError` (404) naming the models there are."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise NotFoundError(f"no model {name!r}: a model name is letters, digits, '_', '-', '.' (at most 64)")
    path = models_dir() / name / MODEL_FILE
    if not path.is_file():
        have = ", ".join(list_models()) or "none yet"
        raise NotFoundError(f"no model {name!r} (models: {have}); train one with ufg learn train")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path}: corrupt model description ({exc})", code="checkpoint") from None


def check_weights(info: dict) -> Path:
    """The model's weights file in the file store, checked against ``model.json``'s SHA-256 (``checkpoint``)."""

    name = info.get("name", "?")
    sha = str(info.get("weights_sha256") or "")
    try:
        path = FileStore(get_settings().file_store).path_for(sha)
    except UserError:
        raise ModelError(f"model {name!r}: model.json names no weights", code="checkpoint") from None
    if not path.is_file():
        raise ModelError(
            f"model {name!r}: its weights ({sha[:12]}...) are not in the file store", code="checkpoint"
        )
    if sha256_file(path) != sha:
        raise ModelError(
            f"model {name!r}: its weights file {path} is corrupt (SHA-256 differs)", code="checkpoint"
        )
    return path


def _read_active() -> dict | None:
    path = models_dir() / ACTIVE_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        str(data["name"])
    except (ValueError, KeyError, TypeError):
        raise ModelError(f"{path} is corrupt: expected {{\"name\": MODEL}}; activate a model again "
                         "(ufg learn activate NAME)", code="active_model") from None  # fmt: skip
    return data


@overload
def active_model(required: Literal[True]) -> str: ...
@overload
def active_model(required: bool = False) -> str | None: ...
def active_model(required: bool = False) -> str | None:
    """The active model's name (None: none, or the active one was removed). ``required``: a
    :class:`NoActiveModelError` instead of None, its code ``no_model`` when no model is stored at all."""
    data = _read_active()
    name = None if data is None else str(data["name"])
    if name is not None and name not in list_models():
        name = None
    if name is None and required:
        have = list_models()
        if not have:
            raise NoActiveModelError(
                "no model is trained yet: train one (ufg learn train --data EXPORT_DIR --out NAME, or "
                "ufg learn train --from-studio --out NAME), then activate it (ufg learn activate NAME)",
                code="no_model",
            )
        raise NoActiveModelError(
            f"no model is active (models: {', '.join(have)}): an admin activates one with ufg learn activate NAME "
            "or POST /api/models/{name}/activate, or name one in the request (model)",
        )
    return name


def activate_model(name: str, by: str = "") -> dict:
    """Make ``name`` the active model (its ``model.json`` and weights checked first). Returns what was recorded."""
    info = read_info(name)
    check_weights(info)
    root = models_dir()
    root.mkdir(parents=True, exist_ok=True)
    record = {
        "name": name,
        "weights_sha256": info["weights_sha256"],
        "activated_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "by": by,
    }
    tmp = root / f".{ACTIVE_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(record) + "\n", encoding="utf-8")
    tmp.replace(root / ACTIVE_FILE)
    return record


def model_summary(name: str, active: str | None = None, full: bool = False) -> dict:
    """What ``GET /api/models`` and ``ufg learn list`` show of a model: config, hands, metrics and the exports it
    was trained on (each with its manifest SHA-256, grasp counts and object splits). ``full``: ``model.json``
    as it is, plus ``active``."""
    info = read_info(name)
    if full:
        return {**info, "active": name == active}
    cfg = info.get("config") or {}
    return {
        "name": name,
        "active": name == active,
        "preset": cfg.get("preset"),
        "conditioning": cfg.get("conditioning"),
        "hands": sorted(info.get("hands") or {}),
        "params": info.get("params"),
        "steps": info.get("steps"),
        "train_time_s": info.get("train_time_s"),
        "metrics": info.get("metrics") or {},
        "data": info.get("data") or [],
        "weights_sha256": info.get("weights_sha256"),
        "code_version": info.get("code_version"),
        "created": info.get("created"),
    }
