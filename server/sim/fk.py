"""Robot forward kinematics for retargeting and calibration (MuJoCo): fingertips in the robot palm frame, joint roles.

The MuJoCo side of ``server.retarget``, which stays pure and is handed these: ``fit_calibration(...,
tip_fk=RobotFK(desc).tip_fk)``, ``auto_calibrate(desc, RobotFK(desc), ...)``, and the retargeter's joint roles and
fingertip refinement (this module satisfies ``server.retarget.retargeter.HandKinematics`` and registers itself
with ``use_hand_kinematics`` when imported; ``server.sim`` imports it).

Frames: the robot palm frame of the description (``desc.palm``: an offset ``pos``, ``quat_wxyz`` in the palm body's
frame; origin at the palm centre, ``x`` distal, ``z`` dorsal, ``y = z x x``), metres. For a left hand the positions
are mirrored into the right-hand convention (``y -> -y``, so ``+y`` is always the thumb side), the convention K2J
gives the human angles and fingertips in: one calibration target means the same thing for both sides.
"""

from __future__ import annotations

import sys
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from server.human.k2j import ABDUCTION_SIGN
from server.human.model import SEGMENT_LENGTHS
from server.retarget.mapping import FINGERS, JointRole, default_mapping
from server.retarget.retargeter import use_hand_kinematics
from server.robots import compile_hand
from server.robots.description import quat_to_matrix


class RobotFK:
    """Fingertip positions of a robot hand as a function of its joint angles (``mj_kinematics`` on the hand alone).

    ``desc`` is a ``HandDescription``; ``model`` an optional compiled ``mujoco.MjModel`` of it (default
    ``server.robots.compile_hand(desc)``). Joints a call does not set stay at the rest pose ``clip(0, lo, hi)``.
    """

    def __init__(self, desc: Any, model: mujoco.MjModel | None = None) -> None:
        if model is None:
            model = compile_hand(desc)
        self.desc = desc
        self.model = model
        self.data = mujoco.MjData(model)
        self.joint_names = list(desc.joint_names)
        self.qpos_adr = {n: int(model.jnt_qposadr[model.joint(n).id]) for n in self.joint_names}
        limits = np.asarray(desc.limits, dtype=float)
        self.rest = np.clip(0.0, limits[:, 0], limits[:, 1])
        self.palm_body = model.body(desc.palm.body).id
        self.palm_pos = np.asarray(desc.palm.pos, dtype=float)
        self.palm_rot = quat_to_matrix(np.asarray(desc.palm.quat_wxyz, dtype=float))
        self.flip_y = str(getattr(desc, "handedness", "right")) == "left"
        self.tips: dict[str, tuple[str, int]] = {}
        self._posed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (theta, tips, R) the data holds
        for finger, spec in desc.fingers.items():
            kind = getattr(spec, "tip_kind", "body")
            obj = model.site(spec.tip) if kind == "site" else model.body(spec.tip)
            self.tips[finger] = (kind, obj.id)

    def _set_rest(self) -> None:
        self._posed = None
        qpos = self.data.qpos
        qpos[:] = self.model.qpos0
        for name, value in zip(self.joint_names, self.rest):
            qpos[self.qpos_adr[name]] = value

    def _tip_in_palm(self, finger: str) -> np.ndarray:
        kind, i = self.tips[finger]
        d = self.data
        p = d.site_xpos[i] if kind == "site" else d.xpos[i]
        Rb = d.xmat[self.palm_body].reshape(3, 3)
        origin = d.xpos[self.palm_body] + Rb @ self.palm_pos
        R = Rb @ self.palm_rot
        local: NDArray[np.float64] = R.T @ (p - origin)
        if self.flip_y:
            local[1] = -local[1]
        return local

    def tip_fk(self, finger: str, joint_names: list[str], theta: np.ndarray) -> np.ndarray:
        """Fingertip ``(S, 3)`` metres (robot palm frame) of ``finger`` with ``joint_names`` at ``theta`` ``(S, r)``.

        This is the ``tip_fk`` callable that :func:`server.retarget.calibration.fit_calibration` takes.
        """
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        adr = [self.qpos_adr[n] for n in joint_names]
        out = np.empty((theta.shape[0], 3))
        self._set_rest()
        for s, row in enumerate(theta):
            self.data.qpos[adr] = row
            mujoco.mj_kinematics(self.model, self.data)
            out[s] = self._tip_in_palm(finger)
        return out

    def tip_fk_jac(self, finger: str, joint_names: list[str], theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip ``(S, 3)`` metres and its Jacobian ``(S, 3, r)`` (metres per radian) w.r.t. ``joint_names``,
        robot palm frame; the ``tip_jac`` callable of :func:`server.retarget.calibration.fit_calibration`."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        m, d = self.model, self.data
        adr = [self.qpos_adr[n] for n in joint_names]
        dof = [int(m.jnt_dofadr[m.joint(n).id]) for n in joint_names]
        kind, i = self.tips[finger]
        jacp = np.zeros((3, m.nv))
        pos = np.empty((theta.shape[0], 3))
        jac = np.empty((theta.shape[0], 3, len(joint_names)))
        self._set_rest()
        for s, row in enumerate(theta):
            d.qpos[adr] = row
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            if kind == "site":
                mujoco.mj_jacSite(m, d, jacp, None, i)
            else:
                mujoco.mj_jacBody(m, d, jacp, None, i)
            R = d.xmat[self.palm_body].reshape(3, 3) @ self.palm_rot
            pos[s] = self._tip_in_palm(finger)
            local = R.T @ jacp[:, dof]
            if self.flip_y:
                local[1] = -local[1]
            jac[s] = local
        return pos, jac

    @property
    def hand_size(self) -> float:
        """The robot hand size, metres: palm base -> middle base, i.e. the palm body's origin to the anchor of the
        middle finger's first joint at the rest pose (the index finger's when there is no middle finger): the
        robot's counterpart of the human wrist -> middle MCP (``server.retarget.fidelity``). A model whose palm body
        sits at the knuckles (the Allegro's: palm base -> middle base under 30% of the finger) gets the size a human
        hand with that middle finger would have (finger base -> tip at rest / the human's 0.96 hand sizes)."""
        finger = "middle" if "middle" in self.desc.fingers else "index"
        spec = self.desc.fingers.get(finger)
        joints = [j for j in (spec.joints if spec else []) if j in self.qpos_adr]
        self._set_rest()
        mujoco.mj_kinematics(self.model, self.data)
        if not joints or finger not in self.tips:
            return 0.1
        anchor = self.data.xanchor[self.model.joint(joints[0]).id]
        base = float(np.linalg.norm(anchor - self.data.xpos[self.palm_body]))
        kind, i = self.tips[finger]
        tip = self.data.site_xpos[i] if kind == "site" else self.data.xpos[i]
        length = float(np.linalg.norm(tip - anchor))
        if base < 0.3 * length:
            return length / float(np.sum(SEGMENT_LENGTHS[FINGERS.index(finger)]))
        return base

    def _fast_setup(self) -> None:
        """What :meth:`tips_pos` / :meth:`tips_jac` reuse on every call (built on first use)."""
        m = self.model
        self._adr_all = np.array([self.qpos_adr[n] for n in self.joint_names])
        dof = np.array([int(m.jnt_dofadr[m.joint(n).id]) for n in self.joint_names])
        self._jacs = np.zeros((len(self.tips), 3, m.nv))
        self._tip_list = list(self.tips.values())
        self._sites = all(kind == "site" for kind, _ in self._tip_list)
        self._site_ids = np.array([i for _, i in self._tip_list])
        contiguous = dof.size and np.array_equal(dof, np.arange(dof[0], dof[0] + dof.size))
        self._dof_sel: slice | np.ndarray = slice(int(dof[0]), int(dof[0]) + dof.size) if contiguous else dof

    def _pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``mj_kinematics`` at ``theta``: ``(pos (k, 3) palm frame, R palm rotation)``."""
        m, d = self.model, self.data
        d.qpos[:] = m.qpos0
        d.qpos[self._adr_all] = theta
        mujoco.mj_kinematics(m, d)
        Rb = d.xmat[self.palm_body].reshape(3, 3)
        R = Rb @ self.palm_rot
        origin = d.xpos[self.palm_body] + Rb @ self.palm_pos
        world = d.site_xpos[self._site_ids] if self._sites else np.array(
            [d.site_xpos[i] if kind == "site" else d.xpos[i] for kind, i in self._tip_list])
        pos = (world - origin) @ R
        if self.flip_y:
            pos[:, 1] *= -1.0
        return pos, R

    def tips_pos(self, theta: np.ndarray) -> np.ndarray:
        """Every fingertip ``(k, 3)`` metres (robot palm frame, ``self.tips`` order) at the full joint vector
        ``theta`` ``(n,)``: :meth:`tips_jac` without the Jacobians (one ``mj_kinematics``). A :meth:`tips_jac`
        call with this very ``theta`` object next reuses the kinematics."""
        if not hasattr(self, "_adr_all"):
            self._fast_setup()
        pos, R = self._pose(theta)
        self._posed = (theta, pos, R)
        return pos

    def tips_jac(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every fingertip ``(k, 3)`` metres (robot palm frame, ``self.tips`` order) and their Jacobians
        ``(k, 3, n)`` w.r.t. the full joint vector ``theta`` ``(n,)`` (``desc.joint_names`` order); one
        ``mj_kinematics`` for all fingers (the fingertip solver of ``server.retarget.auto``), none when the last
        call was :meth:`tips_pos` of this same ``theta`` object (the per-frame refinement's accepted step)."""
        m, d = self.model, self.data
        if not hasattr(self, "_adr_all"):
            self._fast_setup()
        posed = self._posed
        if posed is not None and posed[0] is theta:
            pos, R = posed[1], posed[2]
        else:
            pos, R = self._pose(theta)
        self._posed = None
        mujoco.mj_comPos(m, d)
        jacs = self._jacs
        for k, (kind, i) in enumerate(self._tip_list):
            if kind == "site":
                mujoco.mj_jacSite(m, d, jacs[k], None, i)
            else:
                mujoco.mj_jacBody(m, d, jacs[k], None, i)
        jac = np.matmul(R.T, jacs[:, :, self._dof_sel])
        if self.flip_y:
            jac[:, 1] *= -1.0
        return pos, jac

    def fingertips(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """All fingertips ``finger -> (T, 3)`` metres (robot palm frame) for full joint vectors ``theta`` ``(T, n)``."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        adr = [self.qpos_adr[n] for n in self.joint_names]
        out = {f: np.empty((theta.shape[0], 3)) for f in self.tips}
        self._set_rest()
        for t, row in enumerate(theta):
            self.data.qpos[adr] = row
            mujoco.mj_kinematics(self.model, self.data)
            for f in self.tips:
                out[f][t] = self._tip_in_palm(f)
        return out


def joint_roles(desc: Any, model: mujoco.MjModel | None = None, step: float = 0.05) -> dict[str, JointRole]:
    """Measure each finger joint's role on the model, for :func:`server.retarget.mapping.default_mapping`.

    Signs follow K2J's conventions (``server.human.k2j``): flexion is positive towards the palm; abduction is
    positive away from the middle finger, i.e. radial (palm ``+y``) for index and middle and ulnar (``-y``) for ring
    and little (``ABDUCTION_SIGN``). Everything is measured at the rest pose in the palm frame (right-hand convention).

    Fingers: from the hinge axis ``a``. A flexion axis lies along the palm's ``y`` (a finger pointing distally,
    ``+x``, flexes towards ``-z`` under a positive rotation about ``+y``); an abduction axis along the palm normal
    ``z`` (``z x x = +y``, radial). An axis along the finger itself (Allegro's base joint, a twist that spreads the
    finger once it is flexed) is an abduction joint whose sign is the fingertip's sideways motion with the finger's
    other joints half flexed. The axis test does not depend on where the fingertip site sits.
    Thumb: the first joint of four or more is its CMC abduction (rotation), positive when the fingertip moves
    radially (``+y``); the others flex, positive when the tip sweeps palmar and across the palm (``-z`` and ``-y``).
    """
    fk = RobotFK(desc, model)
    m, d = fk.model, fk.data
    roles: dict[str, JointRole] = {}

    def velocity(finger: str, joint: str, base: dict[str, float]) -> np.ndarray:
        names = [joint, *base]
        i = fk.joint_names.index(joint)
        q0 = base.get(joint, fk.rest[i])
        h = step if q0 + step <= desc.limits[i][1] else -step
        rows = np.array([[q0, *base.values()], [q0 + h, *base.values()]])
        p = fk.tip_fk(finger, names, rows)
        v: NDArray[np.float64] = (p[1] - p[0]) / h
        return v

    fk._set_rest()
    mujoco.mj_kinematics(m, d)
    R = d.xmat[fk.palm_body].reshape(3, 3) @ fk.palm_rot
    for ray, finger in enumerate(FINGERS):
        spec = desc.fingers.get(finger)
        if spec is None:
            continue
        joints = [j for j in spec.joints if j in fk.qpos_adr]
        for k, joint in enumerate(joints):
            if finger == "thumb":
                v = velocity(finger, joint, {})
                if k == 0 and len(joints) >= 4:
                    roles[joint] = JointRole("abduction", 1.0 if v[1] >= 0 else -1.0)
                else:
                    roles[joint] = JointRole("flexion", 1.0 if (v[1] + v[2]) <= 0 else -1.0)
                continue
            a = R.T @ d.xaxis[m.joint(joint).id]
            if fk.flip_y:  # an axis is a pseudo-vector: under the y-reflection it maps to (-x, y, -z)
                a = np.array([-a[0], a[1], -a[2]])
            ax, ay, az = np.abs(a)
            if ay >= max(ax, az):
                roles[joint] = JointRole("flexion", 1.0 if a[1] >= 0 else -1.0)
                continue
            if az >= ax:
                radial = 1.0 if a[2] >= 0 else -1.0
            else:
                half = {}
                for other in joints:
                    if other != joint:
                        lo, hi = desc.limits[fk.joint_names.index(other)]
                        half[other] = float(np.clip(0.5 * (lo + hi) if hi - lo < 3.0 else 0.5, lo, hi))
                radial = 1.0 if velocity(finger, joint, half)[1] >= 0 else -1.0
            roles[joint] = JointRole("abduction", radial * ABDUCTION_SIGN[ray])
    return roles


def default_mapping_from_model(desc: Any, model: mujoco.MjModel | None = None) -> dict[str, Any]:
    """:func:`server.retarget.mapping.default_mapping` with the joint roles measured on the model: the blocks an
    importer can write into a new hand's ``[mapping.*]`` tables (``FingerBlock.to_dict()`` per finger)."""
    return default_mapping(desc, joint_roles(desc, model))


use_hand_kinematics(sys.modules[__name__])  # this module is the HandKinematics
