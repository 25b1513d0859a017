"""Capture a simulated grasp as a ``server.grasp.GraspRecord`` and put a record back into a scene.

Frames. A record is in the OBJECT frame (the object body's frame: its mesh file's frame, for bundled objects the
bottom centre, z up), as ``GraspRecord``, ``annotation_db`` and every export say for ``pose_frame = "palm"``:
``base_pos``/``base_quat_wxyz`` are the palm frame's pose (the pose the six virtual base joints track) relative to
the object, and ``contact_positions``/``contact_normals`` are object-frame points and directions, so a training set
does not depend on where the scene put the object. With the object body at world pose ``(t_o, q_o)`` (rotation
``R_o``) at the captured instant, a world point ``p`` is stored as ``R_o^T (p - t_o)``, a normal ``n`` as
``R_o^T n``, the palm orientation ``q`` as ``q_o^-1 q``. The tangential contact forces are contact-frame
components (no frame to change). The world pose at capture is kept in ``meta["object_pose"]`` (``pos`` +
``quat_wxyz``), so the world scene is rebuilt as ``object_pose ∘ stored`` (:func:`record_palm_world`,
:func:`record_contacts_world`); a record without it (an imported grasp) is placed on the object's home pose in the
scene. ``meta["table"]`` says whether the scene had a table, ``meta["frame"] = "object"`` marks records in this
convention (records captured before it had world-frame values).

Public: :func:`record_from_state`, :func:`restore_record`, :func:`record_object_pose`, :func:`record_palm_world`,
:func:`record_contacts_world`, :func:`world_to_object`, :func:`object_to_world`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Protocol

import mujoco
import numpy as np

from server.errors import UserError
from server.grasp import GraspRecord
from server.sim.contacts import Contact, max_penetration
from server.sim.grasps import scene_retargeter
from server.sim.scene import Scene
from server.sim.session import SimSession, SimState

if TYPE_CHECKING:
    from server.retarget.retargeter import Retargeter
    from server.sim.lift import LiftResult


class QualityFields(Protocol):
    """What a capture stores of a grasp's quality: :class:`server.grasp.GraspQuality` and the pipeline's
    ``GraspQualitySummary`` both have it."""

    @property
    def force_closure(self) -> bool: ...

    @property
    def epsilon(self) -> float: ...

    @property
    def torque_length(self) -> float: ...

    @property
    def mu(self) -> float: ...

    @property
    def rays(self) -> int: ...


class CaptureError(UserError):
    code = "capture"


# ------------------------------------------------------------------------------------------------ frames


def _unit_quat(quat: Any, what: str) -> np.ndarray:
    q = np.asarray(quat, dtype=float).reshape(-1)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if q.shape != (4,) or not np.all(np.isfinite(q)) or norm < 1e-9:
        raise CaptureError(
            f"{what} must be a finite non-zero quaternion (w, x, y, z), got {np.asarray(quat).tolist()}"
        )
    return q / norm


def _position(pos: Any, what: str) -> np.ndarray:
    p = np.asarray(pos, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise CaptureError(f"{what} must be 3 finite numbers (metres), got {np.asarray(pos).tolist()}")
    return p


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
    return R.reshape(3, 3)


def _mul_quat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out


def world_to_object(
    object_pos: np.ndarray, object_quat: np.ndarray, pos: np.ndarray, quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A world pose ``(pos (3,) m, quat_wxyz (4,))`` expressed in the frame of an object body at world pose
    ``(object_pos, object_quat)``: ``(R_o^T (pos - t_o), q_o^-1 q)`` (unit quaternion)."""
    q_o = _unit_quat(object_quat, "object quaternion")
    R_o = _quat_to_mat(q_o)
    inv = q_o * np.array([1.0, -1.0, -1.0, -1.0])
    q = _mul_quat(inv, _unit_quat(quat, "quaternion"))
    return R_o.T @ (np.asarray(pos, dtype=float) - np.asarray(object_pos, dtype=float)), q / np.linalg.norm(q)


def object_to_world(
    object_pos: np.ndarray, object_quat: np.ndarray, pos: np.ndarray, quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`world_to_object`: an object-frame pose -> world ``(t_o + R_o pos, q_o q)``."""
    q_o = _unit_quat(object_quat, "object quaternion")
    q = _mul_quat(q_o, _unit_quat(quat, "quaternion"))
    world = np.asarray(object_pos, dtype=float) + _quat_to_mat(q_o) @ np.asarray(pos, dtype=float)
    return world, q / np.linalg.norm(q)


def _field(record: Any, name: str, default: Any = None) -> Any:
    if isinstance(record, Mapping):
        return record.get(name, default)
    return getattr(record, name, default)


def record_object_pose(scene: Scene, record: Any) -> tuple[np.ndarray, np.ndarray]:
    """The object body's world pose ``(pos (3,) m, quat_wxyz (4,))`` a record's object-frame values hang on:
    ``meta["object_pose"]`` (the pose at capture), else the object's home pose in ``scene``. ``record``: a
    ``GraspRecord`` or a mapping of its fields."""
    pose = (_field(record, "meta") or {}).get("object_pose")
    if pose is None:
        return np.array(scene.object_home[:3], dtype=float), np.array(scene.object_home[3:7], dtype=float)
    if not isinstance(pose, Mapping) or "pos" not in pose or "quat_wxyz" not in pose:
        raise CaptureError('meta["object_pose"] must be {"pos": [x, y, z], "quat_wxyz": [w, x, y, z]}')
    return _position(pose["pos"], 'meta["object_pose"]["pos"]'), _unit_quat(
        pose["quat_wxyz"], 'meta["object_pose"]["quat_wxyz"]'
    )


def record_palm_world(scene: Scene, record: Any) -> tuple[np.ndarray, np.ndarray]:
    """The palm frame's world pose ``(R (3,3), T (3,) m)`` of a record in ``scene``: ``object_pose ∘ base pose``."""
    obj_pos, obj_quat = record_object_pose(scene, record)
    pos, quat = object_to_world(
        obj_pos,
        obj_quat,
        _position(_field(record, "base_pos"), "base_pos"),
        _unit_quat(_field(record, "base_quat_wxyz"), "base_quat_wxyz"),
    )
    return _quat_to_mat(quat), pos


def record_contacts_world(scene: Scene, record: Any) -> tuple[np.ndarray, np.ndarray]:
    """A record's contacts in ``scene``'s world: ``(points (k,3) m, normals (k,3) unit, into the object)``."""
    obj_pos, obj_quat = record_object_pose(scene, record)
    R_o = _quat_to_mat(obj_quat)
    points = np.asarray(_field(record, "contact_positions", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    normals = np.asarray(_field(record, "contact_normals", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    return obj_pos + points @ R_o.T, normals @ R_o.T


# ----------------------------------------------------------------------------------------------- capture


def record_from_state(
    scene: Scene,
    state: SimState,
    contacts: list[Contact],
    quality: QualityFields | None = None,
    lift: LiftResult | None = None,
    source: str = "capture",
    retargeter: Retargeter | None = None,
    **extra: Any,
) -> GraspRecord:
    """A ``GraspRecord`` of a captured sim state (+ its contacts, grasp quality and lift result, if judged).

    ``state`` and ``contacts`` (world frame) must be of one instant (``SimSession.state()`` / ``.contacts()``); the
    record holds the palm pose and the contacts in the object body's frame at that instant (module docstring) and
    the object's world pose in ``meta["object_pose"]``.

    ``calibration_version`` (the record's): an explicit ``calibration_version=`` keyword, else
    ``retargeter.calibration_version`` when the retargeter that drove the hand is given (a pipeline's), else the
    version the scripted grasps use (:func:`server.sim.grasps.scene_retargeter`: the store's active calibration).
    """
    desc = scene.description
    if "calibration_version" in extra:
        calibration_version = int(extra.pop("calibration_version") or 0)
    elif retargeter is not None:
        calibration_version = int(getattr(retargeter, "calibration_version", 0) or 0)
    else:
        rt = scene_retargeter(scene)
        calibration_version = int(getattr(rt, "calibration_version", 0) or 0) if rt is not None else 0
    obj_pos = _position(state.object_pose[0], "object position")
    obj_quat = _unit_quat(state.object_pose[1], "object quaternion")
    base_pos, base_quat = world_to_object(obj_pos, obj_quat, state.base_pose[0], state.base_pose[1])
    R_o = _quat_to_mat(obj_quat)
    points = np.array([c.pos for c in contacts], dtype=float).reshape(-1, 3)
    normals = np.array([c.normal for c in contacts], dtype=float).reshape(-1, 3)
    meta = {
        "object_pose": {"pos": [float(x) for x in obj_pos], "quat_wxyz": [float(x) for x in obj_quat]},
        "frame": "object",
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
        base_pos=base_pos,
        base_quat_wxyz=base_quat,
        actuator_names=list(scene.hand.actuator_names),
        actuator_values=np.asarray(state.u, dtype=float),
        contact_positions=(points - obj_pos) @ R_o,
        contact_normals=normals @ R_o,
        contact_normal_forces=np.array([c.normal_force for c in contacts]),
        contact_tangent_forces=np.array([c.tangent_force for c in contacts]).reshape(-1, 2),
        contact_penetrations=np.array([c.penetration for c in contacts]),
        contact_bodies=[c.hand_body for c in contacts],
        contact_fingers=[c.finger for c in contacts],
        contact_parts=[c.part or "" for c in contacts],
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
    """Put a ``GraspRecord`` (or its dict) into ``scene``: object at ``meta["object_pose"]`` (else its home pose),
    palm at that pose ∘ the stored object-frame base pose (:func:`record_palm_world`), joints at their stored
    values, actuators at the stored targets, the object free with its weight cancelled; then ``settle_s`` seconds
    of simulation (0: none, the state as placed) so the contact forces build up again. Returns the session and its
    state (ready for :func:`server.sim.lift.lift_test`)."""
    rec = record if isinstance(record, GraspRecord) else GraspRecord.from_dict(record)
    if rec.hand != scene.hand.name:
        raise CaptureError(f"the grasp is for hand {rec.hand!r}, the scene has {scene.hand.name!r}")
    if rec.object_name != scene.obj.name:
        raise CaptureError(f"the grasp is on object {rec.object_name!r}, the scene has {scene.obj.name!r}")
    if not np.isfinite(settle_s) or settle_s < 0:
        raise CaptureError(f"settle_s must be >= 0 seconds, got {settle_s}")
    obj_pos, obj_quat = record_object_pose(scene, rec)
    R, T = record_palm_world(scene, rec)
    session = SimSession(scene)
    m, d = scene.model, session.data
    names = list(rec.joint_names)
    missing = [n for n in scene.hand.joint_names if n not in names]
    if missing:
        raise CaptureError(f"the grasp has no value for joints {missing}")
    values = dict(zip(names, np.asarray(rec.joint_values, dtype=float), strict=True))
    for name, adr in zip(scene.hand.joint_names, scene.hand_qpos_adr, strict=True):
        d.qpos[adr] = values[name]
    d.qpos[scene.object_qpos_adr : scene.object_qpos_adr + 3] = obj_pos
    d.qpos[scene.object_qpos_adr + 3 : scene.object_qpos_adr + 7] = obj_quat
    u = np.asarray(rec.actuator_values, dtype=float)
    if list(rec.actuator_names) and list(rec.actuator_names) != list(scene.hand.actuator_names):
        by = dict(zip(rec.actuator_names, u, strict=True))
        absent = [n for n in scene.hand.actuator_names if n not in by]
        if absent:
            raise CaptureError(f"the grasp has no value for actuators {absent}")
        u = np.array([by[n] for n in scene.hand.actuator_names])
    # free object, weight cancelled while the contact forces build up (as when a scripted grasp is captured)
    session.hold_object(False)
    state = session.teleport(R, T, u if u.size else None)
    d.xfrc_applied[scene.object_body_id, :3] = -m.opt.gravity * m.body_mass[scene.object_body_id]
    dt = m.opt.timestep * 10
    for _ in range(round(settle_s / dt)):
        state = session.step(R, T, None, substeps=10)
    d.xfrc_applied[scene.object_body_id] = 0.0
    return session, state
