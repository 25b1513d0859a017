"""Alembic migrations on SQLite and PostgreSQL: upgrade from empty, downgrade one step, upgrade again; the CLI."""

from __future__ import annotations

import numpy as np
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from annotation_db import migrate
from annotation_db.engine import check_migrated, make_engine, session_scope
from annotation_db.models import Base
from server.cli import main

pytest_plugins = ("pg",)

EXPECTED_TABLES = {
    "alembic_version", "api_tokens", "audit_log", "calibrations", "categories", "export_jobs", "files", "grasps",
    "hand_files", "hands", "objects", "reviews", "sessions", "users",
}  # fmt: skip


def _diff(engine) -> list:
    with engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)


def test_upgrade_downgrade_upgrade(db_url):
    engine = make_engine(db_url)
    try:
        assert migrate.current_revision(engine) is None
        revisions = [r for r, _, _ in migrate.history()]
        assert revisions[-5:] == ["0001", "0002", "0003", "0004", "0005"] and revisions[-1] == migrate.head_revision()
        assert migrate.upgrade(engine) == migrate.head_revision()
        assert set(migrate.table_names(engine)) == EXPECTED_TABLES
        assert _diff(engine) == [], "the migrations must build exactly the models' schema"
        assert check_migrated(engine) == migrate.head_revision()

        # One step down (0005 only copies calibration files in) and the server refuses to start; one more
        # removes what 0004 added.
        assert migrate.downgrade(engine) == revisions[-2]
        assert migrate.downgrade(engine) == revisions[-3]
        columns = {c["name"] for c in sa.inspect(engine).get_columns("grasps")}
        assert "contact_parts" not in columns and "source_ref" in columns
        try:
            check_migrated(engine)
        except Exception as exc:  # noqa: BLE001
            assert "ufg db upgrade" in str(exc)
        else:
            raise AssertionError("check_migrated accepted an old schema")

        assert migrate.upgrade(engine) == migrate.head_revision()
        assert _diff(engine) == []
        migrate.downgrade(engine, "0002")
        columns = {c["name"] for c in sa.inspect(engine).get_columns("grasps")}
        assert "source_ref" not in columns and "human_angle_names" not in columns
        # Down one more step: export_jobs (0002) goes too.
        migrate.downgrade(engine, "0001")
        assert "export_jobs" not in migrate.table_names(engine)
        migrate.downgrade(engine, "base")
        assert migrate.table_names(engine) == ["alembic_version"]
        assert migrate.upgrade(engine) == migrate.head_revision()
    finally:
        engine.dispose()


def test_data_survives_a_downgrade_and_upgrade(db_url):
    from annotation_db import queries as q

    engine = make_engine(db_url)
    try:
        migrate.upgrade(engine)
        with session_scope(engine) as s:
            q.create_user(s, "kept", "admin")
        migrate.downgrade(engine)
        migrate.upgrade(engine)
        with session_scope(engine) as s:
            assert q.get_user(s, "kept").role == "admin"
    finally:
        engine.dispose()


def test_grasps_stored_before_contact_parts_read_as_on_no_part(db_url):
    """Rows written before 0004 (no contact_parts) read and export with "" per contact, not a short list."""
    from annotation_db import queries as q
    from annotation_db.export import ExportQuery
    from annotation_db.export.source import plan_export, stream_rows
    from annotation_db.synthetic import seed_library, synthetic_records

    engine = make_engine(db_url)
    try:
        migrate.upgrade(engine)
        with session_scope(engine) as s:
            lib = seed_library(s, categories={"mug": 1})
            records = synthetic_records(np.random.default_rng(3), lib, 12)
            record = next(r for r in records if len(r["contact_fingers"]) >= 2)
            k = len(record["contact_fingers"])
            record["contact_parts"] = ["handle"] * k
            grasp_id = q.add_grasp(s, record).id
        with session_scope(engine) as s:
            assert q.grasp_to_record(q.get_grasp(s, grasp_id))["contact_parts"] == ["handle"] * k
        migrate.downgrade(engine, "0003")  # the column goes: as if stored by an older studio
        migrate.upgrade(engine)
        with session_scope(engine) as s:
            assert q.grasp_to_record(q.get_grasp(s, grasp_id))["contact_parts"] == [""] * k
        with engine.connect() as conn:
            plan = plan_export(conn, ExportQuery(hand=lib.hand))
            rows = [r for batch in stream_rows(conn, plan) for r in batch]
        assert [r.contact_parts for r in rows] == [[""] * k]
    finally:
        engine.dispose()


def test_cli_db_commands(tmp_path, capsys, ufg_env):
    url = f"sqlite:///{tmp_path / 'cli.sqlite3'}"
    assert main(["db", "current", "--db", url]) == 0
    assert "none (empty database)" in capsys.readouterr().out
    assert (
        main(["export", "--hand", "shadow", "--format", "npz", "--out", str(tmp_path / "x"), "--db", url])
        == 2
    )
    assert "database is not migrated: run `ufg db upgrade`" in capsys.readouterr().err
    assert main(["db", "upgrade", "--db", url]) == 0
    head = migrate.head_revision()
    assert f"revision {head}" in capsys.readouterr().out
    assert main(["db", "current", "--db", url]) == 0
    assert "up to date" in capsys.readouterr().out
    assert main(["db", "downgrade", "--db", url]) == 0
    assert main(["db", "current", "--db", url]) == 0
    assert "behind" in capsys.readouterr().out
    assert main(["db", "upgrade", "--db", url]) == 0
    assert main(["db", "create-user", "root", "--role", "admin", "--db", url]) == 0
    out = capsys.readouterr().out
    token = out.strip().rsplit(" ", 1)[-1]
    engine = make_engine(url)
    with session_scope(engine) as s:
        from annotation_db.queries import authenticate

        assert authenticate(s, token).name == "root"
    engine.dispose()
    assert main(["db", "create-user", "root", "--role", "admin", "--db", url]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["db", "check-files", "--db", url]) == 0
    assert "all stored files match" in capsys.readouterr().out
