"""The per-frame pipeline (server.pipeline): K2J -> JAM -> RTJ -> MuJoCo -> contacts -> force closure, on the 621
real recorded frames and on bad input; the palm placement."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared
from scipy.spatial.transform import Rotation

from server.errors import UserError
from server.pipeline import FramePipeline, PalmPlacement, PlacementError, summarize
from server.sim import build_scene
from server.sim.grasps import approach_pose


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))


@pytest.fixture(scope="module")
def inspire_bottle():
    return build_scene("inspire", "bottle_small")


def test_replay_621_real_frames_end_to_end(frames, inspire_bottle):
    pipe = FramePipeline(inspire_bottle)
    results = list(pipe.run(frames))
    assert len(results) == 621 and all(r.ok for r in results)
    for r in results:
        assert np.all(np.isfinite(r.theta)) and np.all(np.isfinite(r.u))
        assert np.all(np.isfinite(r.state.qpos))
        assert np.isfinite(r.epsilon) and r.epsilon >= 0
        assert r.max_penetration < 0.01
        for c in r.contacts:
            assert np.all(np.isfinite(c.pos)) and np.isfinite(c.normal_force)
    # the palm rests on the bottle (first frame on the grasp pose); the recording closes the hand into a fist around
    # frame 260: the robot's fingers close around the bottle there, and not while the human hand is open (frame 0)
    fingers_open = {f for f in results[0].fingers if f != "palm"}
    fingers_fist = set().union(*({f for f in r.fingers if f != "palm"} for r in results[250:280]))
    assert len(fingers_fist) >= 3 and len(fingers_fist) > len(fingers_open)
    assert any(r.force_closure for r in results)
    summary = summarize(results, 1.0)
    assert summary.frames == 621 and summary.valid_frames == 621
    assert summary.frames_in_force_closure == sum(r.force_closure for r in results)
    for part, n in summary.frames_on_parts.items():
        assert n == sum(any(c.part == part for c in r.contacts) for r in results if r.ok) > 0
    assert 0 < summary.frame_ms_p50 <= summary.frame_ms_p99
    line = results[260].to_dict()
    assert set(line) >= {
        "frame",
        "force_closure",
        "epsilon",
        "contacts",
        "q",
        "u",
        "base_pose",
        "object_pose",
    }


def test_first_frame_lands_on_the_approach_pose(frames, inspire_bottle):
    pipe = FramePipeline(inspire_bottle)
    first = pipe.process(frames[0])
    R, T = approach_pose(inspire_bottle)
    np.testing.assert_allclose(first.palm_R, R, atol=1e-9)
    np.testing.assert_allclose(first.palm_T, T, atol=1e-9)
    # the palm is there (teleported on the first frame, then tracked)
    np.testing.assert_allclose(first.state.base_pose[0], T, atol=2e-3)
    # computed once (a live session computes it when it is created, not in its first frame)
    assert pipe.approach() is pipe.approach()
    np.testing.assert_array_equal(pipe.approach()[1], T)


def test_a_live_sessions_pipeline_has_its_approach_pose_before_the_first_frame():
    from server.studio.sessions import build_pipeline

    pipe = build_pipeline("inspire", "bottle_small")
    assert pipe._approach is not None
    R, T = approach_pose(pipe.scene)
    np.testing.assert_array_equal(pipe._approach[0], R)
    np.testing.assert_array_equal(pipe._approach[1], T)


def test_bad_frames_are_rejected_without_stepping(frames, inspire_bottle):
    pipe = FramePipeline(inspire_bottle)
    pipe.process(frames[0])
    t = pipe.session.data.time
    bad = frames[1].copy()
    bad[5] = np.nan
    r = pipe.process(bad)
    assert not r.ok and "nan" in r.error.lower()
    assert pipe.session.data.time == t
    assert r.to_dict() == {"frame": 1, "ok": False, "error": r.error}
    assert pipe.process(frames[2]).ok


def test_placement_maps_rotation_offset_and_scale():
    R_w = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    p = PalmPlacement(
        rotation=R_w, offset=np.array([0.1, 0, 0.2]), scale=2.0, reference=np.array([0, 0, 0.5])
    )
    R, T = p.apply(np.eye(3), np.array([0.01, 0.0, 0.5]))
    np.testing.assert_allclose(R, R_w)
    np.testing.assert_allclose(T, [0.1, 0.02, 0.2], atol=1e-12)
    anchored = PalmPlacement.anchored(R_w, np.ones(3), np.eye(3), np.zeros(3))
    R2, T2 = anchored.apply(R_w, np.ones(3))
    np.testing.assert_allclose(R2, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T2, 0, atol=1e-12)
    assert PalmPlacement.from_dict(p.to_dict()).to_dict() == p.to_dict()
    cam = PalmPlacement.for_frame("camera", offset=np.array([0, 0, 0.3]))
    _, up = cam.apply(np.eye(3), np.array([0.0, -0.1, 0.0]))  # 10 cm up in the image (y down) ...
    np.testing.assert_allclose(up, [0, 0, 0.4], atol=1e-12)  # ... is 10 cm up in the world
    with pytest.raises(PlacementError, match="keypoint frame"):
        PalmPlacement.for_frame("retina", offset=np.zeros(3))
    with pytest.raises(PlacementError):
        PalmPlacement(scale=0)
    with pytest.raises(UserError, match="rotation"):
        PalmPlacement(rotation=np.diag([1.0, 1.0, -1.0]))


def test_left_hand_keypoints_on_a_right_hand_is_a_clear_error(frames, inspire_bottle):
    pipe = FramePipeline(inspire_bottle, handedness="left")
    r = pipe.process(frames[0])
    assert not r.ok and "inspire_left" in r.error


def test_a_hand_taking_over_a_stored_pose_blends_from_it_over_a_few_frames(frames, inspire_bottle):
    """``start_at`` (a proposal being fixed): the first tracked palm is anchored on the start pose, and the commanded
    palm and actuator targets go ``k / blend_frames`` of the way from the start to the tracked hand at the ``k``-th
    frame, the tracked hand's own from then on; no teleport. A pipeline with ``blend_frames=0`` jumps."""
    from server.grasp.rotations import rotation_exp as _rotation_exp
    from server.grasp.rotations import rotation_log as _rotation_log

    R0, T0 = approach_pose(inspire_bottle)
    R0 = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix() @ np.asarray(R0)
    T0 = np.asarray(T0) + np.array([0.0, 0.0, 0.02])
    u0 = np.zeros(len(inspire_bottle.hand_actuator_ids))
    n = 6
    pipe = FramePipeline(inspire_bottle, blend_frames=n)
    pipe.session.teleport(R0, T0, u0)
    pipe.start_at(R0, T0, u0)
    plain = FramePipeline(inspire_bottle, placement=None, blend_frames=0)  # the tracked hand alone, same anchor
    plain.start_at(R0, T0, u0)
    for k in range(1, n + 3):
        r, t = pipe.process(frames[k - 1]), plain.process(frames[k - 1])
        w = min(1.0, k / n)
        assert np.allclose(r.theta, t.theta)  # the same tracking: only what is commanded blends
        assert np.allclose(r.u, u0 + w * (t.u - u0), atol=1e-12), k
        assert np.allclose(r.palm_T, T0 + w * (t.palm_T - T0), atol=1e-12), k
        assert np.allclose(r.palm_R, R0 @ _rotation_exp(w * _rotation_log(R0.T @ t.palm_R)), atol=1e-9), k
        if k == 1:  # the first tracked palm is anchored on the start pose
            assert np.allclose(t.palm_T, T0, atol=1e-12) and np.allclose(t.palm_R, R0, atol=1e-9)
    assert pipe._blend is None
    rng = np.random.default_rng(0)
    for _ in range(50):  # the rotation helpers invert each other up to half a turn
        v = rng.normal(size=3)
        v *= rng.uniform(0.0, 3.1) / np.linalg.norm(v)
        assert np.allclose(_rotation_log(_rotation_exp(v)), v, atol=1e-6)
    with pytest.raises(PlacementError):
        FramePipeline(inspire_bottle, blend_frames=-1)
