"""The lift test: does a captured grasp hold the object when it is carried?

From a captured state (usually in annotation mode, object held by the weld): the weld is released, gravity acts on
the object, the hand actuators keep their targets, the base (the palm) rises ``height`` (10 cm) along world +z over
``lift_duration`` (1 s, smooth-step profile), then holds still for ``hold_duration`` (1 s). The grasp passes when the
object's pose *relative to the palm* changed by less than ``max_translation_m`` (5 cm) and ``max_rotation_deg``
(15 deg): DexGraspBench's criteria. Judging relative to the palm catches an object that rose but tumbled in hand.

The parameters are returned with the result (``LiftResult.params``) so a stored grasp says how it was judged.

Early stop (``LiftParams.stop_when_fallen``, on by default): the test ends as soon as the object has provably left
the hand for good, with the verdict the full-length test would give (fail). The proof (:meth:`_LiftRun._fallen_at`):
every point of every hand geom lies within ``reach`` of the palm centre in any posture (:func:`hand_reach`, a bound from
the kinematic chain: link offsets, joint anchors, slide travel, geom bounding spheres), every point of the object
within ``radius`` of its centre of mass. When the object's centre of mass is more than ``reach + radius`` (+1 cm)
*below* the palm centre, no contact is possible; when that vertical gap is also growing (the object falls faster
than the palm moves) it keeps growing: the object then only feels gravity (or a table under it), while the palm's
target rises monotonically or holds and its critically damped servo never pulls it down faster than gravity. And
when the gap exceeds the object's start distance from the palm plus ``max_translation_m``, the final translation
relative to the palm is at least that: the test fails whatever happens next. The result says so in ``reason`` and
``stopped_early``; ``translation_m`` is the value at the stop (already past the limit). There is no early stop for
a held object: slow slip can fail a grasp late in the hold, so a passing test always runs to the end.

The steps run in ``mujoco.rollout`` chunks of :data:`_CHUNK` steps (the controls of every step precomputed, the
warm start handed from chunk to chunk): the same trajectory, bit for bit, as calling ``mj_step`` once a step, without
the Python between steps, which held the GIL: :func:`lift_tests` runs many lift tests on a thread pool, one
``MjData`` per worker, and two workers now scale to ~1.9x instead of ~1.7x. The checks read the kinematics of the
recorded states, the ones step-by-step stepping would have left in ``data``.

Public: :class:`LiftParams`, :class:`LiftResult`, :func:`lift_test`, :func:`lift_tests`, :func:`hand_reach`.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout

from server.core.lift_params import LiftParams, LiftParamsError
from server.sim.contacts import hand_object_contacts
from server.sim.scene import Scene, set_object_hold
from server.sim.session import SimState


@dataclass(frozen=True)
class LiftResult:
    """Outcome of :func:`lift_test`.

    ``translation_m`` / ``rotation_deg``: change of the object's pose relative to the palm between the start and
    the end of the test; ``max_translation_m``: the largest translation seen during the test; ``lifted_m``: how far
    the object's centre of mass rose in the world; ``n_contacts_end``: hand-object contacts at the end;
    ``reason``: why it failed ("" when passed). ``trajectory``: when asked for (``record_every``), the scene's
    ``qpos`` ``(k, nq)`` at the start and after every ``record_every`` steps (``trajectory_dt_s`` apart), for
    watching the test; not part of :meth:`to_dict`.
    """

    passed: bool
    translation_m: float
    rotation_deg: float
    params: LiftParams
    max_translation_m: float = 0.0
    lifted_m: float = 0.0
    n_contacts_end: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    reason: str = ""
    final_object_pose: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    stopped_early: bool = False
    trajectory: np.ndarray | None = field(default=None, repr=False)
    trajectory_dt_s: float = 0.0

    def to_dict(self) -> dict:
        return {
            "passed": bool(self.passed),
            "translation_m": float(self.translation_m),
            "rotation_deg": float(self.rotation_deg),
            "max_translation_m": float(self.max_translation_m),
            "lifted_m": float(self.lifted_m),
            "n_contacts_end": int(self.n_contacts_end),
            "sim_time_s": float(self.sim_time_s),
            "wall_time_s": float(self.wall_time_s),
            "reason": self.reason,
            "stopped_early": bool(self.stopped_early),
            "params": self.params.to_dict(),
        }


def _model_for(scene: Scene, timestep: float | None) -> mujoco.MjModel:
    """The lift test's copy of the scene's model (kept on the scene, made once per timestep): at ``timestep``
    (None = the scene's) and with the annotation hold weld *off by default* (``eq_active0``), because
    ``mujoco.rollout`` resets its data before it sets the state, and ``mjSTATE_FULLPHYSICS`` does not carry
    ``eq_active``: with the scene's default the object would be welded again."""
    dt = float(scene.model.opt.timestep if timestep is None else timestep)
    cache = scene.__dict__.setdefault("_lift_models", {})
    m = cache.get(dt)
    if m is None:
        m = copy.deepcopy(scene.model)
        m.opt.timestep = dt
        m.eq_active0[scene.hold_eq_id] = 0
        cache[dt] = m
    return m


def _relative_pose(scene: Scene, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """The object body's pose in the palm frame: ``(R (3,3), p (3,))``."""
    Rp, pp = scene.palm_pose(data)
    Ro = data.xmat[scene.object_body_id].reshape(3, 3)
    po = data.xpos[scene.object_body_id]
    return Rp.T @ Ro, Rp.T @ (po - pp)


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def hand_reach(scene: Scene) -> float:
    """An upper bound (metres) on the distance from the palm centre to any point of any hand geom, in any posture.

    Along the kinematic chain down from the palm body: a body's origin is at most ``|body_pos| + 2 |anchor|`` (per
    hinge or ball joint, ``anchor`` its position in the body) ``+ travel`` (per slide) from its parent's; a geom's
    points at most ``|geom_pos| + rbound`` from its body's origin; the palm centre is ``|palm offset|`` from the palm
    body's. Hand geoms outside the palm's subtree (a wrist) are bounded through the base body (where the six virtual
    joints end), the palm centre too, and the two bounds add. ``inf`` when a hand body has a free joint or an
    unlimited slide. Kept on the scene."""
    cached = scene.__dict__.get("_hand_reach")
    if cached is not None:
        return cached
    m = scene.model

    def chain_bounds(root: int) -> dict[int, float]:
        """Bound on the distance from ``root``'s origin to each descendant body's origin (``inf`` elsewhere)."""
        bound: dict[int, float] = {root: 0.0}
        for b in range(m.nbody):  # parents come before children in MuJoCo's body order
            if b in bound:
                continue
            parent = int(m.body_parentid[b])
            if b == 0 or parent not in bound:
                continue
            total = bound[parent] + float(np.linalg.norm(m.body_pos[b]))
            for j in range(int(m.body_jntadr[b]), int(m.body_jntadr[b] + m.body_jntnum[b])):
                kind = int(m.jnt_type[j])
                if kind == mujoco.mjtJoint.mjJNT_FREE:
                    total = math.inf
                elif kind == mujoco.mjtJoint.mjJNT_SLIDE:
                    lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-math.inf, math.inf)
                    total += max(abs(float(lo)), abs(float(hi)))
                total += 2.0 * float(np.linalg.norm(m.jnt_pos[j]))
            bound[b] = total
        return bound

    from_base = chain_bounds(int(m.jnt_bodyid[_base_joint(scene)]))
    from_palm = chain_bounds(scene.palm_body_id)
    palm_offset = float(np.linalg.norm(scene.palm_pos))
    # the palm centre from the base origin (for hand geoms outside the palm's subtree, e.g. a wrist)
    palm_from_base = from_base.get(scene.palm_body_id, math.inf) + palm_offset
    geoms = []
    for g in np.flatnonzero(scene.hand_geom_mask):
        b = int(m.geom_bodyid[g])
        extent = float(np.linalg.norm(m.geom_pos[g])) + float(m.geom_rbound[g])
        if b in from_palm:
            geoms.append(palm_offset + from_palm[b] + extent)
        else:
            geoms.append(palm_from_base + from_base.get(b, math.inf) + extent)
    reach = max(geoms, default=0.0)
    scene.__dict__["_hand_reach"] = reach
    return reach


def _base_joint(scene: Scene) -> int:
    """The last of the six virtual base joints (its body carries the hand)."""
    m = scene.model
    adr = int(scene.base_qpos_adr[-1])
    return int(np.flatnonzero(m.jnt_qposadr == adr)[0])


class _LiftRun:
    """One worker's lift tests: a model (the scene's, or a timestep copy) and one ``MjData`` reused for each test
    (``mj_resetData`` before each, so a test starts exactly as on a fresh ``MjData``)."""

    def __init__(self, scene: Scene, params: LiftParams) -> None:
        params.validate()
        self.scene = scene
        self.params = params
        self.model = _model_for(scene, params.timestep)
        self.data = mujoco.MjData(self.model)
        self.scratch = mujoco.MjData(self.model)  # kinematics of recorded states for the checks
        self.reach = hand_reach(scene) if params.stop_when_fallen else math.inf
        self.obj_radius = float(scene.obj.radius)
        body = scene.object_body_id
        self.com_offset = float(np.linalg.norm(self.model.body_ipos[body]))
        # one rollout object and its output buffers per worker: the module's ``rollout.rollout`` checks and
        # allocates on every call (~60 us, 10 calls a test); the shapes here are fixed, so the checks are skipped
        self._rollout = rollout.Rollout(nthread=0)
        nstate = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._states = np.empty((1, _CHUNK, nstate))
        self._sensordata = np.empty((1, _CHUNK, self.model.nsensordata))

    def _roll(self, data: mujoco.MjData, start: np.ndarray, ctrl: np.ndarray, warm: np.ndarray) -> np.ndarray:
        """``len(ctrl)`` (<= :data:`_CHUNK`) steps of ``mujoco.rollout`` from the full-physics state ``start`` with
        the warm start ``warm``: the states after each step ``(n, nstate)``, a view of this worker's buffer."""
        n = ctrl.shape[0]
        states, sensordata = self._states, self._sensordata
        if n < _CHUNK:  # a shorter last chunk: the C side takes whole contiguous arrays
            states, sensordata = np.empty((1, n, states.shape[2])), np.empty((1, n, sensordata.shape[2]))
        self._rollout.rollout(
            [self.model],
            [data],
            np.ascontiguousarray(start[None], dtype=np.float64),
            np.ascontiguousarray(ctrl[None], dtype=np.float64),
            initial_warmstart=np.ascontiguousarray(warm[None], dtype=np.float64),
            state=states,
            sensordata=sensordata,
            nstep=n,
            skip_checks=True,
        )
        return states[0]

    def check(self, state: SimState) -> None:
        model = self.model
        if np.shape(state.qpos) != (model.nq,) or np.shape(state.ctrl) != (model.nu,):
            raise LiftParamsError(
                f"the state is not of this scene ({self.scene.hand.name} on {self.scene.obj.name}): qpos "
                f"{np.shape(state.qpos)}, the scene has nq={model.nq}, nu={model.nu}",
                code="state_mismatch",
            )

    def _check_poses(self, states: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For each full-physics state its kinematics' palm centre ``(k, 3)``, palm frame ``(k, 3, 3)``, the
        object's ``xpos`` / ``xipos`` ``(k, 2, 3)`` (world, metres) and orientation ``(k, 3, 3)``: one
        ``mj_kinematics`` each, the rest at once."""
        model, scratch, scene = self.model, self.scratch, self.scene
        k = len(states)
        palm_xmat, palm_xpos, obj = np.empty((k, 3, 3)), np.empty((k, 3)), np.empty((k, 2, 3))
        obj_R = np.empty((k, 3, 3))
        pb, ob = scene.palm_body_id, scene.object_body_id
        for i, st in enumerate(states):
            mujoco.mj_setState(model, scratch, st, _STATE_SPEC)
            mujoco.mj_kinematics(model, scratch)
            palm_xmat[i] = scratch.xmat[pb].reshape(3, 3)
            palm_xpos[i] = scratch.xpos[pb]
            obj[i, 0] = scratch.xpos[ob]
            obj[i, 1] = scratch.xipos[ob]
            obj_R[i] = scratch.xmat[ob].reshape(3, 3)
        palm_R, palm_pos = scene.palm_frame(palm_xmat, palm_xpos)
        return palm_pos, palm_R, obj, obj_R

    def _fallen_at(self, gaps: np.ndarray, last_gap: float, p0_norm: float) -> int | None:
        """The first check (index into ``gaps``) at which the object has provably fallen, or None: see the module
        docstring. ``gaps``: palm centre z minus the object's centre of mass z (world, metres) at the checks,
        ``last_gap`` the one before them (inf: none yet)."""
        clear = self.reach + self.obj_radius + FALLEN_MARGIN_M
        away = p0_norm + self.params.max_translation_m + self.com_offset + FALLEN_MARGIN_M
        before = np.concatenate([[last_gap], gaps[:-1]])
        hit = np.flatnonzero((gaps > clear) & (gaps > away) & (gaps > before))
        return int(hit[0]) if hit.size else None

    def run(self, state: SimState, record_every: int = 0) -> LiftResult:
        params, scene, model, data = self.params, self.scene, self.model, self.data
        t0 = time.perf_counter()
        self.check(state)
        mujoco.mj_resetData(model, data)
        data.qpos[:] = state.qpos
        data.qvel[:] = state.qvel
        data.ctrl[:] = state.ctrl
        set_object_hold(scene, data, False)
        mujoco.mj_forward(model, data)
        R0, p0 = _relative_pose(scene, data)
        p0_norm = float(np.linalg.norm(p0))
        com0 = data.xipos[scene.object_body_id].copy()
        n_settle = round(params.settle_s / model.opt.timestep)
        if n_settle > 0:
            data.xfrc_applied[scene.object_body_id, :3] = (
                -model.opt.gravity * model.body_mass[scene.object_body_id]
            )
            mujoco.mj_step(model, data, nstep=n_settle)
            data.xfrc_applied[scene.object_body_id] = 0.0
        assert scene._kin is not None
        start = state.base_target.copy()
        delta = np.zeros(6)
        delta[:3] = np.linalg.solve(scene._kin.slide_axes, np.array([0.0, 0.0, params.height_m]))
        dt = model.opt.timestep
        n_lift = max(1, round(params.lift_duration_s / dt))
        n_hold = max(0, round(params.hold_duration_s / dt))
        # the fallen check needs a rising (or level) palm target: a lift with height <= 0 runs to the end
        watch = params.stop_when_fallen and params.height_m >= 0.0 and math.isfinite(self.reach)
        ctrl_all, checks = _schedule(data.ctrl, scene.base_actuator_ids, start, delta, n_lift, n_hold,
                                     params.control_every)  # fmt: skip
        total = n_lift + n_hold
        scratch = self.scratch
        spec = _STATE_SPEC
        last = np.empty(mujoco.mj_stateSize(model, spec))  # the state after the last step run
        mujoco.mj_getState(model, data, last, spec)
        before_last = last.copy()  # the state that step started from (its kinematics: what the checks read)
        warm = data.qacc_warmstart.copy()
        frames = [data.qpos.copy()] if record_every > 0 else None  # the trajectory, when asked for
        qpos_at = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)  # qpos follows the time in the state
        max_tr = 0.0
        gap = math.inf  # no "falling away" before two checks have measured the gap
        beyond: dict[str, int] = {}  # the first check (step) at which the translation / rotation passed its limit
        fallen = False
        done = 0
        check_i = 0
        while done < total and not fallen:
            n = min(_CHUNK, total - done)
            # the steps run in C with the GIL released (two workers use two cores); ``data`` keeps the last step's
            # warm start, handed to the next chunk, so the trajectory is the one step-by-step mj_step gives
            traj = self._roll(data, last, ctrl_all[done : done + n], warm)
            chunk_start = done
            warm = data.qacc_warmstart.copy()
            # the checks in this chunk, on the kinematics of the state each check's step started from
            first_check = check_i
            while check_i < len(checks) and checks[check_i] <= done + n:
                check_i += 1
            ats = checks[first_check:check_i]
            if ats:
                priors = [traj[at - done - 2] if at - done >= 2 else last for at in ats]
                palm_pos, palm_R, obj, obj_R = self._check_poses(priors)
                rel = np.einsum("kji,kj->ki", palm_R, obj[:, 0] - palm_pos)  # object position in the palm frame
                shift = np.linalg.norm(rel - p0, axis=1)
                # the object's turn relative to the palm: the angle of R0^T (palm_R^T obj_R)
                cos = (np.einsum("ij,kli,klj->k", R0, palm_R, obj_R) - 1.0) / 2.0
                turn = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
                stop = None
                if watch:
                    gaps = palm_pos[:, 2] - obj[:, 1, 2]
                    stop = self._fallen_at(gaps, gap, p0_norm)
                    gap = float(gaps[-1] if stop is None else gaps[stop])
                seen = slice(None if stop is None else stop + 1)
                max_tr = max(max_tr, float(shift[seen].max()))
                for measure, limit, key in ((shift, params.max_translation_m, "tr"),
                                            (turn, params.max_rotation_deg, "rot")):  # fmt: skip
                    over = np.flatnonzero(measure[seen] >= limit)
                    if key not in beyond and over.size:
                        beyond[key] = int(ats[over[0]])
                if stop is not None:
                    fallen = True
                    at = ats[stop]
                    before_last = priors[stop].copy()
                    last = traj[at - done - 1].copy()
                    done = at
            if frames is not None:  # the states after steps k * record_every of this chunk (up to a stop)
                ran = (done if fallen else done + n) - chunk_start
                picks = np.arange(record_every - 1 - chunk_start % record_every, ran, record_every)
                frames.extend(traj[picks, qpos_at : qpos_at + model.nq].copy())
            if not fallen:
                before_last = (traj[n - 2] if n >= 2 else last).copy()
                last = traj[n - 1].copy()
                done += n
        # the end state as step-by-step stepping leaves ``data``: positions after the last step, kinematics and
        # contacts of the state it started from
        mujoco.mj_setState(model, scratch, last, spec)  # positions after the last step
        finite = bool(np.all(np.isfinite(scratch.qpos)))
        mujoco.mj_setState(model, data, before_last, spec)
        mujoco.mj_forward(model, data)
        R1, p1 = _relative_pose(scene, data)
        translation = float(np.linalg.norm(p1 - p0)) if finite else float("inf")
        rotation = _rotation_angle_deg(R0, R1) if finite else float("inf")
        reasons = []
        if not finite:
            reasons.append("simulation diverged")
        if fallen:
            reasons.append(
                f"object fell out of the hand ({gap * 100:.1f} cm below the palm after "
                f"{(n_settle + done) * dt:.2f} s: it cannot come back)"
            )
        def since(key: str) -> str:
            """When the measure first passed its limit, and in which phase (the checks' resolution)."""
            if key not in beyond:
                return ""
            at = beyond[key]
            return f", beyond it from {(n_settle + at) * dt:.2f} s ({'rising' if at <= n_lift else 'held still'})"

        if translation >= params.max_translation_m:
            reasons.append(
                f"object moved {translation * 100:.1f} cm relative to the palm "
                f"(limit {params.max_translation_m * 100:.1f} cm){since('tr')}"
            )
        if rotation >= params.max_rotation_deg:
            reasons.append(
                f"object turned {rotation:.1f} deg relative to the palm (limit {params.max_rotation_deg:.1f} deg)"
                f"{since('rot')}"
            )
        contacts = hand_object_contacts(scene, data) if finite else []
        return LiftResult(
            passed=not reasons,
            translation_m=translation,
            rotation_deg=rotation,
            params=params,
            max_translation_m=max_tr,
            lifted_m=float(data.xipos[scene.object_body_id][2] - com0[2]),
            n_contacts_end=len(contacts),
            sim_time_s=(n_settle + done) * dt,
            wall_time_s=time.perf_counter() - t0,
            reason="; ".join(reasons),
            final_object_pose=scene.object_pose(data),
            stopped_early=fallen,
            trajectory=None if frames is None else np.array(frames),
            trajectory_dt_s=record_every * dt,
        )


_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_CHUNK = 200
"""Steps per ``mujoco.rollout`` call: checks inside a chunk are read from its recorded states afterwards, so a fallen
object is still caught at its 10-step check; at most this many steps past the stop are wasted. 200 (five calls for
the default 1000 steps) rather than 100: a held grasp's test is ~4 % faster on Inspire, 1-2 % on HNU and Shadow
(each call's checks cost Python time under the GIL), the mixed batch's early stops no slower (bench/lift.py)."""


def _schedule(
    ctrl0: np.ndarray,
    base_act: np.ndarray,
    start: np.ndarray,
    delta: np.ndarray,
    n_lift: int,
    n_hold: int,
    k: int,
) -> tuple[np.ndarray, list[int]]:
    """The lift's controls step by step ``(n_lift + n_hold, nu)`` and the steps after which it checks the object.

    The base target follows the smooth step ``start + delta (3 s^2 - 2 s^3)`` updated every ``k`` steps (``s`` at
    the end of each update's block), then holds ``start + delta``; the hand keeps ``ctrl0``. Checks: every 10 steps
    of the lift (every block that crosses a multiple of 10), every 50 of the hold."""
    ctrl = np.tile(ctrl0, (n_lift + n_hold, 1))
    ends = np.minimum(np.arange(k, n_lift + k, k), n_lift)
    s_all = ends / n_lift
    targets = start + delta * (3 * s_all * s_all - 2 * s_all * s_all * s_all)[:, None]
    ctrl[:n_lift, base_act] = np.repeat(targets, k, axis=0)[:n_lift]
    ctrl[n_lift:, base_act] = start + delta
    sizes = np.diff(ends, prepend=0)  # steps in each update block; ``ends``: the step count after it
    lift_checks = ends[ends % 10 < sizes]
    hold_checks = n_lift + np.minimum(np.arange(50, n_hold + 50, 50), n_hold)
    return ctrl, np.concatenate([lift_checks, hold_checks]).astype(int).tolist()


#: Extra clearance (m) in the fallen test: covers a servo's millimetre of sag and the check interval.
FALLEN_MARGIN_M = 0.01


def lift_test(
    scene: Scene, state: SimState, params: LiftParams | None = None, record_every: int = 0
) -> LiftResult:
    """Run the lift test from ``state`` (a state of a session on ``scene``); the session is not touched.
    ``record_every`` > 0 keeps the trajectory (``LiftResult.trajectory``: ``qpos`` every so many steps), to watch
    the test; the result is the same either way."""
    if isinstance(record_every, bool) or not isinstance(record_every, int) or record_every < 0:
        raise LiftParamsError(f"record_every must be an integer >= 0, got {record_every!r}")
    return _LiftRun(scene, params or LiftParams()).run(state, record_every)


def lift_tests(
    scene: Scene,
    states: Sequence[SimState],
    params: LiftParams | None = None,
    workers: int = 2,
) -> list[LiftResult]:
    """Lift tests of many captured states of ``scene`` (results in ``states`` order), on ``workers`` threads, each
    with its own ``MjData`` (``mj_step`` releases the GIL: two workers use two cores). Each result equals
    :func:`lift_test`'s for the same state. ``workers=1`` runs them in this thread."""
    params = params or LiftParams()
    params.validate()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise LiftParamsError(f"workers must be an integer >= 1, got {workers!r}")
    states = list(states)
    first = _LiftRun(scene, params)
    for st in states:
        first.check(st)  # a bad state is refused before any work starts
    if workers == 1 or len(states) <= 1:
        return [first.run(st) for st in states]
    local = threading.local()
    spare = [first]
    lock = threading.Lock()

    def run_one(st: SimState) -> LiftResult:
        runner = getattr(local, "runner", None)
        if runner is None:
            with lock:
                runner = spare.pop() if spare else None
            local.runner = runner = runner or _LiftRun(scene, params)
        return runner.run(st)

    with ThreadPoolExecutor(max_workers=min(workers, len(states)), thread_name_prefix="lift") as pool:
        return list(pool.map(run_one, states))
