"""Frames of the simulation's captured state.

1. One instant per state: after ``SimSession.step`` the joint values (``SimState.qpos``), the palm and object poses,
   the hand's body poses and the contacts are those of one instant (``mj_step`` alone leaves ``xpos``/contacts one
   substep behind ``qpos``: the state reports the ``qpos`` the last substep started from), and the simulated
   trajectory stays plain ``mj_step``'s, bit for bit.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from server.sim import SimSession, build_scene
from server.sim.grasps import power_grasp, tabled_pose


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
        state = session.step(grasp.palm_R, grasp.palm_T, grasp.u_open + s * (grasp.u_close - grasp.u_open), substeps)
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
    # one more substep from the state's qpos/qvel lands on data's qpos
    again = mujoco.MjData(m)
    again.qpos[:], again.qvel[:], again.ctrl[:] = state.qpos, state.qvel, ours.data.ctrl
    again.qacc_warmstart[:] = ours.data.qacc_warmstart  # not needed for the kinematics, kept for a like-for-like step
    mujoco.mj_forward(m, again)
    assert np.array_equal(again.xpos, ours.data.xpos)


def test_state_is_the_same_instant_when_read_later(inspire_bottle):
    """A capture reads ``session.state()`` after the frame (``server.api.capture``): the same instant as the step's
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
