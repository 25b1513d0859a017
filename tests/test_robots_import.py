"""Importing the real hands in ../shared/data/hands and refusing bad input (issue 2).

Each real hand (Shadow Menagerie MJCF, Inspire robosuite MJCF, HNU URDF with /home/cxc/... mesh paths, Allegro with
four fingers) is imported into a fresh store: the detected fingers, fingertips and palm are asserted by name,
`hands check` passes, and the hand mounted on the six virtual joints reaches a commanded palm pose in simulation.
Every bad input raises its own UserError and leaves nothing in the store.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import mujoco
import numpy as np
import pytest

from server.core.config import get_settings
from server.errors import UserError
from server.robots import (
    HandExistsError,
    HandModelError,
    ImportRejectedError,
    MeshNotFoundError,
    check_hand,
    compile_hand,
    import_hand,
    load_hand,
    mount_on_base,
)
from server.robots.base_pose import euler_xyz_to_matrix
from tests.conftest import require_shared

# name -> (source path in shared/data/hands, DoF, actuators, palm body, {finger: (tip body, first joint, n joints)}).
# Every one of these tip bodies sits on a joint (its origin is the DIP joint), so the importer adds a fingertip pad
# "<finger>_tip" at the distal end of its geometry: a site in MJCF, a fixed child link in URDF.
REAL_HANDS = {
    "shadow_menagerie": (
        ("shadow_hand_menagerie", "right_hand.xml"), 24, 20, "rh_palm",
        {"thumb": ("rh_thdistal", "rh_THJ5", 5), "index": ("rh_ffdistal", "rh_FFJ4", 4),
         "middle": ("rh_mfdistal", "rh_MFJ4", 4), "ring": ("rh_rfdistal", "rh_RFJ4", 4),
         "little": ("rh_lfdistal", "rh_LFJ5", 5)},
    ),
    "inspire_robosuite": (
        ("inspire_hand_robosuite", "inspire_right_hand.xml"), 12, 12, "r_palm",
        {"thumb": ("r_thumb_distal", "joint_r_thumb_proximal_1", 4),
         "index": ("r_index_distal", "joint_r_index_proximal", 2),
         "middle": ("r_middle_distal", "joint_r_middle_proximal", 2),
         "ring": ("r_ring_distal", "joint_r_ring_proximal", 2),
         "little": ("r_pinky_distal", "joint_r_pinky_proximal", 2)},
    ),
    "hnu_urdf": (
        ("hnu_hand_unifucgrasp", "hunan_hand.urdf"), 20, 20, "plam_link",
        {"thumb": ("th_dis_link", "th_ankle_joint", 4), "index": ("in_dis_link", "in_ankle_joint", 4),
         "middle": ("mi_dis_link", "mi_ankle_joint", 4), "ring": ("ri_dis_link", "ri_ankle_joint", 4),
         "little": ("li_dis_link", "li_ankle_joint", 4)},
    ),
    "allegro": (
        ("allegro_hand_menagerie", "right_hand.xml"), 16, 16, "palm",
        {"thumb": ("th_tip", "thj0", 4), "index": ("ff_tip", "ffj0", 4), "middle": ("mf_tip", "mfj0", 4),
         "ring": ("rf_tip", "rfj0", 4)},
    ),
}  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One fresh UFG_DATA_DIR for the module, with every real hand imported once."""
    data = tmp_path_factory.mktemp("ufg-data")
    mp = pytest.MonkeyPatch()
    mp.setenv("UFG_DATA_DIR", str(data))
    get_settings(fresh=True)
    results = {}
    for name, (src, *_rest) in REAL_HANDS.items():
        path = require_shared("hands", *src)
        results[name] = import_hand(path, name)
    yield results
    mp.undo()
    get_settings(fresh=True)


def store_entries() -> list[str]:
    root = get_settings().hand_store
    return sorted(os.listdir(root)) if root.is_dir() else []


@pytest.mark.shared
@pytest.mark.parametrize("name", list(REAL_HANDS))
def test_real_hand_detected_fingers_and_tips(store, name):
    _, dof, n_act, palm_body, fingers = REAL_HANDS[name]
    desc = store[name].desc
    assert desc.dof == dof and desc.n_actuators == n_act
    assert desc.handedness == "right"
    assert desc.palm.body == palm_body
    assert list(desc.fingers) == list(fingers)
    model = compile_hand(desc)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for f, (tip_body, first, count) in fingers.items():
        spec = desc.fingers[f]
        assert spec.tip == f"{f}_tip", f
        assert spec.joints[0] == first, f
        assert len(spec.joints) == count, f
        if spec.tip_kind == "site":
            assert model.body(model.site(spec.tip).bodyid[0]).name == tip_body
            pad = data.site(spec.tip).xpos
        else:
            assert model.body(model.body(spec.tip).parentid[0]).name == tip_body
            pad = data.body(spec.tip).xpos
        assert spec.tip_kind == ("body" if name == "hnu_urdf" else "site")
        # the pad is at the distal end, 2-6 cm beyond the finger's last joint
        assert 0.02 < np.linalg.norm(pad - data.xanchor[model.joint(spec.joints[-1]).id]) < 0.06, f
    # the stored hand is self-contained and loads by name
    again = load_hand(name)
    assert again.model_path.is_relative_to(get_settings().hand_store / name)
    assert (get_settings().hand_store / name / "hand.toml").read_text().count("[fingers.") == len(fingers)


@pytest.mark.shared
@pytest.mark.parametrize("name", list(REAL_HANDS))
def test_real_hand_check_passes(store, name):
    desc = load_hand(name)
    report = check_hand(desc, compile_hand(desc))
    assert report.ok, report.errors
    assert report.info["coupling_rank"] == desc.n_actuators
    local = report.info["fingertips_in_palm_frame"]
    assert all(local[f][0] > 0 for f in local if f != "thumb")  # fingers distal of the palm centre


@pytest.mark.shared
@pytest.mark.parametrize("name", list(REAL_HANDS))
def test_real_hand_mounts_and_reaches_commanded_base_pose(store, name):
    desc = load_hand(name)
    mounted = mount_on_base(desc)
    model = mounted.compile()
    data = mujoco.MjData(model)
    assert model.nq == desc.dof + 6
    assert [model.joint(j).name for j in mounted.base_joints] == list(mounted.base_joints)
    R_goal = euler_xyz_to_matrix([0.4, -0.3, 1.1])
    T_goal = np.array([0.05, -0.1, 0.25])
    q6 = mounted.base_targets(R_goal, T_goal)
    for act, q in zip(mounted.base_actuators, q6, strict=True):
        data.ctrl[model.actuator(act).id] = q
    for a in mounted.actuator_names:  # hold the fingers at their rest pose (clipped into range)
        aid = model.actuator(a).id
        data.ctrl[aid] = (
            np.clip(0.0, *model.actuator_ctrlrange[aid]) if model.actuator_ctrllimited[aid] else 0.0
        )
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    R, T = mounted.palm_pose(model, data)
    assert np.linalg.norm(T - T_goal) < 2e-3
    angle = np.degrees(np.arccos(np.clip((np.trace(R_goal.T @ R) - 1) / 2, -1, 1)))
    assert angle < 1.0


@pytest.mark.shared
def test_hnu_urdf_repairs_absolute_paths_and_gets_servos(store):
    result = store["hnu_urdf"]
    assert any("/home/cxc/" in r and "found by basename" in r for r in result.repairs)
    assert any("position servos" in r for r in result.repairs)
    text = (result.path / "hunan_hand.urdf").read_text()
    assert "/home/cxc" not in text and 'filename="meshes/plam_link.STL"' in text
    desc = result.desc
    assert desc.generated_actuators is not None and desc.actuator_names[0] == "th_ankle_joint_act"
    np.testing.assert_allclose(desc.coupling, np.eye(20))
    model = compile_hand(desc)
    assert model.ngeom > 21  # visual geoms kept next to the collision geoms (discardvisual off)
    assert any("placeholders" in w for w in result.warnings)


@pytest.mark.shared
def test_hnu_generated_servos_are_stable_and_track(store):
    desc = store["hnu_urdf"].desc
    model = compile_hand(desc)
    model.opt.disableflags |= (
        mujoco.mjtDisableBit.mjDSBL_CONTACT
    )  # servo tracking alone, no finger collisions
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    targets = rng.uniform(-0.8, 0.8, size=model.nu)
    data.ctrl[:] = targets
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    qadr = [model.jnt_qposadr[model.joint(j).id] for j in desc.generated_actuators.joints]
    np.testing.assert_allclose(data.qpos[qadr], targets, atol=0.02)
    assert np.max(np.abs(data.qvel)) < 0.05


@pytest.mark.shared
def test_shadow_coupling_from_tendons(store):
    desc = store["shadow_menagerie"].desc
    j1, j2 = desc.joint_index("rh_FFJ1"), desc.joint_index("rh_FFJ2")
    a = desc.actuator_names.index("rh_A_FFJ0")
    assert desc.coupling[j1, a] == pytest.approx(0.5) and desc.coupling[j2, a] == pytest.approx(0.5)
    assert desc.coupling[desc.joint_index("rh_FFJ3"), desc.actuator_names.index("rh_A_FFJ3")] == 1.0


@pytest.mark.shared
def test_zip_import_of_real_hnu(tmp_path, ufg_env):
    src = require_shared("hands", "hnu_hand_unifucgrasp")
    archive = tmp_path / "hnu.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.write(src / "hunan_hand.urdf", "hnu/hunan_hand.urdf")
        for mesh in sorted((src / "meshes").iterdir()):
            zf.write(mesh, f"hnu/meshes/{mesh.name}")
    result = import_hand(archive, "hnu_zip")
    assert result.desc.dof == 20 and set(result.desc.fingers) == {
        "thumb",
        "index",
        "middle",
        "ring",
        "little",
    }
    assert store_entries() == ["hnu_zip"]


@pytest.mark.shared
def test_finger_and_tip_overrides(ufg_env):
    path = require_shared("hands", "allegro_hand_menagerie", "right_hand.xml")
    result = import_hand(path, "allegro_custom", fingers={"index": ["ffj1", "ffj2", "ffj3"]},
                         tips={"index": "ff_distal", "thumb": "th_distal"})  # fmt: skip
    desc = result.desc
    assert desc.fingers["index"].joints == ["ffj1", "ffj2", "ffj3"]
    assert desc.fingers["index"].tip == "ff_distal" and desc.fingers["thumb"].tip == "th_distal"
    assert desc.fingers["index"].tip_kind == "body"


# ---------------------------------------------------------------------------------------------------------------
# bad input: a specific error each, nothing written
# ---------------------------------------------------------------------------------------------------------------

BOX_HAND = """<mujoco model="box_hand">
  <compiler angle="radian"/>
  <worldbody>
    <body name="palm">
      <geom type="box" size="0.04 0.01 0.05"/>
      {fingers}
    </body>
  </worldbody>
</mujoco>"""


def assert_store_empty() -> None:
    assert store_entries() == []


def test_malformed_xml(tmp_path, ufg_env):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body name='a'></worldbody></mujoco>")
    with pytest.raises(HandModelError, match="malformed XML") as err:
        import_hand(bad, "bad")
    assert err.value.code == "malformed_xml"
    assert_store_empty()


def test_malformed_xml_inside_a_zip(tmp_path, ufg_env):
    archive = tmp_path / "bad.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("hand/robot.xml", "<mujoco><worldbody><body name='a'><geom size='1'/></worldbody>")
    with pytest.raises(HandModelError, match="robot.xml: malformed XML"):
        import_hand(archive, "bad")
    assert_store_empty()


def test_missing_mesh(tmp_path, ufg_env):
    xml = tmp_path / "hand.xml"
    xml.write_text(BOX_HAND.replace("{fingers}", """<body name="ff" pos="0 0 0.06"><joint name="j"/>
        <geom type="mesh" mesh="link"/></body>""").replace("<worldbody>", """<asset><mesh name="link"
        file="package://robot/meshes/link.stl"/></asset><worldbody>"""))  # fmt: skip
    with pytest.raises(MeshNotFoundError, match="link.stl"):
        import_hand(xml, "nomesh")
    assert_store_empty()


def test_zip_slip(tmp_path, ufg_env):
    archive = tmp_path / "evil.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("hand/hand.xml", BOX_HAND.replace("{fingers}", ""))
        zf.writestr("../../outside.txt", "escaped")
    with pytest.raises(ImportRejectedError, match="escapes") as err:
        import_hand(archive, "evil")
    assert err.value.code == "zip_slip"
    assert not (tmp_path.parent / "outside.txt").exists()
    assert_store_empty()


def test_archive_over_size_cap(tmp_path, ufg_env, monkeypatch):
    archive = tmp_path / "big.zip"
    with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(
            "hand.xml",
            BOX_HAND.replace("{fingers}", '<body name="f"><joint name="j"/><geom size="0.01"/></body>'),
        )
        zf.writestr(
            "padding.bin", b"\0" * 200_000
        )  # compresses to almost nothing: the unpacked size is what counts
    monkeypatch.setenv("UFG_MAX_UPLOAD_BYTES", "100000")
    get_settings(fresh=True)
    assert archive.stat().st_size < 100_000
    with pytest.raises(ImportRejectedError, match="100000") as err:
        import_hand(archive, "big")
    assert err.value.code == "too_large"
    assert_store_empty()


def test_no_movable_joints(tmp_path, ufg_env):
    xml = tmp_path / "rigid.xml"
    xml.write_text(BOX_HAND.replace("{fingers}", '<body name="f" pos="0 0 0.06"><geom size="0.01"/></body>'))
    with pytest.raises(ImportRejectedError, match="no movable") as err:
        import_hand(xml, "rigid")
    assert err.value.code == "no_joints"
    assert_store_empty()


def test_name_taken_unless_force(tmp_path, ufg_env):
    xml = tmp_path / "two.xml"
    xml.write_text(BOX_HAND.replace("{fingers}", """
      <body name="index_proximal" pos="0.02 0 0.05"><joint name="index_j" axis="1 0 0" range="0 1.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
        <body name="index_tip" pos="0 0 0.04"><geom size="0.008"/></body></body>
      <body name="thumb_proximal" pos="0.04 -0.02 0.0" euler="0 0.8 0"><joint name="thumb_j" axis="1 0 0" range="0 1.2"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
        <body name="thumb_tip" pos="0 0 0.04"><geom size="0.008"/></body></body>"""))  # fmt: skip
    first = import_hand(xml, "two")
    assert set(first.desc.fingers) == {"index", "thumb"}
    assert first.desc.generated_actuators is not None  # no actuators in the file: servos were generated
    with pytest.raises(HandExistsError):
        import_hand(xml, "two")
    again = import_hand(xml, "two", force=True)
    assert again.path == first.path and store_entries() == ["two"]
    with pytest.raises(HandExistsError, match="bundled"):
        import_hand(xml, "shadow", force=True)
    assert store_entries() == ["two"]


def test_bad_overrides(tmp_path, ufg_env):
    path = require_shared("hands", "allegro_hand_menagerie", "right_hand.xml")
    with pytest.raises(ImportRejectedError, match="not a movable joint"):
        import_hand(path, "x", fingers={"index": ["nope"]})
    with pytest.raises(ImportRejectedError, match="neither a site nor a body"):
        import_hand(path, "x", tips={"index": "nope"})
    with pytest.raises(ImportRejectedError, match="unknown finger"):
        import_hand(path, "x", fingers={"sixth": ["ffj0"]})
    assert_store_empty()


def test_glb_mesh_converted_and_absolute_path_resolved(tmp_path, ufg_env):
    import trimesh

    folder = tmp_path / "glbhand"
    (folder / "parts").mkdir(parents=True)
    trimesh.creation.box(extents=(0.016, 0.016, 0.04)).export(folder / "parts" / "link.glb")
    (folder / "hand.xml").write_text(BOX_HAND.replace("<worldbody>", """<asset>
        <mesh name="link" file="/home/someone/robot/meshes/link.glb"/></asset><worldbody>""").replace("{fingers}", """
        <body name="index_link" pos="0 0 0.06"><joint name="index_j" axis="1 0 0" range="0 1.5"/>
          <geom type="mesh" mesh="link" pos="0 0 0.02"/>
          <body name="index_tip" pos="0 0 0.04"/></body>"""))  # fmt: skip
    result = import_hand(folder, "glbhand")
    assert any("converted link.glb to OBJ" in r for r in result.repairs)
    assert (result.path / "meshes" / "link.obj").is_file()
    model = compile_hand(result.desc)
    assert model.nmesh == 1 and model.mesh_vertnum[0] >= 8
    assert result.desc.fingers["index"].tip == "index_tip"


def test_every_import_error_is_a_user_error():
    for cls in (HandModelError, MeshNotFoundError, ImportRejectedError, HandExistsError):
        assert issubclass(cls, UserError)


def test_unknown_file_type(tmp_path, ufg_env):
    p = tmp_path / "hand.obj"
    p.write_text("v 0 0 0\n")
    with pytest.raises(ImportRejectedError, match="expected an MJCF"):
        import_hand(p)
    with pytest.raises(ImportRejectedError, match="no such file"):
        import_hand(tmp_path / "missing.urdf")
    assert_store_empty()


def _unused(_: Path) -> None:  # keep Path imported for type readers
    return None


def test_zip_urdf_with_package_uri_dae_mesh_and_fixed_tip_link(tmp_path, ufg_env):
    """A URDF zip as ROS packages ship it: package:// paths, a DAE mesh, a fingertip link on a fixed joint."""
    import trimesh

    dae = trimesh.exchange.dae.export_collada(trimesh.creation.box(extents=(0.016, 0.016, 0.04)))
    inertial = '<inertial><mass value="0.02"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>'
    urdf = f"""<robot name="ros_finger">
  <link name="palm">{inertial}<collision><geometry><box size="0.06 0.02 0.08"/></geometry></collision></link>
  <link name="index_link">{inertial}
    <visual><origin xyz="0 0 0.02"/><geometry><mesh filename="package://ros_finger/meshes/visual/link.dae"/></geometry></visual>
    <collision><origin xyz="0 0 0.02"/><geometry><mesh filename="package://ros_finger/meshes/visual/link.dae"/></geometry></collision>
  </link>
  <link name="index_tip_link">{inertial}</link>
  <link name="thumb_link">{inertial}<collision><origin xyz="0 0 0.02"/><geometry><box size="0.016 0.016 0.04"/></geometry></collision></link>
  <joint name="index_joint" type="revolute"><parent link="palm"/><child link="index_link"/><origin xyz="0.01 0 0.05"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="index_tip_fixed" type="fixed"><parent link="index_link"/><child link="index_tip_link"/><origin xyz="0 0 0.04"/></joint>
  <joint name="thumb_joint" type="revolute"><parent link="palm"/><child link="thumb_link"/><origin xyz="0.035 -0.02 0" rpy="0 0.7 0"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="1.2" effort="1" velocity="1"/></joint>
</robot>"""
    archive = tmp_path / "ros_finger.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("ros_finger/urdf/ros_finger.urdf", urdf)
        zf.writestr("ros_finger/meshes/visual/link.dae", dae)
    result = import_hand(archive)
    assert result.path.name == "ros_finger"
    assert any("converted link.dae to OBJ" in r for r in result.repairs)
    assert any("package://ros_finger/meshes/visual/link.dae" in r for r in result.repairs)
    desc = result.desc
    assert (
        desc.fingers["index"].tip == "index_tip_link"
    )  # the fixed-joint fingertip link survived (fusestatic off)
    assert desc.fingers["thumb"].tip == "thumb_tip"  # thumb_link sits on its joint: a pad link was added
    model = compile_hand(desc)
    assert model.nmesh == 1
    assert check_hand(desc, model).ok


def numbered_hand(order: list[int], thumb_number: int, side: str = "right") -> str:
    """A hand whose fingers are only numbered: finger_<k>; the thumb sits at the radial side, opposed."""
    bodies = []
    s = 1.0 if side == "right" else -1.0
    ys = {0: 0.03 * s, 1: 0.01 * s, 2: -0.01 * s, 3: -0.03 * s}  # index .. little across the palm
    for slot, k in enumerate(order):
        bodies.append(f"""
      <body name="finger_{k}_link1" pos="0 {ys[slot]} 0.09">
        <joint name="finger_{k}_j1" axis="0 1 0" range="-0.2 1.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.007"/>
        <body name="finger_{k}_link2" pos="0 0 0.04">
          <joint name="finger_{k}_j2" axis="0 1 0" range="0 1.6"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.03" size="0.007"/>
          <body name="finger_{k}_end" pos="0 0 0.03"/>
        </body>
      </body>""")
    bodies.append(f"""
      <body name="finger_{thumb_number}_link1" pos="0.02 {0.045 * s} 0.02" xyaxes="0 {s} 0 {-s} 0 {0.3 * s}">
        <joint name="finger_{thumb_number}_j1" axis="0 1 0" range="-0.2 1.2"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.009"/>
        <body name="finger_{thumb_number}_link2" pos="0 0 0.04">
          <joint name="finger_{thumb_number}_j2" axis="0 1 0" range="0 1.2"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.03" size="0.008"/>
          <body name="finger_{thumb_number}_end" pos="0 0 0.03"/>
        </body>
      </body>""")
    return f"""<mujoco model="numbered"><compiler angle="radian"/><worldbody>
    <body name="base_link"><geom type="box" size="0.012 0.045 0.05" pos="0 0 0.04"/>{"".join(bodies)}
    </body></worldbody></mujoco>"""


@pytest.mark.parametrize(
    ("order", "thumb", "side"),
    [
        ([0, 1, 2, 3], 4, "right"),
        ([4, 3, 2, 1], 0, "right"),
        ([2, 0, 3, 1], 4, "right"),
        ([0, 1, 2, 3], 4, "left"),
    ],
)
def test_numbered_fingers_are_labelled_by_geometry(tmp_path, ufg_env, order, thumb, side):
    xml = tmp_path / "numbered.xml"
    xml.write_text(numbered_hand(order, thumb, side))
    result = import_hand(xml, "numbered")
    fingers = result.desc.fingers
    assert fingers["thumb"].joints == [f"finger_{thumb}_j1", f"finger_{thumb}_j2"]
    for label, k in zip(["index", "middle", "ring", "little"], order, strict=True):
        assert fingers[label].joints[0] == f"finger_{k}_j1", label
        assert fingers[label].tip == f"finger_{k}_end"
    assert result.desc.handedness == side
    assert any("by geometry" in n for n in result.notes)
    assert check_hand(result.desc, compile_hand(result.desc)).ok
