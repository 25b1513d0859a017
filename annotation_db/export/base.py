"""The writer interface every export format implements."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from annotation_db.export.source import ExportPlan, ExportRow

if TYPE_CHECKING:
    from annotation_db.filestore import FileStore


@dataclass(frozen=True)
class WrittenFile:
    """One data file of an export: ``path`` relative to the export folder, its split and row count."""

    path: str
    split: str | None
    rows: int


class Writer:
    """Receives decoded rows in stream order (splits interleaved) and writes the format's files.

    Files are written under ``out_dir``; nothing in them depends on the time of the export, so the same database and
    parameters give byte-identical files.
    """

    def __init__(self, out_dir: Path, plan: ExportPlan) -> None:
        self.out_dir = out_dir
        self.plan = plan
        self.store: FileStore | None = None  # the file store, for formats that copy object meshes

    def write(self, rows: list[ExportRow]) -> None:
        raise NotImplementedError

    def close(self) -> list[WrittenFile]:
        raise NotImplementedError

    def file_stem(self, split: str) -> str:
        return f"{self.plan.query.hand}_{split}"
