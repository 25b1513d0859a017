"""The server's periodic backups (``server.studio.backup_schedule``): a real studio on real data backs itself up on
schedule while it serves (the grasp captured from the real recording is in the next backup), keeps the newest
``UFG_BACKUP_KEEP`` (and clears what a killed server half-wrote), waits for the newest existing backup's interval after a restart, reports a failed backup in
``/api/health`` and recovers, and ``ufg serve`` refuses a backup folder inside the data folder."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from api_harness import recorded_frames, running_studio

from annotation_db import queries as q
from annotation_db.backup import check_backup, list_backups
from annotation_db.engine import make_engine, session_scope
from annotation_db.filestore import FileStore
from annotation_db.migrate import upgrade
from annotation_db.synthetic import seed_library, synthetic_records
from server.cli import main
from server.studio.backup_schedule import BackupSchedule


def _wait(predicate, timeout: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _studio_db(data: Path):
    data.mkdir(parents=True, exist_ok=True)
    engine = make_engine(f"sqlite:///{data / 'ufg.sqlite3'}")
    upgrade(engine)
    with session_scope(engine) as s:
        lib = seed_library(s, categories={"mug": 2})
        q.add_grasps(s, synthetic_records(np.random.default_rng(0), lib, 5, status="accepted"))
    return engine


def test_a_serving_studio_backs_itself_up_on_schedule(tmp_path, monkeypatch):
    folder = tmp_path / "backups"
    monkeypatch.setenv("UFG_BACKUP_DIR", str(folder))
    monkeypatch.setenv("UFG_BACKUP_INTERVAL_H", str(1.0 / 3600))  # every second
    monkeypatch.setenv("UFG_BACKUP_KEEP", "2")
    (folder / "by-hand").mkdir(parents=True)  # an admin's own backup there: never pruned
    (folder / ".ufg-backup-20261201T000000Z.partial-x1").mkdir()  # left by a killed server: cleared
    with running_studio(tmp_path / "data") as studio:
        schedule = studio.app.state.backups
        _wait(lambda: schedule.runs >= 1, what="the first backup (due at start: the folder had none)")
        sid = studio.new_session()
        studio.feed(sid, recorded_frames()[:40])
        grasp = studio.capture(sid)
        _wait(lambda: schedule.runs >= 4, what="three more backups")
        with studio.http() as c:
            health = c.get("/api/health").json()["backups"]
        assert health["enabled"] and health["last_ok"] is True and health["keep"] == 2
        assert health["every_h"] == 1.0 / 3600 and health["last"] is not None
        assert str(folder) not in str(health)  # the health route needs no token: no paths in it
    kept = list_backups(folder)
    assert [p.name for p, _ in kept if not p.name.startswith("ufg-backup-")] == []  # by-hand has no manifest
    assert (folder / "by-hand").is_dir() and not list(folder.glob(".ufg-backup-*"))
    assert len(kept) == 2 and all(p.name.startswith("ufg-backup-") for p, _ in kept)
    newest = check_backup(kept[-1][0])
    assert newest["counts"]["grasps"].get("pending") == 1  # the captured grasp
    assert newest["counts"]["hands"] >= 3 and newest["stores"]["files"]["files"] > 0  # bundled hands' files
    assert grasp["status"] == "pending"


def test_after_a_restart_the_next_backup_waits_for_the_newest_one(tmp_path):
    data = tmp_path / "data"
    engine = _studio_db(data)
    folder = tmp_path / "backups"
    first = BackupSchedule(engine, data, folder, interval_s=3600, keep=3)
    first.run_once()
    again = BackupSchedule(engine, data, folder, interval_s=3600, keep=3).start()
    try:
        time.sleep(0.5)
        assert again.runs == 0 and len(list_backups(folder)) == 1
        assert abs(again.next_at - (time.time() + 3600)) < 60
        assert again.status()["last"] == first.last_at
    finally:
        again.stop()
    engine.dispose()


def test_a_failed_backup_is_reported_and_the_next_one_recovers(tmp_path):
    data = tmp_path / "data"
    engine = _studio_db(data)
    with session_scope(engine) as s:
        q.store_file(s, FileStore(data / "files"), b"mesh bytes" * 50, name="m.obj")
    blob = next(p for p in (data / "files").rglob("*") if p.is_file())
    good = blob.read_bytes()
    blob.write_bytes(b"corrupted")
    schedule = BackupSchedule(engine, data, tmp_path / "backups", interval_s=0.2, keep=2).start()
    try:
        _wait(lambda: schedule.last_ok is False, what="the failing backup")
        assert "SHA-256" in schedule.last_error and schedule.runs == 0
        assert list_backups(tmp_path / "backups") == []  # nothing half-written left
        blob.write_bytes(good)
        _wait(lambda: schedule.last_ok is True, what="the retried backup")
    finally:
        schedule.stop()
    assert check_backup(list_backups(tmp_path / "backups")[-1][0])["counts"]["grasps_total"] == 5
    engine.dispose()


def test_serve_refuses_backups_inside_the_data_folder(ufg_env, monkeypatch, capsys):
    from server.core.config import get_settings

    monkeypatch.setenv("UFG_BACKUP_DIR", str(ufg_env / "backups"))
    get_settings(fresh=True)
    assert main(["serve", "--no-viewer", "--port", "1"]) == 2
    assert "inside the data folder" in capsys.readouterr().err
    monkeypatch.setenv("UFG_BACKUP_DIR", str(ufg_env.parent / "backups"))
    monkeypatch.setenv("UFG_BACKUP_KEEP", "0")
    get_settings(fresh=True)
    assert main(["serve", "--no-viewer", "--port", "1"]) == 2
    assert "UFG_BACKUP_KEEP must be >= 1" in capsys.readouterr().err
    blocker = ufg_env.parent / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("UFG_BACKUP_DIR", str(blocker / "backups"))
    monkeypatch.setenv("UFG_BACKUP_KEEP", "3")
    get_settings(fresh=True)
    assert main(["serve", "--no-viewer", "--port", "1"]) == 2
    assert "is not a folder this server can write to" in capsys.readouterr().err


def test_scheduled_backups_hard_link_the_blobs_the_previous_one_holds(tmp_path):
    """The second backup links the first one's blobs (same inode, no second copy), copies only the new blob, and
    stays intact when the first is pruned."""
    data = tmp_path / "data"
    engine = _studio_db(data)
    store = FileStore(data / "files")
    with session_scope(engine) as s:
        old = q.store_file(s, store, b"an object mesh" * 1000, name="a.obj").sha256
    folder = tmp_path / "backups"
    schedule = BackupSchedule(engine, data, folder, interval_s=3600, keep=1)
    first = schedule.run_once()
    ((first_path, _),) = list_backups(folder)
    with session_scope(engine) as s:
        new = q.store_file(s, store, b"a new hand mesh" * 1000, name="b.obj").sha256
    second = schedule.run_once()
    ((second_path, _),) = list_backups(folder)  # keep=1: the first was pruned after the second was complete
    assert second_path != first_path and not first_path.exists()
    assert second["linked_from"] == first_path.name and "linked_from" not in first
    assert second["stores"]["files"] == {"files": 2, "bytes": 29000, "linked": 1}
    blob = second_path / "files" / old[:2] / old
    assert blob.stat().st_nlink == 1  # its first copy went with the pruned backup; the bytes stayed
    assert check_backup(second_path)["counts"]["files"] == 2
    assert (second_path / "files" / new[:2] / new).read_bytes() == b"a new hand mesh" * 1000
    third = schedule.run_once()
    ((third_path, _),) = list_backups(folder)
    assert third["stores"]["files"]["linked"] == 2
    assert (third_path / "files" / old[:2] / old).stat().st_nlink == 1
    engine.dispose()


def test_link_dest_shares_inodes_and_falls_back_to_copying(ufg_env, tmp_path, capsys):
    data = ufg_env
    engine = _studio_db(data)
    with session_scope(engine) as s:
        sha = q.store_file(s, FileStore(data / "files"), b"mesh" * 500, name="m.obj").sha256
    engine.dispose()
    assert main(["db", "backup", str(tmp_path / "a"), "--no-progress"]) == 0
    assert (
        main(["db", "backup", str(tmp_path / "b"), "--no-progress", "--link-dest", str(tmp_path / "a")]) == 0
    )
    rel = Path("files") / sha[:2] / sha
    assert (tmp_path / "a" / rel).stat().st_ino == (tmp_path / "b" / rel).stat().st_ino
    (tmp_path / "a" / rel).unlink()  # gone from the earlier backup: copied, not linked
    assert (
        main(["db", "backup", str(tmp_path / "c"), "--no-progress", "--link-dest", str(tmp_path / "a")]) == 0
    )
    assert (tmp_path / "c" / rel).stat().st_nlink == 1 and (
        tmp_path / "c" / rel
    ).read_bytes() == b"mesh" * 500
    assert main(["db", "backup", str(tmp_path / "d"), "--no-progress", "--link-dest", str(tmp_path)]) == 2
    assert "not a UFG Studio backup" in capsys.readouterr().err


def test_an_admin_backs_up_now_and_lists_the_backups_over_rest(tmp_path, monkeypatch):
    folder = tmp_path / "backups"
    monkeypatch.setenv("UFG_BACKUP_DIR", str(folder))
    monkeypatch.setenv("UFG_BACKUP_INTERVAL_H", "24")
    with running_studio(tmp_path / "data") as studio:
        schedule = studio.app.state.backups
        _wait(lambda: schedule.runs >= 1, what="the first backup (due at start)")
        with studio.http("admin") as c:
            r = c.post("/api/backups")
            assert r.status_code == 202 and r.json()["started"] is True
            _wait(lambda: schedule.runs >= 2 and not schedule.running, what="the backup started over REST")
            listed = c.get("/api/backups").json()
            assert listed["schedule"]["enabled"] and listed["schedule"]["last_ok"] is True
            on_disk = sorted((p.name for p, _ in list_backups(folder)), reverse=True)
            assert [b["name"] for b in listed["items"]] == on_disk and len(on_disk) == 2
            newest = listed["items"][0]
            assert newest["schema"] and newest["store_files"] > 0
            assert newest["linked_files"] > 0  # the bundled hands' blobs, linked from the first backup
            assert str(folder) not in str(listed)  # names, not paths
            with schedule._lock:  # a backup in progress: a second one is refused, not queued
                r = c.post("/api/backups")
            assert r.status_code == 409 and "a backup is running" in r.text
        with studio.http("reviewer") as c:
            assert c.post("/api/backups").status_code == 403
