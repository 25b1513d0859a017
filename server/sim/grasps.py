"""Scripted grasps: a palm pose and a closing posture per hand and object category, executed in the sim.

A *power grasp* here is the hand wrapped around the graspable part of the object (a bottle's or a flashlight's body,
a mug's body away from its handle, a drill's or a spray bottle's grip; a lying hammer's handle): the palm faces the
part's axis (from the side for an upright part, from above for a lying one: :func:`grasp_target`), the thumb side
points along the axis (up an upright part's), the fingers (their measured direction in the palm plane) wrap around
it, and the actuators close from an open to a closed posture, each stopping a little past contact (squeeze). Everything
is expressed in the palm convention of docs/contracts.md (x distal, z dorsal, y = z x x towards the thumb of a right
hand), so the same script works for any hand; what differs per hand is the closing posture (a human open hand and
power grasp retargeted by the hand's own JAM + RTJ, :func:`closing_posture`), the palm geometry read from the model
(:func:`hand_geometry`) and a few pose numbers (where along the fingers the axis sits, how close to the palm, how
opposed the thumb): :func:`find_power_grasp` tries candidates, :data:`GRASP_TABLE` keeps the ones that hold.

Used by the tests, ``ufg sim grasp`` and the pipeline's default palm placement (:func:`approach_pose`).

Public: :class:`GraspTarget`, :class:`ScriptedGrasp`, :class:`GraspRun`, :func:`grasp_target`, :func:`power_grasp`,
:func:`execute_grasp`, :func:`judge`, :func:`find_power_grasp`, :func:`approach_pose`, :func:`closing_posture`,
:data:`GRASP_TABLE`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from server.errors import UserError
from server.grasp import evaluate
from server.human.k2j import HUMAN_JOINT_NAMES
from server.retarget import Retargeter
from server.retarget.calibration import active_version, calibration_hand
from server.sim.contacts import Contact, contact_arrays, max_penetration
from server.sim.lift import LiftParams, lift_test
from server.sim.scene import PALM_FINGER, Scene
from server.sim.session import SimSession, SimState


class GraspScriptError(UserError):
    code = "grasp_script"


#: Per category: where along the graspable part's height (fraction from its bottom) a power grasp closes; the
#: functional part whose region *is* the graspable part (``grip``: a drill's handle); the functional part the palm
#: faces from the opposite side (``face``: a mug's handle, a spray bottle's trigger), and whether that part is an
#: obstacle to leave out of the cross-section (a mug's handle sticks out of the body).
CATEGORY_GRASPS: dict[str, dict[str, Any]] = {
    "bottle": {"height": 0.40, "grip": None, "face": None, "face_is_obstacle": False},
    "mug": {"height": 0.50, "grip": None, "face": "handle", "face_is_obstacle": True},
    "flashlight": {"height": 0.40, "grip": None, "face": "button", "face_is_obstacle": True},
    "spray_bottle": {"height": 0.30, "grip": None, "face": "trigger", "face_is_obstacle": True},
    "drill": {"height": 0.50, "grip": "handle", "face": "trigger", "face_is_obstacle": True},
    "other": {"height": 0.50, "grip": None, "face": None, "face_is_obstacle": False},
}


@dataclass(frozen=True)
class GraspTarget:
    """The part a power grasp closes around, in the world frame (metres): an axis through ``center`` with
    ``radius``; ``approach`` is the unit direction from the palm towards the axis. An upright part: a vertical axis
    approached from the side (``azimuth_deg``); a lying one (``overhead``): its long horizontal axis approached from
    above (``approach`` = -z)."""

    center: np.ndarray
    axis: np.ndarray
    radius: float
    approach: np.ndarray
    azimuth_deg: float
    overhead: bool = False


@dataclass(frozen=True)
class ScriptedGrasp:
    """A scripted grasp: final palm pose ``(palm_R, palm_T)`` (world), the start of the approach ``approach_T``
    (the palm backed off along its normal), actuator targets ``u_open`` -> ``u_close``.

    ``start_q`` (hand joint values, ``scene.hand.joint_names`` order): a grasp given as a pose and joints (a
    stored grasp, a CVAE proposal: :func:`server.learn.sample.plan_grasp`) starts there, the palm at its pose and
    the fingers at ``start_q`` with no approach, and squeezes from ``u_open`` (the targets of ``start_q``) towards
    ``u_close``: the state a validated grasp was in when it was judged, re-entered (see :func:`execute_grasp`)."""

    hand: str
    object: str
    kind: str
    palm_R: np.ndarray
    palm_T: np.ndarray
    approach_T: np.ndarray
    u_open: np.ndarray
    u_close: np.ndarray
    target: GraspTarget | None = None
    params: dict[str, float] = field(default_factory=dict)
    start_q: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "hand": self.hand,
            "object": self.object,
            "kind": self.kind,
            "palm_R": self.palm_R.tolist(),
            "palm_T": self.palm_T.tolist(),
            "approach_T": self.approach_T.tolist(),
            "u_open": self.u_open.tolist(),
            "u_close": self.u_close.tolist(),
            "params": dict(self.params),
            "start_q": None if self.start_q is None else np.asarray(self.start_q).tolist(),
        }


@dataclass
class GraspRun:
    """A scripted grasp executed in a session: the captured state and its contacts; ``start_penetration`` (m): the
    deepest hand-object interpenetration of a grasp started at ``start_q`` (0 for one that approaches)."""

    grasp: ScriptedGrasp
    session: SimSession
    state: SimState
    contacts: list[Contact]
    start_penetration: float = 0.0

    @property
    def fingers(self) -> list[str]:
        out: list[str] = []
        for c in self.contacts:
            if c.finger not in out:
                out.append(c.finger)
        return out


# ---------------------------------------------------------------------------------------------- geometry


def _region_world(scene: Scene, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A functional region's (centre, half extents) in the world at the object's home pose, if the object has it."""
    desc = scene.object_description
    parts = getattr(desc, "functional_parts", None) or {}
    region = parts.get(name)
    if region is None:
        return None
    home = scene.object_home
    flat = np.zeros(9)
    mujoco.mju_quat2Mat(flat, home[3:])
    R = flat.reshape(3, 3)
    return R @ np.asarray(region.center, dtype=float) + home[:3], np.abs(R) @ np.asarray(
        region.half_extents, dtype=float
    )


def _cross_section(
    scene: Scene, data: mujoco.MjData, centre: np.ndarray, z: float, reach: float, n_rays: int = 48
) -> np.ndarray:
    """Surface points of the object's collision geoms at height ``z``: horizontal rays from a circle of radius
    ``reach`` around ``centre`` (world) towards it, each keeping its first hit. ``(k, 3)`` world points. A thin
    section that these converging rays mostly miss (a knife's blade beside the centre) is swept with parallel rays
    instead (:func:`_swept_section`)."""
    m = scene.model
    group = _object_groups(scene)
    geomid = np.zeros(1, dtype=np.int32)
    hits = []
    for k in range(n_rays):
        a = 2 * math.pi * k / n_rays
        start = np.array([centre[0] + reach * math.cos(a), centre[1] + reach * math.sin(a), z])
        vec = np.array([-math.cos(a), -math.sin(a), 0.0])
        dist = mujoco.mj_ray(m, data, start, vec, group, 1, -1, geomid)
        if dist >= 0 and scene.object_geom_mask[geomid[0]] and dist < 2 * reach:
            hits.append(start + dist * vec)
    if len(hits) < MIN_SECTION_HITS:
        e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        return _swept_section(scene, data, np.array([centre[0], centre[1], z]), e1, e2, reach)
    return np.array(hits).reshape(-1, 3)


def _object_groups(scene: Scene) -> np.ndarray:
    """The geom-group filter for ``mj_ray`` that sees the object's collision geoms."""
    group = np.zeros(6, dtype=np.uint8)
    for g in np.flatnonzero(scene.object_geom_mask):
        group[int(scene.model.geom_group[g])] = 1
    return group


def _swept_section(
    scene: Scene,
    data: mujoco.MjData,
    centre: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    reach: float,
    n_dirs: int = 24,
    n_offsets: int = 25,
) -> np.ndarray:
    """Surface points of the object's collision geoms in the plane through ``centre`` spanned by the unit vectors
    ``e1``, ``e2`` (world): from each of ``n_dirs`` directions in the plane, ``n_offsets`` parallel rays across the
    object's width (its bounding-box diagonal), each keeping its first hit. ``(k, 3)`` world points; thin or
    off-centre sections are hit too. ``reach``: how far out the rays start."""
    m = scene.model
    group = _object_groups(scene)
    geomid = np.zeros(1, dtype=np.int32)
    half = 0.5 * max(float(np.linalg.norm(scene.object_bounds[1] - scene.object_bounds[0])), 0.01)
    hits = []
    for k in range(n_dirs):
        a = 2 * math.pi * k / n_dirs
        towards = -(math.cos(a) * e1 + math.sin(a) * e2)
        across = -math.sin(a) * e1 + math.cos(a) * e2
        for offset in np.linspace(-half, half, n_offsets):
            start = centre - reach * towards + offset * across
            dist = mujoco.mj_ray(m, data, start, towards, group, 1, -1, geomid)
            if dist >= 0 and scene.object_geom_mask[geomid[0]] and dist < 2 * reach:
                hits.append(start + dist * towards)
    return np.array(hits).reshape(-1, 3)


#: Fewer surface points than this in a cross-section: nothing to fit a circle to.
MIN_SECTION_HITS = 6

#: Where else to look (fractions of the part's height, nearest first) when the grasp height has no section.
SECTION_SHIFTS: tuple[float, ...] = (0.02, -0.02, 0.05, -0.05, 0.1, -0.1)

#: The largest part radius (m) a hand closes around from the side; a wider section of an object lying down (a
#: hammer's outline seen from above, a camera) is grasped from above instead (:func:`grasp_target`).
WRAP_RADIUS_M = 0.06


def _fit_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle through 2-D points (algebraic fit): ``(centre (2,), radius)``."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = np.sum(xy**2, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 0.0)))
    return c, r


def _robust_circle(xy: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Circle fit that drops what sticks out (a handle): ``(centre, radius, outlier points)``. The radius is the
    farthest kept point's distance (the fingers wrap the hull of a non-round section)."""
    keep = np.ones(len(xy), dtype=bool)
    centre, r = _fit_circle(xy)
    for _ in range(3):
        dist = np.linalg.norm(xy - centre, axis=1)
        new = np.abs(dist - r) <= max(0.003, 0.1 * r)
        if new.sum() < 6 or np.array_equal(new, keep):
            break
        keep = new
        centre, r = _fit_circle(xy[keep])
    radius = float(np.max(np.linalg.norm(xy[keep] - centre, axis=1)))
    return centre, radius, xy[~keep]


def grasp_target(
    scene: Scene,
    azimuth_deg: float | None = None,
    height: float | None = None,
    overhead: bool | None = None,
) -> GraspTarget:
    """Where a power grasp of ``scene``'s object closes: the axis of the graspable part, its radius, the approach.

    An upright part (the default): the vertical axis at the category's grasp height (``height`` overrides, as a
    fraction of the part's height from its bottom). The part's cross-section is found by casting horizontal rays at
    the object (so hollow or coarse convex parts work) and fitting a circle, leaving out hits inside the functional
    part the category avoids (a mug's handle). The approach is the azimuth ``azimuth_deg`` (world, about +z; 0 =
    the palm on the -x side facing +x) or, by default, facing the category's functional part (the palm opposite a
    mug's handle, behind a drill's or a spray bottle's trigger, opposite a flashlight's button).

    An object lying down (:data:`LYING_RATIO`: a hammer, scissors, a camera) whose horizontal section is wider than
    a hand wraps (:data:`WRAP_RADIUS_M`), or has none: its long horizontal axis (:func:`_overhead_target`),
    approached from above. ``overhead`` True / False forces one or the other (None: as just said).
    """
    data = mujoco.MjData(scene.model)  # the object at its home pose, for the rays
    mujoco.mj_forward(scene.model, data)
    if overhead:
        return _overhead_target(scene, data, height)
    try:
        target = _upright_target(scene, data, azimuth_deg, height)
    except GraspScriptError:
        if overhead is None and _lies(scene):
            return _overhead_target(scene, data, height)
        raise
    if overhead is None and target.radius > WRAP_RADIUS_M and _lies(scene):
        return _overhead_target(scene, data, height)
    return target


def _upright_target(
    scene: Scene, data: mujoco.MjData, azimuth_deg: float | None, height: float | None
) -> GraspTarget:
    """:func:`grasp_target` for an upright part: a vertical axis approached from the side."""
    rules = CATEGORY_GRASPS.get(scene.obj.category, CATEGORY_GRASPS["other"])
    grip = _region_world(scene, rules["grip"]) if rules["grip"] else None
    face = _region_world(scene, rules["face"]) if rules["face"] else None
    lo, hi = scene.object_bounds
    if grip is not None:
        lo, hi = grip[0] - grip[1], grip[0] + grip[1]
    frac = rules["height"] if height is None else float(height)
    centre0 = 0.5 * (lo + hi)
    reach = float(np.linalg.norm(scene.object_bounds[1] - scene.object_bounds[0])) + 0.05

    def section(z: float) -> np.ndarray:
        pts = _cross_section(scene, data, centre0, z, reach)
        if face is not None and rules["face_is_obstacle"] and len(pts):
            keep = ~np.all(np.abs(pts - face[0]) <= face[1] + 2e-3, axis=1)
            pts = pts[keep]
        if grip is not None and len(pts):
            keep = np.all(np.abs(pts[:, :2] - grip[0][:2]) <= grip[1][:2] + 5e-3, axis=1)
            if keep.sum() >= 6:
                pts = pts[keep]
        return pts

    z = float(lo[2] + frac * (hi[2] - lo[2]))
    pts = section(z)
    # a gap between an imported object's convex parts at exactly that height (a real knife's blade meets its
    # handle there): the nearest height a little above or below that has a section
    for shift in SECTION_SHIFTS:
        if len(pts) >= MIN_SECTION_HITS:
            break
        z_try = float(lo[2] + min(max(frac + shift, 0.0), 1.0) * (hi[2] - lo[2]))
        pts_try = section(z_try)
        if len(pts_try) >= MIN_SECTION_HITS:
            z, pts = z_try, pts_try
    if len(pts) < MIN_SECTION_HITS:
        raise GraspScriptError(
            f"object {scene.obj.name!r}: no cross-section to grasp at height {z:.3f} m (nor within 10 % of its height "
            "above or below): choose another height (`--pose height=F`, a fraction from its bottom) or record the "
            "grasp by hand"
        )
    centre_xy, radius, outliers = _robust_circle(pts[:, :2])
    # the hull of a non-round section (a drill grip) is what the fingers wrap: take the farthest kept point
    if azimuth_deg is None:
        azimuth_deg = 0.0
        towards = None
        if face is not None:
            towards = face[0][:2] - centre_xy
        elif rules["face_is_obstacle"] and len(outliers):
            # no named part (an imported mug): what sticks out of the round body is the part to face
            towards = np.mean(outliers, axis=0) - centre_xy
        if towards is not None and np.linalg.norm(towards) > 1e-6:
            azimuth_deg = math.degrees(math.atan2(towards[1], towards[0]))
    a = math.radians(azimuth_deg)
    approach = np.array([math.cos(a), math.sin(a), 0.0])
    return GraspTarget(
        center=np.array([centre_xy[0], centre_xy[1], z]),
        axis=np.array([0.0, 0.0, 1.0]),
        radius=radius,
        approach=approach,
        azimuth_deg=float(azimuth_deg),
    )


def _object_points(scene: Scene, data: mujoco.MjData) -> np.ndarray:
    """The vertices of the object's collision meshes (world, metres; the object at its home pose); ``(k, 3)``."""
    m = scene.model
    pts = []
    for g in np.flatnonzero(scene.object_geom_mask):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = int(m.geom_dataid[g])
        v = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
        pts.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.vstack(pts) if pts else np.zeros((0, 3))


def _lies(scene: Scene) -> bool:
    """The object lies: its height is under :data:`LYING_RATIO` of its longest horizontal extent (a hammer, a knife
    on its side, scissors, a camera; not a pistol drill, about as high as it is long)."""
    ext = scene.object_bounds[1] - scene.object_bounds[0]
    return bool(ext[2] < LYING_RATIO * max(ext[0], ext[1]))


#: Height over longest horizontal extent below which an object counts as lying (:func:`grasp_target`).
LYING_RATIO = 0.6


def _overhead_target(scene: Scene, data: mujoco.MjData, height: float | None) -> GraspTarget:
    """:func:`grasp_target` for a lying object: the axis is its long horizontal direction (the principal axis of
    its collision vertices seen from above), the section the vertical plane across it at ``height`` (a fraction
    of the object's length along the axis, default the middle), the approach from above (palm facing down)."""
    pts = _object_points(scene, data)
    lo, hi = scene.object_bounds
    if len(pts) >= 3:
        xy = pts[:, :2] - pts[:, :2].mean(axis=0)
        _, vecs = np.linalg.eigh(xy.T @ xy)
        v = vecs[:, -1]  # the largest spread
    else:  # primitives only: the longer side of the bounding box
        v = np.array([1.0, 0.0]) if hi[0] - lo[0] >= hi[1] - lo[1] else np.array([0.0, 1.0])
    if v[np.argmax(np.abs(v))] < 0:
        v = -v  # one sign, so the same object always gives the same axis
    axis = np.array([v[0], v[1], 0.0])
    along = (pts if len(pts) else np.array([lo, hi])) @ axis
    frac = 0.5 if height is None else float(height)
    centre = 0.5 * (lo + hi)
    centre = centre + (along.min() + frac * (along.max() - along.min()) - centre @ axis) * axis
    e1, e2 = np.cross([0.0, 0.0, 1.0], axis), np.array([0.0, 0.0, 1.0])
    reach = float(np.linalg.norm(hi - lo)) + 0.05
    hits = _swept_section(scene, data, centre, e1, e2, reach)
    if len(hits) < MIN_SECTION_HITS:
        raise GraspScriptError(
            f"object {scene.obj.name!r}: no cross-section to grasp from above at {frac:.2f} of its length"
        )
    uv = np.column_stack([(hits - centre) @ e1, (hits - centre) @ e2])
    c, radius, _ = _robust_circle(uv)
    return GraspTarget(
        center=centre + c[0] * e1 + c[1] * e2,
        axis=axis,
        radius=radius,
        approach=np.array([0.0, 0.0, -1.0]),
        azimuth_deg=math.degrees(math.atan2(axis[1], axis[0])),
        overhead=True,
    )


@dataclass(frozen=True)
class HandGeometry:
    """Palm-frame facts read from the compiled model at zero hand joints (metres): ``palm_thickness`` from the palm
    centre to the palm surface (along -z), ``finger_dir`` the unit direction (palm x-y plane) the straight
    non-thumb fingers point in (the palm's x on most hands, not on a hand whose palm frame is turned), and
    ``knuckle_x`` the mean distance of their first joints along it."""

    palm_thickness: float
    knuckle_x: float
    finger_dir: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))


def hand_geometry(scene: Scene) -> HandGeometry:
    """The scene's :class:`HandGeometry` (read once per scene: it depends on the compiled model alone)."""
    geo = scene.__dict__.get("_hand_geometry")
    if geo is None:
        geo = scene.__dict__["_hand_geometry"] = _hand_geometry(scene)
    return geo


def _hand_geometry(scene: Scene) -> HandGeometry:
    m = scene.model
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    R, p = scene.palm_pose(data)
    lows = []
    for g in np.flatnonzero(scene.hand_geom_mask):
        if int(m.geom_bodyid[g]) != scene.palm_body_id:
            continue
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
        corners = (c + signs * h) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        local = (corners - p) @ R
        # only the part of the palm around the palm centre (not a wrist flange far behind)
        lows.append(local[:, 2].min())
    thickness = float(-min(lows)) if lows else 0.01
    roots, dirs = [], []
    for finger, joints in scene.hand.fingers.items():
        if finger == "thumb" or not joints:
            continue
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, scene.hand.prefix + joints[0])
        root = (data.xanchor[j] - p) @ R
        # the finger's farthest geom point from its root, in the palm plane
        far = None
        body = int(m.jnt_bodyid[j])
        for g in np.flatnonzero(scene.hand_geom_mask):
            if scene.geom_finger[g] != finger:
                continue
            b = int(m.geom_bodyid[g])
            while b > 0 and b != body:
                b = int(m.body_parentid[b])
            if b != body:
                continue
            q = (data.geom_xpos[g] - p) @ R
            if far is None or np.linalg.norm(q - root) > np.linalg.norm(far - root):
                far = q
        roots.append(root)
        if far is not None:
            v = (far - root)[:2]
            if np.linalg.norm(v) > 1e-6:
                dirs.append(v / np.linalg.norm(v))
    f = np.array([1.0, 0.0, 0.0])
    if dirs:
        mean = np.mean(dirs, axis=0)
        if np.linalg.norm(mean) > 1e-6:
            f = np.array([*(mean / np.linalg.norm(mean)), 0.0])
    knuckle = float(np.mean([r @ f for r in roots])) if roots else 0.05
    return HandGeometry(palm_thickness=max(thickness, 0.0), knuckle_x=knuckle, finger_dir=f)


#: Human hand postures (K2J angles, radians, by ``HUMAN_JOINT_NAMES``) that scripted grasps retarget through a
#: hand's own JAM and RTJ into its open and closed actuator postures: a flat hand and a cylindrical power grasp.
#: Names not given are 0. The thumb's CMC abduction is set per try (``thumb_abduction``: the opposition).
HUMAN_OPEN: dict[str, float] = {"thumb_cmc_flex": 0.15}
HUMAN_POWER: dict[str, float] = {
    "thumb_cmc_flex": 0.5,
    "thumb_mcp_flex": 0.5,
    "thumb_ip_flex": 0.8,
    **{
        f"{f}_{j}": v
        for f in ("index", "middle", "ring", "little")
        for j, v in (("mcp_flex", 1.3), ("pip_flex", 1.6), ("dip_flex", 1.0))
    },
}


def _human_angles(posture: dict[str, float], thumb_abduction: float) -> np.ndarray:
    out = np.array([posture.get(n, 0.0) for n in HUMAN_JOINT_NAMES], dtype=float)
    out[list(HUMAN_JOINT_NAMES).index("thumb_cmc_abd")] = thumb_abduction
    return out


def closing_posture(
    scene: Scene, thumb_abduction: float = -0.5, thumb: dict[str, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(u_open, u_close)`` in the hand's actuator order.

    A hand with a description: :data:`HUMAN_OPEN` and :data:`HUMAN_POWER` (with the thumb's CMC abduction
    ``thumb_abduction``, radians, K2J's sign: negative opposes) retargeted by the hand's own JAM + RTJ, so every hand,
    bundled or imported, closes the way a human hand drives it; the power posture is deeper than any contact, the
    squeeze in :func:`execute_grasp` stops each finger at the object. Otherwise (a bare scene): every actuator from
    the low to the high end of its range. ``thumb``: actuator name -> value held in both postures."""
    names = list(scene.hand.actuator_names)
    rng = scene.model.actuator_ctrlrange[scene.hand_actuator_ids]
    lo, hi = rng[:, 0].copy(), rng[:, 1].copy()
    unlimited = ~scene.model.actuator_ctrllimited[scene.hand_actuator_ids].astype(bool)
    lo[unlimited], hi[unlimited] = -np.inf, np.inf
    if scene.description is not None:
        rt = scene_retargeter(scene)
        _, u, _ = rt.from_angles(
            np.stack(
                [_human_angles(HUMAN_OPEN, thumb_abduction), _human_angles(HUMAN_POWER, thumb_abduction)]
            )
        )
        u_open, u_close = u[0].copy(), u[1].copy()
    else:
        u_open, u_close = np.where(np.isfinite(lo), lo, 0.0), np.where(np.isfinite(hi), hi, 1.0)
    for n, v in (thumb or {}).items():
        if n in names:
            u_open[names.index(n)] = u_close[names.index(n)] = v
    return np.clip(u_open, lo, hi), np.clip(u_close, lo, hi)


def scene_retargeter(scene: Scene) -> Any:
    """The retargeter the studio uses for the scene's hand (``Retargeter.for_hand``: the store's active calibration,
    measured joint roles for fingers with no mapping block), kept on the scene per active calibration version, so
    scripted grasps close the way the live path drives the hand. ``None`` for a scene without a description."""
    desc = scene.description
    if desc is None:
        return None

    version = active_version(calibration_hand(desc))
    cache = scene.__dict__.setdefault("_retargeters", {})
    rt = cache.get(version)
    if rt is None:
        rt = cache[version] = Retargeter.for_hand(desc)
    return rt


def power_grasp(
    scene: Scene,
    azimuth_deg: float | None = None,
    height: float | None = None,
    axis_x: float | None = None,
    gap: float = 0.004,
    standoff: float = 0.06,
    thumb_up: bool = True,
    thumb: dict[str, float] | None = None,
    thumb_abduction: float = -0.5,
    overhead: bool | None = None,
) -> ScriptedGrasp:
    """The scripted power grasp of ``scene``'s hand on its object.

    The palm's -z (palm side) faces the part's axis (:func:`grasp_target`: from ``azimuth_deg`` for an upright
    part, from above for a lying one or with ``overhead``); the fingers' direction (``finger_dir`` of
    :func:`hand_geometry`, the palm's x on most hands) lies across the axis and the thumb side points along it (up
    an upright part's; ``thumb_up``); the axis lies ``axis_x`` metres from the palm centre along the fingers
    (default: at the knuckles), ``gap`` in front of the palm surface. ``standoff``: how far back the approach starts.
    """
    target = grasp_target(scene, azimuth_deg, height, overhead)
    geo = hand_geometry(scene)
    d = target.approach
    # the hand's grasp frame (palm coordinates): fingers f, thumb side a, palm normal n (dorsal) ...
    n = np.array([0.0, 0.0, 1.0])
    f = geo.finger_dir
    a = np.cross(n, f)
    # ... goes onto the world: fingers across the approach, thumb side along the part's axis, palm facing it
    a_w = target.axis if thumb_up else -target.axis
    n_w = -d
    f_w = np.cross(a_w, n_w)
    R = np.stack([f_w, a_w, n_w], axis=1) @ np.stack([f, a, n], axis=1).T
    if axis_x is None:
        axis_x = geo.knuckle_x
    axis_in_palm = f * axis_x - n * (target.radius + geo.palm_thickness + gap)
    T = target.center - R @ axis_in_palm
    u_open, u_close = closing_posture(scene, thumb_abduction, thumb)
    return ScriptedGrasp(
        hand=scene.hand.name,
        object=scene.obj.name,
        kind="power",
        palm_R=R,
        palm_T=T,
        approach_T=T - d * standoff,
        u_open=u_open,
        u_close=u_close,
        target=target,
        params={
            "azimuth_deg": target.azimuth_deg,
            "axis_x": float(axis_x),
            "gap": float(gap),
            "standoff": float(standoff),
            "radius": target.radius,
            "height": float(height or -1.0),
            "thumb_abduction": float(thumb_abduction),
            "thumb_up": float(bool(thumb_up)),
            "overhead": float(target.overhead),
            **{f"thumb:{k}": float(v) for k, v in (thumb or {}).items()},
        },
    )


def approach_pose(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Where a power grasp of the scene's object closes: the palm facing the part, fingers across it, the palm
    :data:`APPROACH_CLEARANCE` clear of it (world ``R (3,3), T (3,)``): the tabled pose for the hand and object when
    there is one. The
    pipeline anchors a recording's first frame here, so a hand that closes in front of the camera closes around
    the object.

    It never fails: an object with no section to grasp (:func:`grasp_target` finds none) gets the palm facing down
    :data:`APPROACH_CLEARANCE` above the middle of its top, so a live session on any imported object starts."""
    pose = tabled_pose(scene)
    pose["gap"] = max(float(pose.get("gap", 0.0)), APPROACH_CLEARANCE)
    try:
        g = power_grasp(scene, **pose)
    except GraspScriptError:
        lo, hi = scene.object_bounds
        thickness = hand_geometry(scene).palm_thickness
        top = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2] + thickness + APPROACH_CLEARANCE])
        return np.eye(3), top  # the home orientation: palm z (dorsal) up, the palm facing the object below
    return g.palm_R, g.palm_T


#: Clearance (m) between the palm and the part at :func:`approach_pose`: the palm starts just clear of the object
#: (no interpenetration on the first frame); closing the fingers still wraps it.
APPROACH_CLEARANCE = 0.005


def tabled_pose(scene: Scene) -> dict[str, Any]:
    """The pose to start from for the scene's hand (or its right twin) and object: the one kept with the object
    (``ObjectDescription.scripted_grasps``, ``ufg sim grasp --search --save``), else the :data:`GRASP_TABLE` pose for
    the object (or its category); ``{}`` if none."""
    hand = scene.hand.name.removesuffix("_left")
    kept = getattr(getattr(scene, "object_description", None), "scripted_grasps", None) or {}
    if hand in kept:
        unknown = sorted(set(kept[hand]) - set(POSE_KEYS))
        if unknown:
            raise GraspScriptError(
                f"{scene.obj.name}'s object.toml [scripted_grasp.{hand}]: unknown pose keys {unknown} (use "
                f"{', '.join(POSE_KEYS)})"
            )
        return {k: bool(v) if k in BOOL_POSE_KEYS else v for k, v in kept[hand].items()}
    table = GRASP_TABLE.get(hand, {})
    return dict(table.get(scene.obj.name) or table.get(scene.obj.category) or {})


#: The :func:`power_grasp` pose keys a caller may set (``ufg sim grasp --pose``, a pose kept with an object); the
#: others in ``ScriptedGrasp.params`` (``radius``) are derived.
POSE_KEYS = ("axis_x", "gap", "azimuth_deg", "height", "thumb_abduction", "thumb_up", "standoff", "overhead")
BOOL_POSE_KEYS = ("thumb_up", "overhead")


def pose_to_keep(params: dict[str, Any]) -> dict[str, float]:
    """The :data:`POSE_KEYS` of a grasp's ``ScriptedGrasp.params`` (the resolved azimuth and approach included; the
    height only when one was given): what reproduces the grasp, to keep with the object."""
    return {k: float(params[k]) for k in POSE_KEYS if k in params and not (k == "height" and params[k] < 0)}


def actuator_fingers(scene: Scene) -> list[str]:
    """The finger each hand actuator moves (``"palm"`` when it moves none), through its joint or tendon (read once
    per scene)."""
    found = scene.__dict__.get("_actuator_fingers")
    if found is None:
        found = scene.__dict__["_actuator_fingers"] = _actuator_fingers(scene)
    return list(found)


def _touch_codes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per geom, a code of its finger (-1: not a hand geom), and per hand actuator the code of the finger it moves:
    what :func:`touching_actuators` compares (kept on the scene)."""
    codes = scene.__dict__.get("_touch_codes")
    if codes is None:
        names = sorted(set(scene.geom_finger) | set(actuator_fingers(scene)), key=str)
        index = {n: i for i, n in enumerate(names)}
        geom = np.array([index[f] if hand else -1 for f, hand in zip(scene.geom_finger, scene.hand_geom_mask,
                                                                         strict=True)], dtype=int)  # fmt: skip
        codes = scene.__dict__["_touch_codes"] = (geom, np.array([index[f] for f in actuator_fingers(scene)]))
    return codes


def touching_actuators(scene: Scene, data: mujoco.MjData) -> np.ndarray:
    """Per hand actuator: whether a finger it moves touches the object now (a hand-object contact with ``dist <=
    0``, as :func:`server.sim.contacts.hand_object_contacts` keeps them), on MuJoCo's contact arrays at once."""
    geom_code, act_code = _touch_codes(scene)
    n = int(data.ncon)
    if n == 0:
        return np.zeros(act_code.size, dtype=bool)
    geom = data.contact.geom[:n]
    hand_first = scene.hand_geom_mask[geom[:, 0]] & scene.object_geom_mask[geom[:, 1]]
    obj_first = scene.hand_geom_mask[geom[:, 1]] & scene.object_geom_mask[geom[:, 0]]
    keep = (hand_first | obj_first) & (data.contact.dist[:n] <= 0.0)
    hand_geom = np.where(hand_first, geom[:, 0], geom[:, 1])[keep]
    return np.isin(act_code, geom_code[hand_geom])


def _actuator_fingers(scene: Scene) -> list[str]:
    m = scene.model
    out = []
    for a in scene.hand_actuator_ids:
        trn = int(m.actuator_trntype[a])
        joints: list[int] = []
        if trn == mujoco.mjtTrn.mjTRN_JOINT:
            joints = [int(m.actuator_trnid[a, 0])]
        elif trn == mujoco.mjtTrn.mjTRN_TENDON:
            t = int(m.actuator_trnid[a, 0])
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            joints = [
                int(m.wrap_objid[w])
                for w in range(adr, adr + num)
                if m.wrap_type[w] == mujoco.mjtWrap.mjWRAP_JOINT
            ]
        finger = PALM_FINGER
        for j in joints:
            body = int(m.jnt_bodyid[j])
            # the finger of the joint's body: from any hand geom on it or below it
            for g in np.flatnonzero(scene.hand_geom_mask):
                b = int(m.geom_bodyid[g])
                while b > 0 and b != body:
                    b = int(m.body_parentid[b])
                if b == body and scene.geom_finger[g] != PALM_FINGER:
                    finger = scene.geom_finger[g]
                    break
            if finger != PALM_FINGER:
                break
        out.append(finger)
    return out


def _squeeze_offsets(scene: Scene, fraction: float) -> np.ndarray:
    """Per hand actuator: the position offset past contact that makes a position servo push with ``fraction`` of
    its force limit (``fraction * fmax / kp``; 0.3 rad-equivalent of the gain when it has no limit)."""
    m = scene.model
    out = []
    for a in scene.hand_actuator_ids:
        kp = float(m.actuator_gainprm[a, 0]) or 1.0
        if m.actuator_forcelimited[a]:
            fmax = float(np.max(np.abs(m.actuator_forcerange[a])))
            out.append(fraction * fmax / kp)
        else:
            out.append(0.5 * fraction)
    return np.array(out)


def execute_grasp(
    scene: Scene,
    grasp: ScriptedGrasp,
    session: SimSession | None = None,
    open_s: float = 0.3,
    approach_s: float = 0.25,
    close_s: float = 0.5,
    settle_s: float = 0.3,
    substeps: int = 10,
    squeeze: float | None = 0.6,
    release: bool = True,
) -> GraspRun:
    """Run a scripted grasp: teleport to the approach pose, open the hand there, move the palm in, close the
    actuators along a straight line from ``u_open`` to ``u_close``, let it settle. The object is held by the
    annotation weld (or free, in a validation scene) throughout.

    ``squeeze`` (a fraction of each drive's force limit): an actuator whose finger touches the object stops closing
    and holds its present position plus ``squeeze * force_limit / kp`` (a grip of about that fraction of its
    strength), so every finger presses about equally instead of the strongest drives shoving the object; ``None``
    closes all the way to ``u_close``.

    ``release``: after closing, the hold weld is switched off and the object's weight is cancelled (an external
    force at its centre of mass) for the settle phase, so it slides into the balance of the finger forces before
    the state is captured; the lift test then turns its weight back on. Without it the captured state keeps the
    weld's reaction (a grasp that only holds because the weld pushes back).

    A grasp with ``start_q`` skips the opening and the approach: the palm is put at its pose and the hand joints at
    ``start_q`` (velocities zero), then it closes and settles as above. A grasp stored as a pose and joints is the
    state after the squeeze and the settle of the run that made it, relative to the object where the settle left it
    (often a centimetre or more from its home: the fingers pull it into the palm); approaching that pose again from
    an open hand sweeps the fingers through where the object now sits and does not re-make the grasp.
    """
    session = session or SimSession(scene)
    dt = scene.model.opt.timestep * substeps
    start_penetration = 0.0
    if grasp.start_q is not None:
        session.teleport(grasp.palm_R, grasp.palm_T, grasp.u_open)
        d = session.data
        d.qpos[scene.hand_qpos_adr] = np.asarray(grasp.start_q, dtype=float)
        d.qvel[:] = 0.0
        mujoco.mj_forward(scene.model, d)
        start_penetration = max_penetration(session.contacts())
    else:
        session.teleport(grasp.palm_R, grasp.approach_T, grasp.u_open)
        for _ in range(max(1, round(open_s / dt))):  # open the hand away from the object
            session.advance(grasp.palm_R, grasp.approach_T, grasp.u_open, substeps)
        n_app = max(1, round(approach_s / dt))
        for i in range(n_app):
            s = (i + 1) / n_app
            session.advance(
                grasp.palm_R, grasp.approach_T + s * (grasp.palm_T - grasp.approach_T), grasp.u_open, substeps
            )
    n_close = max(1, round(close_s / dt))
    direction = np.sign(grasp.u_close - grasp.u_open)
    frozen = np.full(direction.size, np.nan)
    offsets = _squeeze_offsets(scene, squeeze or 0.0)
    lengths_of = scene.hand_actuator_ids
    u = grasp.u_open.copy()
    for i in range(n_close):
        s = (i + 1) / n_close
        u = grasp.u_open + s * (grasp.u_close - grasp.u_open)
        if squeeze is not None:
            # an actuator whose finger touches stops: its present length plus the squeeze offset
            new = np.isnan(frozen) & (direction != 0) & touching_actuators(scene, session.data)
            if new.any():
                length = session.data.actuator_length[lengths_of]
                frozen[new] = length[new] + direction[new] * offsets[new]
            u = np.where(np.isnan(frozen), u, frozen)
        session.advance(grasp.palm_R, grasp.palm_T, u, substeps)
    d = session.data
    if release:
        session.hold_object(False)
        d.xfrc_applied[scene.object_body_id, :3] = (
            -scene.model.opt.gravity * scene.model.body_mass[scene.object_body_id]
        )
    state = session.state()
    for _ in range(max(1, round(settle_s / dt))):
        state = session.step(grasp.palm_R, grasp.palm_T, u, substeps)
    d.xfrc_applied[scene.object_body_id] = 0.0
    return GraspRun(
        grasp=grasp,
        session=session,
        state=state,
        contacts=session.contacts(),
        start_penetration=start_penetration,
    )


# ---------------------------------------------------------------------------------------------- search


#: Thumb oppositions to try (the human thumb's CMC abduction, K2J sign: negative = opposed), most opposed first.
THUMB_ABDUCTIONS: tuple[float, ...] = (-1.3, -0.7, -0.2)


@dataclass
class GraspOutcome:
    """A scripted grasp, executed and judged: force closure of its contacts and the lift test."""

    grasp: ScriptedGrasp
    run: GraspRun
    quality: Any
    lift: Any

    @property
    def ok(self) -> bool:
        return bool(self.quality.force_closure and self.lift.passed)

    def score(self) -> tuple:
        return (
            bool(self.lift.passed),
            bool(self.quality.force_closure),
            -float(self.lift.translation_m) - 0.001 * float(self.lift.rotation_deg),
        )


def judge(scene: Scene, run: GraspRun, lift_params: Any = None) -> tuple[Any, Any]:
    """``(GraspQuality, LiftResult)`` of an executed grasp: force closure + epsilon of its contacts about the
    object's centre of mass (torques over the object's radius, 6-ray cones fixed in the object frame, mu 0.5) and
    the lift test."""
    pts, nrm, _ = contact_arrays(run.contacts)
    data = run.session.data
    quality = evaluate(
        pts, nrm, scene.object_com(data), scene.obj.radius, object_rotation=scene.object_rotation(data)
    )
    lift = lift_test(scene, run.state, lift_params or LiftParams())
    return quality, lift


def candidate_grasps(scene: Scene) -> list[dict[str, Any]]:
    """The power-grasp parameters :func:`find_power_grasp` tries, most likely first: the table entry for this hand
    and object (or category), then palm offsets along x and y around the knuckles, gaps and thumb settings."""
    base = scene.hand.name.removesuffix("_left")
    table = GRASP_TABLE.get(base, {})
    first = [dict(table[k]) for k in (scene.obj.name, scene.obj.category) if k in table]
    geo = hand_geometry(scene)
    r = grasp_target(scene).radius
    out = list(first)
    for height in (None, 0.65, 0.3):
        for thumb in THUMB_ABDUCTIONS:
            for k in (0.0, 0.5, -0.5, 1.0, -1.0, 1.5):
                for gap in (-0.006, -0.012, 0.002):
                    c = {"axis_x": round(geo.knuckle_x + k * r, 4), "gap": gap, "thumb_abduction": thumb}
                    if height is not None:
                        c["height"] = height
                    out.append(c)
    return out


def find_power_grasp(
    scene: Scene,
    candidates: list[dict[str, Any]] | None = None,
    max_tries: int | None = None,
    progress: Callable[[int], None] | None = None,
    lift_params: Any = None,
) -> GraspOutcome:
    """Try scripted power grasps (:func:`candidate_grasps`) until one is in force closure and passes the lift test
    (``lift_params``, a :class:`server.sim.lift.LiftParams`; None = the defaults); return that one, or the best tried
    (lift passed, then force closure, then least slip). ``progress(n)``: called after each try with the number tried
    so far (a search over every candidate takes a minute or two)."""
    best: GraspOutcome | None = None
    cands = candidates if candidates is not None else candidate_grasps(scene)
    for i, params in enumerate(cands):
        if max_tries is not None and i >= max_tries:
            break
        grasp = power_grasp(scene, **params)
        run = execute_grasp(scene, grasp)
        quality, lift = judge(scene, run, lift_params)
        outcome = GraspOutcome(grasp, run, quality, lift)
        if progress is not None:
            progress(i + 1)
        if best is None or outcome.score() > best.score():
            best = outcome
        if outcome.ok:
            return outcome
    assert best is not None
    return best


#: Tuned scripted power grasps per hand and object (or category): :func:`power_grasp` keyword arguments found
#: with :func:`find_power_grasp` (``ufg sim grasp --search`` prints them).
GRASP_TABLE: dict[str, dict[str, dict[str, Any]]] = {
    "inspire": {
        "bottle_large": {"axis_x": 0.0409, "gap": -0.006, "thumb_abduction": -1.3},
        "bottle_small": {"axis_x": 0.0209, "gap": -0.006, "thumb_abduction": -1.3},
        "drill_large": {"axis_x": 0.0358, "gap": -0.012, "thumb_abduction": -1.3},
        "drill_small": {"axis_x": 0.0209, "gap": 0.002, "thumb_abduction": -1.3},
        "flashlight_large": {"axis_x": 0.0209, "gap": -0.006, "thumb_abduction": -1.3},
        "flashlight_small": {"axis_x": 0.0209, "gap": -0.012, "thumb_abduction": -1.3},
        "mug_large": {"axis_x": 0.044, "gap": -0.006, "thumb_abduction": -1.3},
        "mug_small": {"axis_x": 0.0409, "gap": -0.006, "thumb_abduction": -1.3},
        "spray_bottle_large": {"axis_x": 0.0209, "gap": -0.006, "thumb_abduction": -1.3, "height": 0.65},
        "spray_bottle_small": {"axis_x": 0.0209, "gap": -0.006, "thumb_abduction": -1.3},
    },
    "hnu": {
        "bottle_large": {"axis_x": 0.0828, "gap": -0.006, "thumb_abduction": -1.3},
        "bottle_small": {"axis_x": 0.0548, "gap": -0.006, "thumb_abduction": -1.3},
        "drill_large": {"axis_x": 0.0228, "gap": -0.006, "thumb_abduction": -1.3},
        "drill_small": {"axis_x": 0.0344, "gap": 0.002, "thumb_abduction": -1.3},
        "flashlight_large": {"axis_x": 0.0228, "gap": -0.012, "thumb_abduction": -1.3},
        "flashlight_small": {"axis_x": 0.0228, "gap": -0.006, "thumb_abduction": -1.3},
        "mug_large": {"axis_x": 0.0458, "gap": -0.006, "thumb_abduction": -1.3, "height": 0.3},
        "mug_small": {"axis_x": 0.0598, "gap": -0.012, "thumb_abduction": -1.3},
        "spray_bottle_large": {"axis_x": 0.0444, "gap": -0.012, "thumb_abduction": -1.3},
        "spray_bottle_small": {"axis_x": 0.0408, "gap": -0.012, "thumb_abduction": -1.3},
    },
    "shadow": {
        "spray_bottle_large": {"axis_x": 0.0299, "gap": 0.002, "height": 0.8, "thumb_abduction": -1.0},
        "bottle_large": {"axis_x": 0.0423, "gap": -0.012, "height": 0.8, "thumb_abduction": -1.3},
        "bottle_small": {"axis_x": 0.0343, "gap": -0.006, "thumb_abduction": -1.3, "height": 0.65},
        "drill_small": {"axis_x": 0.049, "gap": -0.003, "thumb_abduction": -0.45},
        "flashlight_large": {"axis_x": 0.0118, "gap": -0.006, "thumb_abduction": -1.3},
        "flashlight_small": {"axis_x": 0.0023, "gap": -0.006, "thumb_abduction": -1.3},
        "mug_small": {"axis_x": 0.0223, "gap": -0.006, "thumb_abduction": -0.2},
        "spray_bottle_small": {"axis_x": 0.0323, "gap": -0.009, "thumb_abduction": -1.0, "height": 0.65},
    },
}
