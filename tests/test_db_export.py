"""Training-set exports on SQLite and PostgreSQL: round trip for every format, reproducible bytes, splits,
manifest, background jobs and the ``ufg export`` command."""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from annotation_db import queries as q
from annotation_db.engine import read_connection, session_scope
from annotation_db.export import ExportQuery, export_dataset, read_manifest, verify_export
from annotation_db.export.jobs import create_export_job, get_export_job, run_export_job, start_export_job
from annotation_db.export.source import plan_export, stream_rows
from annotation_db.export.unifucgrasp import INSPIRE_JOINTS, MAX_TIP_RESIDUAL_MM, SHADOW_JOINTS
from annotation_db.splits import ObjectRef, n_train_objects, split_objects
from annotation_db.synthetic import Library, seed_library, synthetic_records
from server.errors import NotFoundError, UserError

pytest_plugins = ("pg",)

FORMATS = ("parquet", "npz", "jsonl", "unifucgrasp")
CATEGORIES = {"mug": 7, "bottle": 5, "knife": 3}


def _seed(engine, hand="shadow", joint_names=None, count=120):
    rng = np.random.default_rng(7)
    with session_scope(engine) as s:
        kwargs = {"joint_names": joint_names} if joint_names else {}
        lib = seed_library(s, hand=hand, categories=CATEGORIES, **kwargs)
        q.add_grasps(s, synthetic_records(rng, lib, count, status="accepted"), annotator=lib.annotator)
        q.add_grasps(s, synthetic_records(rng, lib, 15, status="pending"), annotator=lib.annotator)
        q.add_grasps(s, synthetic_records(rng, lib, 10, status="rejected"), annotator=lib.annotator)
        # Review a few accepted ones so reviewer names and times are exported too.
        for grasp in q.list_grasps(s, status="accepted", limit=5).items:
            q.review_grasp(s, grasp.id, lib.reviewer, "accept", grasp.version, note="ok")
    return lib


def _stored(engine, status=("accepted",)) -> dict[int, dict]:
    with session_scope(engine, readonly=True) as s:
        out = {}
        offset = 0
        while offset is not None:
            page = q.list_grasps(s, status=list(status), limit=1000, offset=offset)
            out.update({g.id: q.grasp_to_record(g) for g in page.items})
            offset = page.next_offset
        return out


def _sha_tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ------------------------------------------------------------------------------------------------ readers


def read_parquet(out: Path) -> list[dict]:
    rows = []
    for name in ("shadow_train.parquet", "shadow_test.parquet"):
        table = pq.read_table(out / name)
        meta = table.schema.metadata
        assert json.loads(meta[b"ufg.joint_names"]) == read_manifest(out)["hands"]["shadow"]["joint_names"]
        units = {c["name"]: c["unit"] for c in json.loads(meta[b"ufg.schema"])}
        assert units["base_pos"] == "m" and units["joint_values"] == "rad"
        rows += table.to_pylist()
    return rows


def read_npz(out: Path) -> list[dict]:
    rows = []
    for name in ("shadow_train.npz", "shadow_test.npz"):
        with np.load(out / name, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        for i in range(len(d["grasp_id"])):
            lo, hi = d["contact_offsets"][i], d["contact_offsets"][i + 1]
            tri = {-1: None, 0: False, 1: True}
            rows.append(
                {
                    "grasp_id": int(d["grasp_id"][i]),
                    "object": str(d["objects"][d["object_index"][i]]),
                    "category": str(d["categories"][d["category_index"][i]]),
                    "split": name.split("_")[1].split(".")[0],
                    "base_pos": d["base_pos"][i],
                    "base_quat_wxyz": d["base_quat_wxyz"][i],
                    "joint_values": d["joint_values"][i],
                    "actuator_values": d["actuator_values"][i],
                    "human_keypoints": d["human_keypoints"][i] if d["has_human"][i] else None,
                    "human_angles": d["human_angles"][i] if d["has_human"][i] else None,
                    "contacts": d["contacts"][lo:hi],
                    "contact_bodies": [
                        str(d["contact_body_names"][j]) for j in d["contact_body_index"][lo:hi]
                    ],
                    "contact_fingers": [
                        str(d["contact_finger_names"][j]) for j in d["contact_finger_index"][lo:hi]
                    ],
                    "contact_parts": [
                        str(d["contact_part_names"][j]) for j in d["contact_part_index"][lo:hi]
                    ],
                    "force_closure": tri[int(d["force_closure"][i])],
                    "lift_passed": tri[int(d["lift_passed"][i])],
                    "epsilon": float(d["epsilon"][i]),
                    "torque_length": float(d["torque_length"][i]),
                    "status": str(d["status"][i]),
                    "joint_names": [str(x) for x in d["joint_names"]],
                }
            )
    return rows


def read_jsonl(out: Path) -> list[dict]:
    rows = []
    for name in ("shadow_train.jsonl", "shadow_test.jsonl"):
        with open(out / name, encoding="utf-8") as fh:
            rows += [json.loads(line) for line in fh]
    return rows


def load_unifucgrasp(root: Path) -> list[dict]:
    """A loader written to the UniFucGrasp layout description (data_utils/HandDataset.py of their release):
    walk for .npy, data[0] = header dict, data[1]["rtj"] = N x rtj_length rows, mesh <obj_class>/<obj_name>.obj;
    shadowhand_motor rows are [quat wxyz, position mm, 22 joints]; inspire/hnu_hand rows [position m, quat, joints]."""
    items = []
    for subdir, _, files in sorted(os.walk(root)):
        for file in sorted(files):
            if not file.endswith(".npy"):
                continue
            data = np.load(os.path.join(subdir, file), allow_pickle=True)
            header, body = data[0], data[1]
            length = header["rtj_length"]
            mesh = os.path.join(header["obj_class"], header["obj_name"] + ".obj")
            for row in body["rtj"]:
                grasp = row[:length]
                if header["hand_name"] == "shadowhand_motor":
                    quat, pos, joints = grasp[:4], grasp[4:7] * 0.001, grasp[7:]
                else:
                    pos, quat, joints = grasp[:3], grasp[3:7], grasp[7:]
                items.append(
                    {
                        "hand_name": header["hand_name"],
                        "mesh": mesh,
                        "split_dir": Path(subdir).parts[-3],
                        "object": header["obj_name"],
                        "pos": pos,
                        "quat": quat,
                        "joints": joints,
                        "row_length": len(row),
                        "padding": row[length:],
                    }
                )
    return items


def their_root_pose(hand: str, pos, quat) -> tuple[np.ndarray, np.ndarray]:
    """The pose a UniFucGrasp row holds for a grasp stored in our palm frame: their URDF root link in the object
    frame (for Shadow GraspIt's base, whose rotation is the root's times V^T), via our model's palm -> root."""
    from scipy.spatial.transform import Rotation

    from server.robots.unifucgrasp import SHADOW_VIEW, bridge_for

    T = bridge_for(hand).root_in_palm
    R_s = Rotation.from_quat(np.roll(quat, -1)).as_matrix()
    R_root, t_root = R_s @ T[:3, :3], R_s @ T[:3, 3] + np.asarray(pos)
    if hand == "shadow":
        R_root = R_root @ SHADOW_VIEW.T
    return t_root, np.roll(Rotation.from_matrix(R_root).as_quat(), 1)


def _eq(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _check_rows(rows: list[dict], stored: dict[int, dict], manifest: dict, joint_order: list[str]) -> None:
    assert sorted(r["grasp_id"] for r in rows) == sorted(stored)
    sides = {name: side for side, names in manifest["splits"].items() for name in names}
    for r in rows:
        s = stored[r["grasp_id"]]
        order = [s["joint_names"].index(n) for n in joint_order]
        assert r["object"] == s["object_name"] and r["split"] == sides[r["object"]]
        assert _eq(r["base_pos"], s["base_pos"]) and _eq(r["base_quat_wxyz"], s["base_quat_wxyz"])
        assert _eq(r["joint_values"], s["joint_values"][order])
        assert _eq(r["actuator_values"], s["actuator_values"])
        assert _eq(r["human_keypoints"], s["human_keypoints"]) and _eq(r["human_angles"], s["human_angles"])
        assert _eq(np.asarray(r["contacts"], dtype=float).reshape(-1, 10), s["contacts"])
        assert r["contact_bodies"] == s["contact_bodies"] and r["contact_fingers"] == s["contact_fingers"]
        assert r["contact_parts"] == s["contact_parts"] and len(r["contact_parts"]) == len(s["contacts"])
        assert r["force_closure"] == s["force_closure"] and r["lift_passed"] == s["lift_passed"]
        assert r["epsilon"] == s["epsilon"] and r["torque_length"] == s["torque_length"]
        assert r["status"] == "accepted"
        if "annotator" in r:
            assert r["annotator"] == s["annotator"] and r["reviewer"] == s["reviewer"]
            assert r["mu"] == s["mu"] and r["rays"] == s["rays"] and r["penetration"] == s["penetration"]
            assert r["lift_params"] in (
                s["lift_params"],
                json.dumps(s["lift_params"], sort_keys=True, separators=(",", ":")),
            )
            assert (
                r["created_at"]
                == s["created_at"].replace(tzinfo=None).isoformat(timespec="microseconds") + "Z"
            )


# ------------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_every_format(db_engine, tmp_path, fmt):
    _seed(db_engine)
    stored = _stored(db_engine)
    out = tmp_path / fmt
    result = export_dataset(db_engine, out, ExportQuery(hand="shadow", fmt=fmt), batch=32)
    manifest = read_manifest(out)
    assert result.rows == len(stored) == 120
    assert manifest["counts"]["grasps"]["train"] + manifest["counts"]["grasps"]["test"] == 120
    assert verify_export(out) == []
    hand_joints = manifest["hands"]["shadow"]["joint_names"]
    if fmt == "parquet":
        _check_rows(read_parquet(out), stored, manifest, hand_joints)
    elif fmt == "npz":
        rows = read_npz(out)
        assert rows[0]["joint_names"] == hand_joints
        _check_rows(rows, stored, manifest, hand_joints)
    elif fmt == "jsonl":
        _check_rows(read_jsonl(out), stored, manifest, hand_joints)
    else:
        items = load_unifucgrasp(out)
        assert len(items) == 120 and {i["hand_name"] for i in items} == {"shadowhand_motor"}
        sides = {name: side for side, names in manifest["splits"].items() for name in names}
        by_object: dict[str, list[dict]] = {}
        for gid in sorted(stored):
            by_object.setdefault(stored[gid]["object_name"], []).append(stored[gid])
        loaded: dict[str, list[dict]] = {}
        for item in items:
            loaded.setdefault(item["object"], []).append(item)
            cat = item["mesh"].split(os.sep)[0]
            assert (
                item["mesh"] == os.path.join(cat, item["object"] + ".obj")
                and item["split_dir"] == sides[item["object"]]
            )
        assert loaded.keys() == by_object.keys()
        for name, grasps in by_object.items():
            assert len(loaded[name]) == len(grasps)
            for item, s in zip(loaded[name], grasps):
                order = [s["joint_names"].index(j) for j in SHADOW_JOINTS]
                assert _eq(item["joints"], s["joint_values"][order])  # Shadow joints: by name, exact
                pos, quat = their_root_pose("shadow", s["base_pos"], s["base_quat_wxyz"])
                np.testing.assert_allclose(item["pos"], pos, rtol=0, atol=1e-12)
                assert abs(abs(float(np.dot(item["quat"], quat))) - 1.0) < 1e-12
        extra = manifest["unifucgrasp"]
        assert extra["rtj_length"] == 29 and extra["dropped_joints"] == ["rh_WRJ2", "rh_WRJ1"]
        assert extra["grasps_with_nonzero_dropped_joints"] == 120
        assert sorted(extra["mesh_paths"]) == sorted(
            {f"{s['object_name'].split('_')[0]}/{s['object_name']}.obj" for s in stored.values()}
        )


def test_reproducible_bytes(db_engine, tmp_path):
    _seed(db_engine, count=60)
    for fmt in FORMATS:
        a = export_dataset(db_engine, tmp_path / f"{fmt}_a", ExportQuery(hand="shadow", fmt=fmt, seed=3))
        b = export_dataset(
            db_engine, tmp_path / f"{fmt}_b", ExportQuery(hand="shadow", fmt=fmt, seed=3), batch=7
        )
        tree_a, tree_b = _sha_tree(a.out_dir), _sha_tree(b.out_dir)
        assert tree_a == tree_b, fmt
        assert "manifest.json" in tree_a and len(tree_a) >= 2
        manifest = (a.out_dir / "manifest.json").read_text()
        assert not re.search(r"\d{4}-\d\d-\d\dT\d\d:", manifest)  # no export timestamp
    c = export_dataset(db_engine, tmp_path / "other_seed", ExportQuery(hand="shadow", fmt="jsonl", seed=4))
    assert read_manifest(c.out_dir)["query"]["seed"] == 4


def test_split_properties_and_manifest(db_engine, tmp_path):
    _seed(db_engine)
    out = export_dataset(
        db_engine, tmp_path / "e", ExportQuery(hand="shadow", fmt="jsonl", ratio=0.85, seed=11)
    ).out_dir
    manifest = read_manifest(out)
    train, test = set(manifest["splits"]["train"]), set(manifest["splits"]["test"])
    assert not train & test and len(train | test) == sum(CATEGORIES.values())
    for cat, n in CATEGORIES.items():
        counts = manifest["counts"]["per_category"][cat]
        assert counts["train"]["objects"] + counts["test"]["objects"] == n
        assert abs(counts["train"]["objects"] - 0.85 * n) <= 1 and counts["test"]["objects"] >= 1
    rows = read_jsonl(out)
    train_objects = {r["object"] for r in rows if r["split"] == "train"}
    test_objects = {r["object"] for r in rows if r["split"] == "test"}
    assert not train_objects & test_objects and test_objects <= test
    assert manifest["query"] == {
        "hand": "shadow",
        "format": "jsonl",
        "category": None,
        "part": None,
        "lift_passed": None,
        "statuses": ["accepted"],
        "train_ratio": 0.85,
        "seed": 11,
    }
    assert manifest["code_version"].startswith("ufg-studio ")
    schema = {c["name"]: c for c in manifest["schema"]}
    assert schema["base_pos"]["unit"] == "m" and schema["joint_values"]["unit"] == "rad"
    assert schema["contacts"]["shape"] == "(k, 10)"
    assert {f["path"] for f in manifest["files"]} == {"shadow_train.jsonl", "shadow_test.jsonl"}
    assert sum(f["rows"] for f in manifest["files"]) == 120
    (out / "shadow_test.jsonl").write_text("tampered\n")
    assert verify_export(out) == ["shadow_test.jsonl"]


def test_split_function_properties():
    rng = np.random.default_rng(0)
    for trial in range(50):
        objects = [
            ObjectRef(f"c{c}_o{i}", f"c{c}") for c in range(4) for i in range(int(rng.integers(1, 30)))
        ]
        ratio = float(rng.uniform(0.5, 0.95))
        sides = split_objects(objects, ratio=ratio, seed=trial)
        assert sides == split_objects(list(reversed(objects)), ratio=ratio, seed=trial)  # order-independent
        for c in range(4):
            members = [o.name for o in objects if o.category == f"c{c}"]
            n_train = sum(sides[m] == "train" for m in members)
            assert n_train == n_train_objects(len(members), ratio)
            assert abs(n_train - ratio * len(members)) <= 1
            if len(members) >= 2:
                assert 1 <= n_train <= len(members) - 1
    objects = [ObjectRef(f"o{i}", "c") for i in range(20)]
    assert split_objects(objects, seed=1) != split_objects(objects, seed=2)
    pinned = [ObjectRef("fixed", "c", pinned="test"), *objects]
    assert split_objects(pinned, seed=1)["fixed"] == "test"
    with pytest.raises(UserError):
        split_objects(objects, ratio=1.5)


def test_filters_and_bad_requests(db_engine, tmp_path):
    _seed(db_engine)
    stored = _stored(db_engine, status=("accepted", "pending"))
    mugs = export_dataset(
        db_engine,
        tmp_path / "mug",
        ExportQuery(hand="shadow", fmt="jsonl", category="mug", statuses=("accepted", "pending")),
    )
    rows = read_jsonl(mugs.out_dir)
    assert {r["category"] for r in rows} == {"mug"}
    assert len(rows) == sum(1 for s in stored.values() if s["object_name"].startswith("mug_"))
    assert {r["status"] for r in rows} == {"accepted", "pending"}
    with pytest.raises(NotFoundError):
        export_dataset(db_engine, tmp_path / "x", ExportQuery(hand="nope", fmt="npz"))
    with pytest.raises(NotFoundError):
        export_dataset(db_engine, tmp_path / "x", ExportQuery(hand="shadow", fmt="npz", category="spoon"))
    with pytest.raises(UserError, match="format"):
        ExportQuery(hand="shadow", fmt="csv")
    with pytest.raises(UserError, match="status"):
        ExportQuery(hand="shadow", statuses=("great",))
    with pytest.raises(UserError, match="not empty"):
        export_dataset(db_engine, mugs.out_dir, ExportQuery(hand="shadow", fmt="npz"))
    other = tmp_path / "not_an_export"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(UserError, match="no earlier export"):
        export_dataset(db_engine, other, ExportQuery(hand="shadow", fmt="npz"), overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"
    again = export_dataset(db_engine, mugs.out_dir, ExportQuery(hand="shadow", fmt="npz"), overwrite=True)
    assert {p.name for p in again.out_dir.iterdir()} == {
        "manifest.json",
        "shadow_train.npz",
        "shadow_test.npz",
    }
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_nothing_to_export_is_an_error_that_says_what_there_is(db_engine, tmp_path):
    """A filter that matches no grasp (a status the hand has none of, a hand without grasps) is refused with the
    counts the hand does have, and nothing is written; ``allow_empty`` writes the empty set on purpose."""
    from annotation_db.export.source import EmptyExportError

    _seed(db_engine)
    with session_scope(db_engine, readonly=True) as s:
        counts = Counter(g.status for g in q.list_grasps(s, category="mug", limit=1000).items)
    assert counts["pending"] and counts["accepted"] and not counts["imported"]
    out = tmp_path / "mugs"
    query = {"hand": "shadow", "fmt": "npz", "category": "mug", "statuses": ("imported",)}
    with pytest.raises(EmptyExportError) as err:
        export_dataset(db_engine, out, ExportQuery(**query))
    message = str(err.value)
    assert err.value.code == "empty_export" and "no imported grasps of shadow in category mug" in message
    for status in ("accepted", "pending", "rejected"):
        assert f"{counts[status]} {status}" in message
    assert "review the pending ones first" in message and "--allow-empty" in message
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    empty = export_dataset(db_engine, out, ExportQuery(**query, allow_empty=True))
    assert empty.rows == 0 and read_manifest(out)["counts"]["grasps"]["train"] == 0
    with session_scope(db_engine) as s:
        q.register_hand(s, "inspire", joint_names=["j0"], actuator_names=["a0"], actor=q.get_user(s, "admin"))
    with pytest.raises(EmptyExportError, match="inspire has no grasps at all yet"):
        export_dataset(db_engine, tmp_path / "i", ExportQuery(hand="inspire", fmt="npz"))


def test_export_of_the_grasps_on_one_functional_part(db_engine, tmp_path):
    """``part``: only grasps with a contact on that functional part, in the grasp list and in every export
    format; a part no grasp touches is an empty export that says so; a malformed part name is refused."""
    from annotation_db.export.source import EmptyExportError

    _seed(db_engine, count=60)
    stored = _stored(db_engine)
    on_trigger = {i for i, r in stored.items() if "trigger" in r["contact_parts"]}
    assert 0 < len(on_trigger) < len(stored)  # the synthetic grasps: some on the trigger, some not
    with session_scope(db_engine, readonly=True) as s:
        page = q.list_grasps(s, status="accepted", part="trigger", limit=1000)
    assert {g.id for g in page.items} == on_trigger and page.total == len(on_trigger)
    for fmt, read in (("jsonl", read_jsonl), ("npz", read_npz), ("parquet", read_parquet)):
        out = tmp_path / fmt
        export_dataset(db_engine, out, ExportQuery(hand="shadow", fmt=fmt, part="trigger"))
        rows = read(out)
        assert {r["grasp_id"] for r in rows} == on_trigger, fmt
        assert all("trigger" in r["contact_parts"] for r in rows)
        assert read_manifest(out)["query"]["part"] == "trigger"
    with pytest.raises(EmptyExportError, match="with a contact on a 'thumb_rest' part: there are none"):
        export_dataset(db_engine, tmp_path / "none", ExportQuery(hand="shadow", fmt="npz", part="thumb_rest"))
    with pytest.raises(UserError, match="bad functional part") as bad:
        export_dataset(db_engine, tmp_path / "bad", ExportQuery(hand="shadow", fmt="npz", part='x"%'))
    assert bad.value.code == "bad_part"


def test_export_of_the_grasps_whose_lift_test_passed(db_engine, tmp_path):
    """``lift_passed``: only grasps whose stored lift test passed (or failed); never-judged grasps are in neither.
    The filter is in the manifest, survives a stored job, and an empty result says which filter emptied it."""
    from annotation_db.export.jobs import create_export_job, run_export_job
    from annotation_db.export.source import EmptyExportError

    _seed(db_engine, count=60)
    stored = _stored(db_engine)
    by_verdict = {v: {i for i, r in stored.items() if r["lift_passed"] is v} for v in (True, False, None)}
    assert all(by_verdict.values())  # the synthetic grasps: passed, failed and never judged
    for verdict in (True, False):
        for fmt, read in (("jsonl", read_jsonl), ("parquet", read_parquet)):
            out = tmp_path / f"{fmt}-{verdict}"
            export_dataset(db_engine, out, ExportQuery(hand="shadow", fmt=fmt, lift_passed=verdict))
            rows = read(out)
            assert {r["grasp_id"] for r in rows} == by_verdict[verdict], (fmt, verdict)
            assert all(r["lift_passed"] is verdict for r in rows)
            assert read_manifest(out)["query"]["lift_passed"] is verdict
    # the manifest says by which lift parameters the exported verdicts were reached, and how many never were
    out = tmp_path / "all"
    export_dataset(db_engine, out, ExportQuery(hand="shadow", fmt="npz"))
    judged = len(by_verdict[True]) + len(by_verdict[False])
    assert read_manifest(out)["lift_tests"] == {
        "not_judged": len(by_verdict[None]),
        "judged_by": [{"params": {"duration_s": 1.0, "height_m": 0.1}, "grasps": judged}],
    }
    with session_scope(db_engine) as s:
        job = create_export_job(s, ExportQuery(hand="shadow", fmt="npz", lift_passed=True), tmp_path / "job")
        job_id = job.id
    assert run_export_job(db_engine, job_id).rows_done == len(by_verdict[True])
    with pytest.raises(EmptyExportError, match="shadow in category knife whose lift test passed"):
        export_dataset(db_engine, tmp_path / "none",
                       ExportQuery(hand="shadow", fmt="npz", category="knife", lift_passed=True,
                                   statuses=("imported",)))  # fmt: skip


def test_streams_in_batches(db_engine):
    _seed(db_engine, count=50)
    with read_connection(db_engine) as conn:
        plan = plan_export(conn, ExportQuery(hand="shadow", fmt="npz"))
        batches = [len(b) for b in stream_rows(conn, plan, batch=16)]
    assert batches == [16, 16, 16, 2] and plan.total == 50


def test_unifucgrasp_inspire_and_hnu_layouts(db_engine, tmp_path):
    """Inspire and HNU rows: [position m, quat, joints] zero-padded to 30. HNU joints by name (exact); Inspire's
    fitted onto their URDF's joints within its limits (synthetic postures in our coupling, J u); the pose is their
    root link's. (Their FK on their URDF: tests/test_unifucgrasp_interop.py.)"""
    from server.robots import load_hand

    rng = np.random.default_rng(3)
    hnu_joints = [
        f"{f}_{p}_joint" for f in ("th", "in", "mi", "ri", "li") for p in ("ankle", "pro", "mid", "dis")
    ]
    inspire = load_hand("inspire")
    J, ranges = np.asarray(inspire.coupling), np.asarray(inspire.actuator_ranges)
    with session_scope(db_engine) as s:
        lib = seed_library(
            s,
            hand="inspire",
            joint_names=list(reversed(INSPIRE_JOINTS)),
            categories={"mug": 2},
            n_actuators=6,
        )
        records = []
        for rec in synthetic_records(rng, lib, 6):
            u = ranges[:, 0] + rng.uniform(0.05, 0.6, 6) * (ranges[:, 1] - ranges[:, 0])
            rec["joint_values"] = (J @ u)[::-1]  # in the registered (reversed) order
            records.append(rec)
        q.add_grasps(s, records)
        q.register_hand(s, "hnu", joint_names=hnu_joints)
        hnu = Library("hnu", hnu_joints, [], lib.objects, lib.annotator, lib.reviewer, lib.admin)
        q.add_grasps(s, synthetic_records(rng, hnu, 4))
        q.register_hand(s, "allegro", joint_names=["a"])
    stored = _stored(db_engine)
    for hand, name, length in (("inspire", "inspire", 19), ("hnu", "hnu_hand", 27)):
        out = export_dataset(db_engine, tmp_path / hand, ExportQuery(hand=hand, fmt="unifucgrasp")).out_dir
        manifest = read_manifest(out)
        items = load_unifucgrasp(out)
        mine = sorted(
            (g for g in stored.values() if g["hand"] == hand), key=lambda g: (g["object_name"], g["id"])
        )
        assert len(items) == len(mine) and {i["hand_name"] for i in items} == {name}
        assert manifest["unifucgrasp"]["rtj_length"] == length and manifest["skipped"] == []
        assert {i["row_length"] for i in items} == {30} and all(np.all(i["padding"] == 0) for i in items)
        items.sort(key=lambda i: i["object"])  # stable: keeps id order within an object
        for item, s in zip(items, mine):
            pos, quat = their_root_pose(hand, s["base_pos"], s["base_quat_wxyz"])
            np.testing.assert_allclose(item["pos"], pos, rtol=0, atol=1e-12)
            assert abs(abs(float(np.dot(item["quat"], quat))) - 1.0) < 1e-12
            if hand == "hnu":
                order = [s["joint_names"].index(j) for j in hnu_joints]
                assert _eq(item["joints"], s["joint_values"][order])
            else:  # fitted: inside their URDF's limits (thumb_1 0..1.1641, thumb_2 0..0.5864, *_1 0..1.4381)
                lim = np.array([[0, 1.1641], [0, 0.5864], [0, 0.5], [0, 3.14]] + [[0, 1.4381], [0, 3.14]] * 4)
                assert np.all(item["joints"] >= lim[:, 0] - 1e-12) and np.all(
                    item["joints"] <= lim[:, 1] + 1e-12
                )
                assert manifest["unifucgrasp"]["tip_residual_mm"][str(s["id"])] <= MAX_TIP_RESIDUAL_MM
    with pytest.raises(UserError, match="UniFucGrasp layout only knows"):
        export_dataset(
            db_engine, tmp_path / "allegro", ExportQuery(hand="allegro", fmt="unifucgrasp", allow_empty=True)
        )


def test_export_jobs_with_progress(db_engine, tmp_path):
    _seed(db_engine, count=40)
    with session_scope(db_engine) as s:
        user = q.get_user(s, "admin")
        job_id = create_export_job(s, ExportQuery(hand="shadow", fmt="parquet"), tmp_path / "job", user).id
        bad_id = create_export_job(s, ExportQuery(hand="missing", fmt="npz"), tmp_path / "bad", user).id
    with session_scope(db_engine, readonly=True) as s:
        job = get_export_job(s, job_id)
        assert job.status == "queued" and job.progress == 0.0
        assert q.list_audit(s, action="export.create")[0].target_id == str(bad_id)
    thread = start_export_job(db_engine, job_id)
    thread.join(timeout=60)
    assert not thread.is_alive()
    with session_scope(db_engine, readonly=True) as s:
        job = get_export_job(s, job_id)
        assert job.status == "done" and job.rows_done == job.rows_total == 40 and job.progress == 1.0
        assert (
            job.manifest_sha256
            == hashlib.sha256((tmp_path / "job" / "manifest.json").read_bytes()).hexdigest()
        )
        assert job.started_at <= job.finished_at
    failed = run_export_job(db_engine, bad_id)
    assert failed.status == "failed" and "missing" in failed.error
    with pytest.raises(UserError, match="not queued"):
        run_export_job(db_engine, job_id)


def test_cli_export(tmp_path, capsys):
    from annotation_db.engine import make_engine
    from annotation_db.migrate import upgrade
    from server.cli import main

    url = f"sqlite:///{tmp_path / 'cli.sqlite3'}"
    engine = make_engine(url)
    upgrade(engine)
    _seed(engine, count=30)
    engine.dispose()
    out = tmp_path / "out"
    args = [
        "export",
        "--hand",
        "shadow",
        "--format",
        "npz",
        "--out",
        str(out),
        "--split",
        "0.8",
        "--seed",
        "5",
        "--db",
        url,
    ]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert (
        "exported 30 grasps of shadow" in captured.out and "export npz" in captured.err
    )  # tqdm bar on stderr
    assert read_manifest(out)["query"]["seed"] == 5 and read_manifest(out)["query"]["train_ratio"] == 0.8
    assert main(args) == 2 and "not empty" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--job", "--status", "accepted,pending"]) == 0
    assert "export job 1 done: 45 grasps" in capsys.readouterr().out
    assert main([*args, "--overwrite", "--job", "--part", "handle"]) == 0  # the job keeps the part filter
    done = int(capsys.readouterr().out.split("done: ")[1].split(" grasps")[0])
    assert 0 < done < 30 and read_manifest(out)["query"]["part"] == "handle"
    assert main([*args, "--overwrite", "--lift-passed"]) == 0
    passed = int(capsys.readouterr().out.split("exported ")[1].split(" grasps")[0])
    assert 0 < passed < 30 and read_manifest(out)["query"]["lift_passed"] is True
    with pytest.raises(SystemExit):
        main(["export", "--hand", "shadow", "--format", "csv", "--out", str(out), "--db", url])
    assert (
        main(["export", "--hand", "nope", "--format", "npz", "--out", str(tmp_path / "n"), "--db", url]) == 2
    )
    assert "no hand 'nope'" in capsys.readouterr().err
    empty = ["export", "--hand", "shadow", "--status", "imported", "--format", "npz", "--db", url]
    assert main([*empty, "--out", str(tmp_path / "e")]) == 2
    assert "no imported grasps of shadow to export" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()
    assert main([*empty, "--out", str(tmp_path / "e"), "--allow-empty"]) == 0
    assert "exported 0 grasps" in capsys.readouterr().out


def test_unifucgrasp_copies_object_meshes(db_engine, tmp_path):
    """The real UniFucGrasp bottle mesh (from ../shared) goes to Obj_Data/<obj_class>/<obj_name>.obj, as OBJ in
    metres with the object's scale applied (their loader samples it as it is)."""
    import trimesh
    from conftest import require_shared

    from annotation_db.filestore import FileStore

    mesh = require_shared("objects", "unifucgrasp_objects") / "bottle.obj"
    store = FileStore(tmp_path / "files")
    rng = np.random.default_rng(5)
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"cup": 1})
        q.register_object(s, "bottle_real", "bottle", scale=0.5, mesh=mesh, store=store)
        q.add_grasps(s, synthetic_records(rng, lib, 6, objects=["bottle_real", "cup_00"]))
    out = export_dataset(
        db_engine, tmp_path / "u", ExportQuery(hand="shadow", fmt="unifucgrasp"), store=store
    ).out_dir
    manifest = read_manifest(out)
    assert manifest["unifucgrasp"]["meshes_missing"] == ["cup_00"]
    mesh_root = out / manifest["unifucgrasp"]["mesh_root"]
    items = load_unifucgrasp(out)
    bottle = [i for i in items if i["object"] == "bottle_real"]
    assert len(bottle) == 3
    exported = trimesh.load(mesh_root / bottle[0]["mesh"], force="mesh", process=False)
    source = trimesh.load(mesh, force="mesh", process=False)
    np.testing.assert_allclose(exported.vertices, source.vertices * 0.5, rtol=0, atol=1e-7)
    assert len(exported.faces) == len(source.faces)
    assert any(f["path"] == "Obj_Data/bottle/bottle_real.obj" for f in manifest["files"])
    assert verify_export(out) == []
