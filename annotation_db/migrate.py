"""Alembic migrations, configured in code so ``ufg db upgrade`` works from any working directory.

The migration scripts live in ``annotation_db/migrations/versions`` (shipped with the package). ``upgrade(engine)``
creates or migrates the schema; ``downgrade(engine, "-1")`` steps back; ``current_revision(engine)`` and
``head_revision()`` tell whether a database is up to date (``annotation_db.engine.check_migrated``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Engine

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"


def alembic_config(engine: Engine | None = None) -> Config:
    """An Alembic config pointing at the packaged scripts; ``engine`` is handed to ``env.py`` as the connection."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("path_separator", "os")
    if engine is not None:
        cfg.set_main_option(
            "sqlalchemy.url", engine.url.render_as_string(hide_password=False).replace("%", "%%")
        )
        cfg.attributes["engine"] = engine
    return cfg


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError("annotation_db: no alembic migrations found")
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head", calibration_store: str | Path | None = None) -> str | None:
    """Migrate to ``revision``. ``calibration_store``: the calibration files migration 0005 copies into the
    database (default: the settings' ``<data>/calibrations``)."""
    cfg = alembic_config(engine)
    if calibration_store is not None:
        cfg.attributes["calibration_store"] = Path(calibration_store)
    command.upgrade(cfg, revision)
    return current_revision(engine)


def downgrade(engine: Engine, revision: str = "-1") -> str | None:
    command.downgrade(alembic_config(engine), revision)
    return current_revision(engine)


def history() -> list[tuple[str, str | Sequence[str] | None, str]]:
    """``(revision, down_revision, message)`` from the first migration to the newest."""
    script = ScriptDirectory.from_config(alembic_config())
    revs = list(script.walk_revisions(base="base", head="heads"))
    return [(r.revision, r.down_revision, r.doc) for r in reversed(revs)]


def table_names(engine: Engine) -> list[str]:
    return sorted(sa.inspect(engine).get_table_names())
