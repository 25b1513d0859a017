"""annotation_db bulk paths: ``add_grasps`` (COPY on PostgreSQL, executemany on SQLite) stores what ``add_grasp``
stores and keeps its transaction semantics; the export's batch decoding reads every array exactly.

Runs on a real SQLite file and on a throwaway PostgreSQL server (``tests/pg.py``).
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
import sqlalchemy as sa

from annotation_db import queries as q
from annotation_db.arrays import ArrayEncodingError, decode_array, encode_array
from annotation_db.engine import read_connection, session_scope
from annotation_db.export.source import ExportQuery, _decode_column, plan_export, stream_rows
from annotation_db.models import Grasp
from annotation_db.synthetic import seed_library, synthetic_records
from server.errors import UserError

pytest_plugins = ("pg",)  # db_url, db_engine: fresh databases on SQLite and PostgreSQL

CREATED = dt.datetime(2026, 3, 4, 5, 6, 7, 123456, tzinfo=dt.UTC)


def _records(lib, count: int, seed: int = 3) -> list[dict]:
    records = list(synthetic_records(np.random.default_rng(seed), lib, count, status="accepted"))
    for i, rec in enumerate(records):
        rec["created_at"] = CREATED + dt.timedelta(seconds=i)
        rec["annotator"] = "ann"
        rec["reviewer"] = "rev" if i % 2 else None
        rec["meta"] = {"i": i, "nested": {"list": [i, None, "x"]}, "empty": {}}
        rec["source_ref"] = f"rec-{i}" if i % 4 == 0 else None
        if i == 1:
            rec["lift_params"] = None  # stored as {} by both paths
    return records


def _stored(engine, source: str) -> list[dict]:
    """Every stored column but the ones each insert sets itself (id, updated_at), as the database returns it."""
    cols = [c for c in Grasp.__table__.columns if c.name not in ("id", "updated_at")]
    with session_scope(engine, readonly=True) as s:
        rows = s.execute(sa.select(*cols).where(Grasp.source == source).order_by(Grasp.id)).mappings().all()
    return [dict(r) for r in rows]


def test_add_grasps_stores_exactly_what_add_grasp_stores(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 3, "knife": 2})
    records = _records(lib, 23)
    with session_scope(db_engine) as s:
        for rec in records:
            q.add_grasp(s, {**rec, "source": "single"})
    with session_scope(db_engine) as s:
        assert q.add_grasps(s, ({**rec, "source": "bulk"} for rec in records), batch=5) == len(records)
    single, bulk = _stored(db_engine, "single"), _stored(db_engine, "bulk")
    assert len(single) == len(bulk) == len(records)
    for a, b in zip(single, bulk):
        assert {k: v for k, v in a.items() if k != "source"} == {k: v for k, v in b.items() if k != "source"}
    first = bulk[0]
    assert first["created_at"].replace(tzinfo=dt.UTC) == CREATED
    assert decode_array(first["joint_values"]).tobytes() == records[0]["joint_values"].tobytes()
    assert first["meta"] == {"i": 0, "nested": {"list": [0, None, "x"]}, "empty": {}}
    assert bulk[1]["lift_params"] == {} and bulk[0]["human_keypoints"] is None  # i % 3 == 0: no human hand
    with read_connection(db_engine) as conn:  # the export reads the bulk rows back bit for bit
        plan = plan_export(conn, ExportQuery(hand="shadow", statuses=("accepted",)))
        rows = {r.grasp_id: r for batch in stream_rows(conn, plan, batch=7) for r in batch}
    with session_scope(db_engine, readonly=True) as s:
        ids = s.scalars(sa.select(Grasp.id).where(Grasp.source == "bulk").order_by(Grasp.id)).all()
    for grasp_id, rec in zip(ids, records):
        row = rows[grasp_id]
        assert row.contacts.tobytes() == rec["contacts"].tobytes() and row.contacts.shape == rec["contacts"].shape
        assert row.base_quat_wxyz.tobytes() == rec["base_quat_wxyz"].tobytes()
        assert row.contact_bodies == rec["contact_bodies"] and row.meta == rec["meta"]
        assert row.reviewer == rec["reviewer"] and row.created_at == _records_iso(rec["created_at"])


def _records_iso(value: dt.datetime) -> str:
    return value.astimezone(dt.UTC).replace(tzinfo=None).isoformat(timespec="microseconds") + "Z"


def _count(engine) -> int:
    with session_scope(engine, readonly=True) as s:
        return s.scalar(sa.select(sa.func.count(Grasp.id)))


def test_add_grasps_constraint_violation_is_an_integrity_error_and_writes_nothing(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 2})
    records = _records(lib, 12)
    records[9]["source_ref"] = records[0]["source_ref"]  # same (source, source_ref) twice: a unique index
    with pytest.raises(sa.exc.IntegrityError, match="uq_grasps_source_ref|UNIQUE"), session_scope(db_engine) as s:
        q.add_grasps(s, records, batch=4)
    assert _count(db_engine) == 0
    bad_session = _records(lib, 3)
    bad_session[2]["session_id"] = 999_999  # a FOREIGN KEY to annotation_sessions, enforced by the database
    with pytest.raises(sa.exc.IntegrityError, match="fk_grasps_session_id|FOREIGN KEY"), session_scope(db_engine) as s:
        q.add_grasps(s, bad_session)
    assert _count(db_engine) == 0
    bad_scale = _records(lib, 3)  # CHECK (object_scale > 0) is the database's too, but GraspRecord refuses it first
    bad_scale[2]["object_scale"] = -1.0
    with pytest.raises(q.GraspRecordError, match="object_scale"), session_scope(db_engine) as s:
        q.add_grasps(s, bad_scale)
    assert _count(db_engine) == 0


def test_add_grasps_bad_record_after_full_batches_rolls_the_whole_call_back(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 2})
    records = _records(lib, 11)
    records[10]["joint_values"] = np.zeros(3)
    with pytest.raises(UserError, match="joint_values"), session_scope(db_engine) as s:
        q.add_grasps(s, records, batch=4)  # two batches were written before the bad record
    assert _count(db_engine) == 0
    with session_scope(db_engine) as s:  # the same session can go on after a caught validation error
        q.add_grasps(s, records[:4], batch=4)
        with pytest.raises(UserError, match="joint_values"):
            q.add_grasps(s, records[10:])
        q.add_grasps(s, records[4:6])
    assert _count(db_engine) == 6


def test_decode_column_matches_decode_array_on_mixed_blobs():
    blobs = [
        encode_array(np.arange(4.0)),
        encode_array(np.arange(8.0), dtype="<f4"),  # same length as a float64 (4,), another header
        None,
        encode_array(np.full(4, np.pi)),
        encode_array(np.zeros((0, 10))),
        encode_array(np.arange(20.0).reshape(2, 10)),
        encode_array(np.arange(20.0).reshape(2, 10) + 1),
        encode_array(np.arange(20.0)),  # (20,) vs (2, 10): different header length
    ]
    got = _decode_column(blobs)
    for blob, value in zip(blobs, got):
        if blob is None:
            assert value is None
            continue
        want = decode_array(blob)
        assert value.dtype == want.dtype and value.shape == want.shape and value.tobytes() == want.tobytes()
        assert not value.flags.writeable
    assert _decode_column([]) == []
    corrupt = encode_array(np.arange(3.0))
    with pytest.raises(ArrayEncodingError, match="corrupt"):
        _decode_column([b"XXXX" + corrupt[4:], corrupt])
