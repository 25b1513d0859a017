"""``server.capture_client`` without MediaPipe: the camera-frame placement of MediaPipe world landmarks (pinhole
model, depth from the palm's apparent size), its errors, and that the client imports nothing heavy."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO_ROOT

from server.capture_client import CaptureError, camera_keypoints


def _hand(rng: np.random.Generator) -> np.ndarray:
    """A hand-sized point set (21, 3) metres centred near the origin (MediaPipe world landmarks are), flat-ish and
    facing the camera (the depth estimate reads in-plane lengths: a palm turned edge-on looks smaller)."""
    return rng.normal(scale=(0.035, 0.035, 0.008), size=(21, 3))


def _project(points: np.ndarray, f: float, width: int, height: int) -> np.ndarray:
    """Pinhole projection (principal point at the centre) -> MediaPipe image landmarks, normalised to [0, 1]."""
    u = f * points[:, 0] / points[:, 2] + width / 2
    v = f * points[:, 1] / points[:, 2] + height / 2
    return np.stack([u / width, v / height, np.zeros(len(points))], axis=1)


@pytest.mark.parametrize("depth", [0.35, 0.6, 1.2])
def test_a_projected_hand_is_placed_where_it_was(depth):
    rng = np.random.default_rng(7)
    world = _hand(rng)
    width, height, f = 1280, 720, 1280.0
    where = np.array([0.08, -0.05, depth])
    truth = world - world[[0, 5, 9, 13, 17]].mean(axis=0) + where
    image = _project(truth, f, width, height)
    kp = camera_keypoints(world, image, width, height)
    # the shape is MediaPipe's own (only translated), the palm lands within a few % of its true depth
    assert np.allclose(kp - kp[0], world - world[0], atol=1e-12)
    palm = kp[[0, 5, 9, 13, 17]].mean(axis=0)
    assert abs(palm[2] - depth) < 0.06 * depth, palm
    assert np.linalg.norm(palm[:2] - where[:2]) < 0.05 * depth, palm


def test_a_hand_twice_as_far_looks_half_as_big_and_is_placed_twice_as_far():
    world = _hand(np.random.default_rng(3))
    near = camera_keypoints(world, _project(world + [0, 0, 0.4], 640.0, 640, 480), 640, 480)
    far = camera_keypoints(world, _project(world + [0, 0, 0.8], 640.0, 640, 480), 640, 480)
    ratio = far[[0, 5, 9, 13, 17], 2].mean() / near[[0, 5, 9, 13, 17], 2].mean()
    assert 1.9 < ratio < 2.1, ratio


def test_focal_length_scales_depth():
    world = _hand(np.random.default_rng(5))
    image = _project(world + [0, 0, 0.5], 1000.0, 1280, 720)
    wide = camera_keypoints(world, image, 1280, 720, focal_px=500.0)
    right = camera_keypoints(world, image, 1280, 720, focal_px=1000.0)
    palm = [0, 5, 9, 13, 17]
    assert right[palm, 2].mean() == pytest.approx(2 * wide[palm, 2].mean(), rel=1e-9)
    assert abs(right[[0, 5, 9, 13, 17], 2].mean() - 0.5) < 0.03


def test_bad_image_size_is_a_user_error():
    world = _hand(np.random.default_rng(1))
    with pytest.raises(CaptureError, match="image size must be positive"):
        camera_keypoints(world, np.zeros((21, 3)), 0, 720)


def test_the_client_imports_no_simulator_database_or_web_server():
    code = (
        "import sys, server.capture_client, server.client; "
        "heavy = [m for m in ('mujoco', 'sqlalchemy', 'fastapi', 'scipy', 'trimesh', 'server.sim', 'server.api', "
        "'annotation_db', 'mediapipe', 'cv2') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=REPO_ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
