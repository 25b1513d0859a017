"""UniFucGrasp's three hands next to ours: their URDF kinematics, the frame between our palm and their root link,
and the conversion of joint values both ways (by name where the models share joints, else by matching fingertips).

The UniFucGrasp release (cxcAxxy/UniFucGrasp) trains on three URDFs: ``shadowhand_motor.urdf`` (hand name
``shadowhand_motor``), ``urdf_right_with_force_sensor_no_xml.urdf`` (``inspire``) and ``hunan_hand.urdf``
(``hnu_hand``). Their hand model builds a ``pytorch_kinematics`` chain from the URDF and places it with the first
7 numbers of a grasp vector: translation ``q[:3]`` (m) and rotation ``R(q[3:7])`` (quaternion wxyz) of the URDF's
root link, except for ``shadowhand_motor`` whose root is rotated by a fixed matrix ``V`` first (``R(q) V``: the
quaternion is GraspIt's Shadow base frame, the pose DexFuncGrasp stores). The joint part is the chain's joint
parameters (every non-fixed joint; ``<mimic>`` tags are ignored by ``pytorch_kinematics``, so mimic joints are free).

:class:`UrdfChain` is that chain in numpy (URDF origins ``xyz``/``rpy``, revolute axes), read from their files
(``settings.shared_data/hands/<folder>``; nothing of theirs is in this repository). :class:`HandBridge` ties one of
our bundled hands to their chain:

- ``root_in_palm``: their root link's pose in our palm frame (``[palm]`` of ``hand.toml``), the rigid fit (Kabsch)
  of their joint origins onto our joint anchors at q = 0 (joints paired by name, for Inspire by finger and order);
- fingertips: ours are the ``*_tip`` sites; theirs is the point of their last finger link that coincides with our
  tip site at q = 0 once the root is aligned, so both models' fingertips are compared on the same physical point;
- ``to_theirs`` / ``to_ours``: joint vectors between the two models; shared names copy values exactly, otherwise
  each finger's joints are fitted (bounded least squares, within the target model's limits) so that its fingertip
  lands where the other model puts it. Both return the fingertip residual (mm, per finger) measured through both FKs.

Pure numpy/scipy plus MuJoCo for our side (no database, no torch).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from lxml import etree

from server.core.config import get_settings
from server.errors import UserError
from server.grasp.rotations import axis_angle_matrix
from server.robots import compile_hand, load_hand
from server.robots.description import quat_to_matrix

__all__ = [
    "SHADOW_VIEW",
    "THEIR_HANDS",
    "HandBridge",
    "TheirHand",
    "UniFucGraspHandError",
    "UrdfChain",
    "bridge_for",
    "their_hands_dir",
]

SHADOW_VIEW = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""``V``: their ``shadowhand_motor`` root rotation is ``R(quat) @ V`` (GraspIt's Shadow base -> URDF ``rh_palm``)."""


class UniFucGraspHandError(UserError):
    code = "unifucgrasp_hand"


@dataclass(frozen=True)
class TheirHand:
    """One UniFucGrasp hand: their name, the URDF (folder under ``shared_data/hands`` + file), row layout facts,
    the paths their ``hand_assert.json`` gives (relative to their repository root) and how joints pair with ours."""

    hand_name: str
    ours: str
    folder: str
    urdf: str
    quat_first_mm: (
        bool  # shadowhand_motor rows: [quat wxyz, position mm, joints]; the others [position m, quat]
    )
    file_joint_order: tuple[
        str, ...
    ]  # the joint order of a file row (their loader reorders shadow's by suffix)
    assert_urdf: str
    assert_meshes: str
    assert_points: str
    remove_links: tuple[str, ...]
    train_dir: str
    test_dir: str
    # our joint name -> their joint name (identity where omitted and the name is theirs too)
    joint_pairs: Mapping[str, str] = field(default_factory=dict)
    by_name: bool = True  # the models share their joints: values are copied, not fitted
    # a stored fingertip calibration (see HandBridge.calibrate): root pose in our palm frame + tip points per finger
    calibration: Mapping[str, Any] | None = None

    @property
    def rtj_length(self) -> int:
        return 7 + len(self.file_joint_order)

    def dataset_dir(self, split: str) -> str:
        return self.train_dir if split == "train" else self.test_dir


_SHADOW_FILE_ORDER = (
    ["rh_LFJ5", "rh_LFJ4", "rh_LFJ3", "rh_LFJ2", "rh_LFJ1"]
    + [f"rh_{f}J{i}" for f in ("RF", "MF", "FF") for i in (4, 3, 2, 1)]
    + ["rh_THJ5", "rh_THJ4", "rh_THJ3", "rh_THJ2", "rh_THJ1"]
)
_INSPIRE_OURS = (
    "thumb_yaw", "thumb_pitch", "thumb_intermediate", "thumb_distal",
    "index_proximal", "index_intermediate", "middle_proximal", "middle_intermediate",
    "ring_proximal", "ring_intermediate", "little_proximal", "little_intermediate",
)  # fmt: skip
_INSPIRE_THEIRS = tuple(
    f"right_{finger}_{i}_joint"
    for finger, n in (("thumb", 4), ("index", 2), ("middle", 2), ("ring", 2), ("little", 2))
    for i in range(1, n + 1)
)
_HNU_ORDER = tuple(
    f"{f}_{p}_joint" for f in ("th", "in", "mi", "ri", "li") for p in ("ankle", "pro", "mid", "dis")
)

THEIR_HANDS: dict[str, TheirHand] = {
    "shadow": TheirHand(
        hand_name="shadowhand_motor",
        ours="shadow",
        folder="shadowhand_motor_unifucgrasp",
        urdf="shadowhand_motor.urdf",
        quat_first_mm=True,
        file_joint_order=tuple(_SHADOW_FILE_ORDER),
        assert_urdf="data/data_hand/shadowhand/shadowhand_motor.urdf",
        assert_meshes="data/data_hand/shadowhand/meshes",
        assert_points="data/Pointhand_down/shadowhand_motor.pth",
        remove_links=("rh_thhub", "rh_thproximal", "rh_thbase"),
        train_dir="shadowhand_train",
        test_dir="shadowhand_test",
    ),
    "inspire": TheirHand(
        hand_name="inspire",
        ours="inspire",
        folder="inspire_hand_unifucgrasp",
        urdf="urdf_right_with_force_sensor_no_xml.urdf",
        quat_first_mm=False,
        file_joint_order=_INSPIRE_THEIRS,
        assert_urdf="data/data_hand/inspire/urdf_right_with_force_sensor_no_xml.urdf",
        assert_meshes="data/data_hand/inspire/meshes",
        assert_points="data/Pointhand_down/inspire.pth",
        remove_links=(),
        train_dir="inspire_train",
        test_dir="inspire_test",
        joint_pairs=dict(zip(_INSPIRE_OURS, _INSPIRE_THEIRS)),
        by_name=False,
        # HandBridge.calibrate over sample_postures(40, seed=0, at_rest=0.3), 10 iterations, from the joint-anchor
        # alignment (`python -m server.robots.unifucgrasp inspire` recomputes it): their URDF is another build of
        # the hand than our model (joint origins 3-17 mm apart), so their root goes where their fingertips follow
        # ours (held-out uniform postures: 0.56 mm mean, 3.9 mm max, 0.95 / 4.3 mm with 30 % of the drives at rest,
        # against 7.5 / 13 mm from the joint anchors alone;
        # open hand 1.4 mm; their joint origins sit 9.7 mm RMS from our anchors instead of 8.1).
        calibration={
            "pos": [-0.1243201, 0.0518946, -0.0059574],
            "quat_wxyz": [0.3904814, -0.3655908, 0.5834184, -0.6111387],
            "tip_points": {
                "thumb": [0.0210745, 0.0227903, -0.0011225],
                "index": [-0.0152437, 0.0317189, -0.0035253],
                "middle": [-0.0141877, 0.0357425, -0.0014124],
                "ring": [-0.0128928, 0.03184, 0.0008073],
                "little": [-0.0120418, 0.0256941, 0.0030721],
            },
        },
    ),
    "hnu": TheirHand(
        hand_name="hnu_hand",
        ours="hnu",
        folder="hnu_hand_unifucgrasp",
        urdf="hunan_hand.urdf",
        quat_first_mm=False,
        file_joint_order=_HNU_ORDER,
        assert_urdf="data/data_hand/hunan_hand/hunan_hand.urdf",
        assert_meshes="data/data_hand/hunan_hand/meshes",
        assert_points="data/Pointhand_down/hnu_hand.pth",
        remove_links=(),
        train_dir="hunand_train",  # sic: their loader's train folder; the test folder is spelled hnuhand_test
        test_dir="hnuhand_test",
    ),
}
"""Our bundled hand name -> their hand. Folder names are those ``HandDataset`` opens (typos included)."""


def their_hands_dir() -> Path:
    """Where their URDF folders are read from: ``settings.shared_data / "hands"`` (``UFG_SHARED_DATA``)."""
    return Path(get_settings().shared_data) / "hands"


# ------------------------------------------------------------------------------------------------ URDF chain


def _rpy_matrix(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if not text:
        return np.full(n, default)
    values = np.array([float(v) for v in text.split()])
    if values.shape != (n,):
        raise UniFucGraspHandError(f"expected {n} numbers, got {text!r}")
    return values


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,)
    lower: float
    upper: float


class UrdfChain:
    """A URDF's kinematic tree in numpy: ``fk(q)`` -> link name -> (4, 4) pose in the root link's frame.

    ``joint_names`` are the movable joints in depth-first order from the root (children in file order), the order
    ``pytorch_kinematics.Chain.get_joint_parameter_names()`` gives; ``limits`` (n, 2) from ``<limit>``.
    """

    def __init__(self, path: Path) -> None:
        parser = etree.XMLParser(resolve_entities=False, no_network=True)
        try:
            root = etree.parse(str(path), parser).getroot()
        except (OSError, etree.XMLSyntaxError) as exc:
            raise UniFucGraspHandError(f"cannot read the UniFucGrasp URDF {path}: {exc}") from None
        joints = []
        for j in root.findall("joint"):
            origin = j.find("origin")
            T = np.eye(4)
            if origin is not None:
                T[:3, :3] = _rpy_matrix(_floats(origin.get("rpy"), 3))
                T[:3, 3] = _floats(origin.get("xyz"), 3)
            axis_el = j.find("axis")
            axis = _floats(axis_el.get("xyz") if axis_el is not None else None, 3)
            if not np.any(axis):
                axis = np.array([1.0, 0.0, 0.0])
            limit = j.find("limit")
            lower = float(limit.get("lower", 0)) if limit is not None else -np.pi
            upper = float(limit.get("upper", 0)) if limit is not None else np.pi
            joints.append(
                _Joint(
                    j.get("name"), j.get("type"), j.find("parent").get("link"), j.find("child").get("link"),
                    T, axis / np.linalg.norm(axis), lower, upper,
                )
            )  # fmt: skip
        children = {j.child for j in joints}
        links = [link.get("name") for link in root.findall("link")]
        roots = [name for name in links if name not in children]
        if len(roots) != 1:
            raise UniFucGraspHandError(f"{path}: expected one root link, found {roots}")
        self.path = Path(path)
        self.root = roots[0]
        by_parent: dict[str, list[_Joint]] = {}
        for j in joints:
            by_parent.setdefault(j.parent, []).append(j)
        self._order: list[_Joint] = []  # every joint, depth first

        def visit(link: str) -> None:
            for j in by_parent.get(link, []):
                self._order.append(j)
                visit(j.child)

        visit(self.root)
        movable = [j for j in self._order if j.kind in ("revolute", "continuous", "prismatic")]
        self.joint_names: list[str] = [j.name for j in movable]
        self._index = {j.name: i for i, j in enumerate(movable)}
        self.limits = np.array([[j.lower, j.upper] for j in movable])
        self.links = [self.root] + [j.child for j in self._order]
        self.parent_joint = {j.child: j for j in self._order}
        self._paths: dict[str, list[_Joint]] = {}

    def fk(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Link poses (4, 4) in the root frame for joint values ``q`` (``joint_names`` order)."""
        q = np.asarray(q, dtype=float)
        poses = {self.root: np.eye(4)}
        for j in self._order:
            T = poses[j.parent] @ j.origin
            if j.kind in ("revolute", "continuous"):
                M = np.eye(4)
                M[:3, :3] = axis_angle_matrix(j.axis, q[self._index[j.name]])
                T = T @ M
            elif j.kind == "prismatic":
                M = np.eye(4)
                M[:3, 3] = j.axis * q[self._index[j.name]]
                T = T @ M
            poses[j.child] = T
        return poses

    def link_pose(self, q: np.ndarray, link: str) -> np.ndarray:
        """The pose (4, 4) of one link in the root frame (only the joints on its path are evaluated)."""
        path = self._paths.get(link)
        if path is None:
            path, at = [], link
            while at in self.parent_joint:
                path.append(self.parent_joint[at])
                at = path[-1].parent
            path = self._paths[link] = list(reversed(path))
        T = np.eye(4)
        for j in path:
            T = T @ j.origin
            if j.kind in ("revolute", "continuous"):
                M = np.eye(4)
                M[:3, :3] = axis_angle_matrix(j.axis, q[self._index[j.name]])
                T = T @ M
            elif j.kind == "prismatic":
                M = np.eye(4)
                M[:3, 3] = j.axis * q[self._index[j.name]]
                T = T @ M
        return T

    def joint_origin(self, poses: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        """Where joint ``name`` sits (its child link's origin) in the root frame, from ``fk`` poses."""
        return poses[next(j.child for j in self._order if j.name == name)][:3, 3]

    def chain_links(self, joint_names: Sequence[str]) -> list[str]:
        """The child links of the given joints, in the given order."""
        child = {j.name: j.child for j in self._order}
        return [child[n] for n in joint_names]

    def last_link(self, joint: str) -> str:
        """The deepest link below ``joint`` following the first child each time (the finger's last link)."""
        child = next(j.child for j in self._order if j.name == joint)
        by_parent: dict[str, list[_Joint]] = {}
        for j in self._order:
            by_parent.setdefault(j.parent, []).append(j)
        while True:
            movable = [j for j in by_parent.get(child, []) if j.kind != "fixed"]
            if not movable:
                return child
            child = movable[0].child


@lru_cache(maxsize=8)
def _chain(path: str, mtime: float) -> UrdfChain:
    return UrdfChain(Path(path))


def load_chain(their: TheirHand, hands_dir: Path | None = None) -> UrdfChain:
    path = (hands_dir or their_hands_dir()) / their.folder / their.urdf
    if not path.is_file():
        raise UniFucGraspHandError(
            f"the UniFucGrasp export needs their {their.hand_name} URDF at {path} (their release's "
            f"{their.assert_urdf}); set UFG_SHARED_DATA to the folder whose hands/{their.folder}/ holds it"
        )
    return _chain(str(path.resolve()), path.stat().st_mtime)


# ------------------------------------------------------------------------------------------------ frames


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R src + t - dst| (rows are points)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _pose(R.T, -R.T @ t)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ------------------------------------------------------------------------------------------------ bridge


@dataclass(frozen=True)
class Conversion:
    """Joint values in the target model's order, and the fingertip residual (mm) per finger."""

    values: np.ndarray
    residual_mm: dict[str, float]

    @property
    def max_residual_mm(self) -> float:
        return max(self.residual_mm.values()) if self.residual_mm else 0.0


class HandBridge:
    """One of our bundled hands (MuJoCo) and their URDF for it: frames, fingertips, joint conversion."""

    def __init__(self, their: TheirHand, hands_dir: Path | None = None) -> None:
        self.their = their
        self._lock = threading.RLock()  # one MjData: a bridge is shared (cached) by export jobs in threads
        self.chain = load_chain(their, hands_dir)
        self.desc = load_hand(their.ours)
        self.model = compile_hand(self.desc)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.our_joints = list(self.desc.joint_names)
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.our_joints])
        self.our_limits = np.asarray(self.desc.limits, dtype=float)
        pairs = dict(their.joint_pairs) or {n: n for n in self.our_joints if n in self.chain.joint_names}
        self.pairs = {o: t for o, t in pairs.items() if t in self.chain.joint_names and o in self.our_joints}
        missing = [n for n in their.file_joint_order if n not in self.chain.joint_names]
        if missing:
            raise UniFucGraspHandError(
                f"{self.chain.path}: no joints {missing[:4]} (not their {their.hand_name}?)"
            )
        self.fingers = list(self.desc.fingers)
        self._our_finger_joints = {f: list(s.joints) for f, s in self.desc.fingers.items()}
        self._their_finger_joints = {
            f: [self.pairs[j] for j in js if j in self.pairs] for f, js in self._our_finger_joints.items()
        }
        # their root in our palm frame: their joint origins fitted onto our joint anchors at q = 0
        q0 = np.zeros(len(self.chain.joint_names))
        poses0 = self.chain.fk(q0)
        self._set_ours(np.zeros(len(self.our_joints)))
        ours, theirs = [], []
        for o, their_joint in self.pairs.items():
            ours.append(self._palm_inv(self.data.xanchor[m.joint(o).id]))
            theirs.append(self.chain.joint_origin(poses0, their_joint))
        R, t = _kabsch(np.array(theirs), np.array(ours))
        self.root_in_palm = _pose(R, t)
        self._anchor_pairs = (np.array(theirs), np.array(ours))
        self.alignment_rms_mm = float(
            1000 * np.sqrt(np.mean(np.sum((np.array(theirs) @ R.T + t - np.array(ours)) ** 2, axis=1)))
        )
        # their fingertip point: our tip site at q = 0, fixed in their finger's last link
        tips0 = self.our_tips(np.zeros(len(self.our_joints)))
        self.tip_links: dict[str, str] = {}
        self.tip_points: dict[str, np.ndarray] = {}
        for f in self.fingers:
            link = self.chain.last_link(self._their_finger_joints[f][0])
            T_link = self.root_in_palm @ poses0[link]
            self.tip_links[f] = link
            self.tip_points[f] = (_inv(T_link) @ np.append(tips0[f], 1.0))[:3]
        self.calibrated = False
        if their.calibration:
            cal = their.calibration
            self.root_in_palm = _pose(quat_to_matrix(np.asarray(cal["quat_wxyz"])), np.asarray(cal["pos"]))
            self.tip_points = {f: np.asarray(p, dtype=float) for f, p in cal["tip_points"].items()}
            self.calibrated = True

    # -- calibration -------------------------------------------------------------------------------------------
    def sample_postures(self, n: int, seed: int = 0, at_rest: float = 0.0) -> list[np.ndarray]:
        """``n`` postures of our hand as its drives make them (``q = J u``, each drive uniform over 0..90 % of its
        range, or at its lower stop with probability ``at_rest``, as a thumb that does not swing in sits), the
        open hand first."""
        rng = np.random.default_rng(seed)
        J = np.asarray(self.desc.coupling, dtype=float)
        r = np.asarray(self.desc.actuator_ranges, dtype=float)
        out = [np.zeros(len(self.our_joints))]
        for _ in range(n - 1):
            x = 0.9 * rng.uniform(0.0, 1.0, len(r)) * (rng.uniform(0.0, 1.0, len(r)) >= at_rest)
            out.append(J @ (r[:, 0] + x * (r[:, 1] - r[:, 0])))
        return out

    def calibrate(
        self, postures: Sequence[np.ndarray], iterations: int = 8, anchor_weight: float = 0.0
    ) -> tuple[float, float]:
        """Fit the root pose and the fingertip points of their model to our fingertips over ``postures``
        (alternating: their joints fitted per posture; each tip point the mean over the postures of where our tip
        sits in their last link; the root the rigid fit of their tips onto ours). For two builds of one hand
        whose links differ (Inspire), this places their hand where its fingertips follow ours. Returns the mean
        fingertip residual (mm) over the postures before and after."""

        def mean_residual() -> float:
            return float(np.mean([self.to_theirs(q).max_residual_mm for q in postures]))

        before = mean_residual()
        for _ in range(iterations):
            fits = [(self.to_theirs(q).values, self.our_tips(q)) for q in postures]
            per: dict[str, list[np.ndarray]] = {f: [] for f in self.fingers}
            for values, ours in fits:
                for f in self.fingers:
                    T = self.root_in_palm @ self.chain.link_pose(values, self.tip_links[f])
                    per[f].append(T[:3, :3].T @ (ours[f] - T[:3, 3]))
            self.tip_points = {f: np.mean(v, axis=0) for f, v in per.items()}
            src, dst = [], []
            for values, ours in fits:
                for f in self.fingers:
                    T = self.chain.link_pose(values, self.tip_links[f])
                    src.append(T[:3, :3] @ self.tip_points[f] + T[:3, 3])
                    dst.append(ours[f])
            if anchor_weight > 0:  # the joint anchors at q = 0 keep the palm near where the joints are
                reps = max(1, round(anchor_weight * len(src) / len(self._anchor_pairs[0])))
                src += list(self._anchor_pairs[0]) * reps
                dst += list(self._anchor_pairs[1]) * reps
            self.root_in_palm = _pose(*_kabsch(np.array(src), np.array(dst)))
        self.calibrated = True
        return before, mean_residual()

    def anchor_rms_mm(self) -> float:
        """RMS distance (mm) between their joint origins and our joint anchors at q = 0 under ``root_in_palm``."""
        theirs, ours = self._anchor_pairs
        T = self.root_in_palm
        return float(1000 * np.sqrt(np.mean(np.sum((theirs @ T[:3, :3].T + T[:3, 3] - ours) ** 2, axis=1))))

    def calibration_dict(self) -> dict[str, object]:
        """The current root pose and tip points, as ``TheirHand.calibration`` stores them."""
        return {
            "pos": [round(float(v), 7) for v in self.root_in_palm[:3, 3]],
            "quat_wxyz": [round(float(v), 7) for v in matrix_to_quat(self.root_in_palm[:3, :3])],
            "tip_points": {f: [round(float(v), 7) for v in p] for f, p in self.tip_points.items()},
        }

    # -- our model ---------------------------------------------------------------------------------------------
    def _set_ours(self, q: np.ndarray) -> None:
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        bid = self.model.body(self.desc.palm.body).id
        Rb = self.data.xmat[bid].reshape(3, 3)
        self._palm_R = Rb @ self.desc.palm.rotation()
        self._palm_t = self.data.xpos[bid] + Rb @ self.desc.palm.pos

    def _palm_inv(self, p: np.ndarray) -> np.ndarray:
        return self._palm_R.T @ (np.asarray(p) - self._palm_t)

    def our_tips(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Our fingertip sites in our palm frame (m) for our joint values ``q`` (``desc.joint_names`` order)."""
        with self._lock:
            return self._our_tips(q)

    def _our_tips(self, q: np.ndarray) -> dict[str, np.ndarray]:
        self._set_ours(np.asarray(q, dtype=float))
        out = {}
        for f, spec in self.desc.fingers.items():
            x = self.data.site(spec.tip).xpos if spec.tip_kind == "site" else self.data.body(spec.tip).xpos
            out[f] = self._palm_inv(x)
        return out

    # -- their model -------------------------------------------------------------------------------------------
    def their_tips(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Their fingertip points in our palm frame (m) for their joint values (``chain.joint_names`` order)."""
        poses = self.chain.fk(q)
        return {
            f: (self.root_in_palm @ poses[self.tip_links[f]] @ np.append(self.tip_points[f], 1.0))[:3]
            for f in self.fingers
        }

    def their_tip_jac(self, q: np.ndarray, finger: str, cols: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """One finger's fingertip point of their model (our palm frame, m) and its Jacobian (3, len(cols)) with
        respect to their joints ``cols`` (revolute: ``axis x (tip - origin)``)."""
        chain, link = self.chain, self.tip_links[finger]
        if link not in chain._paths:
            chain.link_pose(q, link)  # fills the path cache
        T = self.root_in_palm.copy()
        frames = {}
        for j in chain._paths[link]:
            T = T @ j.origin
            k = chain._index.get(j.name)
            if k is not None:
                frames[k] = (T[:3, :3] @ j.axis, T[:3, 3].copy())
                if j.kind in ("revolute", "continuous"):
                    M = np.eye(4)
                    M[:3, :3] = axis_angle_matrix(j.axis, q[k])
                    T = T @ M
        tip = T[:3, :3] @ self.tip_points[finger] + T[:3, 3]
        jac = np.zeros((3, len(cols)))
        for c, k in enumerate(cols):
            if k in frames:
                axis, origin = frames[k]
                r = tip - origin
                jac[:, c] = (
                    axis[1] * r[2] - axis[2] * r[1],
                    axis[2] * r[0] - axis[0] * r[2],
                    axis[0] * r[1] - axis[1] * r[0],
                )
        return tip, jac

    def our_tip_jac(self, q: np.ndarray, finger: str, cols: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """One finger's tip site (our palm frame, m) and its Jacobian (3, len(cols)) w.r.t. our joints ``cols``."""
        m, d = self.model, self.data
        self._set_ours(np.asarray(q, dtype=float))
        mujoco.mj_comPos(m, d)
        spec = self.desc.fingers[finger]
        jacp = np.zeros((3, m.nv))
        if spec.tip_kind == "site":
            x = d.site(spec.tip).xpos.copy()
            mujoco.mj_jacSite(m, d, jacp, None, m.site(spec.tip).id)
        else:
            x = d.body(spec.tip).xpos.copy()
            mujoco.mj_jacBody(m, d, jacp, None, m.body(spec.tip).id)
        dofs = [m.jnt_dofadr[m.joint(self.our_joints[c]).id] for c in cols]
        return self._palm_inv(x), self._palm_R.T @ jacp[:, dofs]

    def their_tip(self, q: np.ndarray, finger: str) -> np.ndarray:
        """One finger's fingertip point of their model in our palm frame (m)."""
        T = self.root_in_palm @ self.chain.link_pose(q, self.tip_links[finger])
        return T[:3, :3] @ self.tip_points[finger] + T[:3, 3]

    # -- conversion --------------------------------------------------------------------------------------------
    def _residual(self, a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> dict[str, float]:
        return {f: float(1000 * np.linalg.norm(a[f] - b[f])) for f in self.fingers}

    def to_theirs(self, q_ours: np.ndarray) -> Conversion:
        """Our joint values (``desc.joint_names`` order) -> theirs (``chain.joint_names`` order)."""
        with self._lock:
            return self._to_theirs(np.asarray(q_ours, dtype=float))

    def _to_theirs(self, q_ours: np.ndarray) -> Conversion:
        target = self.our_tips(q_ours)
        q = np.zeros(len(self.chain.joint_names))
        idx = {n: i for i, n in enumerate(self.chain.joint_names)}
        for o, t in self.pairs.items():
            q[idx[t]] = q_ours[self.our_joints.index(o)]
        if not self.their.by_name:
            for f in self.fingers:
                cols = [idx[t] for t in self._their_finger_joints[f]]
                q[cols] = self._fit(
                    cols, q, target[f], self.chain.limits[cols],
                    lambda x, f=f, cols=cols: self.their_tip_jac(x, f, cols),
                )  # fmt: skip
        return Conversion(q, self._residual(self.their_tips(q), target))

    def to_ours(self, q_theirs: np.ndarray) -> Conversion:
        """Their joint values (``chain.joint_names`` order) -> ours (``desc.joint_names`` order)."""
        with self._lock:
            return self._to_ours(np.asarray(q_theirs, dtype=float))

    def _to_ours(self, q_theirs: np.ndarray) -> Conversion:
        target = self.their_tips(q_theirs)
        q = np.zeros(len(self.our_joints))
        idx = {n: i for i, n in enumerate(self.chain.joint_names)}
        for o, t in self.pairs.items():
            q[self.our_joints.index(o)] = q_theirs[idx[t]]
        if not self.their.by_name:
            for f in self.fingers:
                cols = [self.our_joints.index(j) for j in self._our_finger_joints[f]]
                q[cols] = self._fit(
                    cols, q, target[f], self.our_limits[cols],
                    lambda x, f=f, cols=cols: self.our_tip_jac(x, f, cols),
                )  # fmt: skip
        return Conversion(q, self._residual(self.our_tips(q), target))

    @staticmethod
    def _fit(cols, q, target, limits, tip_jac, iterations: int = 60) -> np.ndarray:
        """Bounded least squares of one finger's joints (``cols`` of ``q``) so that its tip (``tip_jac(q)`` ->
        tip, Jacobian) reaches ``target``: Levenberg-Marquardt steps projected onto the joint limits; a weak pull
        towards the name-paired start (0.5 mm per rad) keeps redundant joints (the thumb) near the paired
        values. Residuals in millimetres."""
        lo, hi = limits[:, 0], limits[:, 1]
        start = np.clip(q[cols], lo, hi)
        n = len(cols)
        reg = 0.5 * np.eye(n)
        full = q.copy()

        def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            full[cols] = x
            tip, jac = tip_jac(full)
            return np.concatenate([1000.0 * (tip - target), 0.5 * (x - start)]), np.vstack(
                [1000.0 * jac, reg]
            )

        x = start
        r, J = evaluate(x)
        cost, lam = float(r @ r), 1e-6
        for _ in range(iterations):
            g, H = J.T @ r, J.T @ J
            # joints at a limit that the gradient pushes further out stay there (active set)
            free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
            if not free.any():
                break
            step = np.zeros(n)
            Hf = H[np.ix_(free, free)]
            step[free] = -np.linalg.solve(
                Hf + lam * (np.diag(np.diag(Hf)) + 1e-9 * np.eye(int(free.sum()))), g[free]
            )
            x_new = np.clip(x + step, lo, hi)
            if np.max(np.abs(x_new - x)) < 1e-10:
                break
            r_new, J_new = evaluate(x_new)
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                done = cost - cost_new < 1e-10 or np.max(np.abs(x_new - x)) < 1e-8  # mm^2, rad
                x, r, J, cost, lam = x_new, r_new, J_new, cost_new, max(lam / 3.0, 1e-9)
                if done:
                    break
            else:
                lam *= 5.0
                if lam > 1e9:
                    break
        return x


@lru_cache(maxsize=4)
def _bridge(ours: str, hands_dir: str) -> HandBridge:
    return HandBridge(THEIR_HANDS[ours], Path(hands_dir))


def bridge_for(ours: str, hands_dir: Path | None = None) -> HandBridge:
    """The (cached) bridge between our bundled hand ``ours`` (inspire, shadow, hnu) and their URDF for it."""
    if ours not in THEIR_HANDS:
        raise UniFucGraspHandError(
            f"UniFucGrasp knows the hands {', '.join(sorted(THEIR_HANDS))} (their shadowhand_motor, inspire, "
            f"hnu_hand); {ours!r} has no UniFucGrasp counterpart"
        )
    return _bridge(ours, str((hands_dir or their_hands_dir()).resolve()))


if __name__ == "__main__":  # recompute a stored calibration: python -m server.robots.unifucgrasp inspire
    import json
    import sys

    hand = sys.argv[1] if len(sys.argv) > 1 else "inspire"
    bridge = HandBridge(replace(THEIR_HANDS[hand], calibration=None))
    before, after = bridge.calibrate(bridge.sample_postures(40, seed=0, at_rest=0.3), iterations=10)
    held = [bridge.to_theirs(q).max_residual_mm for q in bridge.sample_postures(40, seed=1)]
    print(f"mean residual {before:.2f} -> {after:.2f} mm; held-out mean {np.mean(held):.2f} max {np.max(held):.2f} mm; "
          f"joint anchors {bridge.anchor_rms_mm():.1f} mm RMS", file=sys.stderr)  # fmt: skip
    print(json.dumps(bridge.calibration_dict(), indent=2))
