"""The live path's integration fixes: the pipeline and the scripted grasps drive the hand with the store's active
calibration (``Retargeter.for_hand``) and record its version; force closure is judged with the friction cones fixed
in the object frame, so epsilon of one in-hand grasp does not change when the whole scene turns."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared
from scipy.spatial.transform import Rotation

from server.grasp import evaluate
from server.pipeline import FramePipeline, evaluate_contacts
from server.retarget import Retargeter
from server.retarget.calibration import activate_calibration, fit_calibration, save_calibration
from server.retarget.mapping import JointMapping
from server.retarget.samples import CalibrationSamples
from server.robots import load_hand
from server.sim import build_scene
from server.sim.capture import record_from_state
from server.sim.contacts import contact_arrays
from server.sim.grasps import GRASP_TABLE, closing_posture, execute_grasp, power_grasp


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))


def _fitted_calibration(desc, gain: float = 0.6):
    """A calibration fitted (least squares, ``fit_calibration``) on postures whose robot joints are ``gain`` times
    the description's mapping: a real fit with a known answer, far from the description's own W."""
    rng = np.random.default_rng(3)
    from server.human.model import sample_angles

    human = sample_angles(200, rng)
    default = JointMapping.from_description(desc)
    robot = gain * (human @ default.W.T + default.b)
    lo, hi = desc.limits[:, 0], desc.limits[:, 1]
    inside = np.all((robot > lo + 1e-3) & (robot < hi - 1e-3), axis=1)
    robot = np.where(inside[:, None], robot, np.nan)  # leave out postures a joint limit would clip
    samples = CalibrationSamples(human=human, robot=robot, robot_joint_names=list(desc.joint_names))
    return fit_calibration(desc, samples, author="test")


@pytest.fixture
def store(ufg_env):
    """A temporary calibration store; inspire's active calibration is set back to 0 afterwards (``ufg_env``'s
    teardown re-reads the settings before the environment is restored, so they stay on this store)."""
    yield ufg_env
    activate_calibration("inspire", 0)


def test_pipeline_drives_the_hand_with_the_active_calibration_and_records_its_version(store, frames):
    desc = load_hand("inspire")
    calibration = save_calibration(_fitted_calibration(desc))
    assert calibration.version >= 1
    scene = build_scene(desc, "bottle_small")
    before = FramePipeline(scene)
    assert before.calibration_version == 0
    default_theta = before.process(frames[260]).theta
    activate_calibration("inspire", calibration.version)

    pipe = FramePipeline(scene)
    assert pipe.calibration_version == calibration.version
    r = pipe.process(frames[260])
    assert r.ok and r.calibration_version == calibration.version
    assert r.to_dict()["calibration_version"] == calibration.version
    expected = Retargeter(desc, calibration=calibration)(frames[260])
    np.testing.assert_allclose(r.theta, expected.theta[0], atol=1e-12)
    np.testing.assert_allclose(r.u, expected.u[0], atol=1e-12)
    # the fitted W is 0.6 x the description's: the joint targets change accordingly (where no limit clips them)
    moved = np.abs(default_theta) > 0.05
    assert moved.sum() >= 3
    assert np.max(np.abs(r.theta[moved] - default_theta[moved])) > 0.02
    # the actuator targets the sim tracks are the calibrated ones
    np.testing.assert_allclose(pipe.session.data.ctrl[scene.hand_actuator_ids], expected.u[0], atol=1e-12)

    # the grasp record carries the version: from the pipeline's retargeter, and by default the active one
    state = r.state
    rec = record_from_state(scene, state, r.contacts, retargeter=pipe.retargeter)
    assert rec.calibration_version == calibration.version
    assert record_from_state(scene, state, r.contacts).calibration_version == calibration.version
    assert record_from_state(scene, state, r.contacts, calibration_version=0).calibration_version == 0
    assert rec.to_dict()["calibration_version"] == calibration.version

    # scripted grasps close with the active calibration too
    _, u_close = closing_posture(scene)
    activate_calibration("inspire", 0)
    _, d_close = closing_posture(scene)
    assert np.max(np.abs(u_close - d_close)) > 0.02
    assert record_from_state(scene, state, r.contacts).calibration_version == 0


def test_left_variant_uses_its_source_hands_calibration(store, frames):
    desc = load_hand("inspire")
    calibration = save_calibration(_fitted_calibration(desc, gain=0.7))
    activate_calibration("inspire", calibration.version)
    left = build_scene("inspire_left", "bottle_small")
    pipe = FramePipeline(left, handedness="left")
    assert pipe.calibration_version == calibration.version
    mirrored = frames[260] * np.array([-1.0, 1.0, 1.0])
    r = pipe.process(mirrored)
    assert r.ok and r.calibration_version == calibration.version


def test_epsilon_of_an_in_hand_grasp_is_unchanged_when_the_whole_scene_turns():
    scene = build_scene("inspire", "bottle_small")
    run = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE["inspire"]["bottle_small"]))
    data = run.session.data
    pts, nrm, _ = contact_arrays(run.contacts)
    assert len(pts) >= 3
    c = scene.object_com(data)
    Ro = scene.object_rotation(data)
    L = scene.obj.radius
    base = evaluate(pts, nrm, c, L, object_rotation=Ro)
    summary = evaluate_contacts(scene, run.session, run.contacts)
    assert base.force_closure and summary.force_closure
    assert summary.epsilon == pytest.approx(base.epsilon, rel=1e-12)
    changed_world_frame = 0
    for k, angles in enumerate(([90, 0, 0], [0, 35, 0], [10, 20, 170], [-60, 45, 30])):
        Q = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        shift = np.array([0.3, -0.2, 0.1]) * k
        # the whole scene turned by Q (and moved): contacts, normals, centre of mass and the object's orientation
        turned = evaluate((pts - c) @ Q.T + c + shift, nrm @ Q.T, c + shift, L, object_rotation=Q @ Ro)
        assert turned.force_closure
        assert turned.epsilon == pytest.approx(base.epsilon, rel=1e-9, abs=1e-12)
        # without the object's rotation the cones would follow the world axes and epsilon would move
        world = evaluate((pts - c) @ Q.T + c + shift, nrm @ Q.T, c + shift, L)
        changed_world_frame += abs(world.epsilon - base.epsilon) > 1e-6 * base.epsilon
    assert changed_world_frame >= 1


def test_pipeline_epsilon_is_unchanged_when_the_object_is_turned_in_the_sim():
    """The same contacts evaluated from a session whose object (and hand with it) is turned about the vertical: the
    pipeline's epsilon uses the object's orientation from MjData."""
    scene = build_scene("inspire", "bottle_small")
    run = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE["inspire"]["bottle_small"]))
    session, data = run.session, run.session.data
    base = evaluate_contacts(scene, session, run.contacts)
    assert base.force_closure
    c = scene.object_com(data)
    Ro = scene.object_rotation(data)
    Q = Rotation.from_euler("z", 73, degrees=True).as_matrix()
    # turn the object's free joint by Q about its centre of mass; contacts turn with it
    adr = scene.object_qpos_adr
    pos = data.xpos[scene.object_body_id].copy()  # the pose the contacts were found at (qpos is one step on)
    data.qpos[adr : adr + 3] = Q @ (pos - c) + c
    quat = Rotation.from_matrix(Q @ Ro).as_quat()  # xyzw
    data.qpos[adr + 3 : adr + 7] = [quat[3], quat[0], quat[1], quat[2]]
    import mujoco

    mujoco.mj_kinematics(scene.model, data)
    np.testing.assert_allclose(scene.object_com(data), c, atol=1e-9)
    np.testing.assert_allclose(scene.object_rotation(data), Q @ Ro, atol=1e-9)
    turned_contacts = [
        type(k)(
            pos=Q @ (k.pos - c) + c,
            normal=Q @ k.normal,
            normal_force=k.normal_force,
            tangent_force=k.tangent_force,
            hand_body=k.hand_body,
            finger=k.finger,
            penetration=k.penetration,
        )
        for k in run.contacts
    ]
    turned = evaluate_contacts(scene, session, turned_contacts)
    assert turned.force_closure
    assert turned.epsilon == pytest.approx(base.epsilon, rel=1e-9)
