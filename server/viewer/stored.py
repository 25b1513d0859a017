"""Pose a stored grasp for the reviewer: the scene of its hand and object, and the ``qpos`` that puts them where
the grasp was captured.

A captured record (``server.sim.capture.record_from_state``, ``pose_frame = "palm"``) holds the palm (base) pose
in the sim world, the hand's joint values by name and the object's world pose in ``meta["object_pose"]``. The
six base joints come from the palm pose (``Scene.base_targets``, the closed-form inverse of the paper's six virtual
links), the hand joints from the stored values, the object's free joint from its stored pose (else its home pose).
No simulation runs: the reviewer sees exactly the stored numbers.

Public: :func:`stored_grasp_scene`, :func:`stored_grasp_qpos`.
"""

from __future__ import annotations

import threading
from functools import lru_cache
from typing import Any

import mujoco
import numpy as np

from server.errors import UserError


class StoredGraspError(UserError):
    code = "stored_grasp"


_scene_lock = threading.Lock()


@lru_cache(maxsize=16)
def _scene(hand: str, obj: str) -> Any:
    from server.robots import load_hand
    from server.sim import build_scene

    return build_scene(load_hand(hand), obj)


def stored_grasp_qpos(scene: Any, record: dict[str, Any]) -> np.ndarray:
    """The full ``qpos`` (nq,) of ``scene`` posed as ``record`` (GraspRecord fields; arrays or lists)."""
    qpos = np.array(scene.model.qpos0, dtype=float)
    quat = np.asarray(record["base_quat_wxyz"], dtype=float).reshape(4)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat / np.linalg.norm(quat))
    qpos[scene.base_qpos_adr] = scene.base_targets(R.reshape(3, 3), np.asarray(record["base_pos"], dtype=float))
    values = dict(zip(record["joint_names"], np.asarray(record["joint_values"], dtype=float), strict=True))
    missing = [n for n in scene.hand.joint_names if n not in values]
    if missing:
        raise StoredGraspError(f"grasp {record.get('id')} has no value for joints {missing}")
    for name, adr in zip(scene.hand.joint_names, scene.hand_qpos_adr, strict=True):
        qpos[adr] = values[name]
    pose = (record.get("meta") or {}).get("object_pose")
    a = scene.object_qpos_adr
    if pose is not None:
        qpos[a : a + 3] = pose["pos"]
        qpos[a + 3 : a + 7] = pose["quat_wxyz"]
    else:
        qpos[a : a + 7] = scene.object_home
    return qpos


def stored_grasp_scene(record: dict[str, Any]) -> tuple[Any, np.ndarray]:
    """``(scene, qpos)`` for a stored grasp: the annotation scene of its hand and object (cached) and its pose."""
    with _scene_lock:
        scene = _scene(str(record["hand"]), str(record["object_name"]))
    return scene, stored_grasp_qpos(scene, record)
