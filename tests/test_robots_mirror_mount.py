"""Left hands by mirroring, and the six virtual base joints (pure math + simulation).

Mirroring: the left variant compiles with the same DoF, its fingertips in palm coordinates are the right hand's
reflected across the palm's sagittal plane ((x, y, z) -> (x, -y, z)) at the same joint values, mesh winding stays
outward (positive volumes), and hinge axes flip so equal joint values give the mirrored motion.
Base pose math: (R, T) -> six joint targets -> (R, T) round trips, stays continuous through a rotation sequence and
near gimbal lock, and matches MuJoCo's own kinematics of the mounted joints.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from server.robots import (
    BASE_JOINT_NAMES,
    base_joints_to_pose,
    compile_hand,
    fingertip_positions,
    load_hand,
    mirror_hand,
    mount_on_base,
    palm_pose_in_world,
    pose_to_base_joints,
)
from server.robots.base_pose import euler_xyz_to_matrix, matrix_to_euler_xyz
from server.robots.description import quat_to_matrix
from server.robots.loader import BUNDLED_HANDS_DIR
from server.robots.validate import check_hand
from tests.conftest import require_shared

RNG = np.random.default_rng(7)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def tips_in_palm(desc, model, qpos) -> dict[str, np.ndarray]:
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    R, p = palm_pose_in_world(model, desc.palm, qpos)
    return {f: R.T @ (x - p) for f, x in fingertip_positions(model, data, desc).items()}


def random_joint_values(desc, model, rng) -> np.ndarray:
    q = model.qpos0.copy()
    for name, (lo, hi) in zip(desc.joint_names, desc.limits, strict=True):
        jid = model.joint(name).id
        q[model.jnt_qposadr[jid]] = rng.uniform(lo, hi)
    return q


def signed_mesh_volumes(model) -> np.ndarray:
    out = []
    for i in range(model.nmesh):
        v = model.mesh_vert[model.mesh_vertadr[i] : model.mesh_vertadr[i] + model.mesh_vertnum[i]]
        f = model.mesh_face[model.mesh_faceadr[i] : model.mesh_faceadr[i] + model.mesh_facenum[i]]
        out.append(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)
    return np.array(out)


@pytest.fixture(scope="module")
def shadow_real(tmp_path_factory):
    """The real Menagerie Shadow hand, imported once into a module store."""
    from server.core.config import get_settings
    from server.robots import import_hand

    path = require_shared("hands", "shadow_hand_menagerie", "right_hand.xml")
    mp = pytest.MonkeyPatch()
    mp.setenv("UFG_DATA_DIR", str(tmp_path_factory.mktemp("ufg")))
    get_settings(fresh=True)
    desc = import_hand(path, "shadow_real").desc
    yield desc
    mp.undo()
    get_settings(fresh=True)


def mirrored_pairs():
    names = [d.name for d in sorted(BUNDLED_HANDS_DIR.iterdir()) if (d / "hand.toml").is_file()]
    return names


@pytest.mark.shared
def test_mirrored_real_shadow_fingertips_are_mirror_images(shadow_real):
    right = shadow_real
    left = mirror_hand(right)
    assert (
        left.name == "shadow_real_left" and left.handedness == "left" and left.mirrored_from == "shadow_real"
    )
    mr, ml = compile_hand(right), compile_hand(left)
    assert ml.nq == mr.nq and ml.nu == mr.nu and left.dof == right.dof
    assert check_hand(left, ml).ok
    for _ in range(3):
        q = random_joint_values(right, mr, RNG)
        tr, tl = tips_in_palm(right, mr, q), tips_in_palm(left, ml, q)
        for f in tr:
            np.testing.assert_allclose(tl[f], tr[f] * [1, -1, 1], atol=1e-9)
    # same palm frame pose in the world at rest; meshes still wound outwards (positive volume)
    Rr, pr = palm_pose_in_world(mr, right.palm)
    Rl, pl = palm_pose_in_world(ml, left.palm)
    np.testing.assert_allclose(pl, pr, atol=1e-9)
    np.testing.assert_allclose(Rl, Rr, atol=1e-9)
    assert np.all(signed_mesh_volumes(ml) > 0)
    np.testing.assert_allclose(ml.body_mass, mr.body_mass, rtol=1e-6)


@pytest.mark.shared
def test_mirrored_shadow_matches_menagerie_left_hand(shadow_real):
    """Our mirrored right hand against the Menagerie's own left hand: same fingertip layout in palm coordinates."""
    from server.robots.detect import detect_hand
    from server.robots.model import compile_spec

    left_model = compile_spec(
        mujoco.MjSpec.from_file(str(require_shared("hands", "shadow_hand_menagerie", "left_hand.xml")))
    )
    det = detect_hand(left_model)
    assert det.handedness == "left"
    data = mujoco.MjData(left_model)
    mujoco.mj_kinematics(left_model, data)
    R, p = palm_pose_in_world(left_model, det.palm)
    ours = mirror_hand(shadow_real)
    mo = compile_hand(ours)
    do = mujoco.MjData(mo)
    mujoco.mj_kinematics(mo, do)
    Ro, po = palm_pose_in_world(mo, ours.palm)
    for spec in det.fingers.values():
        theirs = R.T @ (data.body(spec.tip).xpos - p)
        mine = Ro.T @ (do.body(spec.tip.replace("lh_", "rh_")).xpos - po)
        np.testing.assert_allclose(mine, theirs, atol=2e-3)


@pytest.mark.parametrize("name", mirrored_pairs())
def test_bundled_hands_mirror(name):
    right = load_hand(name)
    left = load_hand(f"{name}_left")
    assert left.mirrored_from == name and left.handedness == "left"
    mr, ml = compile_hand(right), compile_hand(left)
    assert (ml.nq, ml.nu) == (mr.nq, mr.nu)
    assert check_hand(left, ml).ok, check_hand(left, ml).errors
    q = random_joint_values(right, mr, RNG)
    tr, tl = tips_in_palm(right, mr, q), tips_in_palm(left, ml, q)
    for f in tr:
        np.testing.assert_allclose(tl[f], tr[f] * [1, -1, 1], atol=1e-9)
    # the left hand mounts too; at zero base joints its palm frame is the world frame
    mounted = mount_on_base(left)
    model = mounted.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    R, T = mounted.palm_pose(model, data)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T, np.zeros(3), atol=1e-9)


def test_mirror_twice_is_refused():
    left = load_hand(f"{mirrored_pairs()[0]}_left")
    with pytest.raises(ValueError, match="already"):
        mirror_hand(left)


# ---------------------------------------------------------------------------------------------------------------
# base pose math
# ---------------------------------------------------------------------------------------------------------------


def test_base_pose_round_trip():
    for _ in range(200):
        R, T = random_rotation(RNG), RNG.normal(size=3)
        q = pose_to_base_joints(R, T)
        R2, T2 = base_joints_to_pose(q)
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(T2, T)
    R0 = random_rotation(RNG)
    R = random_rotation(RNG)
    R2, _ = base_joints_to_pose(pose_to_base_joints(R, np.zeros(3), rest_R=R0), rest_R=R0)
    np.testing.assert_allclose(R2, R, atol=1e-9)


def test_base_targets_continuous_along_a_trajectory_and_through_gimbal_lock():
    # a palm spinning twice about world z, then pitching through b = pi/2: targets never jump
    t = np.linspace(0, 1, 400)
    Rs = np.array([euler_xyz_to_matrix([0.2, 1.45 + 0.25 * np.sin(6 * s), 4 * np.pi * s]) for s in t])
    q = pose_to_base_joints(Rs, np.zeros((len(t), 3)))
    assert np.max(np.abs(np.diff(q[:, 3:], axis=0))) < 0.5
    for k in range(len(t)):
        np.testing.assert_allclose(base_joints_to_pose(q[k])[0], Rs[k], atol=1e-7)
    assert q[-1, 5] > 3 * np.pi  # unwrapped, not folded back into (-pi, pi]
    locked = euler_xyz_to_matrix([0.3, np.pi / 2, 0.5])
    angles = matrix_to_euler_xyz(locked, previous=np.array([0.0, 1.5, 0.5]))
    np.testing.assert_allclose(euler_xyz_to_matrix(angles), locked, atol=1e-9)
    assert angles[2] == pytest.approx(0.5)


def test_mounted_joint_kinematics_match_the_math():
    desc = load_hand(mirrored_pairs()[0])
    rest = np.array([0.9238795, 0.0, 0.3826834, 0.0])
    mounted = mount_on_base(desc, rest_quat=rest)
    model = mounted.compile()
    data = mujoco.MjData(model)
    assert list(mounted.base_joints) == list(BASE_JOINT_NAMES)
    assert [model.actuator(a).name for a in mounted.base_actuators] == [f"{n}_act" for n in BASE_JOINT_NAMES]
    for _ in range(20):
        R, T = random_rotation(RNG), RNG.normal(scale=0.2, size=3)
        q = mounted.base_targets(R, T)
        data.qpos[:] = model.qpos0
        for name, value in zip(mounted.base_joints, q, strict=True):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = value
        mujoco.mj_kinematics(model, data)
        Rp, Tp = mounted.palm_pose(model, data)
        np.testing.assert_allclose(Tp, T, atol=1e-9)
        np.testing.assert_allclose(Rp, R, atol=1e-9)
        np.testing.assert_allclose(data.body("base").xpos, T, atol=1e-9)
    # gains scale with the hand's inertia; gravity compensation on every hand body
    assert np.all(mounted.base_kp > 0) and np.all(mounted.base_damping > 0)
    assert np.all(model.body_gravcomp[model.body("base").id :] == 1.0)


def test_mount_into_an_existing_scene_with_prefix():
    desc = load_hand(mirrored_pairs()[0])
    scene = mujoco.MjSpec()
    scene.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    mounted = mount_on_base(desc, scene, prefix="r/", gravity_compensation=False)
    model = mounted.compile()
    assert model.geom("table").id >= 0
    assert model.joint("r/base_x").id >= 0 and model.body("r/base").id >= 0
    assert all(model.joint(j).id >= 0 for j in mounted.joint_names)
    assert all(model.actuator(a).id >= 0 for a in mounted.actuator_names)
    assert mounted.joint_names[0] == "r/" + desc.joint_names[0]
    assert model.body_gravcomp[model.body("r/base").id] == 0.0


ODD_HAND = """<mujoco model="odd">
  <compiler angle="degree" eulerseq="zyx"/>
  <asset><mesh name="wedge" file="wedge.stl" scale="0.001 0.001 0.001"/></asset>
  <worldbody>
    <body name="root" pos="0.1 0.2 0.3" euler="10 20 30">
      <body name="palm" axisangle="1 1 0 25">
        <inertial pos="0.01 0 0.02" mass="0.2" fullinertia="2e-4 2.5e-4 3e-4 1e-5 2e-5 3e-5"/>
        <geom type="box" size="0.03 0.01 0.04"/>
        <geom type="mesh" mesh="wedge" pos="0.01 -0.005 0.02" xyaxes="0 1 0 -1 0 1"/>
        <body name="index_base" pos="0.015 0.002 0.045" zaxis="0.1 0.2 1">
          <joint name="index_mcp" axis="1 0.2 0" range="0 80"/>
          <geom type="capsule" fromto="0 0 0 0.005 0 0.04" size="0.007"/>
          <body name="index_tip" pos="0.005 0 0.04" quat="0.9 0.1 0.3 0.1"><geom size="0.006"/></body>
        </body>
        <body name="thumb_base" pos="0.03 -0.02 0.0" euler="0 40 10">
          <joint name="thumb_j" axis="0 1 0.3" range="0 60"/>
          <joint name="thumb_slide" type="slide" axis="0.2 0 1" range="0 0.01"/>
          <geom type="capsule" fromto="0 0 0 0 -0.02 0.04" size="0.008"/>
          <site name="thumb_tip" pos="0 -0.02 0.04"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="a1" joint="index_mcp" ctrlrange="0 1.3"/>
    <position name="a2" joint="thumb_j" ctrlrange="0 1"/>
    <position name="a3" joint="thumb_slide" ctrlrange="0 0.01"/>
  </actuator>
</mujoco>"""

ODD_TOML = """[hand]
name = "odd"
model = "odd.xml"
joints = ["index_mcp", "thumb_j", "thumb_slide"]
[palm]
body = "palm"
pos = [0.0, 0.003, 0.02]
quat_wxyz = [0.9, 0.1, -0.2, 0.3]
[fingers.index]
joints = ["index_mcp"]
tip = "index_tip"
[fingers.thumb]
joints = ["thumb_j", "thumb_slide"]
tip = "thumb_tip"
tip_kind = "site"
[actuators]
names = ["a1", "a2", "a3"]
"""


def test_mirror_handles_every_orientation_form_meshes_and_full_inertia(tmp_path):
    import trimesh

    wedge = trimesh.Trimesh(
        vertices=[[0, 0, 0], [20, 0, 0], [0, 10, 0], [0, 0, 30], [5, 5, 5]],
        faces=[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 4], [1, 4, 3], [2, 3, 4]],
    )
    wedge.fix_normals()
    wedge.export(tmp_path / "wedge.stl")
    (tmp_path / "odd.xml").write_text(ODD_HAND)
    (tmp_path / "hand.toml").write_text(ODD_TOML)
    right = load_hand(tmp_path, validate=False)
    left = mirror_hand(right)
    mr, ml = compile_hand(right), compile_hand(left)
    Rr, pr = palm_pose_in_world(mr, right.palm)
    np.testing.assert_allclose(palm_pose_in_world(ml, left.palm)[1], pr, atol=1e-12)
    n = Rr[:, 1]
    reflect = np.eye(3) - 2 * np.outer(n, n)

    def world_points(model, qpos):
        data = mujoco.MjData(model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        pts = [
            data.xpos[1:].copy(),
            data.geom_xpos.copy(),
            data.site_xpos.copy(),
            data.xipos[model.body_mass > 0],
        ]
        g = 1  # the wedge mesh geom
        v = model.mesh_vert[: model.mesh_vertnum[0]]
        pts.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
        return np.concatenate(pts)

    for q in ([0.0, 0.0, 0.0], [1.0, 0.7, 0.008]):
        a = world_points(mr, np.array(q))
        b = world_points(ml, np.array(q))
        mirrored = (a - pr) @ reflect.T + pr
        d = np.linalg.norm(mirrored[:, None, :] - b[None, :, :], axis=-1).min(axis=1)
        assert d.max() < 1e-9
    assert signed_mesh_volumes(ml)[0] > 0
    # inertia is a mirror image too: same principal moments, same mass
    np.testing.assert_allclose(np.sort(ml.body_inertia, axis=1), np.sort(mr.body_inertia, axis=1), rtol=1e-9)
