"""The content-addressed file store's registry (``files`` rows): store and verify bytes.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.filestore import FileStore
from annotation_db.models import (
    StoredFile,
)

# --------------------------------------------------------------------------------------------------- files


def store_file(
    session: Session,
    store: FileStore,
    data: bytes | str | Path,
    name: str = "",
    media_type: str = "application/octet-stream",
) -> StoredFile:
    """Put bytes (or a file path) in the content-addressed store and register them; idempotent per checksum."""
    if isinstance(data, (str, Path)):
        path = Path(data)
        sha = store.put_file(path)
        size = path.stat().st_size
        name = name or path.name
    else:
        sha = store.put_bytes(bytes(data))
        size = len(data)
    row = session.get(StoredFile, sha)
    if row is None:
        row = StoredFile(sha256=sha, size=size, media_type=media_type, original_name=name)
        session.add(row)
        session.flush()
    return row


def verify_files(session: Session, store: FileStore) -> list[str]:
    """SHA-256 of every registered file that is missing from the store or whose bytes no longer match."""
    return [
        sha
        for sha in session.scalars(sa.select(StoredFile.sha256).order_by(StoredFile.sha256))
        if not store.verify(sha)
    ]
