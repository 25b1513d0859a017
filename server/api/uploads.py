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
from fastapi.responses import JSONResponse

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


#: room for the multipart framing and form fields around the file itself
BODY_SLACK_BYTES = 1 << 20


class BodyLimitMiddleware:
    """Refuse request bodies over ``settings.max_upload_bytes`` (+ 1 MiB for the form around the file) *before* they
    are parsed or spooled to disk: a too large ``Content-Length`` is answered 413 at once; a chunked body is counted
    as it arrives and stopped with 413 when it passes the limit. Reads ``scope["app"].state.settings``."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        settings = getattr(scope["app"].state, "settings", None)
        if settings is None:
            await self.app(scope, receive, send)
            return
        limit = int(settings.max_upload_bytes) + BODY_SLACK_BYTES
        message = (
            f"request body larger than the {settings.max_upload_bytes / 2**20:.1f} MiB upload limit "
            "(UFG_MAX_UPLOAD_BYTES)"
        )
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            await _refuse(scope, receive, send, message)
            return
        seen = 0
        refused = False

        async def limited_receive():
            nonlocal seen, refused
            msg = await receive()
            if msg["type"] == "http.request" and not refused:
                seen += len(msg.get("body", b""))
                if seen > limit:
                    refused = True
                    await _refuse(scope, receive, send, message)
                    return {"type": "http.disconnect"}  # the app stops reading; its own reply is swallowed
            return msg

        async def guarded_send(msg) -> None:
            if not refused:
                await send(msg)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not refused:  # after a refusal the app only sees a disconnect; its complaint is moot
                raise


async def _refuse(scope, receive, send, message: str) -> None:
    from server.api.errors import error_body

    await JSONResponse(error_body("too_large", message), status_code=413)(scope, receive, send)
