"""Synthetic grasp records for tests and benchmarks (random but valid values; never real annotations).

``seed_library(session, store=None, ...)`` registers a hand, users and objects in several categories;
``synthetic_records(rng, hand, objects, count)`` yields grasp-record mappings for them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from annotation_db import queries
from annotation_db.models import User

SHADOW_JOINT_NAMES = (
    ["rh_WRJ2", "rh_WRJ1"]
    + [f"rh_{f}J{i}" for f in ("FF", "MF", "RF") for i in (4, 3, 2, 1)]
    + [f"rh_LFJ{i}" for i in (5, 4, 3, 2, 1)]
    + [f"rh_THJ{i}" for i in (5, 4, 3, 2, 1)]
)


@dataclass(frozen=True)
class Library:
    hand: str
    joint_names: list[str]
    actuator_names: list[str]
    objects: list[str]
    annotator: User
    reviewer: User
    admin: User


def seed_library(
    session: Session,
    hand: str = "shadow",
    joint_names: Sequence[str] = SHADOW_JOINT_NAMES,
    categories: dict[str, int] | None = None,
    n_actuators: int = 20,
) -> Library:
    """Register ``hand``, three users (admin, reviewer, annotator) and objects ``<category>_<i>``."""
    categories = categories or {"mug": 7, "bottle": 5, "knife": 3}
    admin, _ = queries.create_user(session, "admin", "admin")
    reviewer, _ = queries.create_user(session, "rev", "reviewer", actor=admin)
    annotator, _ = queries.create_user(session, "ann", "annotator", actor=admin)
    actuators = [f"A_{i}" for i in range(n_actuators)]
    queries.register_hand(session, hand, joint_names=list(joint_names), actuator_names=actuators, actor=admin)
    objects = []
    for cat, n in categories.items():
        for i in range(n):
            name = f"{cat}_{i:02d}"
            queries.register_object(session, name, cat, scale=1.0 + 0.01 * i, actor=admin)
            objects.append(name)
    return Library(hand, list(joint_names), actuators, objects, annotator, reviewer, admin)


def _unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def synthetic_records(
    rng: np.random.Generator,
    lib: Library,
    count: int,
    status: str = "accepted",
    objects: Sequence[str] | None = None,
) -> Iterator[dict]:
    """``count`` random grasp records over ``objects`` (default: all of the library's), round-robin."""
    objects = list(objects or lib.objects)
    n, m = len(lib.joint_names), len(lib.actuator_names)
    quats = _unit_quats(rng, count)
    for i in range(count):
        k = int(rng.integers(0, 6))
        contacts = rng.normal(size=(k, 10))
        contacts[:, 9] = np.abs(contacts[:, 9]) * 1e-3
        has_human = i % 3 != 0
        yield {
            "hand": lib.hand,
            "object": objects[i % len(objects)],
            "calibration_version": int(i % 2),
            "base_pos": rng.normal(scale=0.1, size=3),
            "base_quat_wxyz": quats[i],
            "joint_names": lib.joint_names,
            "joint_values": rng.uniform(-1.5, 1.5, size=n),
            "actuator_names": lib.actuator_names,
            "actuator_values": rng.uniform(-1.0, 1.0, size=m),
            "human_keypoints": rng.normal(scale=0.05, size=(21, 3)) if has_human else None,
            "human_angles": rng.uniform(-1, 1, size=20) if has_human else None,
            "handedness": "right" if has_human else None,
            "contacts": contacts,
            "contact_bodies": [f"rh_body{j}" for j in range(k)],
            "contact_fingers": [("thumb", "index", "middle", "ring", "little", "")[j % 6] for j in range(k)],
            "contact_parts": [("handle", "", "trigger")[(i + j) % 3] for j in range(k)],
            "force_closure": bool(i % 2),
            "epsilon": float(rng.uniform(0, 0.3)),
            "torque_length": 0.05,
            "mu": 0.5,
            "rays": 6,
            "lift_passed": None if i % 5 == 0 else bool(i % 3),
            "lift_translation_m": float(rng.uniform(0, 0.02)),
            "lift_rotation_deg": float(rng.uniform(0, 10)),
            "lift_params": {"height_m": 0.1, "duration_s": 1.0},
            "status": status,
            "meta": {"i": i},
        }
