"""Find fingers, fingertips, the palm and its frame in a compiled hand model (what the importer writes down).

Fingers: the kinematic tree's leaf bodies whose path carries movable joints; the palm is the deepest body that is
an ancestor of all of them; leaves that share a joint below the palm are one finger, its joints listed proximal ->
distal and its tip the deepest leaf (or a site named ``*tip*`` on it). Names decide which finger is which when
they can: words (thumb, index, middle, ring, little/pinky) or the usual codes (th/ff/mf/rf/lf as in Shadow and
Allegro, in/mi/ri/li as in the HNU hand). Otherwise geometry decides: the thumb is the chain that is most opposed
(its rest direction farthest from the others') and farthest from the others' bases; the rest are ordered across the
palm from the thumb side: index, middle, ring, little.

Palm frame: built like K2J's human palm frame (``server.human.keypoints.palm_frame``) from the robot's counterparts
of MediaPipe keypoints 0, 5, 9, 13, 17: the wrist (the palm body's origin when it sits at the proximal end of the
palm, else the proximal end of the palm geometry) and the MCP joint centres (third joint centre from the tip, or the
first for two-joint fingers). Origin = their centroid, ``z = (ring - c) x (index - c)`` (dorsal for a right hand,
negated for a left one), ``x`` towards the middle MCP in the palm plane, ``y = z x x``.

Handedness: fingers flex towards the palm; when joint ranges are asymmetric (real limits), the side the fingertips
move to when joints go towards their upper limit is palmar, which fixes right or left. Otherwise the thumb base
(palmar of the knuckle line on most hands), then names ("left", "lh_", "l_"), then right.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import cast

import mujoco
import numpy as np

from server.robots.description import FINGER_NAMES, FingerSpec, Handedness, PalmFrame, TipKind, matrix_to_quat
from server.robots.validate import MOVABLE, is_placeholder_limit

_WORDS = {
    "thumb": "thumb", "index": "index", "forefinger": "index", "pointer": "index", "middle": "middle",
    "ring": "ring", "little": "little", "pinky": "little", "pinkie": "little", "small": "little",
}  # fmt: skip
_PREFIX_CODES = {"th": "thumb", "ff": "index", "mf": "middle", "rf": "ring", "lf": "little"}
_EXACT_CODES = {
    "in": "index",
    "idx": "index",
    "mi": "middle",
    "mid": None,
    "ri": "ring",
    "li": "little",
    "pi": "little",
}


@dataclass
class Chain:
    """One finger chain found in the tree (ids into the compiled model, positions in the world at ``qpos0``)."""

    leaf: int
    bodies: list[int]
    joints: list[int]
    tip: str
    tip_kind: TipKind
    tip_pos: np.ndarray
    anchors: list[np.ndarray]
    finger: str | None = None
    votes: dict[str, int] = field(default_factory=dict)

    @property
    def base(self) -> np.ndarray:
        return self.anchors[0]

    @property
    def mcp(self) -> np.ndarray:
        distinct: list[np.ndarray] = []
        for a in self.anchors:
            if not distinct or np.linalg.norm(a - distinct[-1]) > 1e-4:
                distinct.append(a)
        return distinct[-3] if len(distinct) >= 3 else distinct[0]

    @property
    def direction(self) -> np.ndarray:
        d = self.tip_pos - self.base
        n = np.linalg.norm(d)
        return d / n if n > 1e-9 else d


@dataclass
class Detection:
    """What :func:`detect_hand` found; ``notes`` say how each decision was made (shown by the importer)."""

    palm_body: str
    palm: PalmFrame
    fingers: dict[str, FingerSpec]
    handedness: Handedness
    joints: list[str]
    notes: list[str]


def detect_hand(
    model: mujoco.MjModel,
    handedness: str | None = None,
    name_hint: str = "",
    overrides: dict[str, FingerSpec] | None = None,
) -> Detection:
    """Detect fingers, tips, palm frame and handedness; ``overrides`` (finger -> FingerSpec) replace detections."""
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    notes: list[str] = []
    joints = [model.joint(j).name for j in range(model.njnt) if int(model.jnt_type[j]) in MOVABLE]
    palm_id, chains = _finger_chains(model, data)
    _assign_by_name(model, chains, notes)
    _assign_by_geometry(chains, notes)
    fingers = {
        c.finger: FingerSpec([model.joint(j).name for j in c.joints], c.tip, c.tip_kind)
        for c in chains
        if c.finger
    }
    if overrides:
        for f, spec in overrides.items():
            fingers[f] = spec
            notes.append(f"{f}: set by the admin")
        claimed = {j for f, s in overrides.items() for j in s.joints}
        for f in list(fingers):
            if f not in overrides and claimed & set(fingers[f].joints):
                notes.append(f"{f}: dropped, its joints were given to another finger")
                del fingers[f]
    fingers = {f: fingers[f] for f in FINGER_NAMES if f in fingers}
    mcp = {c.finger: c.mcp for c in chains if c.finger}
    for f, spec in fingers.items():
        if f not in mcp:
            mcp[f] = data.xanchor[model.joint(spec.joints[0]).id].copy()
    dirs = [c.direction for c in chains if c.finger and c.finger != "thumb"] or [c.direction for c in chains]
    distal = np.mean(dirs, axis=0)
    # detect_hand's caller checked an explicit handedness is "right" or "left"
    side = cast(Handedness, handedness) or _handedness(model, data, fingers, mcp, distal, name_hint, notes)
    palm_R, palm_c, wrist_note = _palm_frame(model, data, palm_id, mcp, side)
    notes.append(wrist_note)
    Rb = data.xmat[palm_id].reshape(3, 3)
    pb = data.xpos[palm_id]
    palm = PalmFrame(model.body(palm_id).name, Rb.T @ (palm_c - pb), matrix_to_quat(Rb.T @ palm_R))
    return Detection(model.body(palm_id).name, palm, fingers, side, joints, notes)


# ---------------------------------------------------------------------------------------------------------------


def _finger_chains(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[int, list[Chain]]:
    parent = model.body_parentid
    children: dict[int, list[int]] = {}
    for b in range(1, model.nbody):
        children.setdefault(int(parent[b]), []).append(b)
    movable = {b: [j for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])
                   if int(model.jnt_type[j]) in MOVABLE] for b in range(model.nbody)}  # fmt: skip

    def path(b: int) -> list[int]:
        out = []
        while b > 0:
            out.append(b)
            b = int(parent[b])
        return out[::-1]

    leaves = [b for b in range(1, model.nbody) if b not in children]
    leaves = [b for b in leaves if any(movable[x] for x in path(b))]
    if not leaves:
        raise ValueError("no movable joints")
    while True:
        paths = [path(b) for b in leaves]
        lca = 0
        for level in zip(*paths, strict=False):
            if all(x == level[0] for x in level):
                lca = level[0]
            else:
                break
        if len(leaves) == 1:  # a single chain: the palm is the parent of its first moving body
            first = next(x for x in paths[0] if movable[x])
            lca = int(parent[first])
        keep = (
            [b for b, p in zip(leaves, paths, strict=True) if any(movable[x] for x in p[p.index(lca) + 1 :])]
            if lca
            else leaves
        )
        if keep == leaves or not keep:
            break
        leaves = keep
    groups: list[list[int]] = []
    joint_group: dict[int, int] = {}
    for leaf in leaves:
        p = path(leaf)
        below = p[p.index(lca) + 1 :] if lca in p else p
        js = [j for x in below for j in movable[x]]
        hit = {joint_group[j] for j in js if j in joint_group}
        if hit:
            gi = min(hit)
            for other in sorted(hit - {gi}, reverse=True):
                groups[gi] += groups.pop(other)
                for j, g in list(joint_group.items()):
                    joint_group[j] = gi if g == other else (g - 1 if g > other else g)
        else:
            gi = len(groups)
            groups.append([])
        groups[gi].append(leaf)
        for j in js:
            joint_group[j] = gi
    chains = []
    for group in groups:

        def depth_key(leaf: int) -> tuple[int, float]:
            return (len(path(leaf)), float(np.linalg.norm(data.xpos[leaf] - data.xpos[lca])))

        leaf = max(group, key=depth_key)
        p = path(leaf)
        below = p[p.index(lca) + 1 :] if lca in p else p
        js = [j for x in below for j in movable[x]]
        for other in group:
            po = path(other)
            for x in po[po.index(lca) + 1 :]:
                for j in movable[x]:
                    if j not in js:
                        js.append(j)
        tip, kind, tip_pos = _tip_of(model, data, below)
        chains.append(Chain(leaf, below, js, tip, kind, tip_pos, [data.xanchor[j].copy() for j in js]))
    return lca, chains


def _tip_of(model: mujoco.MjModel, data: mujoco.MjData, bodies: list[int]) -> tuple[str, TipKind, np.ndarray]:
    for b in reversed(bodies[-2:]):
        for s in range(model.nsite):
            if model.site_bodyid[s] == b and "tip" in (model.site(s).name or "").lower():
                return model.site(s).name, "site", data.site_xpos[s].copy()
    leaf = bodies[-1]
    return model.body(leaf).name, "body", data.xpos[leaf].copy()


def _tokens(name: str) -> list[str]:
    name = re.sub(r"([a-z])([A-Z])", r"\1_\2", name)
    return [t for t in re.split(r"[^a-z0-9]+|(?<=[a-z])(?=[0-9])", name.lower()) if t]


def finger_votes(names: list[str]) -> dict[str, int]:
    """Votes for each finger from the names of a chain's bodies, joints and tip."""
    votes: dict[str, int] = {}
    for name in names:
        hit = None
        for tok in _tokens(name):
            for word, finger in _WORDS.items():
                if tok.startswith(word):
                    hit = finger
                    break
            if hit is None and tok in _EXACT_CODES:
                hit = _EXACT_CODES[tok]
            if hit is None:
                for code, finger in _PREFIX_CODES.items():
                    if tok.startswith(code) and not any(tok.startswith(w) for w in ("thr", "the", "thi")):
                        hit = finger
                        break
            if hit:
                break
        if hit:
            votes[hit] = votes.get(hit, 0) + 1
    return votes


def _assign_by_name(model: mujoco.MjModel, chains: list[Chain], notes: list[str]) -> None:
    for c in chains:
        names = [model.body(b).name for b in c.bodies] + [model.joint(j).name for j in c.joints] + [c.tip]
        c.votes = finger_votes([n for n in names if n])
        if c.votes:
            best = max(c.votes, key=c.votes.__getitem__)
            if c.votes[best] >= 0.6 * sum(c.votes.values()):
                c.finger = best
    for f in FINGER_NAMES:
        claimed = [c for c in chains if c.finger == f]
        if len(claimed) > 1:
            for c in claimed:
                c.finger = None
            notes.append(f"names: several chains look like the {f}; deciding by geometry")
    for c in chains:
        if c.finger:
            notes.append(f"{c.finger}: named ({c.tip})")


def _assign_by_geometry(chains: list[Chain], notes: list[str]) -> None:
    free = [c for c in chains if c.finger is None]
    if not free:
        return
    used = {c.finger for c in chains if c.finger}
    if "thumb" not in used and len(chains) >= 2:

        def opposition(c: Chain) -> float:
            others = [o for o in chains if o is not c]
            mean_dir = np.mean([o.direction for o in others], axis=0)
            mean_dir /= max(np.linalg.norm(mean_dir), 1e-9)
            centroid = np.mean([o.base for o in others], axis=0)
            spread = np.mean([np.linalg.norm(o.base - centroid) for o in others]) + 1e-3
            return (
                float(np.arccos(np.clip(c.direction @ mean_dir, -1, 1)))
                + float(np.linalg.norm(c.base - centroid) / spread) * 0.25
            )

        thumb = max(free, key=opposition)
        thumb.finger = "thumb"
        used.add("thumb")
        free.remove(thumb)
        notes.append(f"thumb: by geometry, the most opposed chain ({thumb.tip})")
    if not free:
        return
    non_thumb = [c for c in chains if c.finger != "thumb"]
    bases = np.array([c.mcp for c in non_thumb])
    centred = bases - bases.mean(axis=0)
    axis = np.linalg.svd(centred)[2][0] if len(non_thumb) >= 2 else np.array([1.0, 0.0, 0.0])
    thumb_chain = next((c for c in chains if c.finger == "thumb"), None)
    if thumb_chain is not None and (thumb_chain.base - bases.mean(axis=0)) @ axis < 0:
        axis = -axis
    ordered = sorted(non_thumb, key=lambda c: -float((c.mcp - bases.mean(axis=0)) @ axis))
    labels = [f for f in FINGER_NAMES[1:] if f not in used]
    for c in ordered:
        if c.finger is None and labels:
            c.finger = labels.pop(0)
            notes.append(f"{c.finger}: by geometry, position across the palm ({c.tip})")


def _handedness(model, data, fingers, mcp, distal: np.ndarray, name_hint: str, notes: list[str]) -> Handedness:
    z_right = _palm_normal_right(mcp, distal)
    if z_right is not None:
        votes = 0
        for f, spec in fingers.items():
            if f == "thumb":
                continue
            d = _flex_displacement(model, data, spec)
            if d is not None:
                votes += -1 if d @ z_right > 0 else 1
        if votes:
            side: Handedness = "right" if votes > 0 else "left"
            notes.append(f"handedness: {side}, from the direction the fingers flex")
            return side
        if "thumb" in fingers:
            thumb_base = data.xanchor[model.joint(fingers["thumb"].joints[0]).id]
            knuckles = np.mean([v for f, v in mcp.items() if f != "thumb"], axis=0)
            offset = float((thumb_base - knuckles) @ z_right)
            if abs(offset) > 3e-3:
                side = "right" if offset < 0 else "left"
                notes.append(f"handedness: {side}, from the thumb base lying on the palm side")
                return side
    toks = set(_tokens(name_hint))
    if toks & {"left", "lh", "l"}:
        notes.append("handedness: left, from the name")
        return "left"
    notes.append("handedness: right (from the name, or by default)")
    return "right"


def _flex_displacement(model, data, spec: FingerSpec) -> np.ndarray | None:
    """Tip displacement when the finger's joints go from rest towards their upper limits (real limits only)."""
    qpos = model.qpos0.copy()
    moved = False
    for jn in spec.joints:
        jid = model.joint(jn).id
        lo, hi = model.jnt_range[jid]
        if not model.jnt_limited[jid] or is_placeholder_limit(lo, hi) or not (hi > 0.3 and hi > 2 * abs(lo)):
            continue
        qpos[model.jnt_qposadr[jid]] = 0.6 * hi
        moved = True
    if not moved:
        return None
    d2 = mujoco.MjData(model)
    d2.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, d2)
    before = _tip_pos(model, d2, spec)
    d2.qpos[:] = qpos
    mujoco.mj_kinematics(model, d2)
    return _tip_pos(model, d2, spec) - before


def _tip_pos(model, data, spec: FingerSpec) -> np.ndarray:
    return (data.site(spec.tip).xpos if spec.tip_kind == "site" else data.body(spec.tip).xpos).copy()


def _palm_normal_right(mcp: dict[str, np.ndarray], distal: np.ndarray) -> np.ndarray | None:
    """The dorsal normal if the hand were a right hand: ``distal x (radial - ulnar)``.

    This is K2J's ``(ring - c) x (index - c)`` with the centre ``c`` moved proximally (a knuckle line alone is
    nearly collinear, so its own cross product has no reliable sign).
    """
    radial = next((mcp[f] for f in ("index", "middle") if f in mcp), None)
    ulnar = next((mcp[f] for f in ("little", "ring", "middle") if f in mcp and mcp[f] is not radial), None)
    if radial is None or ulnar is None:
        return None
    n = np.cross(distal, radial - ulnar)
    norm = np.linalg.norm(n)
    return n / norm if norm > 1e-9 else None


def _palm_frame(
    model, data, palm_id: int, mcp: dict[str, np.ndarray], side: str
) -> tuple[np.ndarray, np.ndarray, str]:
    knuckles = {f: v for f, v in mcp.items() if f != "thumb"}
    if not knuckles:
        knuckles = dict(mcp)
    middle = knuckles.get("middle", np.mean(list(knuckles.values()), axis=0))
    pts = _palm_geometry_points(model, data, palm_id)
    origin = data.xpos[palm_id].copy()
    centroid = pts.mean(axis=0) if len(pts) else origin
    d0 = middle - centroid
    if np.linalg.norm(d0) < 1e-6:
        d0 = middle - origin
    d0 /= max(np.linalg.norm(d0), 1e-9)
    if len(pts):
        proj = (pts - middle) @ d0
        near = pts[proj <= proj.min() + 0.005]
        proximal = near.mean(axis=0)
        reach = -float(proj.min())
    else:
        proximal, reach = origin, 0.0
    if float((origin - middle) @ d0) <= -0.6 * reach and reach > 0 or not len(pts):
        wrist, note = origin, f"palm: body {model.body(palm_id).name}, wrist at the body origin"
    else:
        wrist, note = (
            proximal,
            f"palm: body {model.body(palm_id).name}, wrist at the proximal end of its geometry",
        )
    c = np.mean([wrist, *knuckles.values()], axis=0)
    radial = next((knuckles[f] for f in ("index", "middle") if f in knuckles), None)
    ulnar = next((knuckles[f] for f in ("ring", "little") if f in knuckles), None)
    if radial is not None and ulnar is not None:
        z = np.cross(ulnar - c, radial - c)
    else:  # fewer than two fingers across the palm: use the thumb side as radial
        across = (mcp["thumb"] - middle) if "thumb" in mcp else np.cross(d0, [0.0, 0.0, 1.0])
        z = np.cross(d0, across)
    if side == "left":
        z = -z
    z /= max(np.linalg.norm(z), 1e-12)
    x = middle - c
    x -= (x @ z) * z
    x /= max(np.linalg.norm(x), 1e-12)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1), c, note


def _palm_geometry_points(model, data, body: int) -> np.ndarray:
    pts = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body:
            continue
        R = data.geom_xmat[g].reshape(3, 3)
        p = data.geom_xpos[g]
        if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH) and model.geom_dataid[g] >= 0:
            m = model.geom_dataid[g]
            v = model.mesh_vert[model.mesh_vertadr[m] : model.mesh_vertadr[m] + model.mesh_vertnum[m]]
            pts.append(v @ R.T + p)
        else:
            centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            corners = (
                np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + centre
            )
            pts.append(corners @ R.T + p)
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def fingertip_pads(
    model: mujoco.MjModel, fingers: dict[str, FingerSpec]
) -> dict[str, tuple[str, np.ndarray]]:
    """Fingertip pad points for fingers whose tip is a body sitting on one of its own joints.

    A body tip whose origin lies on a joint of its finger (Shadow's ``rh_ffdistal`` sits on the DIP joint, a one-link
    finger's link on its only joint) is not at the fingertip and does not move with that joint. For those the pad is
    the distal end of the body's geometry: the centroid of its geometry points within 2 mm of the farthest one along
    the direction from the last joint to the geometry's centroid. Returns finger -> (body name, point in the body
    frame, metres); the importer adds a site (MJCF) or a fixed link (URDF) there.
    """
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    out: dict[str, tuple[str, np.ndarray]] = {}
    for f, spec in fingers.items():
        if spec.tip_kind != "body":
            continue
        bid = model.body(spec.tip).id
        origin = data.xpos[bid]
        anchors = [data.xanchor[model.joint(j).id] for j in spec.joints]
        if min(np.linalg.norm(origin - a) for a in anchors) > 1e-3:
            continue
        pts = _palm_geometry_points(model, data, bid)
        if not len(pts):
            continue
        last = anchors[-1]
        d = pts.mean(axis=0) - last
        if np.linalg.norm(d) < 1e-6:
            d = origin - anchors[0]
        d /= max(np.linalg.norm(d), 1e-12)
        proj = (pts - last) @ d
        pad = pts[proj >= proj.max() - 0.002].mean(axis=0)
        R = data.xmat[bid].reshape(3, 3)
        out[f] = (spec.tip, R.T @ (pad - origin))
    return out
