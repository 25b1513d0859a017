"""Hands and objects sent to batch workers by content hash, not by path.

A worker on another machine shares no folder with the driver, and a path names whatever is there when the worker
reads it. So the driver packs each hand folder (``hand.toml`` + model) and each object folder (``object.toml`` +
meshes) it sends into a *bundle*: a tar of the folder with its entries sorted and their times, owners and modes
fixed, so the same files give the same bytes, and names it by the SHA-256 of those bytes, as the studio's file store
(:mod:`annotation_db.filestore`) names its files. Tasks carry the hash (``hand_sha``, ``object_sha``); a worker
unpacks a bundle it has not seen into ``settings.cache_dir/bundles/<sha>/`` (the bytes checked against the hash
first) and loads the hand or object from there. The local engine's processes read bundles from the file store (the
driver puts them there); a Ray worker gets them from Ray's object store (the driver puts each once).

Public: :func:`hand_bundle`, :func:`object_bundle`, :func:`unpack`, :func:`load_hand_bundle`,
:func:`load_object_bundle`, :func:`unpacked`, :func:`resolve`, :class:`BundleError`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import shutil
import tarfile
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

from server.core.config import get_settings
from server.errors import UserError


class BundleError(UserError):
    code = "bundle"


def _pack(folder: Path, meta: str) -> bytes:
    """The folder as a deterministic tar: ``meta`` (one line, what the folder is) then every file, sorted."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        def add(name: str, data: bytes) -> None:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode, info.uid, info.gid = len(data), 0, 0o644, 0, 0
            tar.addfile(info, io.BytesIO(data))

        add(".bundle", meta.encode())
        for path in sorted(p for p in folder.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            add(f"{folder.name}/{path.relative_to(folder).as_posix()}", path.read_bytes())
    return buf.getvalue()


@lru_cache(maxsize=256)
def _bundle_of(folder: str, meta: str, stamp: tuple[tuple[str, int, int], ...]) -> tuple[str, bytes]:
    data = _pack(Path(folder), meta)
    return hashlib.sha256(data).hexdigest(), data


def _bundle(folder: Path, meta: str) -> tuple[str, bytes]:
    """(sha256, bytes) of a folder's bundle, packed again only when a file's size or time changed."""
    stamp = tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*")) if p.is_file())
    return _bundle_of(str(folder), meta, stamp)


def hand_bundle(name: str) -> tuple[str, bytes]:
    """The bundle of hand ``name``'s folder (a ``<name>_left`` variant: its base hand's, mirrored on loading)."""
    from server.robots.errors import HandNotFoundError
    from server.robots.loader import hand_toml_path

    try:
        return _bundle(hand_toml_path(name).parent, "hand")
    except HandNotFoundError:
        for side in ("left", "right"):
            if name.endswith("_" + side):
                return _bundle(hand_toml_path(name[: -len(side) - 1]).parent, "hand")
        raise


def object_bundle(name: str) -> tuple[str, bytes]:
    """The bundle of object ``name``'s folder."""
    from server.objects import load_object

    desc = load_object(name)
    return _bundle(Path(desc.root), "object bundled" if desc.bundled else "object")


def _cache_root() -> Path:
    return get_settings().cache_dir / "bundles"


def unpack(sha: str, data: bytes) -> Path:
    """The folder bundle ``sha`` was unpacked into (unpacked now if it was not; ``data`` checked against ``sha``)."""
    target = _cache_root() / sha
    if (target / ".bundle").is_file():
        return target
    if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != sha:
        raise BundleError(f"bundle {sha[:12]}...: its bytes do not match their SHA-256", code="checksum")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{sha[:12]}-", dir=target.parent))
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        tar.extractall(tmp, filter="data")
    try:
        os.rename(tmp, target)  # atomic: another process unpacking the same bundle wins or loses whole
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (target / ".bundle").is_file():
            raise
    return target


def _folder(root: Path) -> Path:
    return next(p for p in sorted(root.iterdir()) if p.is_dir())


def load_hand_bundle(root: Path, name: str) -> Any:
    """The hand ``name`` from an unpacked bundle (``<hand>_left`` / ``_right``: the bundled hand mirrored)."""
    from server.robots.loader import load_hand
    from server.robots.mirror import mirror_hand

    desc = load_hand(_folder(root))
    if desc.name != name:
        if name not in (desc.name + "_left", desc.name + "_right"):
            raise BundleError(f"bundle holds hand {desc.name!r}, not {name!r}")
        if desc.handedness != name.rsplit("_", 1)[1]:
            desc = mirror_hand(desc)
    return desc


def load_object_bundle(root: Path) -> Any:
    from server.objects.description import OBJECT_TOML, parse_object_toml

    desc = parse_object_toml(_folder(root) / OBJECT_TOML)
    if (root / ".bundle").read_text() == "object bundled":
        desc = dataclasses.replace(desc, bundled=True)
    return desc


def unpacked(sha: str) -> Path | None:
    """The folder bundle ``sha`` is unpacked in on this machine, or None."""
    target = _cache_root() / sha
    return target if (target / ".bundle").is_file() else None


def resolve(sha: str) -> Path:
    """The unpacked folder of bundle ``sha``; a worker that was never sent it is a clear error."""
    found = unpacked(sha)
    if found is None:
        raise BundleError(f"bundle {sha[:12]}... was never sent to this worker", code="no_bundle")
    return found
