"""UniFucGrasp interoperability, checked against the authors' code as read (cxcAxxy/UniFucGrasp), on real data.

- The contract: what their ``HandDataset`` (``data_utils/HandDataset.py``) and their loss (``model/module.py``,
  ``model/network.py``) do with a file, reimplemented here from reading them: the folder walk per hand and split
  (``train/shadowhand_train``, ``train/hunand_train``, ``test/hnuhand_test``, ``train/all`` for every hand), the
  per-hand slicing (``[:29]`` / ``[:19]`` / ``[:27]``), the Shadow reorder by joint-name suffix onto the
  pytorch_kinematics order plus its appended 0, the padding to 30 and the target shapes of the loss, for the three
  hands and a mixed batch.
- Their FK on their URDF: ``pytorch_kinematics`` on the URDFs in ``../shared/data/hands``, placed as their
  ``update_kinematics`` places it (``R(q[3:7])`` (``@ V`` for Shadow), ``q[:3]``), puts the fingertips of every
  exported grasp within 3 mm of where our MuJoCo model puts them: real grasps captured from the recorded human hand
  for each hand, and the two imported DexFuncGrasp Shadow grasps.
- Round trip: export then import gives the grasps back (palm pose exact, joints within 1e-6 by name, Inspire's
  fitted joints with fingertips within 2 mm).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
import pytorch_kinematics as pk
import sqlalchemy as sa
import torch
from conftest import require_shared

from annotation_db import queries as q
from annotation_db.engine import make_engine, session_scope
from annotation_db.export import ExportQuery, export_dataset, read_manifest, verify_export
from annotation_db.export.unifucgrasp import MAX_TIP_RESIDUAL_MM, ROW_LENGTH
from annotation_db.filestore import FileStore
from annotation_db.migrate import upgrade
from annotation_db.models import Grasp
from annotation_db.unifucgrasp import UniFucGraspImportError, import_unifucgrasp, read_ufg_file

HANDS = ("shadow", "inspire", "hnu")
THEIR = {"shadow": "shadowhand_motor", "inspire": "inspire", "hnu": "hnu_hand"}
URDF = {
    "shadowhand_motor": ("shadowhand_motor_unifucgrasp", "shadowhand_motor.urdf"),
    "inspire": ("inspire_hand_unifucgrasp", "urdf_right_with_force_sensor_no_xml.urdf"),
    "hnu_hand": ("hnu_hand_unifucgrasp", "hunan_hand.urdf"),
}
# their HandDataset's dataset paths per robot_name and split (below Grasps_Dataset/)
THEIR_DIRS = {
    ("shadowhand_motor", True): "train/shadowhand_train",
    ("inspire", True): "train/inspire_train",
    ("hnu_hand", True): "train/hunand_train",
    ("all", True): "train/all",
    ("shadowhand_motor", False): "test/shadowhand_test",
    ("inspire", False): "test/inspire_test",
    ("hnu_hand", False): "test/hnuhand_test",
}
THEIR_LENGTH = {
    "shadowhand_motor": 29,
    "inspire": 19,
    "hnu_hand": 27,
}  # target_q[:n] in __getitem__ / the loss
THEIR_MLP_OUT = {"shadowhand_motor": 29, "inspire": 19, "hnu_hand": 20}  # their MLP heads (model/mlp.py)
DFG_ORDER = (  # the order of a shadowhand_motor row's joints in their data (their shadowhand_motor_joints_name)
    ["rh_LFJ5", "rh_LFJ4", "rh_LFJ3", "rh_LFJ2", "rh_LFJ1"]
    + [f"rh_{f}J{i}" for f in ("RF", "MF", "FF") for i in (4, 3, 2, 1)]
    + ["rh_THJ5", "rh_THJ4", "rh_THJ3", "rh_THJ2", "rh_THJ1"]
)
VIEW = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


# ------------------------------------------------------------------------------------------------ their side


@pytest.fixture(scope="module")
def chains():
    hands = require_shared("hands")
    return {
        name: pk.build_chain_from_urdf((hands / folder / urdf).read_text()).to(dtype=torch.float64)
        for name, (folder, urdf) in URDF.items()
    }


def their_walk(root: Path, robot_name: str, is_train: bool, chains) -> list[dict]:
    """Their HandDataset.__init__: os.walk the dataset path, read header/rtj, build per-grasp target vectors."""
    items = []
    for subdir, _, files in os.walk(root / THEIR_DIRS[(robot_name, is_train)]):
        for file in files:
            if not file.endswith(".npy"):
                continue
            data = np.load(os.path.join(subdir, file), allow_pickle=True)
            head, rtj = data[0], data[1]["rtj"]
            mesh = os.path.join(head["obj_class"], head["obj_name"] + ".obj")
            for grasp in rtj:
                if head["hand_name"] == "shadowhand_motor":
                    grasp = grasp[: head["rtj_length"]]
                    quat = torch.from_numpy(grasp[:4]).float()
                    pos = torch.from_numpy(grasp[4:7] * 0.001).float()
                    joints = torch.from_numpy(grasp[7:])
                    target = chains["shadowhand_motor"].get_joint_parameter_names()
                    reordered = torch.zeros_like(joints)
                    for i, name in enumerate(target):  # their modify_hand_pose: match the last 4 characters
                        j = [k for k, n in enumerate(DFG_ORDER) if n[-4:] == name[-4:]]
                        assert j, name
                        reordered[i] = joints[j[0]]
                    pose = torch.cat([pos, quat, reordered.float(), torch.zeros(1)])
                else:
                    pose = torch.from_numpy(grasp).float()
                items.append({"hand": head["hand_name"], "target_q": pose, "mesh": mesh, "file": file})
    return items


def their_points(
    chain, q: torch.Tensor, hand_name: str, points: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Their update_kinematics + a point fixed in a link: R(q[3:7]) (@ V for shadowhand_motor) (FK p) + q[:3]."""
    q = q.to(torch.float64)
    w, x, y, z = (q[3:7] / torch.linalg.norm(q[3:7])).tolist()
    R = torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )
    if hand_name == "shadowhand_motor":
        R = R @ VIEW
    status = chain.forward_kinematics(q[7:][None])
    out = {}
    for name, (link, p) in points.items():
        M = status[link].get_matrix()[0]
        local = M[:3, :3] @ torch.as_tensor(p, dtype=torch.float64) + M[:3, 3]
        out[name] = (R @ local + q[:3]).numpy()
    return out


# ------------------------------------------------------------------------------------------------ our side


def our_tips_in_object(hand: str, pos, quat, joint_names, joint_values) -> dict[str, np.ndarray]:
    """Our MuJoCo model posed at a stored grasp (palm pose in the object frame + joint values by name)."""
    from server.robots import compile_hand, load_hand

    desc = load_hand(hand)
    model = compile_hand(desc)
    data = mujoco.MjData(model)
    values = dict(zip(joint_names, np.asarray(joint_values, dtype=float).tolist()))
    for name in desc.joint_names:
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = values.get(name, 0.0)
    mujoco.mj_kinematics(model, data)
    body = model.body(desc.palm.body).id
    Rb = data.xmat[body].reshape(3, 3)
    R_palm = Rb @ desc.palm.rotation()
    t_palm = data.xpos[body] + Rb @ desc.palm.pos
    R_obj = np.zeros(9)
    mujoco.mju_quat2Mat(R_obj, np.asarray(quat, dtype=float) / np.linalg.norm(quat))
    R_obj = R_obj.reshape(3, 3)
    out = {}
    for finger, spec in desc.fingers.items():
        x = data.site(spec.tip).xpos if spec.tip_kind == "site" else data.body(spec.tip).xpos
        out[finger] = R_obj @ (R_palm.T @ (x - t_palm)) + np.asarray(pos, dtype=float)
    return out


# ------------------------------------------------------------------------------------------------ fixtures


def _captured(hand: str, frames: np.ndarray, every: int = 20) -> list:
    """Grasp records captured as the studio does: the recorded human hand drives the hand through the live
    pipeline around the mug; every ``every`` frames the state is recorded (``record_from_state``)."""
    from server.pipeline import FramePipeline
    from server.robots import load_hand
    from server.sim import build_scene
    from server.sim.capture import record_from_state

    scene = build_scene(load_hand(hand), "mug_small")
    pipe = FramePipeline(scene)
    records = []
    for i in range(260, 500):
        r = pipe.process(frames[i])
        if r.ok and i % every == 0:
            state, contacts, quality = pipe.snapshot()
            records.append(
                record_from_state(scene, state, contacts, quality=quality, retargeter=pipe.retargeter)
            )
    return records


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """A SQLite studio database with the three bundled hands, the bundled mug (its visual mesh in the file store,
    registered at scale 0.9) and real captured grasps of each hand, accepted."""
    from server.objects import load_object
    from server.robots import load_hand

    frames = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    root = tmp_path_factory.mktemp("ufg")
    store = FileStore(root / "files")
    engine = make_engine(f"sqlite:///{root / 'db.sqlite3'}")
    upgrade(engine)
    mug = load_object("mug_small")
    with session_scope(engine) as s:
        admin, _ = q.create_user(s, "admin", "admin")
        for hand in HANDS:
            desc = load_hand(hand)
            q.register_hand(
                s, hand, joint_names=list(desc.joint_names), actuator_names=list(desc.actuator_names)
            )
        q.register_object(
            s,
            "mug_small",
            "mug",
            scale=0.9,
            mesh=mug.visual_mesh,
            mesh_name=mug.visual_mesh.name,
            store=store,
        )
        for hand in HANDS:
            for rec in _captured(hand, frames):
                rec.status = "accepted"
                q.add_grasp(s, rec, annotator=admin)
    yield engine, store, root
    engine.dispose()


def _records(engine, hand: str, status=("accepted",)) -> list[dict]:
    with session_scope(engine, readonly=True) as s:
        page = q.list_grasps(s, hand=hand, status=list(status), limit=1000)
        return [q.grasp_to_record(g) for g in page.items]


@pytest.fixture(scope="module")
def exports(studio):
    engine, store, root = studio
    out = {}
    for hand in HANDS:
        # ratio 0.5 with one object per category: the mug lands in train
        out[hand] = export_dataset(
            engine, root / f"export_{hand}", ExportQuery(hand=hand, fmt="unifucgrasp"), store=store
        )
    return out


# ------------------------------------------------------------------------------------------------ tests


def test_their_loader_and_loss_read_our_files(exports, chains, tmp_path):
    mixed = tmp_path / "Grasps_Dataset"
    batch = []
    for hand in HANDS:
        result = exports[hand]
        out, manifest, name = result.out_dir, result.manifest, THEIR[hand]
        assert verify_export(out) == [] and manifest["unifucgrasp"]["hand_name"] == name
        split = "train" if manifest["splits"]["train"] else "test"
        items = their_walk(out, name, split == "train", chains)
        written = manifest["counts"]["grasps"][split]
        assert len(items) == written >= 5 and {i["hand"] for i in items} == {name}
        # another hand's folder name finds nothing: the folder names are theirs, per hand
        other = next(h for h in THEIR.values() if h != name)
        assert their_walk(out, other, split == "train", chains) == []
        chain = chains[name]
        for item in items:
            tq = item["target_q"]
            assert tq.shape == (ROW_LENGTH,) and tq.dtype == torch.float32  # every hand: 30 values
            n = THEIR_LENGTH[name]
            assert torch.all(tq[n:] == 0)  # the padding is zeros, so their L1 on it is 0
            assert (
                len(chain.get_joint_parameter_names()) == n - 7
            )  # target_q[7:n] is exactly their FK's input
            chain.forward_kinematics(tq[7:n].to(torch.float64)[None])  # does not raise
            assert (
                abs(float(torch.linalg.norm(tq[3:7])) - 1.0) < 1e-6
            )  # a unit quaternion where they read one
            mesh = out / "Obj_Data" / item["mesh"]
            assert mesh.is_file(), item["mesh"]
        (mixed / "train" / "all").mkdir(parents=True, exist_ok=True)
        shutil.copytree(out / "train", mixed / "train" / "all" / hand)
        batch += items[:3]
    # robot_name "all": their loader walks train/all and finds every hand's grasps; a mixed batch stacks
    everything = their_walk(mixed, "all", True, chains)
    assert {i["hand"] for i in everything} == set(THEIR.values())
    target_q = torch.stack([i["target_q"] for i in batch])  # default_collate stacks 'target_q'
    names = [i["hand"] for i in batch]
    assert target_q.shape == (9, ROW_LENGTH)
    # their network: each hand's MLP head, pad_to_30, re-ordered to the batch; the trj loss slices :3, 3:7, 7:
    trj = torch.stack(
        [
            torch.nn.functional.pad(torch.zeros(THEIR_MLP_OUT[n]), (0, ROW_LENGTH - THEIR_MLP_OUT[n]))
            for n in names
        ]
    )
    for lo, hi, width in ((0, 3, 3), (3, 7, 4), (7, None, 23)):
        loss = torch.nn.L1Loss(reduction="sum")(target_q[:, lo:hi], trj[:, lo:hi])
        assert target_q[:, lo:hi].shape == trj[:, lo:hi].shape == (9, width) and torch.isfinite(loss)
    # get_pred_hand_pt: trj[:29] / [:19] / [:27] per hand goes through that hand's FK
    for row, name in zip(target_q, names):
        chains[name].forward_kinematics(row[7 : THEIR_LENGTH[name]].to(torch.float64)[None])


def test_hand_assert_and_meshes(exports):
    shared = json.loads(require_shared("hands", "unifucgrasp_hand_assert.json").read_text())
    import trimesh

    from server.objects import load_object

    mug = trimesh.load(load_object("mug_small").visual_mesh, force="mesh", process=False)
    for hand in HANDS:
        out = exports[hand].out_dir
        table = json.loads((out / "hand_assert.json").read_text())
        assert set(table) == set(shared)
        for key, by_hand in shared.items():
            for name, value in by_hand.items():
                if key == "remove_links":
                    assert table[key][name] == value
                else:  # their absolute paths, relative to their repository root (cxc_hand/)
                    assert not Path(table[key][name]).is_absolute()
                    assert value.endswith("/cxc_hand/" + table[key][name])
        exported = trimesh.load(out / "Obj_Data" / "mug" / "mug_small.obj", force="mesh", process=False)
        np.testing.assert_allclose(
            exported.extents, mug.extents * 0.9, rtol=0, atol=1e-6
        )  # our scale, metres
        assert exports[hand].manifest["unifucgrasp"]["meshes_missing"] == []


RESIDUALS: dict[str, list[float]] = {}


@pytest.mark.parametrize("hand", HANDS)
def test_their_fk_puts_fingertips_where_our_model_does(studio, exports, chains, hand):
    from server.robots.unifucgrasp import bridge_for

    engine = studio[0]
    name = THEIR[hand]
    bridge = bridge_for(hand)
    points = {f: (bridge.tip_links[f], bridge.tip_points[f]) for f in bridge.fingers}
    manifest = exports[hand].manifest
    stored = {r["id"]: r for r in _records(engine, hand)}
    split = "train" if manifest["splits"]["train"] else "test"
    items = their_walk(exports[hand].out_dir, name, split == "train", chains)
    written = [gid for gid in sorted(stored) if str(gid) in manifest["unifucgrasp"]["tip_residual_mm"]]
    assert len(written) == len(items) and len(written) >= 0.8 * len(stored)  # almost all real grasps convert
    errors = []
    for gid, item in zip(written, items):
        s = stored[gid]
        ours = our_tips_in_object(
            hand, s["base_pos"], s["base_quat_wxyz"], s["joint_names"], s["joint_values"]
        )
        theirs = their_points(chains[name], item["target_q"][: THEIR_LENGTH[name]].double(), name, points)
        errors += [1000 * np.linalg.norm(ours[f] - theirs[f]) for f in ours]
    # float32 rows (their loader's dtype) cost ~0.01 mm; the rest is the kinematic difference between the models
    assert max(errors) < 3.0, max(errors)
    RESIDUALS[hand] = errors
    print(f"\n{hand}: fingertips their FK vs our MuJoCo over {len(items)} grasps: "
          f"mean {np.mean(errors):.3f} mm, max {np.max(errors):.3f} mm")  # fmt: skip
    reported = [manifest["unifucgrasp"]["tip_residual_mm"][str(g)] for g in written]
    assert max(reported) <= MAX_TIP_RESIDUAL_MM and max(reported) < 3.0


def test_dexfuncgrasp_shadow_grasps_through_their_fk(chains, tmp_path):
    from annotation_db.dexfuncgrasp import import_dexfuncgrasp
    from server.robots import load_hand
    from server.robots.unifucgrasp import bridge_for

    samples = require_shared("grasps", "dexfuncgrasp_samples")
    engine = make_engine(f"sqlite:///{tmp_path / 'dfg.sqlite3'}")
    upgrade(engine)
    with session_scope(engine) as s:
        q.register_hand(s, "shadow", joint_names=list(load_hand("shadow").joint_names))
        import_dexfuncgrasp(s, samples, hand="shadow")
    out = export_dataset(
        engine,
        tmp_path / "dfg",
        ExportQuery(hand="shadow", fmt="unifucgrasp", statuses=("imported",), ratio=0.5),
    )
    stored = {r["object_name"]: r for r in _records(engine, "shadow", status=("imported",))}
    bridge = bridge_for("shadow")
    points = {f: (bridge.tip_links[f], bridge.tip_points[f]) for f in bridge.fingers}
    items = their_walk(out.out_dir, "shadowhand_motor", True, chains) + their_walk(
        out.out_dir, "shadowhand_motor", False, chains
    )
    assert len(items) == 2 and out.manifest["pose_frames"] == {"graspit_shadowhand_base": 2}
    errors = []
    for item in items:
        s = stored[item["file"][:-4]]
        # GraspIt's base (the stored frame) -> their root rh_palm (R V, same origin) -> our palm frame
        R_g = _quat_matrix(s["base_quat_wxyz"])
        T = bridge.root_in_palm
        R_palm = R_g @ VIEW.numpy() @ T[:3, :3].T
        t_palm = s["base_pos"] - R_palm @ T[:3, 3]
        ours = our_tips_in_object("shadow", t_palm, _matrix_quat(R_palm), s["joint_names"], s["joint_values"])
        theirs = their_points(
            chains["shadowhand_motor"], item["target_q"][:29].double(), "shadowhand_motor", points
        )
        errors += [1000 * np.linalg.norm(ours[f] - theirs[f]) for f in ours]
        # the row is DexFuncGrasp's own numbers: quaternion and millimetres as stored
        np.testing.assert_allclose(item["target_q"][:3].double().numpy(), s["base_pos"], atol=1e-6)
    assert max(errors) < 3.0, max(errors)
    print(f"\nshadow (DexFuncGrasp): mean {np.mean(errors):.3f} mm, max {np.max(errors):.3f} mm")
    engine.dispose()


def _quat_matrix(quat) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float) / np.linalg.norm(quat))
    return R.reshape(3, 3)


def _matrix_quat(R) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).reshape(9))
    return quat


def _angle(qa, qb) -> float:
    d = abs(float(np.dot(np.asarray(qa) / np.linalg.norm(qa), np.asarray(qb) / np.linalg.norm(qb))))
    return 2 * np.arccos(min(1.0, d))


@pytest.mark.parametrize("hand", HANDS)
def test_round_trip_export_import(studio, exports, hand, tmp_path):
    engine = studio[0]
    original = {r["id"]: r for r in _records(engine, hand)}
    residuals = exports[hand].manifest["unifucgrasp"]["tip_residual_mm"]
    written = [original[g] for g in sorted(original) if str(g) in residuals]
    target = make_engine(f"sqlite:///{tmp_path / 'back.sqlite3'}")
    upgrade(target)
    names = original[next(iter(original))]["joint_names"]
    with session_scope(target) as s:
        q.register_hand(s, hand, joint_names=names)
        result = import_unifucgrasp(s, exports[hand].out_dir, hand=hand, store=FileStore(tmp_path / "files"))
    assert len(result.imported) == len(written) and result.objects_created == ["mug_small"]
    back = sorted(_records(target, hand, status=("imported",)), key=lambda r: r["id"])
    shared = {"shadow": [n for n in names if "WRJ" not in n], "hnu": names, "inspire": []}[hand]
    for a, b in zip(written, back):
        assert b["source"] == "unifucgrasp" and b["pose_frame"] == "palm" and b["status"] == "imported"
        np.testing.assert_allclose(b["base_pos"], a["base_pos"], rtol=0, atol=1e-9)
        assert _angle(a["base_quat_wxyz"], b["base_quat_wxyz"]) < 1e-7
        va, vb = dict(zip(names, a["joint_values"])), dict(zip(names, b["joint_values"]))
        for n in shared:
            assert abs(va[n] - vb[n]) < 1e-6, n
        ta = our_tips_in_object(hand, a["base_pos"], a["base_quat_wxyz"], names, a["joint_values"])
        tb = our_tips_in_object(hand, b["base_pos"], b["base_quat_wxyz"], names, b["joint_values"])
        assert max(1000 * np.linalg.norm(ta[f] - tb[f]) for f in ta) < 2.0
    with session_scope(target) as s:  # the same rows again: skipped, not doubled
        again = import_unifucgrasp(s, exports[hand].out_dir, hand=hand)
    assert again.imported == [] and len(again.skipped) == len(written)
    target.dispose()


def test_refusals(studio, tmp_path):
    """Hands outside their three, frames that cannot be converted and grasps their URDF cannot reach are refused
    with a reason; the files never hold them."""
    from server.errors import UserError

    engine = studio[0]
    with session_scope(engine) as s:
        q.register_hand(s, "allegro", joint_names=["a"])
        admin = q.get_user(s, "admin")
        curled = dict(zip(*_inspire_fist()))
        base = _records(engine, "inspire")[0]
        for frame, values in (("graspit_shadowhand_base", base["joint_values"]), ("palm", curled)):
            rec = dict(base)
            for k in ("id", "version", "created_at", "updated_at", "reviewed_at", "reviewer", "annotator"):
                rec.pop(k, None)
            rec.update(pose_frame=frame, status="pending")
            if isinstance(values, dict):
                rec["joint_values"] = np.array([values[n] for n in base["joint_names"]])
            q.add_grasp(s, rec, annotator=admin)
    with pytest.raises(UserError, match="only knows the hands"):
        export_dataset(
            engine, tmp_path / "allegro", ExportQuery(hand="allegro", fmt="unifucgrasp", allow_empty=True)
        )
    result = export_dataset(
        engine,
        tmp_path / "p",
        ExportQuery(hand="inspire", fmt="unifucgrasp", statuses=("pending",), allow_empty=True),
    )
    reasons = [s["reason"] for s in result.manifest["skipped"]]
    assert len(reasons) == 2 and result.rows == 0
    assert any("pose_frame 'graspit_shadowhand_base'" in r for r in reasons)
    assert any(re.search(r"fingertip residual [\d.]+ mm .* exceeds", r) for r in reasons)


def _inspire_fist():
    from server.robots import load_hand

    desc = load_hand("inspire")
    return list(desc.joint_names), np.asarray(desc.limits)[:, 1]


def test_bad_files_are_refused_clearly(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    np.save(bad / "plain.npy", np.zeros((3, 30)))
    with pytest.raises(UniFucGraspImportError, match="HandDataset layout"):
        read_ufg_file(bad / "plain.npy")
    data = np.empty(2, dtype=object)
    data[0] = {"obj_class": "mug", "obj_name": "m", "hand_name": "allegro", "rtj_length": 23}
    data[1] = {"rtj": np.zeros((1, 30))}
    np.save(bad / "other.npy", data, allow_pickle=True)
    with pytest.raises(UniFucGraspImportError, match="not one of UniFucGrasp"):
        read_ufg_file(bad / "other.npy")
    class Boom:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    evil = np.empty(2, dtype=object)
    evil[0], evil[1] = Boom(), {"rtj": np.zeros((1, 30))}
    np.save(bad / "evil.npy", evil, allow_pickle=True)
    with pytest.raises(UniFucGraspImportError, match="refusing"):
        read_ufg_file(bad / "evil.npy")
    (bad / "text.npy").write_text("hello")
    with pytest.raises(UniFucGraspImportError, match="not a .npy"):
        read_ufg_file(bad / "text.npy")


def test_cli_import(exports, tmp_path, capsys, monkeypatch):
    from server.cli import main
    from server.core.config import get_settings

    monkeypatch.setenv("UFG_DATA_DIR", str(tmp_path / "data"))
    get_settings(fresh=True)
    try:
        url = f"sqlite:///{tmp_path / 'cli.sqlite3'}"
        engine = make_engine(url)
        upgrade(engine)
        root = tmp_path / "theirs"
        for hand in HANDS:
            shutil.copytree(exports[hand].out_dir, root / hand)
        assert main(["import", "unifucgrasp", str(root), "--hand", "hnu", "--db", url]) == 0
        out = json.loads(capsys.readouterr().out)
        assert len(out["imported"]) == exports["hnu"].rows and out["max_tip_residual_mm"] < 1.0
        assert main(["import", "unifucgrasp", str(root), "--db", url]) == 0  # the other two hands, registered
        out = json.loads(capsys.readouterr().out)
        assert len(out["imported"]) == exports["shadow"].rows + exports["inspire"].rows
        with session_scope(engine, readonly=True) as s:
            for hand in HANDS:
                assert q.list_grasps(s, hand=hand, status="imported").total == exports[hand].rows
                imported = q.grasp_filter(hand=hand, source="imported")  # what `ufg export --source imported` takes
                n = s.scalar(q.joined_grasps([sa.func.count(Grasp.id)]).where(*imported))
                assert n == exports[hand].rows, "their grasps count as imported for exports and stats"
        assert main(["import", "unifucgrasp", str(tmp_path / "missing"), "--db", url]) == 2
        assert "not a folder" in capsys.readouterr().err
        engine.dispose()
    finally:
        get_settings(fresh=True)


def test_manifest_reports_residuals(exports):
    for hand in HANDS:
        extra = exports[hand].manifest["unifucgrasp"]
        assert extra["joint_conversion"] == ("fingertip_fit" if hand == "inspire" else "by_name")
        assert extra["pose_frames_in"] == {
            "palm": exports[hand].rows + len(exports[hand].manifest["skipped"])
        }
        summary = extra["tip_residual_summary_mm"]
        assert 0 <= summary["mean"] <= summary["max"] < 3.0
        assert read_manifest(exports[hand].out_dir)["unifucgrasp"]["rtj_length"] == THEIR_LENGTH[THEIR[hand]]


def test_frames_between_our_models_and_theirs():
    """Shadow and HNU: our models are their kinematics (joint anchors within 0.1 mm RMS once the root is placed).
    Inspire: their URDF is another build, so the stored fingertip calibration places their root; on postures it
    was not fitted on it keeps the fingertips far closer than the joint-anchor fit alone, and re-running the
    calibration from the joint anchors improves the fingertips the same way."""
    from dataclasses import replace

    from server.robots.unifucgrasp import THEIR_HANDS, HandBridge, bridge_for

    for hand in ("shadow", "hnu"):
        assert bridge_for(hand).alignment_rms_mm < 0.1 and not bridge_for(hand).calibrated
    stored = bridge_for("inspire")
    anchors = HandBridge(replace(THEIR_HANDS["inspire"], calibration=None))
    assert stored.calibrated and not anchors.calibrated
    held_out = stored.sample_postures(12, seed=7, at_rest=0.3)
    mean = {
        name: float(np.mean([b.to_theirs(p).max_residual_mm for p in held_out]))
        for name, b in (("stored", stored), ("anchors", anchors))
    }
    assert mean["stored"] < 1.5 and mean["anchors"] > 3 * mean["stored"], mean
    before, after = anchors.calibrate(anchors.sample_postures(6, seed=3, at_rest=0.3), iterations=2)
    assert after < 0.6 * before
