"""Hand-object contacts of a MuJoCo state, in the form grasp quality (force closure, epsilon) needs.

MuJoCo's ``data.contact[i]`` has a frame whose first row is the normal pointing from ``geom1`` to ``geom2``, and
``mj_contactForce`` gives the contact force in that frame (``f[0]`` normal, ``f[1:3]`` tangential). Here only the
pairs between a hand geom and an object geom are kept, and the normal is flipped where needed so it always points
*into the object* (from the hand to the object): the convention of ``server.grasp.quality.evaluate``.

Each contact also names the object's **functional part** it lies on (``part``: the object description's named
regions, the paper's functional grasp targets: a drill's trigger, a mug's handle, a flashlight's button; ``None``
elsewhere or for an object without parts). A contact point is on the surface to within its penetration, so a part's
box counts :data:`PART_MARGIN_M` larger on every side; where two parts overlap (a trigger on a drill's handle) the
smaller, more specific one wins. :func:`functional_contacts` sums a frame up as ``{part: [fingers]}``.

MuJoCo 4.0's multi-point collision (multiccd) sometimes reported one contact of a geom pair twice: the same point,
the same frame, the force shared equally between the two (on the real recording, 10-21 % of the hand-object contacts
of the bundled hands). MuJoCo 4.2 reports none on the bundled hands and objects or the recording, but a model may
still bring them, and they are one contact: :func:`hand_object_contacts` keeps the first and gives it the forces of
both (the total force at that point), so the studio's contact count, the viewer's cones and the captured and
exported contacts count it once. Force closure is unchanged (a repeat's wrenches equal the first's to round-off:
they add no point to the hull).

Public: :class:`Contact`, :func:`hand_object_contacts`, :func:`contact_arrays`, :func:`functional_contacts`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from server.sim.scene import Scene


@dataclass(frozen=True)
class Contact:
    """One hand-object contact (world frame, metres, newtons).

    ``pos``: contact point; ``normal``: unit normal pointing into the object; ``normal_force`` (>= 0) and
    ``tangent_force`` (2,) in the contact frame (tangents ``frame[1]``, ``frame[2]``, oriented with the normal);
    ``hand_body``: the hand link touching; ``finger``: thumb/index/middle/ring/little or ``"palm"``;
    ``penetration``: depth of interpenetration (>= 0); ``part``: the object's functional part the point lies on
    (see the module docstring), or ``None``.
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
    part: str | None = None

    def to_dict(self) -> dict:
        return {
            "pos": [float(x) for x in self.pos],
            "normal": [float(x) for x in self.normal],
            "normal_force": float(self.normal_force),
            "tangent_force": [float(x) for x in self.tangent_force],
            "hand_body": self.hand_body,
            "finger": self.finger,
            "penetration": float(self.penetration),
            "part": self.part,
        }


def hand_object_contacts(scene: Scene, data: mujoco.MjData, active_only: bool = True) -> list[Contact]:
    """All hand-object contacts of ``data`` (after a step or ``mj_forward``).

    ``active_only`` drops contacts inside the collision margin that are not touching (``dist > 0``). The pairs are
    picked and their frames, points and functional parts computed on MuJoCo's contact arrays at once; only the
    contact forces (``mj_contactForce``) are read one by one.
    """
    n = int(data.ncon)
    if n == 0:
        return []
    model = scene.model
    contact = data.contact
    geom = contact.geom[:n]
    hand_first = scene.hand_geom_mask[geom[:, 0]] & scene.object_geom_mask[geom[:, 1]]
    obj_first = scene.hand_geom_mask[geom[:, 1]] & scene.object_geom_mask[geom[:, 0]]
    dist = contact.dist[:n]
    keep = hand_first | obj_first
    if active_only:
        keep &= dist <= 0.0
    rows = np.flatnonzero(keep)
    if rows.size == 0:
        return []
    sign = np.where(hand_first[rows], 1.0, -1.0)
    hand_geom = np.where(hand_first[rows], geom[rows, 0], geom[rows, 1])
    obj_geom = np.where(hand_first[rows], geom[rows, 1], geom[rows, 0])
    pos = contact.pos[rows].copy()
    frame = contact.frame[rows]
    normal = frame[:, :3] * sign[:, None]
    first = _first_of_same(hand_geom, obj_geom, pos, frame)
    part = _parts_of(scene, data, pos)
    body_names = _body_names(scene)
    forces = np.zeros((rows.size, 6))
    for k, i in enumerate(rows.tolist()):
        mujoco.mj_contactForce(model, data, i, forces[k])
    kept = _fold_repeats(first, forces)
    out: list[Contact] = []
    for k in kept:
        i = int(rows[k])
        hg = int(hand_geom[k])
        out.append(
            Contact(
                pos=pos[k],
                normal=normal[k],
                normal_force=float(forces[k, 0]),
                tangent_force=sign[k] * forces[k, 1:3],
                hand_body=body_names[int(model.geom_bodyid[hg])],
                finger=scene.geom_finger[hg],
                penetration=max(0.0, -float(dist[i])),
                hand_geom=hg,
                object_geom=int(obj_geom[k]),
                part=part[k],
            )
        )
    return out


REPEAT_POINT_TOL_M = 1e-12
"""Two contacts of the same geom pair whose points agree to this (metres) and frames to :data:`REPEAT_FRAME_TOL`
are one contact reported twice: MuJoCo's own repeats agree to ~1e-15 m (a nanometre apart is two points)."""

REPEAT_FRAME_TOL = 1e-9
"""... and whose contact frames (unit vectors) agree to this: a repeat's frame is computed again, ~1e-12 apart."""


def _first_of_same(
    hand_geom: np.ndarray, obj_geom: np.ndarray, pos: np.ndarray, frame: np.ndarray
) -> np.ndarray | None:
    """For each contact the index of the first one it repeats (itself when it is the first), or ``None`` when no
    contact repeats another: same geom pair, point and frame (:data:`REPEAT_POINT_TOL_M`, :data:`REPEAT_FRAME_TOL`)."""
    n = pos.shape[0]
    if n < 2:
        return None
    same = (
        (hand_geom[:, None] == hand_geom[None, :])
        & (obj_geom[:, None] == obj_geom[None, :])
        & (np.abs(pos[:, None, :] - pos[None, :, :]).max(axis=2) <= REPEAT_POINT_TOL_M)
        & (np.abs(frame[:, None, :] - frame[None, :, :]).max(axis=2) <= REPEAT_FRAME_TOL)
    )
    first = same.argmax(axis=1)  # the diagonal is True: the first True is at or before k
    if np.all(first == np.arange(n)):
        return None
    while np.any(first[first] != first):  # a chain of near-equal points: all go to its first
        first = first[first]
    return first


def _fold_repeats(first: np.ndarray | None, forces: np.ndarray) -> list[int]:
    """The rows to keep of contacts whose first reports are ``first`` (:func:`_first_of_same`): each repeat's
    forces ``(n, 6)`` are added, in place, to its first report's, which alone is kept."""
    if first is None:
        return list(range(forces.shape[0]))
    repeat = first != np.arange(first.size)
    np.add.at(forces, first[repeat], forces[repeat])
    return np.flatnonzero(~repeat).tolist()


def _body_names(scene: Scene) -> list[str]:
    """Every body's name, by id (kept on the scene)."""
    names = scene.__dict__.get("_body_names")
    if names is None:
        names = [scene.model.body(b).name for b in range(scene.model.nbody)]
        scene.__dict__["_body_names"] = names
    return names


def _parts_of(scene: Scene, data: mujoco.MjData, pos: np.ndarray) -> list[str | None]:
    """The functional part each world point ``pos (k, 3)`` lies on (``None``: none), see the module docstring."""
    boxes = _part_boxes(scene)
    if boxes is None:
        return [None] * pos.shape[0]
    names, lo, hi = boxes
    R = data.xmat[scene.object_body_id].reshape(3, 3)
    local = ((pos - data.xpos[scene.object_body_id]) @ R)[:, None, :]  # R^T (p - o) per row: object frame
    inside = ((local >= lo) & (local <= hi)).all(axis=2)  # (k, parts), parts smallest first
    first = inside.argmax(axis=1)
    return [names[j] if hit else None for j, hit in zip(first.tolist(), inside.any(axis=1).tolist())]


PART_MARGIN_M = 0.003
"""How far outside a functional part's box (metres, every side) a contact still counts as on it."""


def refresh_parts(scene: Scene, description: Any) -> None:
    """Give ``scene`` its object's edited functional parts (``description``: the same object, re-read after an
    admin changed its parts): contacts are labelled with them from the next call on. Parts are labels, not physics:
    the compiled model stays as it is."""
    scene.object_description = description
    scene.__dict__.pop("_part_boxes", None)


def _part_boxes(scene: Scene) -> tuple[list[str], np.ndarray, np.ndarray] | None:
    """The object's functional parts as boxes in the object frame grown by :data:`PART_MARGIN_M`: ``(names,
    lo (p, 3), hi (p, 3))``, smallest first; ``None`` without parts (kept on the scene)."""
    if "_part_boxes" in scene.__dict__:
        return scene.__dict__["_part_boxes"]
    regions = getattr(scene.object_description, "functional_parts", None) or {}
    ordered = sorted(regions.values(), key=lambda r: (r.volume, r.name))
    boxes = None
    if ordered:
        c = np.array([r.center for r in ordered], dtype=float)
        h = np.array([r.half_extents for r in ordered], dtype=float) + PART_MARGIN_M
        boxes = ([r.name for r in ordered], c - h, c + h)
    scene.__dict__["_part_boxes"] = boxes
    return boxes


def functional_contacts(contacts: list[Contact]) -> dict[str, list[str]]:
    """``{part: [fingers touching it, first-contact order]}`` over the contacts that lie on a functional part
    (``{}`` when none does): e.g. ``{"trigger": ["index"], "handle": ["middle", "ring", "palm"]}``."""
    out: dict[str, list[str]] = {}
    for c in contacts:
        if c.part is not None:
            fingers = out.setdefault(c.part, [])
            if c.finger not in fingers:
                fingers.append(c.finger)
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
