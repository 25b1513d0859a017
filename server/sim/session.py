"""A simulation session: one scene, one ``MjData``, stepped once per keypoint frame.

Per frame (the "sim.session" arrow of the pipeline) the palm pose ``(R, T)`` from K2J (mapped into the sim world)
becomes the targets of the six virtual base joints, RTJ's actuator vector ``u`` becomes the hand actuators' targets,
and MuJoCo steps a fixed number of substeps. The returned :class:`SimState` is the hand's joint positions by name, the
measured palm (base) pose and the object pose, plus the raw ``qpos/qvel/ctrl`` so a captured state can be restored
exactly (the lift test starts from it).

One instant per state. ``mj_step`` computes the kinematics (``xpos``), the contacts and their forces
(``efc_force``) from ``qpos``/``qvel`` at the start of each substep and then integrates: afterwards ``MjData``'s
``qpos``/``qvel``/``time`` are one timestep ahead of everything derived from them. :meth:`SimSession.step` keeps
the ``qpos``/``qvel``/``time`` the last substep started from (a copy, no extra MuJoCo call) and its
:class:`SimState` reports those, so the joint values, the palm and object poses, :meth:`SimSession.contacts` and
the force closure computed from them describe one instant (``SimState.time``). ``MjData`` itself keeps its
integrated ``qpos`` (the next substep starts there; the trajectory is plain ``mj_step``'s, bit for bit). The other
option, an ``mj_forward`` after the last substep, costs ~0.03 ms per frame (p99 ~0.1 ms, against ~0.3 ms for the 8
substeps) and moves what the scripted grasps read between frames (contacts, actuator lengths) by a timestep,
which changes tuned grasps.

Public: :class:`SimSession`, :class:`SimState`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from server.errors import UserError
from server.sim.contacts import Contact, hand_object_contacts
from server.sim.scene import Scene, set_object_hold


class SimInputError(UserError):
    """A frame's palm pose or actuator vector has the wrong shape or is not finite."""

    code = "sim_input"


@dataclass(frozen=True)
class SimState:
    """The state after a step (world frame, metres, radians, seconds), all of it at one instant ``time``: the
    ``qpos``/``qvel`` the session's kinematics and contacts were computed from (see the module docstring).

    ``q``: hand joint positions by joint name (the description's joint order); ``base_pose``: the palm frame,
    ``(pos (3,), quat_wxyz (4,))``; ``object_pose``: the object body, ``(pos, quat_wxyz)``; ``time``: sim time.
    ``qpos``, ``qvel``, ``ctrl``: the full MuJoCo vectors; ``u``: the hand actuator targets;
    ``base_target``: the six base joint targets; ``object_held``: whether the annotation weld was on.
    """

    q: dict[str, float]
    base_pose: tuple[np.ndarray, np.ndarray]
    object_pose: tuple[np.ndarray, np.ndarray]
    time: float
    qpos: np.ndarray = field(repr=False)
    qvel: np.ndarray = field(repr=False)
    ctrl: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    base_target: np.ndarray = field(repr=False)
    object_held: bool = True

    @property
    def joint_values(self) -> np.ndarray:
        """Hand joint positions in the description's joint order, ``(n,)`` radians (or metres for slides)."""
        return np.array(list(self.q.values()))

    def to_dict(self) -> dict:
        return {
            "q": {k: float(v) for k, v in self.q.items()},
            "base_pose": {"pos": _floats(self.base_pose[0]), "quat_wxyz": _floats(self.base_pose[1])},
            "object_pose": {"pos": _floats(self.object_pose[0]), "quat_wxyz": _floats(self.object_pose[1])},
            "time": float(self.time),
            "u": _floats(self.u),
        }


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a).ravel()]


class SimSession:
    """Steps one scene. Not thread-safe; one session per annotator stream.

    >>> session = SimSession(scene)
    >>> state = session.step(palm_R, palm_T, u)        # one keypoint frame
    >>> contacts = session.contacts()
    """

    def __init__(self, scene: Scene, data: mujoco.MjData | None = None) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = data if data is not None else scene.new_data()
        # after step(): (qpos, qvel, time) the last substep started from = the instant data's xpos/contacts/forces
        # belong to, and data.qpos/time right after the step (to notice when someone else moved data since)
        self._instant: tuple[np.ndarray, np.ndarray, float] | None = None
        self._stepped: tuple[np.ndarray, float] | None = None
        self._u = self.data.ctrl[scene.hand_actuator_ids].copy()
        self._lo = self.model.actuator_ctrlrange[scene.hand_actuator_ids, 0].copy()
        self._hi = self.model.actuator_ctrlrange[scene.hand_actuator_ids, 1].copy()
        limited = self.model.actuator_ctrllimited[scene.hand_actuator_ids].astype(bool)
        self._lo[~limited] = -np.inf
        self._hi[~limited] = np.inf

    @property
    def n_actuators(self) -> int:
        return len(self.scene.hand_actuator_ids)

    def reset(self) -> SimState:
        """Back to the scene's initial state (palm at its home pose, object at home)."""
        self._instant = None
        self.data = self.scene.new_data()
        self._u = self.data.ctrl[self.scene.hand_actuator_ids].copy()
        return self.state()

    def set_targets(self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray | None) -> None:
        """Set the base joint targets from the palm pose (world) and the hand actuator targets from ``u``."""
        palm_R = np.asarray(palm_R, dtype=float)
        palm_T = np.asarray(palm_T, dtype=float)
        if palm_R.shape != (3, 3) or palm_T.shape != (3,):
            raise SimInputError(
                f"palm pose must be R (3,3) and T (3,), got {palm_R.shape} and {palm_T.shape}"
            )
        if not (np.isfinite(palm_R).all() and np.isfinite(palm_T).all()):
            raise SimInputError("palm pose is not finite")
        d = self.data
        sc = self.scene
        current = d.qpos[sc.base_qpos_adr]
        d.ctrl[sc.base_actuator_ids] = sc.base_targets(palm_R, palm_T, current)
        if u is not None:
            u = np.asarray(u, dtype=float).reshape(-1)
            if u.shape != (self.n_actuators,):
                raise SimInputError(
                    f"u must have one value per actuator of hand {sc.hand.name!r} ({self.n_actuators}), got {u.shape}"
                )
            if not np.isfinite(u).all():
                raise SimInputError("u is not finite")
            self._u = np.clip(u, self._lo, self._hi)
            d.ctrl[sc.hand_actuator_ids] = self._u

    def step(
        self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray | None, substeps: int = 8
    ) -> SimState:
        """Track ``(palm_R, palm_T)`` (world) with the base and ``u`` with the hand actuators for ``substeps`` steps.

        ``u=None`` keeps the previous actuator targets. The returned state (and :meth:`state` until ``data``
        changes again) is the instant the last substep started from: the one ``data``'s kinematics, contacts and
        contact forces belong to; ``data.qpos`` is one timestep further on.
        """
        self.advance(palm_R, palm_T, u, substeps)
        return self.state()

    def advance(self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray | None, substeps: int = 8) -> None:
        """:meth:`step` without building the state (a scripted grasp's phases step ~70 times and read the state
        once)."""
        if substeps < 1:
            raise SimInputError(f"substeps must be >= 1, got {substeps}")
        self.set_targets(palm_R, palm_T, u)
        m, d = self.model, self.data
        if substeps > 1:
            mujoco.mj_step(m, d, nstep=int(substeps) - 1)
        self._instant = (d.qpos.copy(), d.qvel.copy(), float(d.time))
        mujoco.mj_step(m, d)
        self._stepped = (d.qpos.copy(), float(d.time))

    def teleport(self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray | None = None) -> SimState:
        """Put the palm at a pose directly (base joints set, velocities zeroed), targets with it: no transit."""
        self._instant = None
        self.set_targets(palm_R, palm_T, u)
        d = self.data
        sc = self.scene
        d.qpos[sc.base_qpos_adr] = d.ctrl[sc.base_actuator_ids]
        d.qvel[sc.base_dof_adr] = 0.0
        mujoco.mj_forward(self.model, d)
        return self.state()

    def hold_object(self, hold: bool) -> None:
        """Annotation weld on (the object is pulled back to and kept at its home pose) or off (free under gravity)."""
        set_object_hold(self.scene, self.data, hold)

    def contacts(self) -> list[Contact]:
        """The hand-object contacts of the current state."""
        return hand_object_contacts(self.scene, self.data)

    def _current_instant(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(qpos, qvel, time)`` that ``data``'s kinematics and contacts belong to: the start of the last substep
        after :meth:`step`; ``data``'s own after :meth:`teleport` / :meth:`restore` / :meth:`reset` (which run
        ``mj_forward``) or when ``data`` was moved since the step (its mover is expected to run ``mj_forward``)."""
        d = self.data
        if self._instant is not None and self._stepped is not None:
            qpos, t = self._stepped
            if d.time == t and np.array_equal(d.qpos, qpos):
                return self._instant
            self._instant = None
        return d.qpos.copy(), d.qvel.copy(), float(d.time)

    def state(self) -> SimState:
        """The session's state at one instant: joint values, palm and object poses of the kinematics in ``data``
        (the instant :meth:`contacts` reads)."""
        d, sc = self.data, self.scene
        qpos, qvel, time = self._current_instant()
        R, p = sc.palm_pose(d)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.reshape(-1).copy())
        q = {name: float(qpos[a]) for name, a in zip(sc.hand.joint_names, sc.hand_qpos_adr, strict=True)}
        return SimState(
            q=q,
            base_pose=(p.copy(), quat),
            object_pose=sc.object_pose(d),
            time=time,
            qpos=qpos.copy(),
            qvel=qvel.copy(),
            ctrl=d.ctrl.copy(),
            u=self._u.copy(),
            base_target=d.ctrl[sc.base_actuator_ids].copy(),
            object_held=bool(d.eq_active[sc.hold_eq_id]),
        )

    def restore(self, state: SimState) -> None:
        """Return to a state returned by :meth:`state` / :meth:`step` of a session on the same scene."""
        self._instant = None
        d = self.data
        d.qpos[:] = state.qpos
        d.qvel[:] = state.qvel
        d.ctrl[:] = state.ctrl
        d.time = state.time
        self._u = np.asarray(state.u, dtype=float).copy()
        set_object_hold(self.scene, d, state.object_held)
        mujoco.mj_forward(self.model, d)
