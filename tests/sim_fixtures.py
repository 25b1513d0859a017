"""A small three-finger gripper and a cylinder, built with MjSpec, for the simulation core's own tests.

The gripper is mounted on the same six virtual base joints (``base_x .. base_rz`` + ``base_*_act``) that
``server.robots.mount_on_base`` provides, so the scene, session, contact and lift code is exercised exactly as with
a real hand. Palm frame = the ``palm`` body frame: x distal, z dorsal; the fingers hang along -z (the palm side) and
close towards the palm's x axis: the thumb from +y, the two fingers from -y.
"""

from __future__ import annotations

import mujoco
import numpy as np

from server.sim.scene import OBJECT_BODY, OBJECT_JOINT, SceneHand, SceneObject, assemble

FINGERS = {"thumb": (0.0, 1.0), "index": (0.02, -1.0), "middle": (-0.02, -1.0)}
LINK = 0.05


def gripper_spec() -> tuple[mujoco.MjSpec, SceneHand]:
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    parent = spec.worldbody
    for name, axis in (("base_x", [1, 0, 0]), ("base_y", [0, 1, 0]), ("base_z", [0, 0, 1])):
        parent = parent.add_body(name=name + "_link", mass=0.01, inertia=[1e-5] * 3, explicitinertial=True)
        parent.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, range=[-2, 2])
    for name, axis in (("base_rx", [1, 0, 0]), ("base_ry", [0, 1, 0]), ("base_rz", [0, 0, 1])):
        parent = parent.add_body(name=name + "_link", mass=0.01, inertia=[1e-5] * 3, explicitinertial=True)
        parent.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis)
    base = parent
    base.name = "base"
    for name in ("base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz"):
        act = spec.add_actuator(name=name + "_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=100.0)
    palm = base.add_body(name="palm")
    palm.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.04, 0.05, 0.008], pos=[0, 0, 0.008], mass=0.2)
    joints: list[str] = []
    actuators: list[str] = []
    fingers: dict[str, tuple[str, ...]] = {}
    for finger, (x, side) in FINGERS.items():
        prox = palm.add_body(name=f"{finger}_proximal", pos=[x, side * 0.045, 0.0])
        j1 = prox.add_joint(
            name=f"{finger}_j1",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[-side, 0, 0],
            range=[-0.3, 1.4],
            damping=0.05,
        )
        prox.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -LINK], size=[0.009], mass=0.03
        )
        dist = prox.add_body(name=f"{finger}_distal", pos=[0, 0, -LINK])
        j2 = dist.add_joint(
            name=f"{finger}_j2",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[-side, 0, 0],
            range=[-0.3, 1.4],
            damping=0.05,
        )
        dist.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.04], size=[0.008], mass=0.02
        )
        dist.add_site(name=f"{finger}_tip", pos=[0, 0, -0.045])
        for j in (j1, j2):
            a = spec.add_actuator(
                name=j.name + "_act",
                target=j.name,
                trntype=mujoco.mjtTrn.mjTRN_JOINT,
                ctrlrange=[-0.3, 1.4],
                ctrllimited=True,
            )
            a.set_to_position(kp=0.5)
            joints.append(j.name)
            actuators.append(a.name)
        fingers[finger] = (j1.name, j2.name)
    hand = SceneHand(
        name="test_gripper",
        joint_names=tuple(joints),
        actuator_names=tuple(actuators),
        fingers=fingers,
        palm_body="palm",
        palm_pos=np.zeros(3),
        palm_quat=np.array([1.0, 0, 0, 0]),
    )
    return spec, hand


def add_cylinder(
    spec: mujoco.MjSpec, radius: float = 0.025, half_height: float = 0.06, mass: float = 0.15
) -> SceneObject:
    body = spec.worldbody.add_body(name=OBJECT_BODY, pos=[0, 0, half_height])
    body.add_freejoint(name=OBJECT_JOINT)
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[radius, half_height, 0],
        mass=mass,
        friction=[1.0, 0.01, 0.0001],
        condim=4,
        solref=[0.005, 1.0],
    )
    return SceneObject(
        name="cylinder",
        category="bottle",
        com=np.zeros(3),
        radius=float(np.hypot(radius, half_height)),
        mass=mass,
    )


def gripper_scene(mode: str = "annotation", table: bool = False, timestep: float = 0.002):
    spec, hand = gripper_spec()
    obj = add_cylinder(spec)
    return assemble(spec, hand, obj, table=table, mode=mode, timestep=timestep)


# palm above the cylinder's top, fingers straddling it
GRASP_R = np.eye(3)
GRASP_T = np.array([0.0, 0.0, 0.13])
OPEN_U = np.full(6, -0.2)
CLOSED_U = np.array([1.0, 0.6] * 3)
