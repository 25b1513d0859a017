"""The retargeting hot path: keypoints -> K2J -> JAM -> RTJ, for one frame or a batch.

``Retargeter(desc)`` compiles a hand's JAM (``W``, ``b``, joint limits) and RTJ (``J``, ``J+``, actuator ranges) once
into contiguous arrays; each call is then K2J (``server.human.k2j``) followed by two matrix products and two clips
over the whole hand, with no Python loop over fingers or frames.

Left/right: K2J mirrors a left human hand into the right-hand convention, so the 20 angles mean the same thing for
both sides. A left human hand drives a left robot hand (``server.robots.mirror_hand(desc)``, named
``<hand>_left``). On a mismatch (a left human hand sent to a right robot hand, or the other way round) the default,
``on_mismatch="error"``, raises :class:`HandednessMismatchError` naming the hand to select; ``on_mismatch="mirror"``
drives the robot anyway with the same joint angles (a mirror-image grasp) and warns once; the result says
``handedness_mismatch=True``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from server.human.k2j import k2j, k2j_frames
from server.retarget.actuation import Actuation
from server.retarget.calibration import (
    active_calibration,
    calibration_hand,
    load_calibration,
    refuse_other_hand,
)
from server.retarget.errors import HandednessMismatchError, RetargetError
from server.retarget.fidelity import tips_in_palm
from server.retarget.mapping import JointMapping

MISMATCH_POLICIES = ("error", "mirror")


class HandKinematics(Protocol):
    """The hand's MuJoCo kinematics the retargeter needs for two optional things: joint roles measured on the model
    (fingers with no mapping block: an imported hand) and the fingertip FK of the per-frame refinement. The sim
    layer provides it (``server.sim.fk``, a module that satisfies this protocol and registers itself with
    :func:`use_hand_kinematics` when imported); ``server.retarget`` never imports MuJoCo or the sim layer."""

    def joint_roles(self, desc: Any) -> dict[str, Any]: ...

    def RobotFK(self, desc: Any) -> Any: ...  # named after the class server.sim.fk provides


_KINEMATICS: HandKinematics | None = None


def use_hand_kinematics(kinematics: HandKinematics | None) -> HandKinematics | None:
    """Make ``kinematics`` what :meth:`Retargeter.for_hand` measures joint roles and builds refiners with (the sim
    layer registers ``server.sim.fk``); returns the previous one."""
    global _KINEMATICS
    previous, _KINEMATICS = _KINEMATICS, kinematics
    return previous


def _kinematics(given: HandKinematics | None, why: str) -> HandKinematics:
    kin = given if given is not None else _KINEMATICS
    if kin is None:
        raise RetargetError(f"{why} needs the hand's MuJoCo kinematics: pass kinematics=server.sim.fk (importing "
                            "server.sim registers it)", code="kinematics")  # fmt: skip
    return kin


@dataclass(slots=True)
class RetargetResult:
    """One retargeted batch (``T`` frames).

    ``angles`` ``(T, 20)`` human joint angles (K2J, radians, ``HUMAN_JOINT_NAMES``); ``theta`` ``(T, n)`` robot joint
    targets (JAM, radians, inside the joint limits, ``joint_names`` order); ``u`` ``(T, m)`` actuator commands (RTJ,
    inside the actuator ranges, ``actuator_names`` order); ``residual`` ``(T,)`` ``||J u - theta||`` radians;
    ``palm_R`` ``(T, 3, 3)`` / ``palm_T`` ``(T, 3)`` the human palm frame in the keypoints' frame (metres).
    """

    angles: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    residual: np.ndarray
    palm_R: np.ndarray
    palm_T: np.ndarray
    joint_names: list[str]
    actuator_names: list[str]
    handedness: str = "right"
    handedness_mismatch: bool = False

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def frame(self, t: int) -> dict[str, Any]:
        """Frame ``t`` as plain named values (JSON-ready): joints, actuators, residual."""
        return {
            "joints": dict(zip(self.joint_names, self.theta[t].tolist())),
            "actuators": dict(zip(self.actuator_names, self.u[t].tolist())),
            "residual": float(self.residual[t]),
        }


class Retargeter:
    """K2J -> JAM -> RTJ for one robot hand.

    ``desc`` is a ``server.robots.HandDescription``; ``calibration`` an optional
    :class:`server.retarget.calibration.Calibration` whose blocks (and ``J``) replace the description's;
    ``roles`` optional joint roles for hands with no mapping (see :func:`server.retarget.mapping.default_mapping`).
    """

    def __init__(
        self,
        desc: Any,
        calibration: Any | None = None,
        on_mismatch: str = "error",
        roles: Any | None = None,
        refiner: Any | None = None,
    ) -> None:
        if on_mismatch not in MISMATCH_POLICIES:
            raise RetargetError(f"on_mismatch must be one of {MISMATCH_POLICIES}, got {on_mismatch!r}", code="handedness")
        if calibration is not None:
            refuse_other_hand(calibration, desc)
        self.desc = desc
        self.calibration = calibration
        self.on_mismatch = on_mismatch
        self.mapping = JointMapping.from_description(desc, calibration, roles)
        self.actuation = Actuation.from_description(desc, calibration)
        if self.actuation.n_joints != self.mapping.n:
            raise RetargetError(
                f"hand {desc.name!r}: coupling J has {self.actuation.n_joints} rows but the hand has "
                f"{self.mapping.n} joints",
                code="coupling",
            )
        self.joint_names = list(desc.joint_names)
        self.actuator_names = list(desc.actuator_names)
        self.handedness = str(getattr(desc, "handedness", "right"))
        # Hot-path arrays, contiguous and transposed for row-vector products.
        self._WT = np.ascontiguousarray(self.mapping.W.T)  # (20, n)
        self._b = self.mapping.b.copy()
        self._lo = np.ascontiguousarray(self.mapping.limits[:, 0])
        self._hi = np.ascontiguousarray(self.mapping.limits[:, 1])
        self._JpT = np.ascontiguousarray(self.actuation.J_pinv.T)  # (n, m)
        self._JT = np.ascontiguousarray(self.actuation.J.T)  # (m, n)
        self._ulo = np.ascontiguousarray(self.actuation.actuator_ranges[:, 0])
        self._uhi = np.ascontiguousarray(self.actuation.actuator_ranges[:, 1])
        self._warned = False
        self.refiner = refiner  # optional per-frame fingertip refinement (server.retarget.refine.FingertipRefiner)

    @property
    def calibration_version(self) -> int:
        """The calibration version in use (0 = the hand description's own blocks): store it with every grasp."""
        return int(getattr(self.calibration, "version", 0) or 0) if self.calibration is not None else 0

    @classmethod
    def for_hand(cls, desc: Any, calibration: Any = "active", on_mismatch: str = "error",
                 refine: bool = False, kinematics: HandKinematics | None = None) -> Retargeter:
        """The retargeter the studio uses for ``desc``: its active calibration from the store (``"active"``), none
        (``None``/``"default"``), a version number or a :class:`Calibration`; fingers without a mapping block (an
        imported hand) get the default mapping with joint roles measured on the model (``kinematics``, default the
        registered :class:`HandKinematics`: ``server.sim.fk.joint_roles``, MuJoCo, used only in that case). ``refine=True`` adds the per-frame fingertip refinement after
        JAM + RTJ (``server.retarget.refine.FingertipRefiner``, MuJoCo FK; off by default, chosen per session)."""
        if calibration == "active":
            calibration = active_calibration(calibration_hand(desc))
        elif calibration == "default":
            calibration = None
        elif isinstance(calibration, int) and not isinstance(calibration, bool):
            calibration = load_calibration(calibration_hand(desc), calibration) if calibration > 0 else None
        covered = set(desc.mapping or {}) | set(getattr(calibration, "blocks", {}) or {})
        roles = None
        if any(f not in covered for f in (desc.fingers or {})):
            roles = _kinematics(kinematics, f"hand {desc.name!r} (fingers without a mapping block)").joint_roles(desc)
        refiner = None
        if refine:
            # lazy: refine imports auto, which imports this module at its top
            from server.retarget.refine import FingertipRefiner

            refiner = FingertipRefiner(desc, _kinematics(kinematics, "the fingertip refinement").RobotFK(desc))
        return cls(desc, calibration=calibration, on_mismatch=on_mismatch, roles=roles, refiner=refiner)

    # -- JAM + RTJ on angles -------------------------------------------------------------------------------------
    def from_angles(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """JAM + RTJ on human angles ``(T, 20)`` -> ``(theta (T, n), u (T, m), residual (T,))``."""
        angles = np.asarray(angles, dtype=float)
        if angles.ndim != 2 or angles.shape[1] != self._WT.shape[0]:
            raise RetargetError(f"human angles have shape {angles.shape}, expected (T, 20)", code="shape")
        if angles.shape[0] == 1:
            return self._from_angles_single(angles[0])
        theta = angles @ self._WT
        theta += self._b
        np.maximum(theta, self._lo, out=theta)
        np.minimum(theta, self._hi, out=theta)
        u = theta @ self._JpT
        np.maximum(u, self._ulo, out=u)
        np.minimum(u, self._uhi, out=u)
        err = u @ self._JT
        err -= theta
        residual = np.sqrt(np.einsum("ij,ij->i", err, err))
        return theta, u, residual

    def _from_angles_single(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame with ufuncs writing into fresh small arrays (numpy call overhead dominates at this size)."""
        theta = np.dot(a, self._WT)
        np.add(theta, self._b, out=theta)
        np.maximum(theta, self._lo, out=theta)
        np.minimum(theta, self._hi, out=theta)
        u = np.dot(theta, self._JpT)
        np.maximum(u, self._ulo, out=u)
        np.minimum(u, self._uhi, out=u)
        err = np.dot(u, self._JT)
        np.subtract(err, theta, out=err)
        residual = np.array([math.sqrt(np.dot(err, err))])
        return theta[None], u[None], residual

    # -- full path -----------------------------------------------------------------------------------------------
    def _check_handedness(self, handedness: str) -> bool:
        if handedness == self.handedness:
            return False
        if self.on_mismatch == "error":
            other = "_left" if handedness == "left" else ""
            base = self.desc.name.removesuffix("_left")
            raise HandednessMismatchError(
                f"a {handedness} human hand cannot drive the {self.handedness} hand {self.desc.name!r}: select "
                f"{base + other!r} (server.robots.mirror_hand) or allow a mirror-image grasp with on_mismatch='mirror' "
                f"(CLI: --on-mismatch mirror)"
            )
        if not self._warned:
            warnings.warn(
                f"{handedness} human hand drives the {self.handedness} hand {self.desc.name!r}: mirror-image motion",
                stacklevel=3,
            )
            self._warned = True
        return True

    def __call__(self, keypoints: np.ndarray, handedness: str = "right") -> RetargetResult:
        """Retarget keypoints ``(21, 3)`` or ``(T, 21, 3)`` (metres, MediaPipe order). Raises on any invalid frame."""
        mismatch = self._check_handedness(handedness)
        human = k2j(keypoints, handedness=handedness)
        return self._result(human, mismatch, keypoints)

    def retarget_frames(
        self, keypoints: np.ndarray, handedness: str = "right"
    ) -> tuple[RetargetResult, np.ndarray, dict[int, str]]:
        """Like ``__call__`` but skips invalid frames: ``(result over valid frames, valid_index (K,), errors)``."""
        mismatch = self._check_handedness(handedness)
        human, valid, errors = k2j_frames(keypoints, handedness)
        kp = np.asarray(keypoints, dtype=float).reshape(-1, 21, 3)[np.asarray(valid, dtype=int)]
        return self._result(human, mismatch, kp), np.asarray(valid), errors

    def _result(self, human: Any, mismatch: bool, keypoints: Any = None) -> RetargetResult:
        theta, u, residual = self.from_angles(human.angles)
        if self.refiner is not None and keypoints is not None and len(theta):
            theta, u = self.refiner.refine_frames(u, tips_in_palm(keypoints, human))
            residual = np.zeros(theta.shape[0])  # theta = J u exactly
        return RetargetResult(
            angles=human.angles,
            theta=theta,
            u=u,
            residual=residual,
            palm_R=human.palm_R,
            palm_T=human.palm_T,
            joint_names=self.joint_names,
            actuator_names=self.actuator_names,
            handedness=human.handedness,
            handedness_mismatch=mismatch,
        )
