"""Hand-object contacts of a MuJoCo state, in the form grasp quality (force closure, epsilon) needs.

MuJoCo's ``data.contact[i]`` has a frame whose first row is the normal pointing from ``geom1`` to ``geom2``, and
``mj_contactForce`` gives the contact force in that frame (``f[0]`` normal, ``f[1:3]`` tangential). Here only the
pairs between a hand geom and an object geom are kept, and the normal is flipped where needed so it always points
*into the object* (from the hand to the object): the convention of ``server.grasp.quality.evaluate``.

Public: :class:`Contact`, :func:`hand_object_contacts`, :func:`contact_arrays`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from server.sim.scene import Scene


@dataclass(frozen=True)
class Contact:
    """One hand-object contact (world frame, metres, newtons).

    ``pos``: contact point; ``normal``: unit normal pointing into the object; ``normal_force`` (>= 0) and
    ``tangent_force`` (2,) in the contact frame (tangents ``frame[1]``, ``frame[2]``, oriented with the normal);
    ``hand_body``: the hand link touching; ``finger``: thumb/index/middle/ring/little or ``"palm"``;
    ``penetration``: depth of interpenetration (>= 0).
    """

    pos: np.ndarray
    normal: np.ndarray
    normal_force: float
    tangent_force: np.ndarray
    hand_body: str
    finger: str
    penetration: float
    hand_geom: int = -1
    object_geom: int = -1

    def to_dict(self) -> dict:
        return {
            "pos": [float(x) for x in self.pos],
            "normal": [float(x) for x in self.normal],
            "normal_force": float(self.normal_force),
            "tangent_force": [float(x) for x in self.tangent_force],
            "hand_body": self.hand_body,
            "finger": self.finger,
            "penetration": float(self.penetration),
        }


def hand_object_contacts(scene: Scene, data: mujoco.MjData, active_only: bool = True) -> list[Contact]:
    """All hand-object contacts of ``data`` (after a step or ``mj_forward``).

    ``active_only`` drops contacts inside the collision margin that are not touching (``dist > 0``).
    """
    model = scene.model
    hand = scene.hand_geom_mask
    obj = scene.object_geom_mask
    out: list[Contact] = []
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if hand[g1] and obj[g2]:
            hg, og, sign = g1, g2, 1.0
        elif hand[g2] and obj[g1]:
            hg, og, sign = g2, g1, -1.0
        else:
            continue
        dist = float(c.dist)
        if active_only and dist > 0.0:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        frame = c.frame.reshape(3, 3)
        body = int(model.geom_bodyid[hg])
        out.append(
            Contact(
                pos=c.pos.copy(),
                normal=sign * frame[0].copy(),
                normal_force=float(f6[0]),
                tangent_force=sign * f6[1:3].copy(),
                hand_body=model.body(body).name,
                finger=scene.geom_finger[hg],
                penetration=max(0.0, -dist),
                hand_geom=hg,
                object_geom=og,
            )
        )
    return out


def contact_arrays(contacts: list[Contact]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points (n,3), normals (n,3) into the object, normal forces (n,))`` for grasp quality."""
    if not contacts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    pts = np.stack([c.pos for c in contacts])
    nrm = np.stack([c.normal for c in contacts])
    fn = np.array([c.normal_force for c in contacts])
    return pts, nrm, fn


def fingers_in_contact(contacts: list[Contact]) -> list[str]:
    """The distinct fingers (and ``"palm"``) touching the object, in first-contact order."""
    seen: list[str] = []
    for c in contacts:
        if c.finger not in seen:
            seen.append(c.finger)
    return seen


def max_penetration(contacts: list[Contact]) -> float:
    """The deepest hand-object interpenetration (metres), 0 with no contact."""
    return max((c.penetration for c in contacts), default=0.0)
