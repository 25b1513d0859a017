"""server.human is pure numpy: importing it (and its CLI) pulls in no MuJoCo, FastAPI or database; small public API."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO_ROOT

from server import human


def test_pure_numpy_imports():
    code = (
        "import sys, server.human, server.human.io, server.cli.human, server.human.metrics; "
        "bad = [m for m in ('mujoco', 'fastapi', 'sqlalchemy', 'annotation_db', 'trimesh', 'viser') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True
    )
    assert proc.stdout.strip() == "", f"server.human imports {proc.stdout.strip()}"


def test_public_api():
    for name in human.__all__:
        assert getattr(human, name) is not None
    assert {"k2j", "k2j_frames", "forward_kinematics", "joint_angle_error", "HUMAN_JOINT_NAMES"} <= set(
        human.__all__
    )


def test_joint_angle_error_is_the_rms_over_joints_and_samples():
    true = np.zeros((3, 20))
    pred = np.zeros((3, 20))
    pred[0, 0] = 0.3
    pred[2, 19] = -0.4
    assert human.joint_angle_error(pred, true) == pytest.approx(np.sqrt((0.09 + 0.16) / 60))
    # a full turn is no error; the wrap keeps the shorter way round
    assert human.joint_angle_error(np.array([2 * np.pi - 0.1]), np.array([0.0])) == pytest.approx(0.1)
    per = human.per_joint_error(pred, true)
    assert per.shape == (20,) and per[0] == pytest.approx(np.sqrt(0.09 / 3)) and per[1] == 0.0
    with pytest.raises(ValueError, match="same shape"):
        human.joint_angle_error(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="empty"):
        human.joint_angle_error(np.zeros(0), np.zeros(0))
