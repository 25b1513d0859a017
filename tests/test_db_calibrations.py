"""Calibrations live in the database (issue 26): migration 0005 copies the calibration files of an older studio
into rows; new ones are a row first and a file in the live path's cache second; a grasp's schema is GraspRecord
on the way in and out.

Runs on a real SQLite file and on a throwaway PostgreSQL server (``tests/pg.py``), as the other migration tests.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import sqlalchemy as sa

from annotation_db import migrate
from annotation_db import queries as q
from annotation_db.engine import make_engine, session_scope
from annotation_db.models import AuditEntry, Calibration
from annotation_db.synthetic import seed_library, synthetic_records
from server.errors import ConflictError, NotFoundError, UserError
from server.grasp.record import GraspRecord
from server.retarget import calibration as files
from server.retarget.mapping import FingerBlock

pytest_plugins = ("pg",)


def _calibration(hand: str, scale: float, note: str) -> files.Calibration:
    """A small JAM calibration: one index block, W scaled (distinct payloads per version)."""
    block = FingerBlock(["index_mcp_flex", "index_pip_flex"], ["rh_FFJ3", "rh_FFJ2"],
                        np.eye(2) * scale, np.array([0.01, -0.02]))  # fmt: skip
    return files.Calibration(hand=hand, blocks={"index": block}, sample_count=7, author="ada", note=note,
                             created_at="2026-12-01T10:00:00+00:00", joint_names=["rh_FFJ3", "rh_FFJ2"])  # fmt: skip


def _rows(engine, hand: str) -> list[tuple[int, bool, dict]]:
    with session_scope(engine, readonly=True) as s:
        return [(c.version, c.active, c.payload) for c in q.list_calibrations(s, hand)]


def test_migration_0005_moves_file_calibrations_into_the_database(db_url, tmp_path):
    store = tmp_path / "calibrations"
    v1, v2 = files.save_calibration(_calibration("shadow", 0.5, "half"), store), None
    v2 = files.save_calibration(_calibration("shadow", 0.8, "most"), store)  # made by `ufg calibrate`: a file only
    files.activate_calibration("shadow", 2, store)
    files.save_calibration(_calibration("ghost", 1.0, "unregistered"), store)
    before = {p.relative_to(store).as_posix(): p.read_bytes() for p in store.rglob("*.json")}
    engine = make_engine(db_url)
    try:
        migrate.upgrade(engine, "0004", calibration_store=store)  # an older studio's database
        with session_scope(engine) as s:
            seed_library(s, categories={"mug": 1})  # registers shadow (ghost stays unregistered)
            q.add_calibration(s, "shadow", v1.to_dict(), version=1, sample_count=7, activate=True)  # the API made v1
        assert migrate.upgrade(engine, calibration_store=store) == "0005"
        rows = _rows(engine, "shadow")
        assert [(v, active) for v, active, _ in rows] == [(1, False), (2, True)]
        assert rows[1][2] == v2.to_dict() and rows[1][2]["note"] == "most"
        with session_scope(engine, readonly=True) as s:
            row = q.active_calibration(s, "shadow")
            back = q.calibration_of(row)
            assert back.version == 2 and back.to_dict() == v2.to_dict() and row.sample_count == 7
            np.testing.assert_array_equal(back.blocks["index"].W, np.eye(2) * 0.8)
            entry = s.scalar(sa.select(AuditEntry).where(AuditEntry.action == "calibration.import"))
            assert entry.detail == {"hand": "shadow", "versions": [2], "migration": "0005"}
        # the files stay, byte for byte: they are the live path's cache now
        assert {p.relative_to(store).as_posix(): p.read_bytes() for p in store.rglob("*.json")} == before
        # a hand registered later brings its files in through the same reader
        with session_scope(engine) as s:
            q.register_hand(s, "ghost", joint_names=["rh_FFJ3", "rh_FFJ2"])
            assert q.import_calibration_files(s, "ghost", store) == [1]
            assert q.import_calibration_files(s, "ghost", store) == []  # once
        assert [v for v, _, _ in _rows(engine, "ghost")] == [1]
        # down and up again: the rows stay and nothing is copied twice
        assert migrate.downgrade(engine) == "0004"
        assert migrate.upgrade(engine, calibration_store=store) == "0005"
        assert [(v, active) for v, active, _ in _rows(engine, "shadow")] == [(1, False), (2, True)]
    finally:
        engine.dispose()


def test_migration_0005_on_a_new_database_reads_no_store(db_url, tmp_path):
    engine = make_engine(db_url)
    try:
        assert migrate.upgrade(engine, calibration_store=tmp_path / "missing") == migrate.head_revision()
        with session_scope(engine, readonly=True) as s:
            assert s.scalar(sa.select(sa.func.count(Calibration.id))) == 0
    finally:
        engine.dispose()


def test_saved_calibration_is_a_row_first_and_a_cache_file_second(db_engine, tmp_path):
    cache = tmp_path / "calibrations"
    files.save_calibration(_calibration("shadow", 0.3, "cli"), cache)  # v1 from outside the database
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        cal = _calibration("shadow", 0.6, "api")
        row = q.save_calibration(s, "shadow", cal, author=lib.admin, activate=True, cache=cache)
        assert row.version == cal.version == 2  # above the file the database did not hold
    assert json.loads((cache / "shadow" / "v2.json").read_text()) == cal.to_dict()
    assert files.active_version("shadow", cache) == 2 and files.active_calibration("shadow", cache).note == "api"
    with session_scope(db_engine) as s:
        with pytest.raises(NotFoundError, match="no calibration version 9"):
            q.activate_calibration(s, "shadow", 9, cache=cache)
        assert q.activate_calibration(s, "shadow", 0, cache=cache) is None  # back to the description's mapping
        assert q.active_calibration(s, "shadow") is None
    assert files.active_version("shadow", cache) == 0
    # the cache never overwrites: another calibration under a version a file holds is refused
    other = _calibration("shadow", 0.9, "other")
    other.version = 2
    with pytest.raises(UserError, match="holds another calibration"):
        files.write_calibration(other, cache)
    # `ufg calibrate activate` chose in the files: the next import follows it, 0 included
    files.activate_calibration("shadow", 1, cache)
    with session_scope(db_engine) as s:
        assert q.import_calibration_files(s, "shadow", cache) == [1]  # the file the database did not hold
        assert q.active_calibration(s, "shadow").version == 1
    files.activate_calibration("shadow", 0, cache)
    with session_scope(db_engine) as s:
        q.import_calibration_files(s, "shadow", cache)
        assert q.active_calibration(s, "shadow") is None
        q.activate_calibration(s, "shadow", 2)  # the database alone: the cache is rebuilt from it below
    # a lost cache (new machine, restored database) is written again from the rows, nothing is read from it
    fresh = tmp_path / "fresh"
    with session_scope(db_engine) as s:
        assert q.import_calibration_files(s, "shadow", fresh) == []
        assert q.refresh_calibration_cache(s, "shadow", fresh) == [1, 2]
        assert q.active_calibration(s, "shadow").version == 2
    assert files.active_version("shadow", fresh) == 2 and files.load_calibration("shadow", 1, fresh).note == "cli"
    # a file and a row that disagree on a version are a conflict, not a silent pick
    (cache / "shadow" / "v2.json").write_text(other.to_json())
    with session_scope(db_engine) as s, pytest.raises(ConflictError, match="differ"):
        q.import_calibration_files(s, "shadow", cache)


def _full_record(lib) -> GraspRecord:
    n, m = len(lib.joint_names), len(lib.actuator_names)
    return GraspRecord(
        hand="shadow", hand_version=1, object_name="mug_00", calibration_version=2, object_scale=1.0,
        joint_names=lib.joint_names, joint_values=np.linspace(-1.0, 1.0, n) / 7.0,
        actuator_names=lib.actuator_names, actuator_values=np.arange(m) / 9.0,
        base_pos=np.array([0.1, -0.2, 1 / 3]), base_quat_wxyz=np.array([0.5, 0.5, -0.5, 0.5]),
        human_keypoints=np.arange(63.0).reshape(21, 3) / 997.0, human_angles=np.linspace(0, 1, 20) / 3.0,
        human_angle_names=[f"a{i}" for i in range(20)], handedness="right",
        contact_positions=np.array([[0.01, 0.02, 0.03]]), contact_normals=np.array([[0.0, 0.0, 1.0]]),
        contact_normal_forces=np.array([1.5]), contact_tangent_forces=np.array([[0.1, 0.2]]),
        contact_penetrations=np.array([0.0005]), contact_bodies=["rh_ffdistal"], contact_fingers=["index"],
        contact_parts=["handle"], force_closure=True, epsilon=0.125, torque_length=0.05, mu=0.7, rays=8,
        penetration=0.0005, lift_passed=False, lift_translation_m=0.03, lift_rotation_deg=12.5,
        lift_params={"height_m": 0.1}, annotator="ann", reviewer="rev", status="accepted", review_note="ok",
        source="capture", source_ref="rec-1#5", meta={"k": [1, None]},
    )  # fmt: skip


def test_grasp_record_round_trips_through_the_database(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        record = _full_record(lib)
        grasp_id = q.add_grasp(s, record).id
        legacy = next(synthetic_records(np.random.default_rng(5), lib, 2))  # the older spellings
        legacy_id = q.add_grasp(s, {**legacy, "source_ref": "legacy"}).id
    with session_scope(db_engine, readonly=True) as s:
        back = q.grasp_record(q.get_grasp(s, grasp_id))
        assert isinstance(back, GraspRecord)
        assert back == dataclasses.replace(record, id=grasp_id, object_id=back.object_id, updated_at=back.updated_at)
        assert back.joint_values.tobytes() == record.joint_values.tobytes()
        # a legacy dict is read once, by GraspRecord.from_mapping, and comes back as that record
        old = q.grasp_record(q.get_grasp(s, legacy_id))
        assert old.object_name == legacy["object"] and old.object_scale == 1.0  # mug_00's registered scale
        np.testing.assert_array_equal(old.contacts_matrix(), legacy["contacts"])
        assert old.contact_bodies == legacy["contact_bodies"] and old.mu == 0.5 and old.rays == 6
        expected = GraspRecord.from_mapping({**legacy, "source_ref": "legacy"}, defaults={"object_scale": 1.0, "hand_version": 1})
        assert old == dataclasses.replace(expected, id=legacy_id, object_id=old.object_id,
                                          created_at=old.created_at, updated_at=old.updated_at)  # fmt: skip
        # the dict view is the record's fields plus the stored extras
        view = q.grasp_to_record(q.get_grasp(s, grasp_id))
        assert GraspRecord(**{k: v for k, v in view.items() if k not in ("quality_params", "contacts")}) == back
        assert view["quality_params"] == {"mu": 0.7, "rays": 8} and view["contacts"].shape == (1, 10)
