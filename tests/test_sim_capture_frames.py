"""Frames of the simulation's captured state.

1. One instant per state: after ``SimSession.step`` the joint values (``SimState.qpos``), the palm and object poses,
   the hand's body poses and the contacts are those of one instant (``mj_step`` alone leaves ``xpos``/contacts one
   substep behind ``qpos``: the state reports the ``qpos`` the last substep started from), and the simulated
   trajectory stays plain ``mj_step``'s, bit for bit.
2. Stored grasps are in the OBJECT frame (``GraspRecord``: base pose = the palm frame's pose relative to the object
   body, contacts in the object frame), checked against the palm and object body poses read from ``MjData``
   directly, on the real YCB mug (imported through ``server.objects``; its origin is not at its bottom, so the scene
   lifts it and the world and object frames differ) and on a bundled object; the record does not change when hand
   and object move together; ``restore_record`` and the viewer's ``stored_grasp_qpos`` put the hand back where it
   was captured, and the lift verdict is unchanged.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import trimesh
from conftest import require_shared
from scipy.spatial.transform import Rotation

from server.grasp import GraspRecord
from server.sim import SimSession, build_scene, lift_test
from server.sim.capture import (
    CaptureError,
    object_to_world,
    record_from_state,
    restore_record,
    world_to_object,
)
from server.sim.grasps import candidate_grasps, find_power_grasp, power_grasp, tabled_pose
from server.viewer.stored import StoredGraspError, stored_grasp_contacts, stored_grasp_palm, stored_grasp_qpos


@pytest.fixture(scope="module")
def inspire_bottle():
    return build_scene("inspire", "bottle_small")


def closing_session(scene, frames: int = 12, substeps: int = 8) -> tuple[SimSession, object, object]:
    """A session whose fingers are closing on the object (moving, in contact): the tabled power grasp's palm pose,
    the actuator targets part-way to closed. Returns ``(session, grasp, state)``."""
    grasp = power_grasp(scene, **tabled_pose(scene))
    session = SimSession(scene)
    session.teleport(grasp.palm_R, grasp.palm_T, grasp.u_open)
    state = None
    for i in range(frames):
        s = (i + 1) / frames
        state = session.step(
            grasp.palm_R, grasp.palm_T, grasp.u_open + s * (grasp.u_close - grasp.u_open), substeps
        )
    return session, grasp, state


def test_step_state_joints_bodies_and_contacts_are_one_instant(inspire_bottle):
    scene = inspire_bottle
    session, _, state = closing_session(scene)
    m, d = scene.model, session.data
    contacts = session.contacts()
    assert len(contacts) >= 2, "the closing fingers should touch the bottle"
    hand_dofs = np.concatenate([scene.base_dof_adr, scene.hand_dof_adr])
    # the hand is moving: one substep of motion is far above the tolerance, so a state one substep off would fail
    assert np.max(np.abs(state.qvel[hand_dofs])) * m.opt.timestep > 1e-7

    fresh = mujoco.MjData(m)
    fresh.qpos[:] = state.qpos
    fresh.eq_active[:] = d.eq_active
    mujoco.mj_kinematics(m, fresh)
    bodies = scene.hand_body_ids
    np.testing.assert_allclose(fresh.xpos[bodies], d.xpos[bodies], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fresh.xquat[bodies], d.xquat[bodies], rtol=0, atol=1e-12)
    R, T = scene.palm_pose(fresh)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1).copy())
    np.testing.assert_allclose(T, state.base_pose[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(quat, state.base_pose[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fresh.xpos[scene.object_body_id], state.object_pose[0], rtol=0, atol=1e-12)
    for name, adr in zip(scene.hand.joint_names, scene.hand_qpos_adr, strict=True):
        assert state.q[name] == fresh.qpos[adr]

    # contacts recomputed from SimState.qpos alone are the session's contacts
    mujoco.mj_collision(m, fresh)
    again = SimSession(scene, data=fresh).contacts()
    assert [c.hand_body for c in again] == [c.hand_body for c in contacts]
    np.testing.assert_allclose([c.pos for c in again], [c.pos for c in contacts], rtol=0, atol=1e-12)
    np.testing.assert_allclose([c.normal for c in again], [c.normal for c in contacts], rtol=0, atol=1e-12)
    # and the contact forces are those of this instant too: a full forward pass from the state's qpos/qvel (and
    # data's controls) gives the same forces (up to the constraint solver's tolerance: its warm start differs)
    fresh.qvel[:], fresh.ctrl[:] = state.qvel, d.ctrl
    fresh.xfrc_applied[:] = d.xfrc_applied
    mujoco.mj_forward(m, fresh)
    forces = np.array([c.normal_force for c in SimSession(scene, data=fresh).contacts()])
    ours = np.array([c.normal_force for c in contacts])
    np.testing.assert_allclose(forces, ours, rtol=1e-9, atol=1e-9)


def test_one_instant_leaves_the_trajectory_unchanged(inspire_bottle):
    """``SimSession.step`` and plain ``mj_step`` with the same targets: bit-identical ``MjData``; the state is the
    instant the last substep started from, one timestep before ``data.qpos``."""
    scene = inspire_bottle
    m = scene.model
    grasp = power_grasp(scene, **tabled_pose(scene))
    ours, plain = SimSession(scene), SimSession(scene)
    for session in (ours, plain):
        session.teleport(grasp.palm_R, grasp.palm_T, grasp.u_open)
    for i in range(10):
        u = grasp.u_open + (i + 1) / 10 * (grasp.u_close - grasp.u_open)
        state = ours.step(grasp.palm_R, grasp.palm_T, u)
        plain.set_targets(grasp.palm_R, grasp.palm_T, u)
        mujoco.mj_step(m, plain.data, nstep=8)
        assert np.array_equal(ours.data.qpos, plain.data.qpos)
        assert np.array_equal(ours.data.qvel, plain.data.qvel)
        assert np.array_equal(ours.data.xpos, plain.data.xpos)
        assert state.time == pytest.approx(ours.data.time - m.opt.timestep, abs=1e-12)
    assert not np.array_equal(state.qpos, ours.data.qpos)  # the fingers moved during the last substep
    # data's kinematics are those of the state's qpos, not of its own
    again = mujoco.MjData(m)
    again.qpos[:], again.qvel[:], again.ctrl[:] = state.qpos, state.qvel, ours.data.ctrl
    mujoco.mj_forward(m, again)
    assert np.array_equal(again.xpos, ours.data.xpos)


def test_state_is_the_same_instant_when_read_later(inspire_bottle):
    """A capture reads ``session.state()`` after the frame (``server.studio.capture``): the same instant as the step's
    state; once someone moves ``data`` (and runs ``mj_forward``) the state follows ``data``."""
    scene = inspire_bottle
    session, grasp, stepped = closing_session(scene, frames=4)
    later = session.state()
    assert np.array_equal(later.qpos, stepped.qpos) and later.time == stepped.time
    assert later.base_pose[0].tolist() == stepped.base_pose[0].tolist()
    d = session.data
    d.qpos[scene.hand_qpos_adr] += 0.01
    mujoco.mj_forward(scene.model, d)
    moved = session.state()
    assert np.array_equal(moved.qpos, d.qpos) and moved.time == d.time
    teleported = session.teleport(grasp.palm_R, grasp.palm_T)
    assert np.array_equal(teleported.qpos, session.data.qpos)
    session.restore(stepped)
    assert np.array_equal(session.state().qpos, stepped.qpos)


# ------------------------------------------------------------------------------------------ object frame


def _mat(quat_wxyz) -> np.ndarray:
    return Rotation.from_quat(np.asarray(quat_wxyz, dtype=float), scalar_first=True).as_matrix()


def _palm_world(scene, data) -> tuple[np.ndarray, np.ndarray]:
    """The palm frame in the world straight from MjData: the palm body's xpos/xmat and the description's offset."""
    body_R = data.xmat[scene.palm_body_id].reshape(3, 3)
    return body_R @ _mat(scene.palm_quat), data.xpos[scene.palm_body_id] + body_R @ scene.palm_pos


def _surface_distance(desc, points: np.ndarray) -> np.ndarray:
    """Distance (m) of object-frame points to the nearest surface of the object's convex collision parts (what
    MuJoCo collides), read from the description's files: per part, the largest signed distance to its hull's face
    planes (0 on the surface, > 0 outside, < 0 inside), its magnitude, the smallest over the parts."""
    best = np.full(len(points), np.inf)
    for path in desc.collision_parts:
        part = trimesh.load(path, force="mesh")
        hull = trimesh.Trimesh(np.asarray(part.vertices) * desc.scale).convex_hull
        normals = hull.face_normals
        offsets = np.einsum("ij,ij->i", normals, hull.triangles[:, 0])
        signed = np.max(points @ normals.T - offsets, axis=1)
        best = np.minimum(best, np.abs(signed))
    return best


def _check_capture(scene, outcome) -> GraspRecord:
    """The checks of a captured grasp (an executed scripted grasp that holds) on ``scene``; returns the record."""
    session = outcome.run.session
    d = session.data
    state, contacts = session.state(), session.contacts()
    assert len(contacts) >= 3
    rec = record_from_state(scene, state, contacts, outcome.quality, outcome.lift, source="scripted")
    assert rec.pose_frame == "palm" and rec.meta["frame"] == "object"

    # the base pose = the palm's pose relative to the object body, both read from MjData
    t_o, R_o = d.xpos[scene.object_body_id], d.xmat[scene.object_body_id].reshape(3, 3)
    R_p, T_p = _palm_world(scene, d)
    np.testing.assert_allclose(rec.base_pos, R_o.T @ (T_p - t_o), rtol=0, atol=1e-12)
    np.testing.assert_allclose(_mat(rec.base_quat_wxyz), R_o.T @ R_p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.meta["object_pose"]["pos"], t_o, rtol=0, atol=0)
    np.testing.assert_allclose(
        rec.meta["object_pose"]["quat_wxyz"], d.xquat[scene.object_body_id], atol=1e-15
    )
    # contacts: MuJoCo's world contact points and normals, in the object frame
    world_pts = np.array([c.pos for c in contacts])
    world_nrm = np.array([c.normal for c in contacts])
    np.testing.assert_allclose(rec.contact_positions, (world_pts - t_o) @ R_o, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.contact_normals, world_nrm @ R_o, rtol=0, atol=1e-12)
    # ... and there they lie on the object's own collision surface (metres, object frame, from its files)
    on_surface = _surface_distance(scene.object_description, rec.contact_positions)
    assert np.all(on_surface < 2e-3 + rec.contact_penetrations), on_surface

    # the viewer: contacts and palm back in the world, qpos whose kinematics are the captured hand and object
    doc = json.loads(json.dumps(rec.to_dict()))
    pts, nrm = stored_grasp_contacts(scene, doc)
    np.testing.assert_allclose(pts, world_pts, rtol=0, atol=1e-12)
    np.testing.assert_allclose(nrm, world_nrm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(stored_grasp_palm(scene, doc)[1], T_p, rtol=0, atol=1e-12)
    shown = mujoco.MjData(scene.model)
    shown.qpos[:] = stored_grasp_qpos(scene, doc)
    mujoco.mj_kinematics(scene.model, shown)
    bodies = np.append(scene.hand_body_ids, scene.object_body_id)
    np.testing.assert_allclose(shown.xpos[bodies], d.xpos[bodies], rtol=0, atol=1e-9)
    np.testing.assert_allclose(shown.xmat[bodies], d.xmat[bodies], rtol=0, atol=1e-9)

    # restore_record: the palm back at the captured world pose, hand and object bodies where they were ...
    placed_session, placed = restore_record(scene, GraspRecord.from_dict(doc), settle_s=0)
    np.testing.assert_allclose(placed.base_pose[0], T_p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_mat(placed.base_pose[1]), R_p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(placed_session.data.xpos[bodies], d.xpos[bodies], rtol=0, atol=1e-9)
    np.testing.assert_allclose(placed_session.data.xmat[bodies], d.xmat[bodies], rtol=0, atol=1e-9)
    # ... and after the default settle the lift verdict is the captured one
    _, restored = restore_record(scene, doc)
    np.testing.assert_allclose(
        restored.base_target, scene.base_targets(R_p, T_p, restored.base_target), atol=1e-9
    )
    again = lift_test(scene, restored)
    assert again.passed == outcome.lift.passed == rec.lift_passed is True, again.reason
    return rec


def _moved_rigidly(scene, session, turn: Rotation, shift: np.ndarray) -> SimSession:
    """A new session with hand and object moved together by the rigid motion ``x -> turn x + shift`` (world)."""
    d = session.data
    moved = SimSession(scene)
    m2 = moved.data
    m2.qpos[:] = session.state().qpos
    m2.ctrl[:] = d.ctrl
    m2.eq_active[:] = d.eq_active
    R_p, T_p = _palm_world(scene, d)
    G = turn.as_matrix()
    m2.qpos[scene.base_qpos_adr] = scene.base_targets(G @ R_p, G @ T_p + shift, d.qpos[scene.base_qpos_adr])
    a = scene.object_qpos_adr
    t_o, q_o = d.xpos[scene.object_body_id], d.xquat[scene.object_body_id]
    m2.qpos[a : a + 3] = G @ t_o + shift
    m2.qpos[a + 3 : a + 7] = (turn * Rotation.from_quat(q_o, scalar_first=True)).as_quat(scalar_first=True)
    mujoco.mj_forward(scene.model, m2)
    R2, T2 = _palm_world(scene, m2)
    np.testing.assert_allclose(T2, G @ T_p + shift, atol=1e-9)  # the base joints did put the palm there
    np.testing.assert_allclose(R2, G @ R_p, atol=1e-9)
    return moved


def _check_frame_invariance(scene, outcome, rec: GraspRecord) -> None:
    """Hand and object turned and moved together: the stored (object-frame) base pose and contacts do not change."""
    moved = _moved_rigidly(
        scene,
        outcome.run.session,
        Rotation.from_euler("zyx", [50, 20, -15], degrees=True),
        np.array([0.1, -0.2, 0.3]),
    )
    contacts = moved.contacts()
    rec2 = record_from_state(scene, moved.state(), contacts, source="scripted")
    assert not np.allclose(rec2.meta["object_pose"]["pos"], rec.meta["object_pose"]["pos"], atol=0.05)
    np.testing.assert_allclose(rec2.base_pos, rec.base_pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_mat(rec2.base_quat_wxyz), _mat(rec.base_quat_wxyz), rtol=0, atol=1e-9)
    assert sorted(rec2.contact_bodies) == sorted(rec.contact_bodies)
    # the collision of the turned meshes agrees to MuJoCo's convex-collision tolerance, not to the last bit
    for p, n in zip(rec.contact_positions, rec.contact_normals, strict=True):
        nearest = np.argmin(np.linalg.norm(rec2.contact_positions - p, axis=1))
        assert np.linalg.norm(rec2.contact_positions[nearest] - p) < 1e-4
        assert np.dot(rec2.contact_normals[nearest], n) > 0.999
    # restored from the moved record, the palm lands at the moved world pose
    _, placed = restore_record(scene, rec2, settle_s=0)
    R_p, T_p = _palm_world(scene, moved.data)
    np.testing.assert_allclose(placed.base_pose[0], T_p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(_mat(placed.base_pose[1]), R_p, rtol=0, atol=1e-9)


@pytest.fixture()
def ycb_mug(ufg_env):
    """The real YCB mug (025_mug MJCF: scan + convex parts) imported through ``server.objects``."""
    from server.objects import import_object

    path = require_shared("objects", "ycb_object_sim", "objects", "ycb", "025_mug.xml")
    # 0.118 kg: the YCB mug's measured mass (the MJCF's density-based body mass is four times that)
    return import_object(path, "mug", name="ycb_mug", mass=0.118).description


def test_capture_on_the_real_ycb_mug_is_in_the_object_frame(ycb_mug):
    scene = build_scene("inspire", ycb_mug)
    # the mug's origin is 3.8 cm above its bottom: the scene lifts it, so world and object frames differ
    assert scene.object_home[2] > 0.03 and ycb_mug.bounds[0, 2] < -0.03
    outcome = find_power_grasp(scene)
    assert outcome.ok, outcome.lift.reason
    rec = _check_capture(scene, outcome)
    # the world-frame numbers (what was stored before) are off the object's surface by its lift (the points on
    # the vertical walls slide along them; the others do not)
    world_pts = np.array([c.pos for c in outcome.run.session.contacts()])
    assert np.max(_surface_distance(ycb_mug, world_pts)) > 0.01
    _check_frame_invariance(scene, outcome, rec)


def test_capture_on_a_bundled_object_is_in_the_object_frame():
    scene = build_scene("inspire", "mug_small")
    outcome = find_power_grasp(scene, candidate_grasps(scene), max_tries=4)
    assert outcome.ok, outcome.lift.reason
    rec = _check_capture(scene, outcome)
    _check_frame_invariance(scene, outcome, rec)


def test_a_record_without_object_pose_sits_on_the_home_pose():
    """An imported grasp has no ``meta["object_pose"]``: its object-frame pose is placed on the object's home."""
    scene = build_scene("inspire", "bottle_small")
    home_pos, home_quat = scene.object_home[:3], scene.object_home[3:]
    palm_R = Rotation.from_euler("xyz", [90, 0, 30], degrees=True).as_matrix()
    rec = GraspRecord(
        hand="inspire",
        hand_version=1,
        object_name="bottle_small",
        joint_names=list(scene.hand.joint_names),
        joint_values=np.zeros(len(scene.hand.joint_names)),
        base_pos=np.array([0.0, -0.09, 0.08]),
        base_quat_wxyz=Rotation.from_matrix(palm_R).as_quat(scalar_first=True),
        actuator_names=list(scene.hand.actuator_names),
        actuator_values=np.zeros(len(scene.hand.actuator_names)),
        contact_positions=np.array([[0.03, 0.0, 0.05]]),
        contact_normals=np.array([[-1.0, 0.0, 0.0]]),
        contact_normal_forces=np.array([1.0]),
        contact_tangent_forces=np.zeros((1, 2)),
        contact_penetrations=np.zeros(1),
        contact_bodies=["index_distal"],
        contact_fingers=["index"],
        source="import",
    )
    R, T = stored_grasp_palm(scene, rec.to_dict())
    np.testing.assert_allclose(T, home_pos + _mat(home_quat) @ rec.base_pos, atol=1e-12)
    np.testing.assert_allclose(R, _mat(home_quat) @ palm_R, atol=1e-12)
    pts, _ = stored_grasp_contacts(scene, rec.to_dict())
    np.testing.assert_allclose(pts[0], home_pos + _mat(home_quat) @ rec.contact_positions[0], atol=1e-12)
    qpos = stored_grasp_qpos(scene, rec.to_dict())
    np.testing.assert_allclose(qpos[scene.object_qpos_adr : scene.object_qpos_adr + 7], scene.object_home)
    _, placed = restore_record(scene, rec, settle_s=0)
    np.testing.assert_allclose(placed.base_pose[0], T, atol=1e-9)


def test_frame_helpers_invert_each_other_and_refuse_bad_poses():
    rng = np.random.default_rng(3)
    for _ in range(20):
        t_o, q_o = rng.normal(size=3), Rotation.random(random_state=rng).as_quat(scalar_first=True)
        p, q = rng.normal(size=3), Rotation.random(random_state=rng).as_quat(scalar_first=True)
        po, qo = world_to_object(t_o, q_o, p, q)
        np.testing.assert_allclose(_mat(qo), _mat(q_o).T @ _mat(q), atol=1e-12)
        back_p, back_q = object_to_world(t_o, q_o, po, qo)
        np.testing.assert_allclose(back_p, p, atol=1e-12)
        np.testing.assert_allclose(_mat(back_q), _mat(q), atol=1e-12)
    with pytest.raises(CaptureError, match="quaternion"):
        world_to_object(np.zeros(3), np.zeros(4), np.zeros(3), [1, 0, 0, 0])
    scene = build_scene("inspire", "bottle_small")
    doc = {"base_pos": [0, 0, 0.2], "base_quat_wxyz": [1, 0, 0, 0], "meta": {"object_pose": {"pos": [0, 0]}}}
    with pytest.raises(StoredGraspError, match="object_pose"):
        stored_grasp_palm(scene, doc)
    doc["meta"]["object_pose"] = {"pos": [0, 0, float("nan")], "quat_wxyz": [1, 0, 0, 0]}
    with pytest.raises(StoredGraspError, match="3 finite numbers"):
        stored_grasp_contacts(scene, doc)


def test_watching_a_stored_lift_judges_by_its_own_parameters_else_the_studios():
    """``stored_grasp_lift`` (the viewer's Watch lift test) runs a grasp with the parameters stored with it; one never
    judged (imported: no ``lift_params``) by the ``unjudged`` ones the viewer passes, the studio's settings."""
    from server.sim.grasps import execute_grasp, judge
    from server.sim.lift import LiftParams
    from server.viewer.stored import stored_grasp_lift

    scene = build_scene("inspire", "bottle_small")
    run = execute_grasp(scene, power_grasp(scene, **tabled_pose(scene)))
    quality, lift = judge(scene, run)
    assert lift.passed, lift.reason
    session = run.session
    doc = record_from_state(scene, session.state(), session.contacts(), quality, lift, source="scripted").to_dict()
    strict = LiftParams(max_rotation_deg=0.01)
    own = stored_grasp_lift(scene, doc, unjudged=strict)
    assert own.params == lift.params and own.passed and own.trajectory is not None
    imported = {**doc, "lift_params": {}, "lift_passed": None}
    watched = stored_grasp_lift(scene, imported, unjudged=strict)
    assert watched.params == strict and not watched.passed and "(limit 0.0 deg)" in watched.reason
    assert stored_grasp_lift(scene, imported).params == LiftParams()
