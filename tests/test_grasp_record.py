"""The grasp record: every field, exact JSON round trip, builders from quality / contacts / lift, bad records."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from types import SimpleNamespace

import numpy as np
import pytest

from server.errors import UserError
from server.grasp import CONTACT_COLUMNS, GraspRecord, GraspRecordError, evaluate

HUMAN_NAMES = [
    f"{f}_{j}" for f in ("thumb", "index", "middle", "ring", "little") for j in ("a", "b", "c", "d")
]


def full_record(rng: np.random.Generator) -> GraspRecord:
    k = 4
    q = rng.normal(size=4)
    return GraspRecord(
        hand="inspire",
        hand_version=3,
        calibration_version=2,
        object_name="mug_small",
        object_id=17,
        object_scale=0.9,
        base_pos=rng.normal(size=3),
        base_quat_wxyz=q / np.linalg.norm(q),
        joint_names=[f"j{i}" for i in range(12)],
        joint_values=rng.normal(size=12),
        actuator_names=[f"a{i}" for i in range(6)],
        actuator_values=rng.normal(size=6),
        handedness="right",
        human_keypoints=rng.normal(size=(21, 3)) * 0.05,
        human_angles=rng.normal(size=20),
        human_angle_names=HUMAN_NAMES,
        contact_positions=rng.normal(size=(k, 3)),
        contact_normals=rng.normal(size=(k, 3)),
        contact_normal_forces=rng.uniform(0, 5, size=k),
        contact_tangent_forces=rng.normal(size=(k, 2)),
        contact_penetrations=rng.uniform(0, 1e-3, size=k),
        contact_bodies=["thumb_distal", "index_distal", "middle_distal", "palm"],
        contact_fingers=["thumb", "index", "middle", "palm"],
        contact_parts=["handle", "trigger", "", "handle"],
        force_closure=True,
        epsilon=0.1234567890123,
        torque_length=0.05,
        mu=0.5,
        rays=6,
        penetration=0.00093,
        lift_passed=True,
        lift_translation_m=0.012,
        lift_rotation_deg=3.5,
        lift_params={"height_m": 0.1, "max_rotation_deg": 15.0},
        annotator="alice",
        reviewer="bob",
        status="accepted",
        review_note="good power grasp",
        source="replay",
        meta={"frame": 120},
        id=5,
        version=2,
        reviewed_at=dt.datetime(2026, 12, 14, 3, 0, 0, 123456, tzinfo=dt.UTC),
    )


def test_every_field_round_trips_exactly_through_json():
    rng = np.random.default_rng(0)
    rec = full_record(rng)
    # values that lose bits in a naive float formatter
    rec.joint_values[0] = 0.1 + 0.2
    rec.joint_values[1] = -0.0
    rec.joint_values[2] = 5e-324
    rec.joint_values[3] = 1.7976931348623157e308
    text = json.dumps(rec.to_dict(), allow_nan=False)
    back = GraspRecord.from_dict(json.loads(text))
    assert back == rec
    for f in dataclasses.fields(GraspRecord):
        a, b = getattr(rec, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert b.dtype == np.float64 and b.shape == a.shape
            assert a.tobytes() == b.tobytes(), f.name  # bit for bit, -0.0 included
        else:
            assert a == b, f.name
    assert back.reviewed_at.tzinfo is not None and back.created_at == rec.created_at


def test_minimal_record_has_empty_contacts_and_round_trips():
    rec = GraspRecord(
        hand="shadow", hand_version=1, object_name="bottle", joint_names=["a"], joint_values=[0.3]
    )
    assert rec.contact_positions.shape == (0, 3) and rec.contact_tangent_forces.shape == (0, 2)
    assert rec.human_keypoints is None and rec.force_closure is None and rec.status == "pending"
    back = GraspRecord.from_dict(json.loads(json.dumps(rec.to_dict())))
    assert back == rec and back.contact_positions.shape == (0, 3)
    assert back.contacts_matrix().shape == (0, len(CONTACT_COLUMNS))


def test_the_dict_has_every_design_field():
    d = full_record(np.random.default_rng(1)).to_dict()
    needed = {
        "hand", "hand_version", "calibration_version", "object_name", "object_id", "object_scale", "base_pos",
        "base_quat_wxyz", "joint_names", "joint_values", "actuator_names", "actuator_values", "human_keypoints",
        "human_angles", "human_angle_names", "contact_positions", "contact_normals", "contact_normal_forces",
        "contact_tangent_forces", "contact_bodies", "contact_fingers", "contact_parts", "force_closure", "epsilon", "torque_length",
        "mu", "rays", "penetration", "lift_passed", "lift_translation_m", "lift_rotation_deg", "lift_params",
        "annotator", "reviewer", "status", "created_at", "updated_at", "reviewed_at",
    }  # fmt: skip
    assert needed <= set(d)
    assert d["schema"] == 1
    json.dumps(d, allow_nan=False)  # JSON-safe


def test_builders_from_quality_contacts_and_lift():
    d = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)
    contacts = [
        SimpleNamespace(pos=0.04 * v, normal=-v, normal_force=1.5 + i, tangent_force=np.array([0.1, -0.2]),
                        hand_body=f"link{i}", finger=f, penetration=1e-4 * i, part=p)
        for i, (v, f, p) in enumerate(zip(d, ["thumb", "index", "middle", "ring"], ["cap", None, "", "cap"],
                                          strict=True))
    ]  # fmt: skip
    quality = evaluate(np.array([c.pos for c in contacts]), -d, np.zeros(3), 0.04)
    lift = SimpleNamespace(passed=False, translation_m=0.07, rotation_deg=20.0,
                           params=SimpleNamespace(to_dict=lambda: {"height_m": 0.1}))  # fmt: skip
    rec = GraspRecord(hand="h", hand_version=1, object_name="o", joint_names=[], joint_values=[])
    rec = rec.with_contacts(contacts).with_quality(quality).with_lift(lift)
    assert rec.n_contacts == 4 and rec.contact_fingers == ["thumb", "index", "middle", "ring"]
    assert rec.contact_parts == ["cap", "", "", "cap"]  # None (on no part) is stored as ""
    assert rec.penetration == pytest.approx(3e-4)
    assert rec.force_closure is True and rec.epsilon == quality.epsilon and rec.torque_length == 0.04
    assert rec.lift_passed is False and rec.lift_params == {"height_m": 0.1}
    m = rec.contacts_matrix()
    assert m.shape == (4, 10)
    assert np.allclose(m[:, 6], [1.5, 2.5, 3.5, 4.5]) and np.allclose(m[2, 7:9], [0.1, -0.2])


def test_a_record_without_part_labels_reads_as_on_no_part():
    """Records written before contacts named their functional part (or imported) have no ``contact_parts``: each
    contact reads as on no part, so the list always has one name per contact."""
    d = full_record(np.random.default_rng(2)).to_dict()
    del d["contact_parts"]
    rec = GraspRecord.from_dict(d)
    assert rec.contact_parts == [""] * rec.n_contacts == [""] * 4
    assert GraspRecord.from_dict(rec.to_dict()) == rec


def test_naive_timestamps_are_taken_as_utc():
    rec = GraspRecord(hand="h", hand_version=1, object_name="o", joint_names=[], joint_values=[],
                      created_at=dt.datetime(2026, 1, 2, 3, 4, 5))  # fmt: skip
    assert rec.created_at.tzinfo is dt.UTC


BASE = {
    "hand": "h",
    "hand_version": 1,
    "object_name": "o",
    "joint_names": ["a", "b"],
    "joint_values": [0.0, 1.0],
}


@pytest.mark.parametrize(
    "change, code",
    [
        ({"joint_values": [0.0]}, "shape"),
        ({"joint_values": [0.0, float("nan")]}, "nan"),
        ({"joint_names": ["a", "a"]}, "shape"),
        ({"joint_names": "ab"}, "type"),
        ({"base_pos": [0.0, 0.0]}, "shape"),
        ({"base_quat_wxyz": [1.0, 1.0, 0.0, 0.0]}, "quaternion"),
        ({"human_keypoints": np.zeros((20, 3))}, "shape"),
        ({"human_angles": np.zeros(20)}, "shape"),  # no names
        ({"contact_positions": np.zeros((2, 3))}, "shape"),  # normals etc. missing
        ({"contact_parts": ["handle"]}, "shape"),  # a part for a contact that is not there
        ({"contact_parts": [None]}, "type"),
        ({"status": "approved"}, "status"),
        ({"hand": ""}, "missing"),
        ({"hand_version": "1"}, "type"),
        ({"object_scale": 0.0}, "type"),
        ({"epsilon": -0.1}, "type"),
        ({"force_closure": "yes"}, "type"),
        ({"handedness": "both"}, "type"),
        ({"meta": {"x": float("nan")}}, "type"),
        ({"created_at": "yesterday"}, "timestamp"),
    ],
)
def test_bad_records_raise_a_user_error(change, code):
    data = dict(BASE)
    data.update(change)
    with pytest.raises(GraspRecordError) as info:
        if "created_at" in change:
            GraspRecord.from_dict(data)
        else:
            GraspRecord(**data)
    assert isinstance(info.value, UserError) and info.value.code == code


def test_from_dict_rejects_unknown_and_missing_fields_and_other_schemas():
    with pytest.raises(GraspRecordError, match="unknown") as info:
        GraspRecord.from_dict({**BASE, "jiont_values": [1.0]})
    assert info.value.code == "unknown_field"
    with pytest.raises(GraspRecordError, match="missing"):
        GraspRecord.from_dict({"hand": "h"})
    with pytest.raises(GraspRecordError, match="schema"):
        GraspRecord.from_dict({**BASE, "schema": 99})
    with pytest.raises(GraspRecordError):
        GraspRecord.from_dict([1, 2])


def test_a_record_survives_the_database_round_trip(tmp_path):
    """GraspRecord -> annotation_db (SQLite) -> grasp_to_record -> GraspRecord: every captured field is kept."""
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade

    engine = make_engine(f"sqlite:///{tmp_path / 'grasps.sqlite3'}")
    upgrade(engine)
    rec = full_record(np.random.default_rng(2))
    with session_scope(engine) as s:
        queries.register_hand(s, rec.hand, joint_names=rec.joint_names, actuator_names=rec.actuator_names,
                              version=rec.hand_version)  # fmt: skip
        queries.register_object(s, rec.object_name, "mug", scale=rec.object_scale)
        queries.create_user(s, "alice", "annotator")
        queries.create_user(s, "bob", "reviewer")
        grasp_id = queries.add_grasp(s, rec).id
    with session_scope(engine, readonly=True) as s:
        back = GraspRecord.from_dict(queries.grasp_to_record(queries.get_grasp(s, grasp_id)), strict=False)
    assigned_by_the_database = {"id", "object_id", "version", "updated_at", "reviewed_at"}
    a, b = rec.to_dict(), back.to_dict()
    assert {k for k in a if a[k] != b[k]} <= assigned_by_the_database
    assert back.contact_positions.tobytes() == rec.contact_positions.tobytes()
    assert back.epsilon == rec.epsilon and back.annotator == "alice" and back.reviewer == "bob"
    with pytest.raises(GraspRecordError):
        GraspRecord.from_dict({**a, "contacts": []})  # strict by default: unknown keys are an error
