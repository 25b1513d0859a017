"""server.learn.fk: the torch forward kinematics the CVAE's keypoint loss goes through, against MuJoCo's own
``mj_kinematics`` (1e-5 m), on every bundled hand mounted in a scene (its six virtual base joints and the object's
free joint included) and on a real imported hand (the Menagerie Allegro)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from server.learn.fk import HandFK, TorchFK
from server.robots import compile_hand
from server.sim.scene import build_scene
from tests.conftest import require_shared

TOL = 1e-5


def _random_qpos(scene, rng):
    m = scene.model
    q = m.qpos0.copy()
    q[scene.base_qpos_adr[:3]] = rng.uniform(-0.2, 0.2, 3)
    q[scene.base_qpos_adr[3:]] = rng.uniform(-np.pi, np.pi, 3)
    lim = scene.description.limits
    q[scene.hand_qpos_adr] = rng.uniform(lim[:, 0], lim[:, 1])
    a = scene.object_qpos_adr
    q[a : a + 3] += rng.normal(size=3) * 0.05
    quat = rng.normal(size=4)
    q[a + 3 : a + 7] = quat / np.linalg.norm(quat)
    return q


def _check(scene, seed=0):
    m = scene.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    qs = np.stack([_random_qpos(scene, rng) for _ in range(5)])
    xpos, xmat = TorchFK(m)(torch.tensor(qs))
    desc = scene.description
    hand = compile_hand(desc)
    hfk = HandFK(hand, desc.joint_names, desc.palm.body, desc.palm.pos, desc.palm.quat_wxyz)
    worst_scene = worst_hand = 0.0
    for i, q in enumerate(qs):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        worst_scene = max(worst_scene, float(np.abs(xpos[i].numpy() - d.xpos).max()))
        assert np.abs(xmat[i].numpy().reshape(-1, 9) - d.xmat).max() < 1e-9
        # the grasp-level FK: the palm pose as a record stores it (the actual palm frame) + theta_RH
        R, T = scene.palm_pose(d)
        theta = q[scene.hand_qpos_adr]
        hp, hm = hfk(torch.tensor(R)[None], torch.tensor(T)[None], torch.tensor(theta)[None])
        for b in range(1, hand.nbody):
            sb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, scene.hand.prefix + hand.body(b).name)
            assert sb >= 0
            worst_hand = max(worst_hand, float(np.abs(hp[0, b].numpy() - d.xpos[sb]).max()))
            assert np.abs(hm[0, b].numpy().ravel() - d.xmat[sb]).max() < 1e-6
    assert worst_scene < TOL, worst_scene
    assert worst_hand < TOL, worst_hand
    return hfk


@pytest.mark.parametrize("hand", ["inspire", "shadow", "hnu"])
def test_torch_fk_matches_mujoco_on_bundled_hands(hand):
    _check(build_scene(hand, "bottle_small"))


def test_torch_fk_matches_mujoco_on_an_imported_real_hand(ufg_env):
    from server.robots import import_hand

    root = require_shared("hands", "allegro_hand_menagerie")
    import_hand(root / "right_hand.xml", "allegro_fk")
    _check(build_scene("allegro_fk", "mug_small"), seed=3)


def test_torch_fk_has_gradients_to_pose_and_joints():
    scene = build_scene("inspire", "bottle_small")
    desc = scene.description
    hfk = HandFK(compile_hand(desc), desc.joint_names, desc.palm.body, desc.palm.pos, desc.palm.quat_wxyz)
    theta = torch.tensor(desc.limits.mean(axis=1))[None].requires_grad_(True)
    T = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    xpos, _ = hfk(torch.eye(3, dtype=torch.float64)[None], T, theta)
    xpos[:, 1:].sum().backward()
    assert torch.allclose(T.grad, torch.full((1, 3), float(hfk.nbody - 1), dtype=torch.float64))
    assert theta.grad.abs().sum() > 0
