"""Content-addressed file store for hand models, meshes and object meshes.

A file is kept once under ``root/<sha[:2]>/<sha>`` where ``sha`` is the SHA-256 of its bytes (lower-case hex). Writes
go to a temporary file in the same folder and are renamed into place, so a crash never leaves a half-written file
under a valid name. Reads can verify the checksum (:meth:`FileStore.read` does by default); a mismatch raises
:class:`ChecksumError`. The database keeps one ``files`` row per checksum (size, media type, original name); the
store itself only knows bytes.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

from server.errors import NotFoundError, UserError

_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_CHUNK = 1 << 20


class ChecksumError(UserError):
    """A stored file's bytes no longer match its SHA-256 (disk corruption or tampering)."""

    code = "checksum"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


class FileStore:
    """Content-addressed store rooted at ``root`` (usually ``settings.file_store``)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def path_for(self, sha256: str) -> Path:
        if not _SHA_RE.match(sha256 or ""):
            raise UserError(f"not a SHA-256 checksum: {sha256!r}", code="checksum")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path_for(sha256).is_file()

    def put_bytes(self, data: bytes) -> str:
        """Store ``data`` (idempotent) and return its SHA-256."""
        sha = sha256_bytes(data)
        target = self.path_for(sha)
        if target.is_file() and target.stat().st_size == len(data):
            return sha
        self._write_atomic(target, [data])
        return sha

    def put_file(self, path: str | os.PathLike) -> str:
        """Copy the file at ``path`` into the store (streamed) and return its SHA-256."""
        src = Path(path)
        if not src.is_file():
            raise NotFoundError(f"file not found: {src}")
        sha = sha256_file(src)
        target = self.path_for(sha)
        if target.is_file() and target.stat().st_size == src.stat().st_size:
            return sha
        with open(src, "rb") as fh:
            self._write_atomic(target, iter(lambda: fh.read(_CHUNK), b""))
        if sha256_file(target) != sha:
            target.unlink(missing_ok=True)
            raise ChecksumError(f"{src} changed while it was being copied into the file store; try again")
        return sha

    def read(self, sha256: str, verify: bool = True) -> bytes:
        path = self.path_for(sha256)
        if not path.is_file():
            raise NotFoundError(f"file {sha256} is not in the file store at {self.root}")
        data = path.read_bytes()
        if verify and sha256_bytes(data) != sha256:
            raise ChecksumError(f"file {sha256} in {self.root} is corrupt: its SHA-256 no longer matches")
        return data

    def verify(self, sha256: str) -> bool:
        """True when the stored file exists and its bytes hash to ``sha256``."""
        path = self.path_for(sha256)
        return path.is_file() and sha256_file(path) == sha256

    def _write_atomic(self, target: Path, chunks) -> None:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as fh:
                for chunk in chunks:
                    fh.write(chunk)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
