"""The hand store: ``settings.hand_store/<name>/`` holds imported hands (hand.toml + model + meshes/).

Writes are atomic: an import builds the hand in a hidden staging folder inside the store (same filesystem), validates
it there, then renames it into place; a failed import removes its staging folder, so nothing is left behind.
"""

from __future__ import annotations

import shutil
import tempfile
import time
import uuid
from pathlib import Path

from server.core.config import get_settings
from server.robots.description import HAND_TOML
from server.robots.errors import HandExistsError, HandNotFoundError
from server.robots.loader import BUNDLED_HANDS_DIR


def store_dir() -> Path:
    return get_settings().hand_store


def stored_hands() -> list[str]:
    """Names of the imported hands (not the bundled ones)."""
    root = store_dir()
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir() if not d.name.startswith(".") and (d / HAND_TOML).is_file())


def is_bundled(name: str) -> bool:
    return (BUNDLED_HANDS_DIR / name / HAND_TOML).is_file()


STALE_SECONDS = 3600.0


def new_staging_dir() -> Path:
    """A fresh hidden folder inside the store for building one import (stale ones of killed imports are removed)."""
    root = store_dir()
    root.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in list(root.glob(".import-*")) + list(root.glob(".trash-*")):
        try:
            if now - old.stat().st_mtime > STALE_SECONDS:
                shutil.rmtree(old, ignore_errors=True)
        except OSError:
            continue
    return Path(tempfile.mkdtemp(prefix=".import-", dir=root))


def reserved_for(name: str) -> str | None:
    """The bundled hand ``name`` belongs to: itself, or the hand whose mirrored variant it names (``inspire_left``,
    ``inspire_right``: :func:`server.robots.loader.load_hand` makes those); None when the name is free."""
    if is_bundled(name):
        return name
    for side in ("_left", "_right"):
        if name.endswith(side) and is_bundled(name[: -len(side)]):
            return name[: -len(side)]
    return None


def check_name_free(name: str, force: bool = False) -> None:
    """Raise :class:`HandExistsError` when ``name`` is a bundled hand or one of its mirrored variants (reserved:
    an imported ``inspire_left`` would shadow the mirrored bundled one), or an imported one and not ``force``."""
    if is_bundled(name):
        raise HandExistsError(f"{name!r} is a bundled hand; choose another --name")
    base = reserved_for(name)
    if base is not None:
        raise HandExistsError(
            f"{name!r} is reserved: it names the mirrored variant of the bundled hand {base!r}; choose another --name",
            code="reserved_name",
        )
    if (store_dir() / name).exists() and not force:
        raise HandExistsError(f"a hand named {name!r} is already imported; use --force to replace it")


def install(staging: Path, name: str, force: bool = False) -> Path:
    """Move a validated staging folder to ``store/<name>`` (replacing an existing one only with ``force``)."""
    check_name_free(name, force)
    target = store_dir() / name
    trash = None
    if target.exists():
        trash = store_dir() / f".trash-{name}-{uuid.uuid4().hex[:8]}"
        target.rename(trash)
    try:
        staging.rename(target)
    except OSError as exc:
        if trash is not None:
            trash.rename(target)
        if target.exists():  # another import of the same name finished first
            raise HandExistsError(f"a hand named {name!r} was imported meanwhile; use --force to replace it") from exc
        raise
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    return target


def remove_hand(name: str) -> None:
    """Delete an imported hand (bundled hands are read-only)."""
    if is_bundled(name) and not (store_dir() / name).exists():
        raise HandExistsError(f"{name!r} is a bundled hand and cannot be removed")
    target = store_dir() / name
    if not (target / HAND_TOML).is_file():
        raise HandNotFoundError(f"no imported hand named {name!r}")
    shutil.rmtree(target)
