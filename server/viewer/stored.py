"""Pose a stored grasp for the reviewer: the scene of its hand and object, and the ``qpos`` that puts them where
the grasp was captured.

A captured record (``server.sim.capture.record_from_state``, ``pose_frame = "palm"``) holds the palm (base) pose
and the contacts in the object body's frame, the hand's joint values by name and the object's world pose at capture
in ``meta["object_pose"]`` (a record without it, e.g. an imported grasp, sits on the object's home pose). The world
palm pose is ``object_pose ∘ stored`` (``server.sim.capture.record_palm_world``); the six base joints come from it
(``Scene.base_targets``, the closed-form inverse of the paper's six virtual links), the hand joints from the stored
values, the object's free joint from its world pose. No simulation runs: the reviewer sees exactly the stored
numbers.

:func:`stored_grasp_lift` is the exception, on request: the grasp's lift test run again from the stored state (as
``ufg sim lift`` does), its trajectory kept so the reviewer can watch the object held or dropped.

Public: :func:`stored_grasp_scene`, :func:`stored_grasp_qpos`, :func:`stored_grasp_palm`,
:func:`stored_grasp_contacts`, :func:`stored_grasp_lift`, :func:`forget_scenes`.
"""

from __future__ import annotations

import threading
from functools import lru_cache
from typing import Any

import numpy as np

from server.errors import UserError
from server.grasp import GraspRecord, GraspRecordError
from server.robots import load_hand
from server.sim import Scene, build_scene
from server.sim.capture import (
    CaptureError,
    record_contacts_world,
    record_object_pose,
    record_palm_world,
    restore_record,
)
from server.sim.lift import LiftParams, LiftResult, lift_test


class StoredGraspError(UserError):
    code = "stored_grasp"


_scene_lock = threading.Lock()


@lru_cache(maxsize=16)
def _scene(hand: str, obj: str) -> Scene:
    return build_scene(load_hand(hand), obj)


def forget_scenes() -> None:
    """Drop the cached review scenes (an object's functional parts were edited: the next review builds its scene
    with them)."""
    with _scene_lock:
        _scene.cache_clear()


def stored_grasp_qpos(scene: Scene, record: dict[str, Any]) -> np.ndarray:
    """The full ``qpos`` (nq,) of ``scene`` posed as ``record`` (GraspRecord fields; arrays or lists)."""
    qpos = np.array(scene.model.qpos0, dtype=float)
    values = dict(zip(record["joint_names"], np.asarray(record["joint_values"], dtype=float), strict=True))
    missing = [n for n in scene.hand.joint_names if n not in values]
    if missing:
        raise StoredGraspError(f"grasp {record.get('id')} has no value for joints {missing}")
    try:
        obj_pos, obj_quat = record_object_pose(scene, record)
        R, T = record_palm_world(scene, record)
    except CaptureError as exc:
        raise StoredGraspError(f"grasp {record.get('id')}: {exc}") from None
    qpos[scene.base_qpos_adr] = scene.base_targets(R, T)
    for name, adr in zip(scene.hand.joint_names, scene.hand_qpos_adr, strict=True):
        qpos[adr] = values[name]
    a = scene.object_qpos_adr
    qpos[a : a + 3] = obj_pos
    qpos[a + 3 : a + 7] = obj_quat
    return qpos


def stored_grasp_palm(scene: Scene, record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The stored grasp's palm frame in ``scene``'s world: ``(R (3,3), T (3,) m)`` (where the camera looks)."""
    try:
        return record_palm_world(scene, record)
    except CaptureError as exc:
        raise StoredGraspError(f"grasp {record.get('id')}: {exc}") from None


def stored_grasp_contacts(scene: Scene, record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The stored grasp's contacts in ``scene``'s world: ``(points (k,3) m, normals (k,3) into the object)``."""
    try:
        return record_contacts_world(scene, record)
    except CaptureError as exc:
        raise StoredGraspError(f"grasp {record.get('id')}: {exc}") from None


def stored_grasp_scene(record: dict[str, Any]) -> tuple[Scene, np.ndarray]:
    """``(scene, qpos)`` for a stored grasp: the annotation scene of its hand and object (cached) and its pose."""
    with _scene_lock:
        scene = _scene(str(record["hand"]), str(record["object_name"]))
    return scene, stored_grasp_qpos(scene, record)


def stored_grasp_lift(
    scene: Scene, record: dict[str, Any], frame_s: float = 0.04, unjudged: LiftParams | None = None
) -> LiftResult:
    """The stored grasp's lift test run again in ``scene`` with the parameters it was judged with (its
    ``lift_params``; ``unjudged``, a ``LiftParams``, when it has none: the studio's ``UFG_LIFT_*`` settings, else the
    defaults), as ``ufg sim lift`` runs it: a ``server.sim.LiftResult`` whose ``trajectory`` holds ``scene``'s
    ``qpos`` every ``frame_s`` seconds of simulated time (at least one step)."""
    params = LiftParams.of_record(record, unjudged or LiftParams())
    try:
        _, state = restore_record(scene, GraspRecord.from_dict(record, strict=False))
    except (CaptureError, GraspRecordError) as exc:
        raise StoredGraspError(f"grasp {record.get('id')}: {exc}") from None
    dt = float(params.timestep or scene.model.opt.timestep)
    return lift_test(scene, state, params, record_every=max(1, round(frame_s / dt)))
