"""The closed-form intrinsic x-y-z angles behind the base joint targets (``server.sim.scene.intrinsic_xyz_angles``)
agree with scipy's ``as_euler("XYZ")`` on random rotations, near and at gimbal lock, and rebuild the rotation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from server.sim.scene import intrinsic_xyz_angles


def test_matches_scipy_and_rebuilds_the_rotation():
    rng = np.random.default_rng(4)
    mats = list(Rotation.random(2000, random_state=7).as_matrix())
    # near gimbal lock: b within 1e-6 .. 1e-3 rad of +-90 deg
    for b in (np.pi / 2 - 1e-3, np.pi / 2 - 1e-6, -np.pi / 2 + 1e-4):
        for _ in range(20):
            a, c = rng.uniform(-np.pi, np.pi, 2)
            mats.append(Rotation.from_euler("XYZ", [a, b, c]).as_matrix())
    for R in mats:
        ours = intrinsic_xyz_angles(R)
        np.testing.assert_allclose(Rotation.from_euler("XYZ", ours).as_matrix(), R, atol=1e-9)
        ref = Rotation.from_matrix(R).as_euler("XYZ")
        if abs(abs(ref[1]) - np.pi / 2) > 1e-5:  # away from the lock the angles themselves are unique
            np.testing.assert_allclose(ours, ref, atol=1e-9)


def test_gimbal_lock_sets_the_third_angle_to_zero():
    for b in (np.pi / 2, -np.pi / 2):
        R = Rotation.from_euler("XYZ", [0.7, b, 0.0]).as_matrix()
        a, bb, c = intrinsic_xyz_angles(R)
        assert c == 0.0 and abs(bb - b) < 1e-7
        np.testing.assert_allclose(Rotation.from_euler("XYZ", [a, bb, c]).as_matrix(), R, atol=1e-7)
