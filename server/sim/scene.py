"""Scene assembly: a robot hand on six virtual base joints, one object, an optional table.

This is the MuJoCo world in which UniFucGrasp's retargeted hand acts. The hand is mounted by
``server.robots.mount_on_base`` on the paper's "six virtual links": slide joints ``base_x, base_y, base_z`` and hinge
joints ``base_rx, base_ry, base_rz`` with position actuators ``base_*_act``, so the *palm frame* (x distal, z dorsal,
``y = z x x``; see docs/contracts.md) can be driven to any pose in the world frame.

The object sits on a free joint at its home pose, its lowest point on the plane ``z = 0`` (the table top when there is
a table). How it is kept still:

* ``mode="annotation"``: a weld equality (``object_hold``) pins the object's free joint to its home pose while the
  annotator's hand approaches and closes. The weld is stiff (``solref`` 4 ms), so finger forces deflect the object by
  a fraction of a millimetre, but contacts and contact forces are computed exactly as for a free body pressed
  against a fixture. Capturing a grasp keeps that state; the lift test releases the weld.
* ``mode="validation"``: the weld starts inactive, the object is free under gravity from the first step.

The hand's bodies get gravity compensation (``gravcomp = 1``): the base stands for a robot arm that carries the hand,
so only the object feels gravity. The base actuators' gains are set here from the hand's mass and inertia so the palm
tracks its target within a few milliseconds (critically damped, implicit damping).

Public: :func:`build_scene`, :class:`Scene`, :func:`palm_pose_to_base_targets`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import mujoco
import numpy as np
from scipy.linalg import lapack
from scipy.spatial.transform import Rotation

from server import objects as objects_pkg
from server import robots as robots_pkg
from server.errors import UserError
from server.objects.mjcf import add_object_to_spec

Mode = Literal["annotation", "validation"]

BASE_SLIDES = ("base_x", "base_y", "base_z")
BASE_HINGES = ("base_rx", "base_ry", "base_rz")
BASE_JOINTS = BASE_SLIDES + BASE_HINGES
OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"
HOLD_EQUALITY = "object_hold"
TABLE_GEOM = "table"
PALM_FINGER = "palm"

# Rest orientation of the base hinges (wxyz): turns the hinge x axis onto (1, 1, 1)/sqrt(3), so the Euler
# singularity of the x-y-z hinges (palm normal along that axis) is >= 35 deg away from every horizontal palm normal
# (side grasps) and from palm up/down (top grasps).
BASE_REST_QUAT = np.array([0.88807383, 0.0, -0.32505758, 0.32505758])

# Base servo bandwidth (rad/s): the palm follows its target with a time constant of ~1/omega.
_BASE_OMEGA = 250.0
_HOLD_SOLREF = (0.004, 1.0)
# Object contacts: stiffer than MuJoCo's default (0.02 s) so finger forces of a few newtons press in ~1 mm, not 1 cm.
OBJECT_SOLREF = (0.005, 1.0)


class SceneError(UserError):
    """A hand or object cannot be put into a simulation scene (names missing, bad mount, bad mode)."""

    code = "scene"


@dataclass(frozen=True)
class SceneHand:
    """What the simulation needs to know of a hand description (names only, no MuJoCo ids).

    ``joint_names``: the robot joint vector order (theta_RH of JAM); ``actuator_names``: the actuator vector order
    (u of RTJ); ``fingers``: finger -> its joints, proximal to distal; ``palm_body`` + ``palm_pos`` + ``palm_quat``:
    the palm frame in that body's frame (metres, wxyz).
    """

    name: str
    joint_names: tuple[str, ...]
    actuator_names: tuple[str, ...]
    fingers: dict[str, tuple[str, ...]]
    palm_body: str
    palm_pos: np.ndarray
    palm_quat: np.ndarray
    prefix: str = ""

    @classmethod
    def from_description(cls, desc: Any, prefix: str = "") -> SceneHand:
        """Read a ``server.robots.HandDescription`` (contract fields only)."""
        fingers = {f: tuple(spec.joints) for f, spec in dict(desc.fingers).items()}
        return cls(
            name=str(desc.name),
            joint_names=tuple(desc.joint_names),
            actuator_names=tuple(desc.actuator_names),
            fingers=fingers,
            palm_body=str(desc.palm.body),
            palm_pos=np.asarray(desc.palm.pos, dtype=float).reshape(3),
            palm_quat=np.asarray(desc.palm.quat_wxyz, dtype=float).reshape(4),
            prefix=prefix,
        )


@dataclass(frozen=True)
class SceneObject:
    """What the simulation needs to know of an object: its name, category, centre of mass in the object frame and
    the characteristic length L (metres) that normalises torques in the grasp wrench space."""

    name: str
    category: str
    com: np.ndarray
    radius: float
    mass: float


@dataclass(frozen=True)
class _BaseKinematics:
    """Closed-form map from a palm pose in the world to the six base joint values.

    At zero base joints the palm frame is at ``palm0_pos``/``palm0_R`` (world). The slides translate along the world
    axes ``slide_axes`` (columns); the hinges turn, one after the other (intrinsic x-y-z), about the axes of
    ``hinge_frame`` (columns: their world axes at zero) through ``pivot``.
    """

    slide_axes: np.ndarray
    hinge_frame: np.ndarray
    pivot: np.ndarray
    palm0_pos: np.ndarray
    palm0_R: np.ndarray


@dataclass
class Scene:
    """A compiled scene with the index maps sessions, contacts and the lift test use.

    All ids are MuJoCo ids in ``model``. ``hand_qpos_adr[i]`` is the qpos address of ``hand.joint_names[i]``;
    ``hand_actuator_ids[j]`` the actuator of ``u[j]``; ``base_qpos_adr``/``base_actuator_ids`` follow
    ``BASE_JOINTS`` order. ``geom_finger[g]`` names the finger (or ``"palm"``) a hand geom belongs to, ``""`` else.
    """

    model: mujoco.MjModel
    hand: SceneHand
    obj: SceneObject
    mode: Mode
    table: bool
    base_qpos_adr: np.ndarray
    base_dof_adr: np.ndarray
    base_actuator_ids: np.ndarray
    hand_qpos_adr: np.ndarray
    hand_dof_adr: np.ndarray
    hand_actuator_ids: np.ndarray
    hand_body_ids: np.ndarray
    hand_geom_mask: np.ndarray
    object_geom_mask: np.ndarray
    geom_finger: list[str]
    object_body_id: int
    object_qpos_adr: int
    object_dof_adr: int
    hold_eq_id: int
    palm_body_id: int
    palm_pos: np.ndarray
    palm_quat: np.ndarray
    object_home: np.ndarray  # (7,) pos + quat wxyz
    object_bounds: np.ndarray  # (2,3) world axis-aligned box of the object's collision geoms at home, metres
    description: Any = None
    object_description: Any = None
    _kin: _BaseKinematics | None = field(default=None, repr=False)

    @property
    def hand_name(self) -> str:
        return self.hand.name

    def new_data(self) -> mujoco.MjData:
        """An ``MjData`` at the scene's initial state: the palm at :meth:`home_palm_pose` (palm facing down, clear
        of the object), base servos holding it there, hand actuators at their lower range end clipped around 0,
        the hold weld set for the scene's mode."""
        data = mujoco.MjData(self.model)
        R, T = self.home_palm_pose()
        q = self.base_targets(R, T)
        data.qpos[self.base_qpos_adr] = q
        data.ctrl[self.base_actuator_ids] = q
        lo = self.model.actuator_ctrlrange[self.hand_actuator_ids, 0]
        hi = self.model.actuator_ctrlrange[self.hand_actuator_ids, 1]
        data.ctrl[self.hand_actuator_ids] = np.clip(0.0, lo, hi)
        set_object_hold(self, data, self.mode == "annotation")
        mujoco.mj_forward(self.model, data)
        return data

    def home_palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Palm facing down (palm z = world +z, x = world +x) 15 cm above the object's top (world, metres)."""
        top = self.object_bounds[1, 2]
        return np.eye(3), np.array([0.0, 0.0, top + 0.15])

    def palm_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The palm frame in the world: ``(R (3,3), pos (3,))`` (metres), from ``data``'s kinematics."""
        return self.palm_frame(data.xmat[self.palm_body_id].reshape(3, 3), data.xpos[self.palm_body_id])

    def palm_frame(self, body_R: np.ndarray, body_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The palm frame ``(R, pos)`` in the world from its body's world frame: ``body_R (3,3)`` and
        ``body_pos (3,)`` (metres), or ``(k, 3, 3)`` and ``(k, 3)`` for k states at once."""
        return body_R @ _quat_to_mat(self.palm_quat), body_pos + body_R @ self.palm_pos

    def object_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The object body frame in the world: ``(pos (3,), quat_wxyz (4,))``."""
        return data.xpos[self.object_body_id].copy(), data.xquat[self.object_body_id].copy()

    def object_com(self, data: mujoco.MjData) -> np.ndarray:
        """The object's centre of mass c in the world (metres): the point the grasp wrenches are taken about."""
        return data.xipos[self.object_body_id].copy()

    def object_rotation(self, data: mujoco.MjData) -> np.ndarray:
        """The object body's orientation (3x3, object-to-world): what ``server.grasp.evaluate`` takes as
        ``object_rotation`` so the friction cones turn with the object and epsilon does not depend on its pose."""
        return data.xmat[self.object_body_id].reshape(3, 3).copy()

    def base_targets(
        self, palm_R: np.ndarray, palm_T: np.ndarray, current: np.ndarray | None = None
    ) -> np.ndarray:
        """The six base joint values that put the palm frame at ``(palm_R, palm_T)`` (world)."""
        assert self._kin is not None
        return palm_pose_to_base_targets(self._kin, palm_R, palm_T, current)


def set_object_hold(scene: Scene, data: mujoco.MjData, hold: bool) -> None:
    """Switch the annotation-mode weld that keeps the object at its home pose on or off."""
    data.eq_active[scene.hold_eq_id] = 1 if hold else 0


def palm_pose_to_base_targets(
    kin: _BaseKinematics, palm_R: np.ndarray, palm_T: np.ndarray, current: np.ndarray | None = None
) -> np.ndarray:
    """Invert the six virtual base joints: palm pose (world, metres/rotation matrix) -> ``(6,)`` joint values.

    With ``current`` (the present joint values) the hinge angles are unwrapped to the nearest equivalent angle so a
    servo never swings through a full turn when the Euler angles jump by 2 pi.
    """
    palm_R = np.asarray(palm_R, dtype=float).reshape(3, 3)
    palm_T = np.asarray(palm_T, dtype=float).reshape(3)
    R_total = palm_R @ kin.palm0_R.T
    H = kin.hinge_frame
    angles = intrinsic_xyz_angles(H.T @ R_total @ H)
    shift = palm_T - kin.pivot - R_total @ (kin.palm0_pos - kin.pivot)
    slides = _solve(kin.slide_axes, shift)
    out = np.concatenate([slides, angles])
    if current is not None:
        cur = np.asarray(current, dtype=float)[3:]
        out[3:] = cur + (out[3:] - cur + np.pi) % (2 * np.pi) - np.pi
    return out


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A x = b`` for the base's 3x3 slide axes: LAPACK's gesv, as ``np.linalg.solve`` calls it, without numpy's
    wrapper (~3 us instead of ~13; this runs for every stream frame). A singular ``A`` raises as numpy does."""
    _, _, x, info = lapack.dgesv(A, b)
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


def intrinsic_xyz_angles(R: np.ndarray) -> np.ndarray:
    """``(a, b, c)`` radians with ``R = Rx(a) Ry(b) Rz(c)`` (intrinsic x-y-z, scipy's ``as_euler("XYZ")``), in
    closed form: this runs for every stream frame, where ``Rotation.from_matrix`` cost ~0.15 ms. ``b`` in
    [-pi/2, pi/2]; at gimbal lock (``|b| = pi/2``) ``c = 0``, as scipy does."""
    sb = min(1.0, max(-1.0, float(R[0, 2])))
    cb = math.hypot(float(R[0, 0]), float(R[0, 1]))
    if cb > 1e-9:
        a = math.atan2(-float(R[1, 2]), float(R[2, 2]))
        b = math.atan2(sb, cb)
        c = math.atan2(-float(R[0, 1]), float(R[0, 0]))
    else:
        a = math.atan2(math.copysign(1.0, sb) * float(R[1, 0]), float(R[1, 1]))
        b = math.asin(sb)
        c = 0.0
    return np.array([a, b, c])


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=float))
    return m.reshape(3, 3)


# --------------------------------------------------------------------------------------------------- assembly


def build_scene(
    hand: Any,
    obj: Any,
    table: bool = False,
    mode: Mode = "annotation",
    timestep: float = 0.002,
    visual: bool = False,
) -> Scene:
    """Compose hand (a ``HandDescription`` or a hand name) on six virtual base joints + object (an
    ``ObjectDescription`` or an object name) + optional table, and compile it.

    The object's lowest point rests on ``z = 0`` at the world origin (x, y); the palm starts above it
    (:meth:`Scene.home_palm_pose`). ``timestep`` in seconds; ``visual`` adds the object's visual mesh (headless
    sessions leave it out: it never collides and only costs compile time).
    """
    desc = robots_pkg.load_hand(hand) if isinstance(hand, str | Path) else hand
    odesc = objects_pkg.load_object(obj) if isinstance(obj, str | Path) else obj
    mounted = robots_pkg.mount_on_base(desc, rest_quat=BASE_REST_QUAT)
    spec = getattr(mounted, "spec", mounted)
    prefix = str(getattr(mounted, "prefix", "") or "")
    scene_hand = SceneHand.from_description(desc, prefix=prefix)
    scene_obj = add_object_body(spec, odesc, visual=visual)
    scene = assemble(spec, scene_hand, scene_obj, table=table, mode=mode, timestep=timestep)
    scene.description = desc
    scene.object_description = odesc
    return scene


def add_object_body(spec: mujoco.MjSpec, odesc: Any, visual: bool = False) -> SceneObject:
    """Add an ``ObjectDescription`` to ``spec`` as body ``object`` on free joint ``object_free`` (through
    ``server.objects.mjcf.add_object_to_spec``), its lowest point on ``z = 0`` at the world origin.

    The collision geoms get friction 1.0 (sliding), torsional friction (``condim`` 4, a soft finger) and the stiffer
    :data:`OBJECT_SOLREF`; mass, centre of mass and inertia are the description's. ``visual`` adds the visual mesh
    (no contacts; for viewers).
    """
    if not list(odesc.collision_parts):
        raise SceneError(f"object {odesc.name!r} has no collision parts", code="object_parts")
    zmin = float(np.asarray(odesc.bounds)[0, 2])
    elements = add_object_to_spec(
        spec,
        odesc,
        body_name=OBJECT_BODY,
        free=True,
        pos=(0.0, 0.0, -zmin),
        visual=visual,
        friction=(1.0, 0.01, 0.0001),
        condim=4,
    )
    for name in elements.collision_geoms:
        spec.geom(name).solref = list(OBJECT_SOLREF)
    return SceneObject(
        name=str(odesc.name),
        category=str(getattr(odesc, "category", "")),
        com=np.asarray(odesc.com, dtype=float).reshape(3),
        radius=float(odesc.radius),
        mass=float(odesc.mass),
    )


def assemble(
    spec: mujoco.MjSpec,
    hand: SceneHand,
    obj: SceneObject,
    table: bool = False,
    mode: Mode = "annotation",
    timestep: float = 0.002,
) -> Scene:
    """Finish and compile a spec that already holds the mounted hand (``base_*`` joints and actuators) and the
    object body ``object`` on a free joint: add the hold weld, the table, gravity compensation, base gains."""
    if mode not in ("annotation", "validation"):
        raise SceneError(f"mode must be 'annotation' or 'validation', not {mode!r}", code="mode")
    spec.compiler.degree = False
    spec.option.timestep = float(timestep)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # one constraint problem per step, not one per island: a grasp is a single island (hand and object joined by
    # their contacts), where MuJoCo's island split finds nothing to split and only costs time (lift tests -4 %, the
    # per-frame sim p99 -3 to -6 %; a held grasp's trajectory bit for bit the split solve's, apart ones to rounding)
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
    spec.option.gravity = [0.0, 0.0, -9.81]
    if table:
        spec.worldbody.add_geom(
            name=TABLE_GEOM,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.4, 0.4, 0.02],
            pos=[0.0, 0.0, -0.02],
            rgba=[0.5, 0.5, 0.55, 1.0],
            friction=[0.5, 0.005, 0.0001],
        )
    # the hold weld: object body to the world, at the reference (home) configuration
    weld = spec.add_equality(
        name=HOLD_EQUALITY,
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=OBJECT_BODY,
    )
    # zero relative pose = "the pose at qpos0" (MjSpec's default data is a connect anchor, so set it all);
    # index 10 is the torque scale
    weld.data = [0.0] * 10 + [1.0, 1.0]
    weld.solref = list(_HOLD_SOLREF)
    weld.active = mode == "annotation"
    base_body = _base_body_name(spec)
    for b in _subtree_bodies(spec.body(base_body)):
        b.gravcomp = 1.0
    model = _compile(spec)
    _tune_base_gains(spec, model)
    model = _compile(spec)
    return _index(model, hand, obj, mode, table)


def _compile(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile, without MuJoCo's warning about attaching with an empty prefix (the hand keeps its own names on
    purpose, see ``server.robots.mount_on_base``); a compile error names the scene."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        try:
            return spec.compile()
        except ValueError as exc:
            raise SceneError(f"the scene does not compile in MuJoCo: {exc}", code="compile") from None


def _base_body_name(spec: mujoco.MjSpec) -> str:
    joint = spec.joint(BASE_JOINTS[0])
    if joint is None:
        raise SceneError(
            "the hand is not mounted on the six virtual base joints (no joint 'base_x')", code="mount"
        )
    # the outermost body of the base chain: the parent of base_x's body's subtree root
    return joint.parent.name


def _subtree_bodies(body: Any) -> list[Any]:
    out = [body]
    child = body.first_body()
    while child is not None:
        out.extend(_subtree_bodies(child))
        child = body.next_body(child)
    return out


def _tune_base_gains(spec: mujoco.MjSpec, model: mujoco.MjModel) -> None:
    """Critically damped position servos for the six base joints, sized to the mounted hand's mass and inertia."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    root = model.joint(BASE_JOINTS[0]).bodyid[0]
    mass = float(model.body_subtreemass[root])
    # rotational inertia about the hinge pivot: a generous upper bound from the subtree's bodies
    pivot = data.xanchor[model.joint(BASE_HINGES[0]).id]
    inertia = 0.0
    for b in range(model.nbody):
        if _is_descendant(model, b, root):
            r2 = float(np.sum((data.xipos[b] - pivot) ** 2))
            inertia += float(model.body_mass[b]) * r2 + float(np.max(model.body_inertia[b]))
    inertia = max(inertia, 1e-5) + 0.002  # leave room for a held object
    mass = max(mass, 1e-3) + 0.5
    for name in BASE_JOINTS:
        act = spec.actuator(f"{name}_act")
        if act is None:
            raise SceneError(f"the mounted hand has no actuator {name}_act", code="mount")
        m = mass if name in BASE_SLIDES else inertia
        kp = m * _BASE_OMEGA**2
        kv = 2.0 * m * _BASE_OMEGA
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        gain = np.zeros(10)
        gain[0] = kp
        bias = np.zeros(10)
        bias[1] = -kp
        bias[2] = -kv
        act.gainprm = gain
        act.biasprm = bias
        act.ctrllimited = False
        act.forcelimited = False


def _is_descendant(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return root == 0


def _index(model: mujoco.MjModel, hand: SceneHand, obj: SceneObject, mode: Mode, table: bool) -> Scene:
    def jid(name: str) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise SceneError(f"hand {hand.name!r}: joint {name!r} is not in the compiled scene", code="joint")
        return i

    def aid(name: str) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if i < 0:
            raise SceneError(
                f"hand {hand.name!r}: actuator {name!r} is not in the compiled scene", code="actuator"
            )
        return i

    p = hand.prefix
    base_j = [jid(n) for n in BASE_JOINTS]
    hand_j = [jid(p + n) for n in hand.joint_names]
    root = int(model.jnt_bodyid[base_j[0]])
    hand_bodies = np.array([b for b in range(model.nbody) if _is_descendant(model, b, root) and b != 0])
    obj_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    palm_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, p + hand.palm_body)
    if palm_body < 0:
        raise SceneError(f"hand {hand.name!r}: palm body {hand.palm_body!r} not found", code="palm")
    # body -> finger: each finger's joints' bodies and everything below them
    body_finger = {int(b): PALM_FINGER for b in hand_bodies}
    for finger, joints in hand.fingers.items():
        for jn in joints:
            jb = int(model.jnt_bodyid[jid(p + jn)])
            for b in hand_bodies:
                if _is_descendant(model, int(b), jb):
                    body_finger[int(b)] = finger
    hand_set = {int(b) for b in hand_bodies}
    geom_finger = [""] * model.ngeom
    hand_mask = np.zeros(model.ngeom, dtype=bool)
    obj_mask = np.zeros(model.ngeom, dtype=bool)
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b in hand_set and (model.geom_contype[g] or model.geom_conaffinity[g]):
            hand_mask[g] = True
            geom_finger[g] = body_finger[b]
        if b == obj_body:
            obj_mask[g] = True
    ojnt = jid(OBJECT_JOINT)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    home = np.concatenate([data.xpos[obj_body], data.xquat[obj_body]])
    bounds = _geom_bounds(
        model, data, np.flatnonzero(obj_mask & (model.geom_contype | model.geom_conaffinity > 0))
    )
    scene = Scene(
        model=model,
        hand=hand,
        obj=obj,
        mode=mode,
        table=table,
        base_qpos_adr=np.array([model.jnt_qposadr[j] for j in base_j]),
        base_dof_adr=np.array([model.jnt_dofadr[j] for j in base_j]),
        base_actuator_ids=np.array([aid(n + "_act") for n in BASE_JOINTS]),
        hand_qpos_adr=np.array([model.jnt_qposadr[j] for j in hand_j], dtype=int),
        hand_dof_adr=np.array([model.jnt_dofadr[j] for j in hand_j], dtype=int),
        hand_actuator_ids=np.array([aid(p + n) for n in hand.actuator_names], dtype=int),
        hand_body_ids=hand_bodies,
        hand_geom_mask=hand_mask,
        object_geom_mask=obj_mask,
        geom_finger=geom_finger,
        object_body_id=int(obj_body),
        object_qpos_adr=int(model.jnt_qposadr[ojnt]),
        object_dof_adr=int(model.jnt_dofadr[ojnt]),
        hold_eq_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, HOLD_EQUALITY),
        palm_body_id=int(palm_body),
        palm_pos=hand.palm_pos,
        palm_quat=hand.palm_quat / np.linalg.norm(hand.palm_quat),
        object_home=home,
        object_bounds=bounds,
    )
    scene._kin = _base_kinematics(scene, data)
    _check_base_kinematics(scene)
    return scene


def _geom_bounds(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """World axis-aligned bounds ``(2,3)`` of the given geoms (their local AABBs, transformed)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    for g in geoms:
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        corners = (c + signs * h) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        lo = np.minimum(lo, corners.min(axis=0))
        hi = np.maximum(hi, corners.max(axis=0))
    if not np.all(np.isfinite(lo)):
        lo = hi = data.xpos[int(model.geom_bodyid[geoms[0]])] if len(geoms) else np.zeros(3)
    return np.stack([lo, hi])


def _base_kinematics(scene: Scene, data: mujoco.MjData) -> _BaseKinematics:
    """Read the base chain's axes at zero base joints and check it has the expected shape: three slides, then three
    mutually orthogonal hinges chained in the order ``base_rx, base_ry, base_rz`` (intrinsic rotations)."""
    m = scene.model
    data.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, data)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in BASE_JOINTS]
    for n, j in zip(BASE_JOINTS, ids, strict=True):
        want = mujoco.mjtJoint.mjJNT_SLIDE if n in BASE_SLIDES else mujoco.mjtJoint.mjJNT_HINGE
        if m.jnt_type[j] != want:
            raise SceneError(f"base joint {n} has the wrong type", code="mount")
    slide_axes = np.stack([data.xaxis[j] for j in ids[:3]], axis=1)
    hinge_frame = np.stack([data.xaxis[j] for j in ids[3:]], axis=1)
    if not np.allclose(hinge_frame.T @ hinge_frame, np.eye(3), atol=1e-6) or np.linalg.det(hinge_frame) < 0:
        raise SceneError("base hinge axes must form a right-handed orthonormal frame", code="mount")
    if [m.jnt_qposadr[j] for j in ids[3:]] != sorted(m.jnt_qposadr[j] for j in ids[3:]):
        raise SceneError("base hinges are not chained in the order base_rx, base_ry, base_rz", code="mount")
    pivot = data.xanchor[ids[3]].copy()
    R0, p0 = scene.palm_pose(data)
    return _BaseKinematics(
        slide_axes=slide_axes, hinge_frame=hinge_frame, pivot=pivot, palm0_pos=p0.copy(), palm0_R=R0.copy()
    )


def _check_base_kinematics(scene: Scene) -> None:
    """Put the palm at a test pose through the inverse map and read it back: a mount that differs from what
    :func:`palm_pose_to_base_targets` assumes is caught at build time, not as a silently wrong pose."""
    m = scene.model
    data = mujoco.MjData(m)
    R = Rotation.from_euler("xyz", [0.3, -0.4, 0.5]).as_matrix()
    T = np.array([0.05, -0.03, 0.2])
    q = scene.base_targets(R, T)
    data.qpos[scene.base_qpos_adr] = q
    mujoco.mj_kinematics(m, data)
    R2, T2 = scene.palm_pose(data)
    if np.max(np.abs(R2 - R)) > 1e-6 or np.max(np.abs(T2 - T)) > 1e-6:
        raise SceneError(
            "the six base joints do not move the palm frame as expected (mount layout)", code="mount"
        )
