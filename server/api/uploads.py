"""Receiving uploaded files safely: size cap while streaming to disk, allowed types, sanitised names.

A file goes to a fresh temporary folder under ``settings.cache_dir/uploads`` and is removed afterwards whatever
happens; the importers then do their own checks (zip-slip, links, mesh repairs) and store nothing on error.
"""

from __future__ import annotations

import contextlib
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from fastapi import UploadFile

from server.api.errors import PayloadTooLargeError, UnsupportedMediaError
from server.errors import UserError

_CHUNK = 1 << 20
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")

#: content types a browser or client may send for each kind of upload (``application/octet-stream`` always allowed)
HAND_TYPES = {
    "application/zip",
    "application/x-zip-compressed",
    "application/xml",
    "text/xml",
    "text/plain",
    "application/x-urdf",
    "application/vnd.mujoco+xml",
}
HAND_SUFFIXES = {".zip", ".xml", ".urdf", ".mjcf"}
OBJECT_TYPES = {
    "model/obj",
    "model/stl",
    "model/gltf-binary",
    "application/sla",
    "application/vnd.ms-pki.stl",
    "text/plain",
    "application/xml",
    "text/xml",
    "application/x-tgif",
    "model/x.stl-binary",
    "application/ply",
    "model/ply",
}
OBJECT_SUFFIXES = {".obj", ".stl", ".ply", ".glb", ".gltf", ".off", ".xml", ".urdf"}
SAMPLE_TYPES = {"application/json", "text/csv", "text/plain"}
SAMPLE_SUFFIXES = {".json", ".csv"}


def safe_filename(name: str | None, default: str = "upload") -> str:
    """The basename of ``name`` with anything but letters, digits, ``._-`` replaced (no folders, no dot-files)."""
    base = Path((name or "").replace("\\", "/")).name
    base = _SAFE.sub("_", base).lstrip(".")
    return base[:200] or default


def check_type(upload: UploadFile, types: set[str], suffixes: set[str]) -> str:
    """The upload's sanitised file name; 415 when its content type or suffix is not one of the allowed ones."""
    name = safe_filename(upload.filename)
    ctype = (upload.content_type or "application/octet-stream").split(";")[0].strip().lower()
    if ctype != "application/octet-stream" and ctype not in types:
        raise UnsupportedMediaError(
            f"content type {ctype!r} is not accepted here; send one of {', '.join(sorted(types))} "
            "or application/octet-stream"
        )
    if Path(name).suffix.lower() not in suffixes:
        raise UnsupportedMediaError(f"file {name!r}: expected a file ending in {', '.join(sorted(suffixes))}")
    return name


@contextlib.contextmanager
def saved_upload(upload: UploadFile, folder: Path, name: str, max_bytes: int) -> Iterator[Path]:
    """Write ``upload`` to a fresh temporary folder under ``folder`` (at most ``max_bytes``, else 413); yields the
    file's path and removes the folder afterwards."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="upload-", dir=folder))
    try:
        path = tmp / name
        size = 0
        with open(path, "wb") as out:
            while True:
                chunk = upload.file.read(_CHUNK)
                if not chunk:
                    break
                size += len(chunk)
                if size > max_bytes:
                    raise PayloadTooLargeError(
                        f"upload larger than the {max_bytes / 2**20:.1f} MiB limit (UFG_MAX_UPLOAD_BYTES)"
                    )
                out.write(chunk)
        if size == 0:
            raise UserError(f"file {name!r} is empty", code="empty_upload")
        yield path
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
