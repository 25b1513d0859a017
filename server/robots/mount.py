"""Mount a hand on the paper's "six virtual links": a body ``base`` driven by 3 slide + 3 hinge joints.

The base body's frame is the hand's palm frame (at the hand's rest pose ``qpos0``): the simulation sets the six
position servos from the human palm pose ``(R, T)`` of K2J directly, with :meth:`MountedHand.base_targets`
(conventions and gimbal lock: :mod:`server.robots.base_pose`).

Servo gains are set per virtual joint from the hand's effective inertia about that joint (the diagonal of the
mass matrix at rest): ``kp = I w^2`` and joint damping ``2 zeta sqrt(kp I)``, with ``w = 2 pi stiffness_hz``, so
every hand, light or heavy, tracks with the same bandwidth. With ``gravity_compensation`` (default) every hand body
gets ``gravcomp = 1``: the hand is carried by an (invisible) arm and does not sag under its weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from server.robots.base_pose import (
    BASE_ACTUATOR_NAMES,
    BASE_JOINT_NAMES,
    base_joints_to_pose,
    pose_to_base_joints,
)
from server.robots.description import HandDescription, matrix_to_quat, quat_to_matrix
from server.robots.model import compile_hand, compile_spec, hand_spec, palm_pose_in_world, quiet_mujoco

_OPTION_FIELDS = (
    "timestep", "impratio", "cone", "integrator", "jacobian", "solver", "iterations", "tolerance",
    "ls_iterations", "noslip_iterations", "gravity", "o_margin",
)  # fmt: skip


@dataclass(eq=False)
class MountedHand:
    """A spec with the hand under ``base`` and the names a simulation needs (all prefixed by ``prefix``)."""

    spec: mujoco.MjSpec
    desc: HandDescription
    prefix: str
    base_body: str
    base_joints: tuple[str, ...]
    base_actuators: tuple[str, ...]
    joint_names: list[str]
    actuator_names: list[str]
    rest_R: np.ndarray
    base_kp: np.ndarray
    base_damping: np.ndarray

    def compile(self) -> mujoco.MjModel:
        return compile_spec(self.spec, self.desc.model_path)

    def base_targets(self, R: np.ndarray, T: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """Six base servo targets ``(x, y, z, a, b, c)`` (metres, radians) that put the palm frame at ``(R, T)``."""
        return pose_to_base_joints(R, T, previous, self.rest_R)

    def base_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Palm frame pose ``(R, T)`` in the world for base joint values ``q`` (6,)."""
        return base_joints_to_pose(q, self.rest_R)

    def palm_pose(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The palm frame's actual world pose ``(R, T)`` in a simulation of this spec (after kinematics)."""
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.prefix + self.desc.palm.body)
        Rb = data.xmat[bid].reshape(3, 3)
        return Rb @ self.desc.palm.rotation(), data.xpos[bid] + Rb @ self.desc.palm.pos


def mount_on_base(
    desc: HandDescription,
    spec: mujoco.MjSpec | None = None,
    *,
    prefix: str = "",
    rest_quat: np.ndarray | None = None,
    stiffness_hz: float = 10.0,
    damping_ratio: float = 1.0,
    gravity_compensation: bool = True,
) -> MountedHand:
    """Put ``desc``'s hand under body ``base`` of ``spec`` (default: a new spec with the hand's physics options).

    The six virtual joints ``base_x, base_y, base_z`` (world-axis slides) and ``base_rx, base_ry, base_rz``
    (intrinsic x-y-z hinges after the rest orientation ``rest_quat``) get position servos ``base_*_act``; the
    hand's own joints and actuators keep their names (with ``prefix`` in front, if given).
    """
    hand = hand_spec(desc)
    for joint in list(hand.joints):
        if joint.type == mujoco.mjtJoint.mjJNT_FREE:
            hand.delete(joint)
    for key in list(hand.keys):  # the hand's keyframes do not fit the scene's qpos
        hand.delete(key)
    R_palm, p_palm = palm_pose_in_world(compile_hand(desc), desc.palm)
    parent = spec if spec is not None else _empty_spec_like(hand)
    R0 = np.eye(3) if rest_quat is None else quat_to_matrix(np.asarray(rest_quat, float))

    names = tuple(prefix + n for n in BASE_JOINT_NAMES)
    act_names = tuple(prefix + n for n in BASE_ACTUATOR_NAMES)
    base = parent.worldbody.add_body(name=prefix + "base", quat=matrix_to_quat(R0))
    base.explicitinertial = True
    base.mass = 1e-3
    base.inertia = [1e-7, 1e-7, 1e-7]
    joints = []
    for i in range(3):
        joints.append(base.add_joint(name=names[i], type=mujoco.mjtJoint.mjJNT_SLIDE, axis=R0.T[:, i]))
    for i in range(3):
        joints.append(base.add_joint(name=names[3 + i], type=mujoco.mjtJoint.mjJNT_HINGE, axis=np.eye(3)[i]))
    for j in joints:
        j.armature = 1e-4
    parent.assets = {**(parent.assets or {}), **(hand.assets or {})}
    frame = base.add_frame(pos=-R_palm.T @ p_palm, quat=matrix_to_quat(R_palm.T))
    with quiet_mujoco():
        attached = [frame.attach_body(b, prefix, "") for b in list(hand.worldbody.bodies)]
    if gravity_compensation:
        base.gravcomp = 1.0
        for root in attached:
            root.gravcomp = 1.0
            for b in root.find_all(mujoco.mjtObj.mjOBJ_BODY):
                b.gravcomp = 1.0
    actuators = []
    for jn, an in zip(names, act_names, strict=True):
        act = parent.add_actuator(name=an, target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=1.0)
        actuators.append(act)

    # gains from the effective inertia about each virtual joint at rest
    model = compile_spec(parent, desc.model_path)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    w = 2.0 * math.pi * stiffness_hz
    kp = np.zeros(6)
    kd = np.zeros(6)
    for i, jn in enumerate(names):
        dof = model.jnt_dofadr[model.joint(jn).id]
        inertia = float(M[dof, dof])
        kp[i] = inertia * w * w
        kd[i] = 2.0 * damping_ratio * math.sqrt(kp[i] * inertia)
        joints[i].damping = [kd[i], 0.0, 0.0]
        actuators[i].set_to_position(kp=float(kp[i]))
    return MountedHand(
        spec=parent,
        desc=desc,
        prefix=prefix,
        base_body=prefix + "base",
        base_joints=names,
        base_actuators=act_names,
        joint_names=[prefix + j for j in desc.joint_names],
        actuator_names=[prefix + a for a in desc.actuator_names],
        rest_R=R0,
        base_kp=kp,
        base_damping=kd,
    )


def _empty_spec_like(hand: mujoco.MjSpec) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = hand.modelname
    spec.compiler.degree = False
    for name in _OPTION_FIELDS:
        try:
            setattr(spec.option, name, getattr(hand.option, name))
        except (AttributeError, TypeError):
            continue
    return spec
