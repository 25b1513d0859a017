"""annotation_db storage: exact arrays, the file store, users/tokens, hands, calibrations, objects, grasps, audit.

Runs on a real SQLite file and on a throwaway PostgreSQL server (``tests/pg.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from annotation_db import queries as q
from annotation_db.arrays import ArrayEncodingError, decode_array, encode_array
from annotation_db.engine import DatabaseError, check_migrated, make_engine, session_scope
from annotation_db.filestore import ChecksumError, FileStore, sha256_bytes
from annotation_db.models import ApiToken, Calibration, Grasp
from annotation_db.synthetic import seed_library, synthetic_records
from server.errors import ConflictError, NotFoundError, UserError

pytest_plugins = ("pg",)  # db_url, db_engine: fresh databases on SQLite and PostgreSQL


def test_arrays_round_trip_bit_exact():
    special = np.array([0.0, -0.0, 5e-324, np.nextafter(1.0, 2.0), 1e308, -np.pi, 1 / 3])
    for values in (special, special.reshape(7, 1), np.arange(24.0).reshape(2, 3, 4), np.zeros((0, 10))):
        back = decode_array(encode_array(values))
        assert back.shape == values.shape and back.dtype == np.float64
        assert back.tobytes() == np.ascontiguousarray(values).tobytes()
    ints = decode_array(encode_array(np.array([1, -2, 3]), dtype="<i8"))
    assert ints.dtype == np.int64 and ints.tolist() == [1, -2, 3]
    assert decode_array(None) is None


def test_arrays_reject_bad_input_and_corrupt_blobs():
    with pytest.raises(ArrayEncodingError):
        encode_array(np.array(["a", "b"]))
    with pytest.raises(ArrayEncodingError, match="unsupported"):
        encode_array([1.0], dtype="complex128")
    blob = encode_array(np.ones(3))
    with pytest.raises(ArrayEncodingError, match="corrupt"):
        decode_array(blob[:-1])
    with pytest.raises(ArrayEncodingError, match="bad header"):
        decode_array(b"XXXX" + blob[4:])


def test_file_store_checksums(tmp_path):
    store = FileStore(tmp_path / "files")
    data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    sha = store.put_bytes(data)
    assert sha == sha256_bytes(data) and store.put_bytes(data) == sha
    path = store.path_for(sha)
    assert path.parent.name == sha[:2] and store.read(sha) == data and store.verify(sha)
    src = tmp_path / "mesh.obj"
    src.write_bytes(data + b"# more\n")
    sha2 = store.put_file(src)
    assert sha2 != sha and store.read(sha2) == src.read_bytes()
    path.write_bytes(b"tampered")
    assert not store.verify(sha)
    with pytest.raises(ChecksumError, match="corrupt"):
        store.read(sha)
    with pytest.raises(UserError):
        store.path_for("../../etc/passwd")
    with pytest.raises(NotFoundError):
        store.read("0" * 64)
    assert not list((tmp_path / "files").rglob(".tmp-*"))


def test_check_migrated_refuses_an_empty_database(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'empty.sqlite3'}")
    with pytest.raises(DatabaseError, match=r"database is not migrated: run `ufg db upgrade`"):
        check_migrated(engine)
    with pytest.raises(DatabaseError, match="unsupported database"):
        make_engine("mysql://x/y")


def test_sqlite_pragmas(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'p.sqlite3'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000


def test_users_tokens_are_hashed(db_engine):
    with session_scope(db_engine) as s:
        admin, admin_token = q.create_user(s, "alice", "admin")
        bob, bob_token = q.create_user(s, "bob", "annotator", actor=admin)
        second = q.issue_token(s, bob, label="laptop", actor=admin)
    assert admin_token != bob_token and len(bob_token) > 40
    with session_scope(db_engine) as s:
        hashes = set(s.scalars(sa.select(ApiToken.token_hash)))
        assert hashes == {q.hash_token(t) for t in (admin_token, bob_token, second)}
        for token in (admin_token, bob_token, second):
            assert token not in hashes
        # The token itself appears nowhere in the database.
        dump = " ".join(str(v) for row in s.execute(sa.text("SELECT * FROM api_tokens")) for v in row)
        assert bob_token not in dump and second not in dump
        assert q.authenticate(s, bob_token).name == "bob"
        assert q.authenticate(s, second).name == "bob"
        with pytest.raises(q.AuthError, match="unknown"):
            q.authenticate(s, bob_token + "x")
        with pytest.raises(q.AuthError, match="required"):
            q.authenticate(s, "")
        with pytest.raises(ConflictError):
            q.create_user(s, "bob", "reviewer")
        with pytest.raises(UserError, match="unknown role"):
            q.create_user(s, "carol", "boss")
    with session_scope(db_engine) as s:
        assert q.revoke_tokens(s, q.get_user(s, "bob"), actor=q.get_user(s, "alice")) == 2
    with session_scope(db_engine) as s:
        with pytest.raises(q.AuthError, match="revoked"):
            q.authenticate(s, bob_token)
        assert q.authenticate(s, admin_token).role == "admin"
        q.get_user(s, "alice").active = False
    with session_scope(db_engine) as s, pytest.raises(q.AuthError, match="disabled"):
        q.authenticate(s, admin_token)


def test_audit_log_records_admin_actions(db_engine, tmp_path):
    store = FileStore(tmp_path / "files")
    with session_scope(db_engine) as s:
        admin, _ = q.create_user(s, "root", "admin")
        q.create_user(s, "ann", "annotator", actor=admin)
        q.register_hand(s, "toy", joint_names=["j1", "j2"], files={"toy.xml": b"<mujoco/>"}, model_path="toy.xml",
                        store=store, actor=admin)  # fmt: skip
        q.add_calibration(s, "toy", {"W": [[1.0]]}, author=admin, activate=True)
        q.register_object(s, "cup", "mug", mesh=b"v 0 0 0\n", mesh_name="cup.obj", store=store, actor=admin)
    with session_scope(db_engine) as s:
        entries = q.list_audit(s)
        actions = [e.action for e in reversed(entries)]
        assert actions == ["user.create", "user.create", "hand.register", "calibration.add", "calibration.activate",
                           "object.register"]  # fmt: skip
        admin_id = q.get_user(s, "root").id
        assert all(e.actor_id == admin_id for e in entries[:-1])
        assert entries[0].detail == {"name": "cup", "category": "mug"}
        assert [e.action for e in q.list_audit(s, action="user.create")] == ["user.create"] * 2


def test_hands_files_and_versions(db_engine, tmp_path):
    store = FileStore(tmp_path / "files")
    files = {"hand.xml": b"<mujoco model='h'/>", "meshes/palm.stl": b"solid palm\nendsolid\n"}
    with session_scope(db_engine) as s:
        hand = q.register_hand(s, "h", joint_names=["a", "b"], version=1, files=files, model_path="hand.xml",
                               store=store, description={"hand": {"name": "h"}})  # fmt: skip
        assert hand.model_sha256 == sha256_bytes(files["hand.xml"])
        assert {f.path: f.sha256 for f in hand.files} == {k: sha256_bytes(v) for k, v in files.items()}
        assert all(store.verify(f.sha256) for f in hand.files)
        same = q.register_hand(s, "h", joint_names=["a", "b"], version=1, files=files, model_path="hand.xml",
                               store=store, description={"hand": {"name": "h"}})  # fmt: skip
        assert same.id == hand.id
        with pytest.raises(ConflictError, match="bump"):
            q.register_hand(s, "h", joint_names=["a", "b", "c"], version=1)
        newer = q.register_hand(s, "h", joint_names=["a", "b", "c"], version=2)
        assert newer.id == hand.id and newer.version == 2 and newer.files == []
        with pytest.raises(UserError, match="unique"):
            q.register_hand(s, "dup", joint_names=["a", "a"])
        with pytest.raises(NotFoundError):
            q.get_hand(s, "nope")


def test_one_active_calibration_per_hand(db_engine):
    with session_scope(db_engine) as s:
        q.register_hand(s, "h", joint_names=["a"])
        q.register_hand(s, "g", joint_names=["a"])
        c1 = q.add_calibration(s, "h", {"v": 1}, activate=True)
        c2 = q.add_calibration(s, "h", {"v": 2}, sample_count=40, residual=0.01)
        q.add_calibration(s, "g", {"v": 1}, activate=True)
        assert (c1.version, c2.version) == (1, 2)
        assert q.active_calibration(s, "h").version == 1
        q.activate_calibration(s, "h", 2)
        assert q.active_calibration(s, "h").version == 2
        assert q.active_calibration(s, "g").version == 1
        with pytest.raises(ConflictError):
            q.add_calibration(s, "h", {"v": 3}, version=2)
        with pytest.raises(NotFoundError):
            q.activate_calibration(s, "h", 9)
    # The database itself refuses a second active calibration for a hand.
    with pytest.raises(sa.exc.IntegrityError), session_scope(db_engine) as s:
        s.execute(sa.update(Calibration).values(active=True))
    with session_scope(db_engine) as s:
        assert [
            c.version
            for c in s.scalars(sa.select(Calibration).where(Calibration.active).order_by(Calibration.hand_id))
        ] == [2, 1]


def test_grasps_filters_paging_and_bad_input(db_engine):
    rng = np.random.default_rng(1)
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 2, "knife": 2})
        q.add_grasps(s, synthetic_records(rng, lib, 30, status="pending"), annotator=lib.annotator)
        q.add_grasps(s, synthetic_records(rng, lib, 10, status="accepted", objects=["knife_00"]))
    with session_scope(db_engine) as s:
        page = q.list_grasps(s, hand="shadow", limit=12)
        assert page.total == 40 and len(page.items) == 12 and page.next_offset == 12
        ids = [g.id for g in page.items]
        assert ids == sorted(ids, reverse=True)
        seen = set()
        offset = 0
        while offset is not None:
            p = q.list_grasps(s, hand="shadow", limit=7, offset=offset)
            seen.update(g.id for g in p.items)
            offset = p.next_offset
        assert len(seen) == 40
        assert q.list_grasps(s, category="knife", status="accepted").total == 10
        assert q.list_grasps(s, obj="mug_01").total == 8  # round-robin over 4 objects: i = 1, 5, ..., 29
        assert q.list_grasps(s, annotator_id=lib.annotator.id).total == 30
        assert q.list_grasps(s, status=["accepted", "pending"]).total == 40
        with pytest.raises(UserError, match="unknown status"):
            q.list_grasps(s, status="done")
        with pytest.raises(UserError, match="limit"):
            q.list_grasps(s, limit=0)
        good = next(synthetic_records(rng, lib, 1))
        bad_cases = {
            "joint_values": np.zeros(3),
            "base_quat_wxyz": [1.0, 1.0, 0.0, 0.0],
            "base_pos": [0.0, np.nan, 0.0],
            "human_keypoints": np.zeros((20, 3)),
            "joint_names": ["nope"] * 24,
            "status": "great",
            "object": "no_such_object",
        }
        for key, value in bad_cases.items():
            with pytest.raises(UserError):
                q.add_grasp(s, {**good, key: value})
    with session_scope(db_engine) as s:
        assert s.scalar(sa.select(sa.func.count(Grasp.id))) == 40


def test_grasp_record_round_trip_exact(db_engine):
    from dataclasses import fields, replace

    from server.grasp.record import GraspRecord

    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        n = len(lib.joint_names)
        record = GraspRecord(
            hand="shadow", hand_version=1, object_name="mug_00", calibration_version=3,
            joint_names=lib.joint_names, joint_values=np.linspace(-1.0, 1.0, n) / 3.0,
            actuator_names=lib.actuator_names, actuator_values=np.arange(20) / 7.0,
            base_pos=np.array([0.1, -0.2, 1 / 3]), base_quat_wxyz=np.array([0.5, 0.5, -0.5, 0.5]),
            human_keypoints=np.arange(63.0).reshape(21, 3) / 1000.0, human_angles=np.linspace(0, 1, 20),
            human_angle_names=[f"angle_{i}" for i in range(20)], handedness="right",
            contact_positions=np.array([[0.01, 0.02, 0.03], [0.0, -0.01, 0.02]]),
            contact_normals=np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
            contact_normal_forces=np.array([1.5, 2.5]), contact_tangent_forces=np.array([[0.1, 0.2], [0.0, -0.3]]),
            contact_penetrations=np.array([0.0005, 0.002]), contact_bodies=["rh_ffdistal", "rh_thdistal"],
            contact_fingers=["index", "thumb"], contact_parts=["handle", ""], force_closure=True, epsilon=0.123,
            torque_length=0.05, mu=0.5, rays=6, penetration=0.002, lift_passed=True, lift_translation_m=0.004,
            lift_rotation_deg=2.5, lift_params={"height_m": 0.1}, annotator="ann", status="pending",
            review_note="first", meta={"k": [1]},
        )  # fmt: skip
        grasp_id = q.add_grasp(s, record).id
    with session_scope(db_engine) as s:
        stored = q.grasp_to_record(q.get_grasp(s, grasp_id))
    names = {f.name for f in fields(GraspRecord)}
    back = GraspRecord(**{k: v for k, v in stored.items() if k in names})
    assert back == replace(record, id=grasp_id, object_id=stored["object_id"], updated_at=back.updated_at)
    assert back.created_at == record.created_at
    assert stored["joint_values"].tobytes() == record.joint_values.tobytes()
    assert stored["contact_parts"] == ["handle", ""]


def test_json_cache_never_confuses_values():
    from annotation_db.engine import json_dumps, json_loads

    names = ["rh_FFJ4", "rh_FFJ3"]
    assert json_dumps(names) == json_dumps(list(names)) == '["rh_FFJ4", "rh_FFJ3"]'
    assert json_dumps([1, 1.0, True]) == "[1, 1.0, true]" and json_dumps([1, 1, 1]) == "[1, 1, 1]"
    assert json_dumps([{"a": 1}]) == '[{"a": 1}]'
    first = json_loads('["a", "b"]')
    first.append("mutated")
    assert json_loads('["a", "b"]') == ["a", "b"]  # cached values are copied out
    flat = json_loads('{"mu": 0.5, "rays": 6}')
    flat["mu"] = 9
    assert json_loads('{"mu": 0.5, "rays": 6}') == {"mu": 0.5, "rays": 6}
    assert json_loads(b'{"nested": {"x": [1]}}') == {"nested": {"x": [1]}}


def test_sessions_link_grasps_and_calibration(db_engine):
    rng = np.random.default_rng(2)
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        q.add_calibration(s, "shadow", {"W": "fitted"}, sample_count=12, activate=True)
        session = q.create_session(
            s, lib.annotator, "shadow", "mug_00", mode="recording", meta={"file": "a.json"}
        )
        for rec in synthetic_records(rng, lib, 3, status="pending"):
            q.add_grasp(s, rec, annotator=lib.annotator, session_id=session.id)
        q.add_grasp(s, next(synthetic_records(rng, lib, 1)))
        sid, cal_id = session.id, q.active_calibration(s, "shadow").id
    with session_scope(db_engine) as s:
        row = q.end_session(s, sid)
        assert row.calibration_id == cal_id and row.ended_at is not None and row.mode == "recording"
        page = q.list_grasps(s, session_id=sid)
        assert page.total == 3 and all(g.session_id == sid for g in page.items)
        assert all(q.grasp_to_record(g)["annotator"] == "ann" for g in page.items)
        with pytest.raises(NotFoundError):
            q.end_session(s, 999)
        with pytest.raises(NotFoundError):
            q.create_session(s, lib.annotator, "shadow", "no_object")


def test_listings_and_file_verification(db_engine, tmp_path):
    store = FileStore(tmp_path / "files")
    with session_scope(db_engine) as s:
        q.register_hand(
            s, "h", joint_names=["a"], files={"h.xml": b"<mujoco/>"}, model_path="h.xml", store=store
        )
        q.register_object(s, "cup", "mug", mesh=b"v 0 0 0\n", mesh_name="cup.obj", store=store)
        q.register_object(s, "blade", "knife")
        q.add_calibration(s, "h", {}, activate=True)
        q.add_calibration(s, "h", {})
        q.create_user(s, "zed", "reviewer")
        q.create_user(s, "amy", "annotator")
    with session_scope(db_engine) as s:
        assert [o.name for o in q.list_objects(s)] == ["blade", "cup"]
        assert [(o.name, o.category.name) for o in q.list_objects(s, category="mug")] == [("cup", "mug")]
        assert [c.name for c in q.list_categories(s)] == ["knife", "mug"]
        assert [(c.version, c.active) for c in q.list_calibrations(s, "h")] == [(1, True), (2, False)]
        assert [u.name for u in q.list_users(s)] == ["amy", "zed"]
        assert [h.name for h in q.list_hands(s)] == ["h"]
        assert q.verify_files(s, store) == []
        mesh_sha = q.get_object(s, "cup").mesh_sha256
        store.path_for(mesh_sha).write_bytes(b"corrupted")
        assert q.verify_files(s, store) == [mesh_sha]


def test_package_knows_nothing_of_mujoco_fastapi_or_grasp():
    """The database layer imports the grasp schema it stores (``server.grasp.record``, issue 26: one schema per
    concept) and nothing else of ``server.grasp``: none of the quality math, no scipy."""
    import subprocess
    import sys

    code = (
        "import sys, pkgutil, importlib, annotation_db\n"
        "for m in pkgutil.walk_packages(annotation_db.__path__, 'annotation_db.'):\n"
        "    if '.migrations' not in m.name: importlib.import_module(m.name)\n"
        "[getattr(annotation_db, n) for n in annotation_db.__all__]\n"
        "schema = ('server.grasp', 'server.grasp.errors', 'server.grasp.record')\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] in ('mujoco', 'fastapi', 'viser', 'scipy')"
        " or (n.startswith('server.grasp') and n not in schema))\n"
        "print(bad)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]", out.stdout
