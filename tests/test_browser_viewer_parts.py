"""The viewer's parts without a browser (fast): indicator text, stream stats, geom meshes posed like MuJoCo's, friction
cone drawing, the human skeleton placement, stored grasps posed exactly, and the token checks of every action."""

from __future__ import annotations

import types

import mujoco
import numpy as np
import pytest

from server.viewer.geometry import geom_meshes, world_vertices
from server.viewer.indicator import GREEN, RED, StreamStats, functional_text, indicator_color, indicator_text
from server.viewer.scene_view import (
    CONTACT_COLOR,
    HAND_BONES,
    ON_PART_COLOR,
    SceneView,
    cone_segments,
    skeleton_in_sim_world,
)


@pytest.fixture(scope="module")
def scene():
    from server.robots import load_hand
    from server.sim import build_scene

    return build_scene(load_hand("inspire"), "mug_small")


def test_indicator_text_wording():
    assert indicator_text(True, 0.0421, 4) == "FORCE CLOSURE · ε 0.042 · 4 contacts"
    assert indicator_text(False, 0.0, 1) == "NO FORCE CLOSURE · 1 contact"
    assert indicator_text(False, 0.3, 0) == "NO FORCE CLOSURE · 0 contacts"
    assert indicator_text(None, 0.0, 0) == "NO FRAME YET"
    assert indicator_color(True) == GREEN and indicator_color(False) == RED
    # the same words as the webcam page's ufg.functionalText (tests/test_browser_capture.py)
    assert functional_text({"trigger": ["index"], "handle": ["middle", "ring"]}) == (
        "on trigger: index · on handle: middle, ring"
    )
    assert functional_text({}) == functional_text(None) == ""


def test_stream_stats_rate_and_latency_percentiles():
    stats = StreamStats(window_s=2.0)
    for i in range(61):  # 60 intervals over one second
        stats.add(latency_ms=1.0 + (i == 60) * 9.0, now=100.0 + i / 60)
    snap = stats.snapshot(now=101.0)
    assert snap["fps"] == pytest.approx(60.0)
    assert snap["p50_ms"] == pytest.approx(1.0)
    assert 1.0 < snap["p99_ms"] <= 10.0
    assert stats.snapshot(now=110.0)["fps"] == 0.0  # the window slid past every sample
    assert "frames/s" in stats.text(now=101.0)


def test_geom_meshes_sit_where_mujoco_puts_the_geoms(scene):
    """Every drawn geom, posed from its body, lands on MuJoCo's own geom pose; compiled meshes lie inside the geom's
    bounding box (MuJoCo recentres meshes: file vertices would not)."""
    model = scene.model
    data = scene.new_data()
    data.qpos[scene.hand_qpos_adr] = 0.3
    mujoco.mj_forward(model, data)
    meshes = geom_meshes(model)
    drawn = {m.geom_id for m in meshes}
    assert drawn == set(range(model.ngeom)), "every geom of the scene is drawn"
    for m in meshes:
        world = world_vertices(m, data.xpos[m.body_id], data.xquat[m.body_id])
        local = (world - data.geom_xpos[m.geom_id]) @ data.geom_xmat[m.geom_id].reshape(3, 3)
        assert np.allclose(local, m.vertices, atol=1e-9), m.name
        centre, half = model.geom_aabb[m.geom_id, :3], model.geom_aabb[m.geom_id, 3:]
        assert np.all(np.abs(m.vertices - centre) <= half + 1e-6), f"{m.name} outside its bounding box"
    mesh_geoms = [m for m in meshes if model.geom_type[m.geom_id] == mujoco.mjtGeom.mjGEOM_MESH]
    assert mesh_geoms and all(len(m.faces) > 0 for m in mesh_geoms)


def test_cones_open_out_of_the_object_at_arctan_mu():
    pts = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # into the object
    segs = cone_segments(pts, normals, mu=0.5, rays=6, length=0.01)
    assert segs.shape == (12, 2, 3)
    for i, (p, n) in enumerate(zip(pts, normals, strict=True)):
        for start, end in segs[6 * i : 6 * i + 6]:
            assert np.allclose(start, p)
            d = (end - start) / np.linalg.norm(end - start)
            assert np.degrees(np.arccos(np.clip(d @ -n, -1, 1))) == pytest.approx(np.degrees(np.arctan(0.5)))
    assert cone_segments(np.zeros((0, 3)), np.zeros((0, 3)), 0.5, 6, 0.01).shape == (0, 2, 3)


def test_skeleton_is_placed_rigidly_on_the_palm_target(shared_data):
    from server.human.k2j import k2j
    from server.human.keypoints import palm_frame

    kp = np.load(shared_data / "human" / "recorded_keypoints" / "human_joint_right.npy")[10]
    r = k2j(kp)
    angle = 0.7
    R_target = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    T_target = np.array([0.1, -0.2, 0.3])
    world = skeleton_in_sim_world(kp, r.palm_R[0], r.palm_T[0], R_target, T_target)
    R2, T2 = (a[0] for a in palm_frame(world[None]))
    assert np.allclose(T2, T_target, atol=1e-9) and np.allclose(R2, R_target, atol=1e-9)
    bones = np.linalg.norm(kp[HAND_BONES[:, 0]] - kp[HAND_BONES[:, 1]], axis=1)
    assert np.allclose(np.linalg.norm(world[HAND_BONES[:, 0]] - world[HAND_BONES[:, 1]], axis=1), bones)


def test_scene_view_nodes_follow_the_step_kinematics(scene):
    import viser

    from server.api.server import free_port

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = SceneView(server.scene, scene.model, hand_geom_mask=scene.hand_geom_mask,
                         object_geom_mask=scene.object_geom_mask)
        assert set(view.geom_nodes) == set(range(scene.model.ngeom))
        assert scene.palm_body_id in view.body_nodes and scene.object_body_id in view.body_nodes
        data = scene.new_data()
        mujoco.mj_step(scene.model, data, nstep=5)
        view.show_body_poses(data.xpos[view.body_ids], data.xquat[view.body_ids])
        for b in view.body_ids:
            pos, quat = view.body_pose(b)
            assert np.allclose(pos, data.xpos[b]) and np.allclose(quat, data.xquat[b])
        qpos = data.qpos.copy()
        qpos[scene.hand_qpos_adr] += 0.2
        view.show_qpos(qpos)
        check = mujoco.MjData(scene.model)
        check.qpos[:] = qpos
        mujoco.mj_kinematics(scene.model, check)
        for b in view.body_ids:
            assert np.allclose(view.body_pose(b)[0], check.xpos[b])
        with pytest.raises(ValueError, match="nq"):
            view.show_qpos(qpos[:-1])
        view.show_contacts(np.array([[0.0, 0.0, 0.05]]), np.array([[1.0, 0.0, 0.0]]))
        assert view.contact_cones.points.shape == (6, 2, 3)
        # a contact on a functional part is green, the others yellow (points and their normals)
        two = np.array([[0.0, 0.0, 0.05], [0.01, 0.0, 0.05]])
        view.show_contacts(two, np.array([[1.0, 0.0, 0.0]] * 2), on_part=[True, False])
        assert view.contact_points.colors.tolist() == [list(ON_PART_COLOR), list(CONTACT_COLOR)]
        assert view.contact_normals.colors.tolist() == [[list(ON_PART_COLOR)] * 2, [list(CONTACT_COLOR)] * 2]
        view.show_contacts(two, np.array([[1.0, 0.0, 0.0]] * 2))  # same points, no part: redrawn yellow
        assert view.contact_points.colors.tolist() == [list(CONTACT_COLOR)] * 2
        with pytest.raises(ValueError, match="one flag per contact"):
            view.show_contacts(two, np.array([[1.0, 0.0, 0.0]] * 2), on_part=[True])
        view.set_contacts_visible(False)
        assert not view.contact_cones.visible and not view.contact_points.visible
        # the mug's handle: a translucent box in the object's body frame, moving with it, hidden by its toggle
        handle = scene.object_description.functional_parts["handle"]
        view.show_parts(scene.object_body_id, scene.object_description.functional_parts)
        box, label = view.part_nodes["handle"]
        assert box.name.startswith(f"/studio/bodies/b{scene.object_body_id}/")
        assert np.allclose(box.position, handle.center) and np.allclose(box.dimensions, 2 * handle.half_extents)
        assert label.text == "handle" and box.visible
        view.set_parts_visible(False)
        assert not box.visible and not label.visible
        view.show_parts(scene.object_body_id, {})
        assert not view.part_nodes
        position, look_at = view.framing(scene.object_bounds, np.array([0.0, 0.1, 0.1]))
        assert np.linalg.norm(position - look_at) > 0.1
        view.remove()
        assert not view.body_nodes
    finally:
        server.stop()


def test_stored_grasp_is_posed_exactly_as_captured(scene, shared_data):
    """A captured record -> qpos -> forward kinematics puts the palm at the stored base pose and the joints at the
    stored values, with the object where it was."""
    from browser_fixtures import closing_keypoints

    from server.pipeline import FramePipeline
    from server.retarget import Retargeter
    from server.sim.capture import record_from_state
    from server.viewer.stored import stored_grasp_qpos

    kp = np.load(shared_data / "human" / "recorded_keypoints" / "human_joint_right.npy")
    pipe = FramePipeline(scene, retargeter=Retargeter(scene.description))
    for frame in closing_keypoints(kp[0], 12):
        result = pipe.process(frame)
    state = result.state
    record = record_from_state(scene, state, result.contacts).to_dict()
    qpos = stored_grasp_qpos(scene, record)
    data = mujoco.MjData(scene.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(scene.model, data)
    R, pos = scene.palm_pose(data)
    # the record's base pose is the palm's pose in the object frame; the object's world pose at capture is in meta
    obj = record["meta"]["object_pose"]
    R_obj, R_rec = np.zeros(9), np.zeros(9)
    mujoco.mju_quat2Mat(R_obj, np.asarray(obj["quat_wxyz"]))
    mujoco.mju_quat2Mat(R_rec, np.asarray(record["base_quat_wxyz"]))
    R_obj = R_obj.reshape(3, 3)
    assert np.allclose(pos, obj["pos"] + R_obj @ record["base_pos"], atol=1e-9)
    assert np.allclose(R, R_obj @ R_rec.reshape(3, 3), atol=1e-9)
    assert np.allclose(pos, state.base_pose[0], atol=1e-9)  # where the palm was at capture
    assert np.allclose(qpos[scene.hand_qpos_adr], record["joint_values"])
    a = scene.object_qpos_adr
    assert np.allclose(qpos[a : a + 3], record["meta"]["object_pose"]["pos"])
    bad = dict(record, joint_names=record["joint_names"][1:], joint_values=record["joint_values"][1:])
    from server.viewer.stored import StoredGraspError

    with pytest.raises(StoredGraspError, match="no value for joints"):
        stored_grasp_qpos(scene, bad)


@pytest.fixture()
def app_state(ufg_env):
    from server.core.config import get_settings
    from server.studio.core import bootstrap, prepare_database
    from server.studio.sessions import SessionRegistry

    settings = get_settings()
    engine = prepare_database(settings)
    report = bootstrap(engine, settings)
    state = types.SimpleNamespace(engine=engine, sessions=SessionRegistry(), settings=settings,
                                  admin_token=report.admin_token)
    yield state
    state.sessions.close_all()
    engine.dispose()


def test_every_action_checks_the_token_and_role(app_state):
    from annotation_db.engine import session_scope
    from annotation_db.queries import AuthError, ForbiddenError, create_user, get_user, revoke_tokens
    from server.viewer import actions

    with session_scope(app_state.engine) as s:
        _, annotator = create_user(s, "ann", "annotator")
    with pytest.raises(actions.SignedOutError, match="sign in"):
        actions.start_session(app_state, None, "inspire", "mug_small")
    with pytest.raises(AuthError, match="unknown"):
        actions.capture(app_state, "ufg_not-a-token", 1)
    with pytest.raises(ForbiddenError, match="reviewer"):
        actions.pending_grasps(app_state, annotator)
    live = actions.start_session(app_state, annotator, "inspire_left", "mug_small")
    assert (live.hand, live.handedness, live.owner_name) == ("inspire_left", "left", "ann")
    assert [lv.id for lv in actions.my_live_sessions(app_state, annotator)] == [live.id]
    assert actions.my_live_sessions(app_state, app_state.admin_token)  # an admin sees every session
    from server.studio.capture import NoFrameError

    with pytest.raises(NoFrameError):
        actions.capture(app_state, annotator, live.id)
    with session_scope(app_state.engine) as s:
        revoke_tokens(s, get_user(s, "ann"))
    with pytest.raises(AuthError, match="revoked"):
        actions.stop_session(app_state, annotator, live.id)
    actions.stop_session(app_state, app_state.admin_token, live.id)
    assert live.closed and len(app_state.sessions) == 0
    choices = actions.hand_choices()
    assert choices[choices.index("inspire") + 1] == "inspire_left"
    assert actions.calibration_choices("inspire")[:2] == ["active", "0"]
