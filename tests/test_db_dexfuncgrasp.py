"""Import of the two real DexFuncGrasp grasps (GraspIt XML, Shadow Hand on the YCB mug) from ../shared."""

from __future__ import annotations

import json
import os
import pickle
import re

import numpy as np
import pytest
from conftest import require_shared
from scipy.spatial.transform import Rotation
from test_db_export import load_unifucgrasp

from annotation_db import queries as q
from annotation_db.dexfuncgrasp import (
    DFG_JOINT_ORDER,
    POSE_FRAME,
    DexFuncGraspError,
    import_dexfuncgrasp,
    parse_graspit_xml,
    read_sidecar_pickle,
)
from annotation_db.engine import make_engine, session_scope
from annotation_db.export import ExportQuery, export_dataset
from annotation_db.migrate import upgrade
from annotation_db.models import Grasp

pytest_plugins = ("pg",)

GRASP_POSE = "Annotation/Grasp_Pose/0_unit_025_mug/0_6.xml"
TRANSFERRED = (
    "Annotation/Tink_Grasp_Transfer/Dataset/Grasps/0_unit_025_mug/transferred/unit_mug_s135/0_20.xml"
)


@pytest.fixture()
def samples():
    return require_shared("grasps", "dexfuncgrasp_samples")


@pytest.fixture()
def shadow_joints():
    """Joint names of the real Shadow Hand model (MuJoCo Menagerie), read from its MJCF text."""
    xml = (require_shared("hands", "shadow_hand_menagerie") / "right_hand.xml").read_text()
    return re.findall(r'<joint [^>]*name="(rh_[A-Z]+J\d)"', xml)


def _raw(path):
    text = path.read_text()
    dofs = [float(v) for v in re.search(r"<dofValues>(.*?)</dofValues>", text).group(1).split()]
    transforms = re.findall(r"<fullTransform>\(([^)]*)\)\[([^\]]*)\]</fullTransform>", text)
    (oq, ot), (hq, ht) = [
        ([float(v) for v in a.split()], [float(v) for v in b.split()]) for a, b in transforms
    ]
    return dofs, np.array(oq), np.array(ot), np.array(hq), np.array(ht)


def test_parse_real_graspit_files(samples):
    for rel, obj in ((GRASP_POSE, "unit_025_mug"), (TRANSFERRED, "unit_mug_s135")):
        g = parse_graspit_xml(samples / rel)
        dofs, _, _, hq, ht = _raw(samples / rel)
        assert g.object_name == obj and g.category == "mug"
        assert g.dof_values.tolist() == dofs and len(dofs) == 22
        np.testing.assert_allclose(g.hand_pos_m, ht / 1000.0)
        np.testing.assert_allclose(g.hand_quat_wxyz, hq / np.linalg.norm(hq))
        assert "ShadowHand" in g.robot_file
    side = read_sidecar_pickle((samples / GRASP_POSE).with_suffix(".pkl"))
    assert side["object_name"] == "unit_025_mug" and np.asarray(side["hand_keypoints_m"]).shape == (28, 3)


def test_import_real_grasps(db_engine, samples, shadow_joints):
    assert len(shadow_joints) == 24 and set(DFG_JOINT_ORDER) <= set(shadow_joints)
    with session_scope(db_engine) as s:
        admin, _ = q.create_user(s, "admin", "admin")
        q.register_hand(s, "shadow", joint_names=shadow_joints)
        result = import_dexfuncgrasp(s, samples, hand="shadow", actor=admin)
    assert len(result.imported) == 2 and result.skipped == []
    assert sorted(result.objects_created) == ["unit_025_mug", "unit_mug_s135"]
    with session_scope(db_engine, readonly=True) as s:
        for grasp_id in result.imported:
            rec = q.grasp_to_record(q.get_grasp(s, grasp_id))
            rel = rec["meta"]["dexfuncgrasp"]["file"]
            dofs, oq, ot, hq, ht = _raw(samples / rel)
            assert (
                rec["status"] == "imported"
                and rec["source"] == "dexfuncgrasp"
                and rec["pose_frame"] == POSE_FRAME
            )
            assert rec["annotator"] == "admin" and rec["joint_names"] == shadow_joints
            joints = dict(zip(rec["joint_names"], rec["joint_values"].tolist()))
            assert [joints[n] for n in DFG_JOINT_ORDER] == dofs  # exact, by name
            assert joints["rh_WRJ1"] == joints["rh_WRJ2"] == 0.0
            # Independent check of the base pose: hand pose in the object frame, metres (scipy uses xyzw).
            r_obj = Rotation.from_quat(np.roll(oq, -1))
            r_hand = Rotation.from_quat(np.roll(hq, -1))
            np.testing.assert_allclose(rec["base_pos"], r_obj.inv().apply((ht - ot) / 1000.0), atol=1e-12)
            expected = r_obj.inv() * r_hand
            assert (
                Rotation.from_quat(np.roll(rec["base_quat_wxyz"], -1)) * expected.inv()
            ).magnitude() < 1e-9
            assert 0.05 < np.linalg.norm(rec["base_pos"]) < 0.5  # a hand around a mug, not millimetres
            assert q.get_object(s, rec["object_name"]).category.name == "mug"
        entries = q.list_audit(s, action="import.dexfuncgrasp")
        assert len(entries) == 1 and entries[0].detail["imported"] == 2
    with session_scope(db_engine) as s:
        again = import_dexfuncgrasp(s, samples, hand="shadow")
    assert again.imported == [] and [r for r, _ in again.skipped] == sorted([GRASP_POSE, TRANSFERRED])


def test_imported_grasps_export_to_unifucgrasp(db_engine, samples, shadow_joints, tmp_path):
    with session_scope(db_engine) as s:
        q.register_hand(s, "shadow", joint_names=shadow_joints)
        import_dexfuncgrasp(s, samples, hand="shadow")
    out = export_dataset(
        db_engine, tmp_path / "ufg", ExportQuery(hand="shadow", fmt="unifucgrasp", statuses=("imported",))
    ).out_dir
    items = {i["object"]: i for i in load_unifucgrasp(out)}
    assert set(items) == {"unit_025_mug", "unit_mug_s135"}
    for obj, rel in (("unit_025_mug", GRASP_POSE), ("unit_mug_s135", TRANSFERRED)):
        dofs = _raw(samples / rel)[0]
        assert items[obj]["joints"].tolist() == dofs  # DexFuncGrasp's DoF order is UniFucGrasp's joint order
        assert items[obj]["mesh"] == os.path.join("mug", f"{obj}.obj")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["pose_frames"] == {POSE_FRAME: 2}
    assert manifest["unifucgrasp"]["grasps_with_nonzero_dropped_joints"] == 0


def test_import_is_one_transaction_and_rejects_bad_files(db_engine, samples, shadow_joints, tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    (folder / "a_good.xml").symlink_to(samples / GRASP_POSE)
    (folder / "b_other.xml").write_text("<config><x/></config>")
    (folder / "c_broken.xml").write_text("<world><robot>")
    with session_scope(db_engine) as s:
        q.register_hand(s, "shadow", joint_names=shadow_joints)
    with pytest.raises(DexFuncGraspError, match="not valid XML"), session_scope(db_engine) as s:
        import_dexfuncgrasp(s, folder)
    with session_scope(db_engine, readonly=True) as s:
        assert s.query(Grasp).count() == 0  # the good file before the broken one was rolled back
    (folder / "c_broken.xml").write_text((samples / GRASP_POSE).read_text().replace(" 0.3489378<", "<"))
    with pytest.raises(DexFuncGraspError, match="22"), session_scope(db_engine) as s:
        import_dexfuncgrasp(s, folder)
    (folder / "c_broken.xml").unlink()
    with session_scope(db_engine) as s:
        result = import_dexfuncgrasp(s, folder)
    assert len(result.imported) == 1 and result.skipped == [("b_other.xml", "not a GraspIt world file")]
    with session_scope(db_engine) as s, pytest.raises(q.NotFoundError):
        import_dexfuncgrasp(s, folder, hand="inspire")


def test_sidecar_pickle_refuses_code(tmp_path):
    evil = tmp_path / "evil.pkl"

    class Boom:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    evil.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(DexFuncGraspError, match="refusing"):
        read_sidecar_pickle(evil)


def test_cli_import(samples, tmp_path, capsys, monkeypatch):
    from server.cli import main
    from server.core.config import ASSETS_DIR, get_settings

    if not (ASSETS_DIR / "hands" / "shadow" / "hand.toml").is_file():
        pytest.skip("the bundled Shadow hand (assets/hands/shadow) is not there yet")
    monkeypatch.setenv("UFG_DATA_DIR", str(tmp_path / "data"))
    get_settings(fresh=True)
    try:
        url = f"sqlite:///{tmp_path / 'cli.sqlite3'}"
        engine = make_engine(url)
        upgrade(engine)
        assert main(["import", "dexfuncgrasp", str(samples), "--db", url]) == 0
        out = json.loads(capsys.readouterr().out)
        assert len(out["imported"]) == 2
        with session_scope(engine, readonly=True) as s:
            hand = q.get_hand(s, "shadow")
            assert hand.model_sha256 is not None and len(hand.files) >= 1
            assert q.list_grasps(s, hand="shadow", status="imported").total == 2
        engine.dispose()
        assert main(["import", "dexfuncgrasp", str(tmp_path / "missing"), "--db", url]) == 2
    finally:
        get_settings(fresh=True)
