"""Simulation core on a small three-finger gripper built with MjSpec (tests/sim_fixtures.py): base kinematics,
palm tracking, the annotation hold, hand-object contacts, the lift test and bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sim_fixtures import CLOSED_U, GRASP_R, GRASP_T, OPEN_U, gripper_scene

from server.errors import UserError
from server.sim import LiftParams, SimSession, hand_object_contacts, lift_test
from server.sim.contacts import contact_arrays, fingers_in_contact, max_penetration
from server.sim.scene import SceneError


@pytest.fixture(scope="module")
def scene():
    return gripper_scene()


def closed_grasp(scene, u=CLOSED_U, frames=60):
    session = SimSession(scene)
    for _ in range(30):
        session.step(GRASP_R, GRASP_T, OPEN_U)
    for _ in range(frames):
        state = session.step(GRASP_R, GRASP_T, u)
    return session, state


def test_base_joints_reach_any_palm_pose(scene):
    rng = np.random.default_rng(0)
    data = mujoco.MjData(scene.model)
    for _ in range(50):
        R = Rotation.random(random_state=rng).as_matrix()
        T = rng.uniform(-0.3, 0.3, 3)
        data.qpos[scene.base_qpos_adr] = scene.base_targets(R, T)
        mujoco.mj_kinematics(scene.model, data)
        R2, T2 = scene.palm_pose(data)
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(T2, T, atol=1e-9)


def test_hinge_targets_unwrap_to_the_nearest_turn(scene):
    current = np.array([0, 0, 0, 0.0, 0.0, 3.1])
    R = Rotation.from_euler(
        "XYZ", [0, 0, -3.1]
    ).as_matrix()  # the same as +3.18: a small step, not a full swing
    q = scene.base_targets(R, np.zeros(3), current)
    assert abs(q[5] - 3.1) < 0.1


def test_palm_tracks_its_target(scene):
    session = SimSession(scene)
    R = Rotation.from_euler("xyz", [0.2, -0.1, 0.4]).as_matrix()
    T = np.array([0.05, -0.04, 0.3])
    for _ in range(40):  # 40 frames x 8 substeps x 2 ms = 0.64 s
        state = session.step(R, T, OPEN_U)
    pos, quat = state.base_pose
    np.testing.assert_allclose(pos, T, atol=1e-3)
    q_target = Rotation.from_matrix(R).as_quat(scalar_first=True)
    assert abs(abs(np.dot(quat, q_target)) - 1.0) < 1e-5
    assert set(state.q) == set(scene.hand.joint_names)
    np.testing.assert_allclose(state.u, OPEN_U)


def test_annotation_mode_keeps_the_object_still_validation_frees_it():
    held = gripper_scene(mode="annotation")
    session, state = closed_grasp(held)
    assert len(session.contacts()) >= 3  # the fingers press on it ...
    moved = np.linalg.norm(state.object_pose[0] - held.object_home[:3])
    assert moved < 5e-4  # ... and it stays put (weld)
    free = gripper_scene(mode="validation")
    s2 = SimSession(free)
    for _ in range(20):
        st = s2.step(np.eye(3), np.array([0.0, 0.0, 0.5]), OPEN_U)
    assert st.object_pose[0][2] < free.object_home[2] - 0.1  # no table: it falls


def test_contacts_are_hand_object_only_and_normals_point_into_the_object():
    scene = gripper_scene(mode="validation", table=True)
    session = SimSession(scene)
    for _ in range(20):
        session.step(GRASP_R, GRASP_T, OPEN_U)
    assert session.data.ncon > 0  # the object rests on the table ...
    assert session.contacts() == []  # ... but those contacts are not hand-object contacts
    for _ in range(60):
        session.step(GRASP_R, GRASP_T, CLOSED_U)
    contacts = session.contacts()
    assert set(fingers_in_contact(contacts)) == {"thumb", "index", "middle"}
    axis = session.data.xpos[scene.object_body_id]
    for c in contacts:
        towards_axis = (axis - c.pos)[:2]
        assert np.dot(c.normal[:2], towards_axis) > 0  # into the cylinder
        assert abs(np.linalg.norm(c.normal) - 1.0) < 1e-9
        assert c.normal_force > 0
        assert 0 <= c.penetration < 3e-3
        assert c.hand_body.startswith(c.finger)
        assert c.tangent_force.shape == (2,)
    pts, nrm, fn = contact_arrays(contacts)
    assert pts.shape == nrm.shape == (len(contacts), 3) and fn.shape == (len(contacts),)
    assert max_penetration(contacts) == max(c.penetration for c in contacts)


def test_contact_normals_agree_with_the_contact_force_direction(scene):
    """The hand pushes the object: the force on the object at each contact is along +normal (into the object)."""
    session, _ = closed_grasp(scene)
    data = session.data
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if not (scene.object_geom_mask[c.geom1] or scene.object_geom_mask[c.geom2]):
            continue
        mujoco.mj_contactForce(scene.model, data, i, f6)
        world = c.frame.reshape(3, 3).T @ f6[:3]  # force of geom1 on geom2, world frame
        on_object = world if scene.object_geom_mask[c.geom2] else -world
        ours = [k for k in hand_object_contacts(scene, data) if np.allclose(k.pos, c.pos)]
        assert ours and np.dot(on_object, ours[0].normal) > 0


def test_closed_grasp_passes_the_lift_test(scene):
    session, state = closed_grasp(scene)
    result = lift_test(scene, state)
    assert result.passed, result.reason
    assert result.translation_m < 0.05 and result.rotation_deg < 15
    assert result.lifted_m > 0.07  # it really went up with the hand
    assert result.params == LiftParams()
    d = result.to_dict()
    assert d["params"]["height_m"] == 0.10 and d["params"]["max_rotation_deg"] == 15.0
    # the session itself was not touched by the lift test
    assert session.data.eq_active[scene.hold_eq_id] == 1


def test_one_sided_grasp_fails_the_lift_test(scene):
    one_side = CLOSED_U.copy()
    one_side[:2] = -0.3  # thumb wide open: only the two fingers push, from one side
    session, state = closed_grasp(scene, u=one_side)
    assert set(fingers_in_contact(session.contacts())) == {"index", "middle"}
    result = lift_test(scene, state)
    assert not result.passed
    assert result.translation_m >= 0.05 or result.rotation_deg >= 15
    assert result.reason


def test_no_contact_grasp_fails_the_lift_test(scene):
    session, state = closed_grasp(scene, u=OPEN_U)
    assert session.contacts() == []
    assert not lift_test(scene, state).passed


def test_lift_with_a_weight_free_settle_first(scene):
    _, state = closed_grasp(scene)
    result = lift_test(scene, state, LiftParams(settle_s=0.3))
    assert result.passed, result.reason
    assert result.params.settle_s == 0.3 and result.to_dict()["params"]["settle_s"] == 0.3
    assert result.sim_time_s == pytest.approx(2.3)


def test_lift_at_another_timestep_runs_on_a_copy_of_the_model(scene):
    _, state = closed_grasp(scene)
    coarse = lift_test(scene, state, LiftParams(timestep=0.004))
    assert coarse.sim_time_s == pytest.approx(2.0) and scene.model.opt.timestep == 0.002
    assert coarse.params.timestep == 0.004


def test_restore_returns_to_a_captured_state(scene):
    session, state = closed_grasp(scene)
    for _ in range(10):
        session.step(GRASP_R, GRASP_T + [0, 0, 0.05], OPEN_U)
    session.restore(state)
    again = session.state()
    np.testing.assert_allclose(again.qpos, state.qpos)
    assert again.q == state.q


def test_bad_input_is_a_user_error(scene):
    session = SimSession(scene)
    with pytest.raises(UserError, match="one value per actuator"):
        session.step(np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(UserError, match="not finite"):
        session.step(np.eye(3), np.array([np.nan, 0, 0]), OPEN_U)
    with pytest.raises(UserError, match=r"R \(3,3\)"):
        session.step(np.eye(4), np.zeros(3), OPEN_U)
    with pytest.raises(UserError, match="substeps"):
        session.step(np.eye(3), np.zeros(3), OPEN_U, substeps=0)
    with pytest.raises(SceneError, match="mode"):
        gripper_scene(mode="flying")
    with pytest.raises(UserError, match="lift_duration_s"):
        lift_test(scene, session.state(), LiftParams(lift_duration_s=0))
    from dataclasses import replace

    with pytest.raises(UserError, match="not of this scene"):
        lift_test(scene, replace(session.state(), qpos=np.zeros(3)))
