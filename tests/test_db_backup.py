"""``ufg db backup`` / ``check-backup`` / ``restore`` (``annotation_db.backup``) on a real SQLite file and a real
PostgreSQL server: a backup taken while grasps are being written is consistent, a restore gives back every row and
file bit for bit, and damaged backups, occupied targets and bad folders are refused with exit code 2 before anything
is written.

The data backed up is a studio's: the real DexFuncGrasp samples imported (their grasps and our Shadow hand's model
files in the content-addressed store), synthetic grasps in several statuses, a hand and a calibration in the data
folder's stores.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from conftest import require_shared

from annotation_db import queries as q
from annotation_db.backup import (
    BackupError,
    backup,
    check_backup,
    list_backups,
    read_manifest,
    read_manifest_summary,
)
from annotation_db.engine import make_engine, session_scope
from annotation_db.filestore import FileStore
from annotation_db.migrate import upgrade
from annotation_db.models import Grasp, StoredFile
from annotation_db.synthetic import seed_library, synthetic_records
from server.cli import main

pytest_plugins = ("pg",)  # db_url: a fresh database on SQLite and on PostgreSQL


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _use_data_dir(monkeypatch, data: Path, db_url: str) -> None:
    data.mkdir(parents=True, exist_ok=True)
    monkeypatch.setenv("UFG_DATA_DIR", str(data))
    monkeypatch.setenv("UFG_DATABASE_URL", db_url)
    from server.core.config import get_settings

    get_settings(fresh=True)


def _populate(data: Path, db_url: str, capsys) -> None:
    """A studio's data: the real DexFuncGrasp samples imported, synthetic grasps in three statuses, a stored file
    per grasp batch, a hand folder and a calibration in the stores, and a temporary file a backup must skip."""
    samples = require_shared("grasps", "dexfuncgrasp_samples")
    assert _run(["db", "upgrade"], capsys)[0] == 0
    code, out, err = _run(["import", "dexfuncgrasp", str(samples)], capsys)
    assert code == 0, err
    assert len(json.loads(out)["imported"]) == 2
    engine = make_engine(db_url)
    store = FileStore(data / "files")
    with session_scope(engine) as s:
        lib = seed_library(s, hand="synthetic", categories={"mug": 3, "bottle": 2})
        for i, status in enumerate(("accepted", "pending", "rejected") * 4):
            rec = next(synthetic_records(np.random.default_rng(i), lib, 1, status=status))
            q.add_grasp(s, rec)
        q.store_file(s, store, b"a mesh the database names" * 100, name="mesh.obj")
    engine.dispose()
    (data / "hands" / "myhand").mkdir(parents=True)
    (data / "hands" / "myhand" / "hand.toml").write_text('name = "myhand"\n')
    (data / "calibrations").mkdir()
    (data / "calibrations" / "myhand-v1.json").write_text('{"W": [[1.0]]}\n')
    (data / "files" / "ab").mkdir(exist_ok=True)
    (data / "files" / "ab" / ".tmp-interrupted-write").write_bytes(b"half a file")


def _snapshot(db_url: str) -> tuple[list[tuple], list[tuple]]:
    """Every grasp (id, status, hand, object, joint values bytes, row version) and file row, in id order."""
    engine = make_engine(db_url)
    try:
        with session_scope(engine, readonly=True) as s:
            grasps = [
                (g.id, g.status, g.hand_id, g.object_id, bytes(g.joint_values), g.version)
                for g in s.scalars(sa.select(Grasp).order_by(Grasp.id))
            ]
            files = [(f.sha256, f.size) for f in s.scalars(sa.select(StoredFile).order_by(StoredFile.sha256))]
    finally:
        engine.dispose()
    return grasps, files


def _tree(data: Path) -> dict[str, bytes]:
    """The data folder's store files (not the database file), by path."""
    return {
        p.relative_to(data).as_posix(): p.read_bytes()
        for store in ("files", "hands", "objects", "calibrations")
        for p in sorted((data / store).rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }


def _second_url(db_url: str, tmp_path: Path) -> str:
    """Another fresh, empty database of the same kind."""
    if db_url.startswith("sqlite"):
        return f"sqlite:///{tmp_path / 'restored' / 'ufg.sqlite3'}"
    from pg import pg_server

    return pg_server().create_database()


def test_backup_check_restore_round_trip(db_url, tmp_path, monkeypatch, capsys):
    data = tmp_path / "data"
    _use_data_dir(monkeypatch, data, db_url)
    _populate(data, db_url, capsys)
    before = _snapshot(db_url)
    dest = tmp_path / "backups" / "monday"

    code, out, err = _run(["db", "backup", str(dest), "--no-progress", "--json"], capsys)
    assert code == 0, err
    manifest = json.loads(out)
    assert manifest == json.loads((dest / "manifest.json").read_text())
    kind = "sqlite" if db_url.startswith("sqlite") else "postgresql"
    assert manifest["database"]["kind"] == kind
    assert manifest["counts"]["grasps"] == {"accepted": 4, "pending": 4, "rejected": 4, "imported": 2}
    assert manifest["counts"]["grasps_total"] == 14 == len(before[0])
    assert manifest["counts"]["files"] == len(before[1]) > 1
    names = set(manifest["sha256"])
    assert {"hands/myhand/hand.toml", "calibrations/myhand-v1.json"} <= names
    assert all(f"files/{sha[:2]}/{sha}" in names for sha, _ in before[1])
    assert not any(".tmp-" in n for n in names), "a temporary file of an interrupted write was backed up"
    assert not list(dest.parent.glob(".monday.partial-*")), "the partial folder was left behind"

    code, out, _ = _run(["db", "check-backup", str(dest), "--no-progress"], capsys)
    assert code == 0 and "backup intact: 14 grasps" in out

    restored_data, restored_url = tmp_path / "restored", _second_url(db_url, tmp_path)
    _use_data_dir(monkeypatch, restored_data, restored_url)
    code, out, err = _run(["db", "restore", str(dest), "--no-progress"], capsys)
    assert code == 0, err
    assert out.startswith("restored 14 grasps")
    assert _snapshot(restored_url) == before  # every row, the arrays bit for bit
    assert _tree(restored_data) == _tree(data)  # every store file
    assert _run(["db", "check-files"], capsys)[0] == 0  # the restored store matches the restored database
    code, out, _ = _run(["db", "current"], capsys)
    assert code == 0 and "up to date" in out

    # work after the restore, then the backup forced back over it (PostgreSQL: pg_restore --clean)
    assert _run(["db", "create-user", "late", "--role", "annotator"], capsys)[0] == 0
    code, _, err = _run(["db", "restore", str(dest), "--no-progress"], capsys)
    assert code == 2 and "already holds data" in err
    code, _, err = _run(["db", "restore", str(dest), "--force", "--no-progress"], capsys)
    assert code == 0, err
    assert _snapshot(restored_url) == before
    engine = make_engine(restored_url)
    with session_scope(engine, readonly=True) as s:
        assert "late" not in {u.name for u in q.list_users(s)}
    engine.dispose()


def test_backup_while_grasps_are_written_is_one_consistent_snapshot(tmp_path):
    """A writer commits grasps one by one while the backup runs: the copy holds a prefix of them, exactly the
    count its manifest states, and passes SQLite's integrity check."""
    data = tmp_path / "data"
    url = f"sqlite:///{data / 'ufg.sqlite3'}"
    data.mkdir()
    engine = make_engine(url)
    upgrade(engine)
    with session_scope(engine) as s:
        lib = seed_library(s, categories={"mug": 2})
    records = list(synthetic_records(np.random.default_rng(0), lib, 400, status="pending"))
    with session_scope(engine) as s:  # enough pages that the copy takes a while
        q.add_grasps(s, records[:300])
    stop, written = threading.Event(), [0]

    def writer() -> None:
        for rec in records[300:]:
            if stop.is_set():
                return
            with session_scope(engine) as s:
                q.add_grasp(s, rec)
            written[0] += 1
            time.sleep(0.001)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        while written[0] < 5:
            time.sleep(0.005)
        manifest = backup(engine, data, tmp_path / "bk")
    finally:
        stop.set()
        thread.join()
    total = manifest["counts"]["grasps_total"]
    assert 305 <= total <= 300 + written[0]
    copy = make_engine(f"sqlite:///{tmp_path / 'bk' / 'ufg.sqlite3'}")
    with copy.connect() as conn:
        assert conn.execute(sa.text("PRAGMA integrity_check")).scalar_one() == "ok"
        ids = [r[0] for r in conn.execute(sa.text("SELECT id FROM grasps ORDER BY id"))]
    copy.dispose()
    assert len(ids) == total and ids == list(range(1, total + 1))  # a prefix: no commit half-seen
    engine.dispose()


@pytest.fixture()
def studio(tmp_path, monkeypatch, capsys) -> tuple[Path, str, Path]:
    """A populated SQLite studio and a backup of it: ``(data dir, database URL, backup folder)``."""
    data = tmp_path / "data"
    url = f"sqlite:///{data / 'ufg.sqlite3'}"
    _use_data_dir(monkeypatch, data, url)
    _populate(data, url, capsys)
    dest = tmp_path / "bk"
    assert _run(["db", "backup", str(dest), "--no-progress"], capsys)[0] == 0
    return data, url, dest


def test_backup_refuses_bad_destinations_and_damaged_sources(studio, tmp_path, capsys):
    data, _, dest = studio
    code, _, err = _run(["db", "backup", str(dest), "--no-progress"], capsys)
    assert code == 2 and "not an empty folder" in err  # the earlier backup is never overwritten
    code, _, err = _run(["db", "backup", str(data / "bk"), "--no-progress"], capsys)
    assert code == 2 and "inside the data folder" in err
    (tmp_path / "a-file").write_text("not a folder")
    code, _, err = _run(["db", "backup", str(tmp_path / "a-file" / "bk"), "--no-progress"], capsys)
    assert code == 2 and "cannot write a backup into" in err
    blob = next(p for p in (data / "files").rglob("*") if p.is_file() and not p.name.startswith("."))
    good = blob.read_bytes()
    blob.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    code, _, err = _run(["db", "backup", str(tmp_path / "bk2"), "--no-progress"], capsys)
    assert code == 2 and "no longer match their SHA-256" in err
    blob.unlink()
    code, _, err = _run(["db", "backup", str(tmp_path / "bk2"), "--no-progress"], capsys)
    assert code == 2 and "not in the file store" in err and blob.name in err
    assert not (tmp_path / "bk2").exists() and not list(tmp_path.glob(".bk2.partial-*"))


def test_check_backup_names_damage(studio, tmp_path, capsys):
    _, _, dest = studio
    code, _, err = _run(["db", "check-backup", str(tmp_path), "--no-progress"], capsys)
    assert code == 2 and "not a UFG Studio backup" in err
    calib = dest / "calibrations" / "myhand-v1.json"
    calib.write_text('{"W": [[2.0]]}\n')
    (dest / "hands" / "stray.txt").write_text("not from the studio")
    code, _, err = _run(["db", "check-backup", str(dest), "--no-progress"], capsys)
    assert code == 2
    assert "1 files damaged" in err and "calibrations/myhand-v1.json" in err
    assert "1 files not in the manifest" in err and "hands/stray.txt" in err
    (dest / "ufg.sqlite3").unlink()
    code, _, err = _run(["db", "check-backup", str(dest), "--no-progress"], capsys)
    assert code == 2 and "files missing (ufg.sqlite3" in err
    manifest = json.loads((dest / "manifest.json").read_text())
    manifest["sha256"]["../outside"] = "0" * 64
    (dest / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BackupError, match="outside the backup"):
        check_backup(dest)


def test_listing_reads_manifests_without_their_file_lists(studio, tmp_path):
    """``list_backups`` (the server's listing and pruning) reads each manifest's summary: every field but the file
    list, the same format checks; a manifest that is damaged, of another version or without its file list is not a
    complete backup and is left out of the listing."""
    _, _, dest = studio
    full = read_manifest(dest)
    summary = read_manifest_summary(dest)
    assert "sha256" not in summary and full["sha256"]
    assert summary == {k: v for k, v in full.items() if k != "sha256"}
    folder = tmp_path / "kept"
    folder.mkdir()
    shutil.copytree(dest, folder / "ufg-backup-good")
    text = (dest / "manifest.json").read_text()
    manifest = json.loads(text)
    damaged = {
        "malformed": text[: len(text) // 2],
        "no-file-list": json.dumps({k: v for k, v in manifest.items() if k != "sha256"}),
        "file-list-not-an-object": json.dumps({**manifest, "sha256": ["files/aa/x"]}),
        "other-version": json.dumps({**manifest, "version": 99}),
        "not-ours": json.dumps({**manifest, "format": "something-else"}),
    }
    for name, body in damaged.items():
        (folder / f"ufg-backup-{name}").mkdir()
        (folder / f"ufg-backup-{name}" / "manifest.json").write_text(body)
        with pytest.raises(BackupError) as summary_error:
            read_manifest_summary(folder / f"ufg-backup-{name}")
        with pytest.raises(BackupError) as full_error:
            read_manifest(folder / f"ufg-backup-{name}")
        assert summary_error.value.code == full_error.value.code, name  # the same verdict as the full read
    assert [(p.name, m) for p, m in list_backups(folder)] == [("ufg-backup-good", summary)]


def test_restore_refuses_an_occupied_target_and_force_keeps_what_it_replaces(
    studio, tmp_path, monkeypatch, capsys
):
    data, url, dest = studio
    before = _snapshot(url)
    engine = make_engine(url)
    with session_scope(engine) as s:  # work done after the backup
        q.create_user(s, "late-annotator", "annotator", actor=q.get_user(s, "admin"))
    engine.dispose()
    code, _, err = _run(["db", "restore", str(dest), "--no-progress"], capsys)
    assert code == 2 and "already holds data" in err and "--force" in err
    assert (data / "ufg.sqlite3").is_file()

    damaged = tmp_path / "damaged"
    shutil.copytree(dest, damaged)
    (damaged / "hands" / "myhand" / "hand.toml").write_text("tampered\n")
    code, _, err = _run(["db", "restore", str(damaged), "--force", "--no-progress"], capsys)
    assert code == 2 and "not intact" in err
    assert not list(data.glob("replaced-*")), "a damaged backup moved data aside"

    code, _, err = _run(["db", "restore", str(dest), "--force", "--no-progress"], capsys)
    assert code == 0, err
    assert _snapshot(url) == before  # the database is the backup's again
    (aside,) = data.glob("replaced-*")
    old = make_engine(f"sqlite:///{aside / 'ufg.sqlite3'}")
    with session_scope(old, readonly=True) as s:  # the replaced database, with the later work, kept aside
        assert q.get_user(s, "late-annotator").role == "annotator"
    old.dispose()
    assert (aside / "hands" / "myhand" / "hand.toml").is_file()
    assert (data / "hands" / "myhand" / "hand.toml").read_text() == 'name = "myhand"\n'


def test_restore_needs_the_same_kind_of_database(studio, tmp_path, monkeypatch, capsys):
    from pg import pg_server

    _, _, dest = studio
    _use_data_dir(monkeypatch, tmp_path / "pgdata", pg_server().create_database())
    code, _, err = _run(["db", "restore", str(dest), "--no-progress"], capsys)
    assert code == 2 and "holds a sqlite database and the target is postgresql" in err


def test_restore_is_refused_while_a_studio_serves_the_data_folder(tmp_path, monkeypatch, capsys):
    """A running server holds the data folder's lock: restoring under it would swap the files it writes to. Once
    it has stopped the restore goes through; while a restore holds the lock no server starts."""
    from api_harness import running_studio

    from annotation_db.datalock import DataFolderBusyError, hold

    data = tmp_path / "data"
    with running_studio(data) as studio:
        dest = tmp_path / "bk"
        with monkeypatch.context() as mp:
            _use_data_dir(mp, data, f"sqlite:///{data / 'ufg.sqlite3'}")
            assert _run(["db", "backup", str(dest), "--no-progress"], capsys)[0] == 0  # fine while serving
            code, _, err = _run(["db", "restore", str(dest), "--force", "--no-progress"], capsys)
            assert code == 2 and "a studio server is running on the data folder" in err
        with studio.http() as c:
            assert c.get("/api/health").json()["status"] == "ok"  # untouched
    assert not list(data.glob("replaced-*"))
    _use_data_dir(monkeypatch, data, f"sqlite:///{data / 'ufg.sqlite3'}")
    code, _, err = _run(["db", "restore", str(dest), "--force", "--no-progress"], capsys)
    assert code == 0, err  # the server has stopped: its lock went with it
    lock = hold(data, exclusive=True, what="restore")  # as a restore in progress holds it
    try:
        with pytest.raises(DataFolderBusyError, match="being restored"):
            hold(data, exclusive=False, what="start the server")
        assert main(["serve", "--no-viewer", "--port", "1"]) == 2
        assert "being restored" in capsys.readouterr().err
    finally:
        lock.close()


def test_a_database_behind_the_code_is_backed_up_before_the_upgrade(tmp_path, monkeypatch, capsys):
    """The moment for a backup is before `ufg db upgrade`: an older schema is backed up as it is, restored as it
    is, and the restore says to upgrade; an empty database is refused."""
    from annotation_db.migrate import current_revision, downgrade, head_revision

    data = tmp_path / "data"
    url = f"sqlite:///{data / 'ufg.sqlite3'}"
    _use_data_dir(monkeypatch, data, url)
    _populate(data, url, capsys)
    engine = make_engine(url)
    older = downgrade(engine, "-1")
    engine.dispose()
    assert older != head_revision()
    code, out, err = _run(["db", "backup", str(tmp_path / "bk"), "--no-progress", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["database"]["revision"] == older
    restored = tmp_path / "restored"
    _use_data_dir(monkeypatch, restored, f"sqlite:///{restored / 'ufg.sqlite3'}")
    code, out, err = _run(["db", "restore", str(tmp_path / "bk"), "--no-progress"], capsys)
    assert code == 0, err
    assert "run `ufg db upgrade` before `ufg serve`" in out
    engine = make_engine(f"sqlite:///{restored / 'ufg.sqlite3'}")
    assert current_revision(engine) == older
    engine.dispose()
    assert _run(["db", "upgrade"], capsys)[0] == 0
    empty = tmp_path / "empty"
    _use_data_dir(monkeypatch, empty, f"sqlite:///{empty / 'ufg.sqlite3'}")
    make_engine(f"sqlite:///{empty / 'ufg.sqlite3'}").connect().close()
    code, _, err = _run(["db", "backup", str(tmp_path / "bk-empty"), "--no-progress"], capsys)
    assert code == 2 and "nothing to back up" in err


def test_serve_copies_an_older_embedded_database_before_migrating_it(ufg_env, capsys):
    """`ufg serve` migrates the embedded SQLite by itself; when it holds a studio's data from an earlier ufg (an
    older revision, not an empty file) the database as it was is copied to <data>/before-upgrade/ first."""
    from annotation_db.migrate import current_revision, downgrade, head_revision
    from server.core.config import get_settings
    from server.studio.core import StartupReport, prepare_database

    settings = get_settings()
    fresh = StartupReport()
    prepare_database(settings, fresh).dispose()
    assert fresh.migrated_to == head_revision() and fresh.backed_up_to is None  # a new studio: nothing to keep
    engine = make_engine(settings.db_url)
    with session_scope(engine) as s:
        q.create_user(s, "from-the-old-version", "annotator")
    older = downgrade(engine, "-1")
    engine.dispose()
    report = StartupReport()
    prepare_database(settings, report).dispose()
    assert report.migrated_to == head_revision() and report.backed_up_to is not None
    kept = Path(report.backed_up_to)
    assert kept.parent == ufg_env / "before-upgrade" and kept.name.startswith(f"ufg-{older}-")
    copy = make_engine(f"sqlite:///{kept}")
    assert current_revision(copy) == older
    with session_scope(copy, readonly=True) as s:
        assert q.get_user(s, "from-the-old-version").role == "annotator"
    copy.dispose()
