"""Capture a simulated grasp as a ``server.grasp.GraspRecord`` and put a record back into a scene.

A record stores the palm (base) pose in the sim world (``pose_frame = "palm"``), the hand's joint values by name,
the actuator targets u, the contacts (world frame), force closure + epsilon and the lift test. The object's pose in
the world (``meta["object_pose"]``: ``pos`` + ``quat_wxyz``) and whether the scene had a table
(``meta["table"]``) are kept in ``meta`` so ``ufg sim lift GRASP.json`` rebuilds the same scene.

Public: :func:`record_from_state`, :func:`restore_record`.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from server.errors import UserError
from server.sim.contacts import Contact, max_penetration
from server.sim.scene import Scene
from server.sim.session import SimSession, SimState


class CaptureError(UserError):
    code = "capture"


def record_from_state(
    scene: Scene,
    state: SimState,
    contacts: list[Contact],
    quality: Any | None = None,
    lift: Any | None = None,
    source: str = "capture",
    retargeter: Any | None = None,
    **extra: Any,
) -> Any:
    """A ``GraspRecord`` of a captured sim state (+ its contacts, grasp quality and lift result, if judged).

    ``calibration_version`` (the record's): an explicit ``calibration_version=`` keyword, else
    ``retargeter.calibration_version`` when the retargeter that drove the hand is given (a pipeline's), else the
    version the scripted grasps use (:func:`server.sim.grasps.scene_retargeter`: the store's active calibration).
    """
    from server.grasp import GraspRecord

    desc = scene.description
    if "calibration_version" in extra:
        calibration_version = int(extra.pop("calibration_version") or 0)
    elif retargeter is not None:
        calibration_version = int(getattr(retargeter, "calibration_version", 0) or 0)
    else:
        from server.sim.grasps import scene_retargeter

        rt = scene_retargeter(scene)
        calibration_version = int(getattr(rt, "calibration_version", 0) or 0) if rt is not None else 0
    pos, quat = state.object_pose
    meta = {
        "object_pose": {"pos": [float(x) for x in pos], "quat_wxyz": [float(x) for x in quat]},
        "table": bool(scene.table),
        "sim_time": float(state.time),
    }
    meta.update(extra.pop("meta", {}) or {})
    kwargs: dict[str, Any] = dict(  # noqa: C408 (keyword names = the record fields)
        hand=scene.hand.name,
        hand_version=int(getattr(desc, "version", 1) or 1),
        calibration_version=calibration_version,
        object_name=scene.obj.name,
        joint_names=list(state.q),
        joint_values=np.array(list(state.q.values())),
        base_pos=np.asarray(state.base_pose[0], dtype=float),
        base_quat_wxyz=np.asarray(state.base_pose[1], dtype=float),
        actuator_names=list(scene.hand.actuator_names),
        actuator_values=np.asarray(state.u, dtype=float),
        contact_positions=np.array([c.pos for c in contacts]).reshape(-1, 3),
        contact_normals=np.array([c.normal for c in contacts]).reshape(-1, 3),
        contact_normal_forces=np.array([c.normal_force for c in contacts]),
        contact_tangent_forces=np.array([c.tangent_force for c in contacts]).reshape(-1, 2),
        contact_penetrations=np.array([c.penetration for c in contacts]),
        contact_bodies=[c.hand_body for c in contacts],
        contact_fingers=[c.finger for c in contacts],
        penetration=float(max_penetration(contacts)),
        source=source,
        meta=meta,
    )
    if quality is not None:
        kwargs.update(
            force_closure=bool(quality.force_closure),
            epsilon=float(quality.epsilon),
            torque_length=float(quality.torque_length),
            mu=float(quality.mu),
            rays=int(quality.rays),
        )
    if lift is not None:
        kwargs.update(
            lift_passed=bool(lift.passed),
            lift_translation_m=float(lift.translation_m),
            lift_rotation_deg=float(lift.rotation_deg),
            lift_params=lift.params.to_dict(),
        )
    kwargs.update(extra)
    return GraspRecord(**kwargs)


def restore_record(scene: Scene, record: Any, settle_s: float = 0.05) -> tuple[SimSession, SimState]:
    """Put a ``GraspRecord`` (or its dict) into ``scene``: palm at the stored base pose, joints at their stored
    values, actuators at the stored targets, object at ``meta["object_pose"]`` (else its home pose), free with its
    weight cancelled; then ``settle_s`` of simulation so the contact forces build up again. Returns the session
    and its state (ready for :func:`server.sim.lift.lift_test`)."""
    from server.grasp import GraspRecord

    rec = record if isinstance(record, GraspRecord) else GraspRecord.from_dict(record)
    if rec.hand != scene.hand.name:
        raise CaptureError(f"the grasp is for hand {rec.hand!r}, the scene has {scene.hand.name!r}")
    if rec.object_name != scene.obj.name:
        raise CaptureError(f"the grasp is on object {rec.object_name!r}, the scene has {scene.obj.name!r}")
    session = SimSession(scene)
    m, d = scene.model, session.data
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(rec.base_quat_wxyz, dtype=float))
    R = R.reshape(3, 3)
    names = list(rec.joint_names)
    missing = [n for n in scene.hand.joint_names if n not in names]
    if missing:
        raise CaptureError(f"the grasp has no value for joints {missing}")
    values = dict(zip(names, np.asarray(rec.joint_values, dtype=float), strict=True))
    for name, adr in zip(scene.hand.joint_names, scene.hand_qpos_adr, strict=True):
        d.qpos[adr] = values[name]
    pose = (rec.meta or {}).get("object_pose")
    if pose is not None:
        d.qpos[scene.object_qpos_adr : scene.object_qpos_adr + 3] = pose["pos"]
        d.qpos[scene.object_qpos_adr + 3 : scene.object_qpos_adr + 7] = pose["quat_wxyz"]
    u = np.asarray(rec.actuator_values, dtype=float)
    if list(rec.actuator_names) and list(rec.actuator_names) != list(scene.hand.actuator_names):
        by = dict(zip(rec.actuator_names, u, strict=True))
        u = np.array([by[n] for n in scene.hand.actuator_names])
    # free object, weight cancelled while the contact forces build up (as when a scripted grasp is captured)
    session.hold_object(False)
    state = session.teleport(R, np.asarray(rec.base_pos, dtype=float), u if u.size else None)
    d.xfrc_applied[scene.object_body_id, :3] = -m.opt.gravity * m.body_mass[scene.object_body_id]
    dt = m.opt.timestep * 10
    for _ in range(max(1, round(settle_s / dt))):
        state = session.step(R, np.asarray(rec.base_pos, dtype=float), None, substeps=10)
    d.xfrc_applied[scene.object_body_id] = 0.0
    return session, state
