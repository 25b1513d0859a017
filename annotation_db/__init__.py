"""Annotation database: SQLAlchemy models, migrations, queries and training-set exporters (no MuJoCo/FastAPI).

The public API (details in ``docs/database.md``)::

    engine = make_engine(url)                # SQLite (WAL, foreign keys) or postgresql+psycopg://
    upgrade(engine); check_migrated(engine)  # Alembic migrations; the server refuses an un-migrated database
    with session_scope(engine) as s:         # one transaction
        queries.add_grasp(s, record)         # record: mapping or server.grasp.record.GraspRecord
        queries.review_grasp(s, grasp_id, reviewer, "accept", expected_version)   # ConflictError if stale
    export_dataset(engine, out_dir, ExportQuery(hand="shadow", fmt="parquet"))
    import_dexfuncgrasp(s, folder)           # DexFuncGrasp GraspIt XML -> status "imported"

Repository functions live in :mod:`annotation_db.queries`, the file store in :mod:`annotation_db.filestore`, the
split rule in :mod:`annotation_db.splits`, background export jobs in :mod:`annotation_db.export.jobs`.
"""

from __future__ import annotations

import importlib

# Attributes load on first use (PEP 562), so `import annotation_db.engine` or the `ufg` CLI stay light: pyarrow and
# lxml are only imported by the code that exports or imports.
_EXPORTS = {
    "queries": ("annotation_db.queries", None),
    "import_dexfuncgrasp": ("annotation_db.dexfuncgrasp", "import_dexfuncgrasp"),
    "check_migrated": ("annotation_db.engine", "check_migrated"),
    "make_engine": ("annotation_db.engine", "make_engine"),
    "read_connection": ("annotation_db.engine", "read_connection"),
    "session_scope": ("annotation_db.engine", "session_scope"),
    "ExportQuery": ("annotation_db.export", "ExportQuery"),
    "ExportResult": ("annotation_db.export", "ExportResult"),
    "export_dataset": ("annotation_db.export", "export_dataset"),
    "read_manifest": ("annotation_db.export", "read_manifest"),
    "verify_export": ("annotation_db.export", "verify_export"),
    "ChecksumError": ("annotation_db.filestore", "ChecksumError"),
    "FileStore": ("annotation_db.filestore", "FileStore"),
    "current_revision": ("annotation_db.migrate", "current_revision"),
    "downgrade": ("annotation_db.migrate", "downgrade"),
    "head_revision": ("annotation_db.migrate", "head_revision"),
    "upgrade": ("annotation_db.migrate", "upgrade"),
}
__all__ = [
    "ChecksumError", "ExportQuery", "ExportResult", "FileStore", "check_migrated", "current_revision", "downgrade",
    "export_dataset", "head_revision", "import_dexfuncgrasp", "make_engine", "queries", "read_connection",
    "read_manifest", "session_scope", "upgrade", "verify_export",
]  # fmt: skip


def __getattr__(name: str):
    try:
        module_name, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'annotation_db' has no attribute {name!r}") from None
    module = importlib.import_module(module_name)
    value = module if attr is None else getattr(module, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
