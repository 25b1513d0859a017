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

from annotation_db import queries
from annotation_db.dexfuncgrasp import import_dexfuncgrasp
from annotation_db.engine import check_migrated, make_engine, read_connection, session_scope
from annotation_db.export import ExportQuery, ExportResult, export_dataset, read_manifest, verify_export
from annotation_db.filestore import ChecksumError, FileStore
from annotation_db.migrate import current_revision, downgrade, head_revision, upgrade

__all__ = [
    "ChecksumError",
    "ExportQuery",
    "ExportResult",
    "FileStore",
    "check_migrated",
    "current_revision",
    "downgrade",
    "export_dataset",
    "head_revision",
    "import_dexfuncgrasp",
    "make_engine",
    "queries",
    "read_connection",
    "read_manifest",
    "session_scope",
    "upgrade",
    "verify_export",
]
