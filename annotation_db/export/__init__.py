"""Training-set export: one hand's grasps -> Parquet, NPZ, JSONL or the UniFucGrasp ``.npy`` layout + manifest.

``export_dataset(engine, out_dir, ExportQuery(hand=..., fmt=...))`` streams rows (no whole-table load), splits
per category by object (:mod:`annotation_db.splits`), writes the data files and ``manifest.json`` into a staging
folder and renames it into place at the end, so ``out_dir`` never holds a half-written export. Background jobs with
progress: :mod:`annotation_db.export.jobs`.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.engine import Engine
from tqdm import tqdm

from annotation_db.engine import read_connection
from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.jsonl import JsonlWriter
from annotation_db.export.manifest import (
    MANIFEST_NAME,
    build_manifest,
    lift_test_key,
    read_manifest,
    verify_export,
    write_manifest,
)
from annotation_db.export.npz import NpzWriter
from annotation_db.export.parquet import ParquetWriter
from annotation_db.export.source import (
    DEFAULT_BATCH,
    FORMATS,
    ExportQuery,
    plan_export,
    stream_rows,
)
from annotation_db.export.unifucgrasp import UniFucGraspWriter
from annotation_db.filestore import FileStore
from server.errors import UserError

__all__ = [
    "FORMATS",
    "MANIFEST_NAME",
    "ExportQuery",
    "ExportResult",
    "export_dataset",
    "read_manifest",
    "verify_export",
]

WRITERS: dict[str, type[Writer]] = {
    "parquet": ParquetWriter,
    "npz": NpzWriter,
    "jsonl": JsonlWriter,
    "unifucgrasp": UniFucGraspWriter,
}

ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class ExportResult:
    out_dir: Path
    manifest: dict
    files: list[WrittenFile]

    @property
    def rows(self) -> int:
        return sum(f.rows for f in self.files)


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise UserError(f"--out {out_dir} exists and is not a folder", code="bad_export")
        if any(out_dir.iterdir()):
            if not overwrite:
                raise UserError(
                    f"--out {out_dir} is not empty (use --overwrite to replace an earlier export)",
                    code="bad_export",
                )
            if not (out_dir / MANIFEST_NAME).is_file():
                raise UserError(
                    f"--out {out_dir} is not empty and holds no earlier export (no {MANIFEST_NAME}); "
                    "refusing to replace it",
                    code="bad_export",
                )


def export_dataset(
    engine: Engine,
    out_dir: str | os.PathLike,
    query: ExportQuery,
    *,
    batch: int = DEFAULT_BATCH,
    progress_bar: bool = False,
    on_progress: ProgressCallback | None = None,
    overwrite: bool = False,
    store: FileStore | None = None,
) -> ExportResult:
    """Export the grasps selected by ``query`` into ``out_dir`` (see the module docstring).

    ``store``: the file store holding object meshes (the UniFucGrasp format copies OBJ meshes next to the grasps).
    """
    out_dir = Path(out_dir).expanduser().resolve()
    _prepare_out_dir(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        with read_connection(engine) as conn:
            plan = plan_export(conn, query)
            writer = WRITERS[query.fmt](staging, plan)
            writer.store = store
            frames: Counter = Counter()
            lift_tests: Counter = Counter()
            done = 0
            bar = None
            if progress_bar:
                bar = tqdm(total=plan.total, unit="grasp", file=sys.stderr, desc=f"export {query.fmt}")
            try:
                if on_progress:
                    on_progress(0, plan.total)
                for rows in stream_rows(conn, plan, batch=batch):
                    writer.write(rows)
                    frames.update(r.pose_frame for r in rows)
                    lift_tests.update(lift_test_key(r.lift_passed, r.lift_params) for r in rows)
                    done += len(rows)
                    if bar is not None:
                        bar.update(len(rows))
                    if on_progress:
                        on_progress(done, plan.total)
            finally:
                if bar is not None:
                    bar.close()
            files = writer.close()
        extra = writer.manifest_extra() if hasattr(writer, "manifest_extra") else {}
        manifest = build_manifest(staging, plan, files, frames, extra, lift_tests)
        write_manifest(staging, manifest)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return ExportResult(out_dir=out_dir, manifest=manifest, files=files)
