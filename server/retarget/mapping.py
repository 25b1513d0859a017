"""JAM, the joint angle mapping: robot joint angles from human joint angles.

The paper's JAM is linear and block-sparse per finger: for finger ``f`` the robot joints ``theta_RH[f]`` read only that
finger's human angles ``theta_HH[f]``::

    theta_RH[f] = W_f @ theta_HH[f] + b_f          (radians), then clipped to the robot's joint limits.

A hand description carries the blocks (``[mapping.<finger>]`` in ``hand.toml``, fields ``human``, ``robot``, ``W``,
``b``); a fitted calibration can replace them. :class:`JointMapping` compiles the blocks once into one dense
``(n, 20)`` matrix over the robot joint vector (``desc.joint_names``) and the 20 human angles
(``server.human.k2j.HUMAN_JOINT_NAMES``), so applying it is one matrix product and one clip, with no loop over fingers.

:func:`default_mapping` derives blocks for a hand that has none (an imported hand): each finger's three human flexions
are spread over the finger's robot flexion joints (total flexion preserved) and the human abduction goes to the
finger's abduction joint when it has one. Which robot joint is the abduction joint, and the sign of each joint, come
from ``roles`` when given (``server.sim.fk.joint_roles`` measures them on the MuJoCo model), otherwise from
the joint names and limits.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.human.k2j import HUMAN_JOINT_NAMES
from server.retarget.errors import RetargetError

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
"""Finger names, in the human angle vector's order."""

HUMAN_INDEX: dict[str, int] = {name: i for i, name in enumerate(HUMAN_JOINT_NAMES)}
HUMAN_FINGER_JOINTS: dict[str, list[str]] = {f: list(HUMAN_JOINT_NAMES[4 * i : 4 * i + 4]) for i, f in enumerate(FINGERS)}
"""Per finger ``[abduction, flex_1, flex_2, flex_3]`` (thumb: CMC abduction, CMC, MCP, IP flexion)."""


@dataclass(frozen=True)
class FingerBlock:
    """One finger's JAM block: ``theta_robot[robot] = W @ theta_human[human] + b`` (radians).

    ``W`` is ``(len(robot), len(human))``, ``b`` is ``(len(robot),)``. Same fields as ``server.robots``'
    ``MappingBlock``, so either can be passed wherever a block is expected.
    """

    human: list[str]
    robot: list[str]
    W: np.ndarray
    b: np.ndarray

    def __post_init__(self) -> None:
        W = np.asarray(self.W, dtype=float)
        b = np.asarray(self.b, dtype=float)
        if W.ndim == 1 and len(self.robot) == 1:
            W = W[None, :]
        object.__setattr__(self, "human", list(self.human))
        object.__setattr__(self, "robot", list(self.robot))
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "b", b)
        if W.shape != (len(self.robot), len(self.human)):
            raise RetargetError(
                f"mapping block W has shape {W.shape}, expected (len(robot), len(human)) = "
                f"({len(self.robot)}, {len(self.human)})",
                code="shape",
            )
        if b.shape != (len(self.robot),):
            raise RetargetError(f"mapping block b has shape {b.shape}, expected ({len(self.robot)},)", code="shape")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise RetargetError("mapping block W or b contains NaN or inf", code="nan")

    def to_dict(self) -> dict[str, Any]:
        return {"human": self.human, "robot": self.robot, "W": self.W.tolist(), "b": self.b.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FingerBlock:
        try:
            return cls(human=data["human"], robot=data["robot"], W=data["W"], b=data.get("b", [0.0] * len(data["robot"])))
        except KeyError as exc:
            raise RetargetError(f"mapping block is missing the field {exc.args[0]!r}", code="samples_format") from None

    @classmethod
    def of(cls, block: Any) -> FingerBlock:
        """A :class:`FingerBlock` from any object with ``human``, ``robot``, ``W``, ``b`` (or a dict)."""
        if isinstance(block, FingerBlock):
            return block
        if isinstance(block, Mapping):
            return cls.from_dict(block)
        return cls(human=block.human, robot=block.robot, W=block.W, b=getattr(block, "b", np.zeros(len(block.robot))))


@dataclass(frozen=True)
class JointRole:
    """What a robot finger joint does, for :func:`default_mapping`: ``kind`` is ``"abduction"`` or ``"flexion"``;
    ``sign`` is +1 when a positive joint angle moves the finger the way a positive human angle does (flexion towards
    the palm, abduction towards the thumb side, the palm frame's +y)."""

    kind: str
    sign: float = 1.0


_ABDUCTION_NAME = re.compile(r"(abd|spread|yaw|lateral|side|splay|adduct|twist|rot|ankle)", re.IGNORECASE)


def _name_role(joint: str, position: int, count: int) -> str:
    """Guess a joint's role from its name and place in the finger when the model was not measured.

    Names with ``abd``, ``spread``, ``yaw``, ``rot``, ``ankle`` (UniFucGrasp's HNU hand) ... are abduction joints;
    Shadow-style ``..J4`` in a finger of four or more joints is the abduction; the first of exactly four joints is the
    abduction (abduction + three flexions, the anthropomorphic layout). Everything else flexes.
    """
    if _ABDUCTION_NAME.search(joint):
        return "abduction"
    if count >= 4 and re.search(r"j4$", joint, re.IGNORECASE):
        return "abduction"
    if count == 4 and position == 0:
        return "abduction"
    return "flexion"


def _limit_sign(limits: np.ndarray) -> float:
    """+1 unless the joint range lies mostly below zero (the joint flexes with negative angles)."""
    lo, hi = float(limits[0]), float(limits[1])
    return -1.0 if hi < 0.5 * -lo else 1.0


def _spread(human_count: int, robot_count: int) -> np.ndarray:
    """``(robot_count, human_count)`` weights spreading the human flexions over the robot flexion joints.

    The human chain ``[0, human_count)`` and the robot chain ``[0, human_count)`` are cut into equal segments; a robot
    joint takes each human angle in proportion to the overlap of their segments. Every column sums to 1, so the total
    flexion of the finger is preserved (3 human -> 2 robot: ``[[1, .5, 0], [0, .5, 1]]``).
    """
    W = np.zeros((robot_count, human_count))
    step = human_count / robot_count
    for i in range(robot_count):
        lo, hi = i * step, (i + 1) * step
        for j in range(human_count):
            W[i, j] = max(0.0, min(hi, j + 1) - max(lo, j))
    return W


def default_block(
    finger: str,
    robot_joints: list[str],
    limits: np.ndarray,
    roles: Mapping[str, JointRole] | None = None,
) -> FingerBlock:
    """The default JAM block for one finger (see the module docstring). ``limits`` is ``(len(robot_joints), 2)``."""
    human = HUMAN_FINGER_JOINTS[finger]
    count = len(robot_joints)
    kinds: list[str] = []
    signs: list[float] = []
    for k, joint in enumerate(robot_joints):
        role = roles.get(joint) if roles else None
        if role is None:
            kind = _name_role(joint, k, count)
            if finger == "thumb" and k == 0 and count >= 4:
                kind = "abduction"  # the thumb's first joint of four or more is its CMC rotation
            role = JointRole(kind, _limit_sign(limits[k]))
        kinds.append(role.kind)
        signs.append(float(role.sign))
    abduction = [k for k, kind in enumerate(kinds) if kind == "abduction"]
    flexion = [k for k, kind in enumerate(kinds) if kind != "abduction"]
    if len(abduction) > 1:  # keep the proximal one as abduction, the others flex
        flexion = sorted(flexion + abduction[1:])
        abduction = abduction[:1]
    W = np.zeros((count, 4))
    if abduction:
        W[abduction[0], 0] = signs[abduction[0]]
    if flexion:
        W[np.ix_(flexion, [1, 2, 3])] = _spread(3, len(flexion)) * np.asarray(signs)[flexion][:, None]
    return FingerBlock(human=human, robot=list(robot_joints), W=W, b=np.zeros(count))


def default_mapping(desc: Any, roles: Mapping[str, JointRole] | None = None) -> dict[str, FingerBlock]:
    """Default JAM blocks for every finger of ``desc`` (a ``HandDescription``) that has robot joints.

    ``roles`` (joint name -> :class:`JointRole`) overrides the name/limit heuristics; get it from the model with
    ``server.sim.fk.joint_roles(desc)``.
    """
    index = {name: i for i, name in enumerate(desc.joint_names)}
    limits = np.asarray(desc.limits, dtype=float)
    blocks: dict[str, FingerBlock] = {}
    for finger in FINGERS:
        spec = desc.fingers.get(finger) if desc.fingers else None
        if spec is None or not spec.joints:
            continue
        joints = [j for j in spec.joints if j in index]
        if not joints:
            continue
        blocks[finger] = default_block(finger, joints, limits[[index[j] for j in joints]], roles)
    return blocks


@dataclass(frozen=True)
class JointMapping:
    """JAM compiled over the whole hand: ``theta = clip(W @ angles + b, lo, hi)``.

    ``W`` is ``(n, 20)`` (rows: ``joint_names``, the robot joint vector; columns: ``HUMAN_JOINT_NAMES``), ``b`` ``(n,)``,
    ``limits`` ``(n, 2)`` radians. Robot joints that no block drives stay at ``clip(0, lo, hi)`` (``mapped`` is
    False for them). ``blocks`` keeps the per-finger form for display and calibration files.
    """

    joint_names: list[str]
    W: np.ndarray
    b: np.ndarray
    limits: np.ndarray
    blocks: dict[str, FingerBlock] = field(default_factory=dict)
    mapped: np.ndarray | None = None

    @classmethod
    def from_blocks(cls, joint_names: list[str], limits: np.ndarray, blocks: Mapping[str, Any]) -> JointMapping:
        """Compile finger blocks (``FingerBlock``/``MappingBlock``/dict) over the robot joint vector ``joint_names``."""
        joint_names = list(joint_names)
        limits = np.asarray(limits, dtype=float)
        n = len(joint_names)
        if limits.shape != (n, 2):
            raise RetargetError(f"limits have shape {limits.shape}, expected ({n}, 2)", code="shape")
        if np.any(limits[:, 0] > limits[:, 1]):
            bad = [joint_names[i] for i in np.flatnonzero(limits[:, 0] > limits[:, 1])]
            raise RetargetError(f"joint limits have lower > upper for {bad}", code="limits")
        index = {name: i for i, name in enumerate(joint_names)}
        W = np.zeros((n, len(HUMAN_JOINT_NAMES)))
        b = np.zeros(n)
        mapped = np.zeros(n, dtype=bool)
        compiled: dict[str, FingerBlock] = {}
        for finger, raw in blocks.items():
            block = FingerBlock.of(raw)
            unknown_human = [h for h in block.human if h not in HUMAN_INDEX]
            if unknown_human:
                raise RetargetError(
                    f"mapping block {finger!r} names unknown human joints {unknown_human}; "
                    f"known: {list(HUMAN_JOINT_NAMES)}",
                    code="unknown_joint",
                )
            unknown_robot = [r for r in block.robot if r not in index]
            if unknown_robot:
                raise RetargetError(
                    f"mapping block {finger!r} names robot joints {unknown_robot} that the hand does not have; "
                    f"hand joints: {joint_names}",
                    code="unknown_joint",
                )
            rows = [index[r] for r in block.robot]
            cols = [HUMAN_INDEX[h] for h in block.human]
            twice = [joint_names[r] for r in rows if mapped[r]]
            if twice or len(set(rows)) != len(rows):
                raise RetargetError(
                    f"robot joints {twice or block.robot} are driven by more than one mapping row", code="duplicate_joint"
                )
            if len(set(cols)) != len(cols):
                raise RetargetError(f"mapping block {finger!r} lists a human joint twice", code="duplicate_joint")
            W[np.ix_(rows, cols)] = block.W
            b[rows] = block.b
            mapped[rows] = True
            compiled[finger] = block
        return cls(joint_names=joint_names, W=W, b=b, limits=limits, blocks=compiled, mapped=mapped)

    @classmethod
    def from_description(
        cls,
        desc: Any,
        calibration: Any | None = None,
        roles: Mapping[str, JointRole] | None = None,
    ) -> JointMapping:
        """The hand's JAM: ``calibration.blocks`` if a calibration is given, else ``desc.mapping``; a finger with no
        block gets :func:`default_mapping`'s block, so every hand retargets out of the box."""
        blocks: dict[str, Any] = dict(default_mapping(desc, roles))
        if desc.mapping:
            blocks.update(desc.mapping)
        if calibration is not None:
            blocks.update(calibration.blocks)
        return cls.from_blocks(desc.joint_names, desc.limits, blocks)

    @property
    def n(self) -> int:
        return len(self.joint_names)

    def apply(self, angles: np.ndarray) -> np.ndarray:
        """``theta_robot (T, n)`` (or ``(n,)`` for a ``(20,)`` input) from human angles ``(T, 20)`` radians."""
        angles = np.asarray(angles, dtype=float)
        if angles.shape[-1] != self.W.shape[1] or angles.ndim not in (1, 2):
            raise RetargetError(
                f"human angles have shape {angles.shape}, expected (T, {self.W.shape[1]}) in HUMAN_JOINT_NAMES order",
                code="shape",
            )
        theta = angles @ self.W.T
        theta += self.b
        clipped: NDArray[np.float64] = np.clip(theta, self.limits[:, 0], self.limits[:, 1], out=theta)
        return clipped

    def unclipped(self, angles: np.ndarray) -> np.ndarray:
        """``W @ angles + b`` before the limit clip (for diagnostics and calibration reports)."""
        theta: NDArray[np.float64] = np.asarray(angles, dtype=float) @ self.W.T + self.b
        return theta
