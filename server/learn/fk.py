"""Differentiable forward kinematics of a MuJoCo model, in torch.

The CVAE's keypoint loss (the paper's reconstruction term) needs the hand's points posed at a predicted grasp, with
gradients back to the palm pose and the joint values: :class:`TorchFK` reads the kinematic tree of any compiled
``mujoco.MjModel`` (bodies, their parents, local poses, joints with their types, axes, anchors and ``qpos0``) and
replays MuJoCo's ``mj_kinematics`` in torch, batched over grasps. Hinge and slide joints (the hand's and the six
virtual base joints of the scene), ball and free joints are supported, so the same code checks against MuJoCo on a
hand alone and on a whole scene.

:class:`HandFK` is the grasp-level view: a hand's description joints (theta_RH, radians) plus the palm frame's pose
(the pose the six virtual base joints track, in the object frame) -> body frames in the object frame. Joints of the
model that are not in the description's joint order follow their joint equality (URDF mimic joints, ``q = c0 + c1
q_leader``) or stay at ``qpos0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from server.robots.description import quat_to_matrix

__all__ = ["HandFK", "TorchFK", "axis_angle_matrix"]


def axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation by ``angle`` (B,) about the unit ``axis`` (3,) -> (B, 3, 3)."""
    x, y, z = axis[0], axis[1], axis[2]
    K = torch.stack(
        [
            torch.stack([torch.zeros_like(x), -z, y]),
            torch.stack([z, torch.zeros_like(x), -x]),
            torch.stack([-y, x, torch.zeros_like(x)]),
        ]
    )
    s = torch.sin(angle)[:, None, None]
    c = torch.cos(angle)[:, None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def _quat_matrix_t(q: torch.Tensor) -> torch.Tensor:
    """(B, 4) quaternions wxyz (normalised here) -> (B, 3, 3)."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


@dataclass(frozen=True)
class _Joint:
    kind: int
    qadr: int
    axis: np.ndarray
    pos: np.ndarray


class TorchFK(torch.nn.Module):
    """``mj_kinematics`` in torch for one compiled model: ``forward(qpos (B, nq))`` -> ``(xpos (B, nbody, 3),
    xmat (B, nbody, 3, 3))`` in the model's world frame, body 0 (the world) at the origin.

    Mocap bodies are placed at their model pose (``body_pos``/``body_quat``), as at ``MjData``'s default."""

    # buffers (register_buffer), declared for the type checker: Module.__getattr__ types them Tensor | Module
    body_pos: torch.Tensor
    body_R: torch.Tensor
    qpos0: torch.Tensor
    jnt_axis: torch.Tensor
    jnt_pos: torch.Tensor

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.nbody = int(model.nbody)
        self.nq = int(model.nq)
        self.parent = [int(p) for p in model.body_parentid]
        self.dtype = dtype
        self.register_buffer("body_pos", torch.tensor(model.body_pos, dtype=dtype))
        self.register_buffer(
            "body_R", torch.tensor(np.stack([quat_to_matrix(q) for q in model.body_quat]), dtype=dtype)
        )
        self.register_buffer("qpos0", torch.tensor(model.qpos0, dtype=dtype))
        self.joints: list[list[_Joint]] = []
        for b in range(self.nbody):
            adr, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
            js = (
                [
                    _Joint(
                        int(model.jnt_type[j]),
                        int(model.jnt_qposadr[j]),
                        model.jnt_axis[j].copy(),
                        model.jnt_pos[j].copy(),
                    )
                    for j in range(adr, adr + num)
                ]
                if adr >= 0
                else []
            )
            self.joints.append(js)
        axes = [j.axis for js in self.joints for j in js] or [np.zeros(3)]
        poss = [j.pos for js in self.joints for j in js] or [np.zeros(3)]
        self.register_buffer("jnt_axis", torch.tensor(np.stack(axes), dtype=dtype))
        self.register_buffer("jnt_pos", torch.tensor(np.stack(poss), dtype=dtype))

    def forward(self, qpos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        qpos = qpos.to(self.dtype)
        B = qpos.shape[0]
        eye = torch.eye(3, dtype=self.dtype, device=qpos.device).expand(B, 3, 3)
        pos: list[torch.Tensor] = [torch.zeros(B, 3, dtype=self.dtype, device=qpos.device)]
        rot: list[torch.Tensor] = [eye]
        k = 0
        for b in range(1, self.nbody):
            p = self.parent[b]
            R = rot[p] @ self.body_R[b]
            x = pos[p] + rot[p] @ self.body_pos[b]
            for jt in self.joints[b]:
                axis, jpos = self.jnt_axis[k], self.jnt_pos[k]
                k += 1
                a = jt.qadr
                if jt.kind == mujoco.mjtJoint.mjJNT_FREE:
                    x = qpos[:, a : a + 3]
                    R = _quat_matrix_t(qpos[:, a + 3 : a + 7])
                    continue
                anchor = x + R @ jpos
                if jt.kind == mujoco.mjtJoint.mjJNT_SLIDE:
                    x = x + (R @ axis) * (qpos[:, a] - self.qpos0[a])[:, None]
                    continue
                if jt.kind == mujoco.mjtJoint.mjJNT_HINGE:
                    R = R @ axis_angle_matrix(axis, qpos[:, a] - self.qpos0[a])
                else:  # ball: qpos holds a quaternion
                    R = R @ _quat_matrix_t(qpos[:, a : a + 4])
                x = anchor - R @ jpos
            pos.append(x)
            rot.append(R)
        return torch.stack(pos, dim=1), torch.stack(rot, dim=1)


class HandFK(torch.nn.Module):
    """A hand's grasp-level FK: ``forward(palm_R (B,3,3), palm_T (B,3), theta (B,n))`` -> body frames
    ``(xpos (B, nbody, 3), xmat (B, nbody, 3, 3))`` with the palm frame at ``(palm_R, palm_T)``.

    ``model`` is the hand alone (``server.robots.compile_hand``); ``joint_names`` the description's joint order
    (theta_RH); ``palm_body``/``palm_pos``/``palm_quat`` the palm frame in its body (``HandDescription.palm``). The
    frame the palm pose is given in (world of a scene, or the object frame of a record) is the frame of the output.
    """

    # buffers (register_buffer), declared for the type checker
    theta_adr: torch.Tensor
    palm_pos: torch.Tensor
    palm_R: torch.Tensor

    def __init__(
        self,
        model: mujoco.MjModel,
        joint_names: list[str],
        palm_body: str,
        palm_pos: np.ndarray,
        palm_quat: np.ndarray,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        self.fk = TorchFK(model, dtype)
        self.dtype = dtype
        self.joint_names = list(joint_names)
        adr = []
        for name in self.joint_names:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise KeyError(f"joint {name!r} is not in the hand's model")
            adr.append(int(model.jnt_qposadr[j]))
        self.register_buffer("theta_adr", torch.tensor(adr, dtype=torch.long))
        # joints outside the description: follow a joint equality (mimic) on a listed joint, else qpos0
        listed = {a: i for i, a in enumerate(adr)}
        mimic: list[tuple[int, int, float, float]] = []
        for e in range(model.neq):
            if model.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT or model.eq_obj2id[e] < 0:
                continue
            a1 = int(model.jnt_qposadr[model.eq_obj1id[e]])
            a2 = int(model.jnt_qposadr[model.eq_obj2id[e]])
            if a1 not in listed and a2 in listed:
                c = model.eq_data[e]
                mimic.append((a1, listed[a2], float(c[0]), float(c[1])))
        self.mimic = mimic
        self.palm_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, palm_body)
        if self.palm_body < 0:
            raise KeyError(f"palm body {palm_body!r} is not in the hand's model")
        self.register_buffer("palm_pos", torch.tensor(np.asarray(palm_pos, float), dtype=dtype))
        self.register_buffer("palm_R", torch.tensor(quat_to_matrix(palm_quat), dtype=dtype))
        self.nbody = self.fk.nbody

    def qpos(self, theta: torch.Tensor) -> torch.Tensor:
        """The model's ``qpos`` (B, nq) for description joint values ``theta`` (B, n)."""
        theta = theta.to(self.dtype)
        q = self.fk.qpos0.expand(theta.shape[0], -1).clone()
        q[:, self.theta_adr] = theta
        for a1, i2, c0, c1 in self.mimic:
            q[:, a1] = c0 + c1 * theta[:, i2]
        return q

    def forward(
        self, palm_R: torch.Tensor, palm_T: torch.Tensor, theta: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        xpos, xmat = self.fk(self.qpos(theta))
        # the palm frame in the hand model's world, at these joint values
        Rb, pb = xmat[:, self.palm_body], xpos[:, self.palm_body]
        Rp = Rb @ self.palm_R
        tp = pb + Rb @ self.palm_pos
        # hand-model world -> target frame: x' = palm_R Rp^T (x - tp) + palm_T
        M = palm_R.to(self.dtype) @ Rp.transpose(1, 2)
        out_pos = torch.einsum("bij,bkj->bki", M, xpos - tp[:, None]) + palm_T.to(self.dtype)[:, None]
        out_mat = M[:, None] @ xmat
        return out_pos, out_mat

    def transform_points(
        self,
        palm_R: torch.Tensor,
        palm_T: torch.Tensor,
        theta: torch.Tensor,
        body: torch.Tensor,
        local: torch.Tensor,
    ) -> torch.Tensor:
        """Points fixed in hand bodies (``body`` (P,) ids, ``local`` (P, 3) in those bodies' frames) posed at the
        grasp -> (B, P, 3) in the palm pose's frame."""
        xpos, xmat = self.forward(palm_R, palm_T, theta)
        R = xmat[:, body]  # (B, P, 3, 3)
        return torch.einsum("bpij,pj->bpi", R, local.to(self.dtype)) + xpos[:, body]
