"""The lift test: does a captured grasp hold the object when it is carried?

From a captured state (usually in annotation mode, object held by the weld): the weld is released, gravity acts on
the object, the hand actuators keep their targets, the base (the palm) rises ``height`` (10 cm) along world +z over
``lift_duration`` (1 s, smooth-step profile), then holds still for ``hold_duration`` (1 s). The grasp passes when the
object's pose *relative to the palm* changed by less than ``max_translation_m`` (5 cm) and ``max_rotation_deg``
(15 deg): DexGraspBench's criteria. Judging relative to the palm catches an object that rose but tumbled in hand.

The parameters are returned with the result (``LiftResult.params``) so a stored grasp says how it was judged.

Public: :class:`LiftParams`, :class:`LiftResult`, :func:`lift_test`.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from server.errors import UserError
from server.sim.contacts import hand_object_contacts
from server.sim.scene import Scene, set_object_hold
from server.sim.session import SimState


class LiftParamsError(UserError):
    code = "lift_params"


@dataclass(frozen=True)
class LiftParams:
    """How a lift test is run and judged (metres, seconds, degrees).

    ``timestep``: None = the scene's (0.002 s); ``control_every``: base target updates every so many steps.
    ``settle_s``: before the lift, this long with the hold weld off and the object's weight cancelled, so a grasp
    captured against the annotation weld first finds the balance of its own finger forces (0 = straight from the
    captured state, as the issue describes; the judged change still starts at the captured pose).
    """

    height_m: float = 0.10
    lift_duration_s: float = 1.0
    hold_duration_s: float = 1.0
    max_translation_m: float = 0.05
    max_rotation_deg: float = 15.0
    timestep: float | None = None
    control_every: int = 1
    settle_s: float = 0.0

    def validate(self) -> None:
        for name in ("lift_duration_s", "hold_duration_s", "max_translation_m", "max_rotation_deg"):
            if not getattr(self, name) > 0:
                raise LiftParamsError(f"lift parameter {name} must be > 0, got {getattr(self, name)}")
        if not np.isfinite(self.height_m):
            raise LiftParamsError("lift height must be finite")
        if self.timestep is not None and not (0 < self.timestep <= 0.01):
            raise LiftParamsError(f"lift timestep must be in (0, 0.01] s, got {self.timestep}")
        if self.control_every < 1:
            raise LiftParamsError("control_every must be >= 1")
        if not (0.0 <= self.settle_s <= 5.0):
            raise LiftParamsError(f"settle_s must be in [0, 5] s, got {self.settle_s}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LiftParams:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


@dataclass(frozen=True)
class LiftResult:
    """Outcome of :func:`lift_test`.

    ``translation_m`` / ``rotation_deg``: change of the object's pose relative to the palm between the start and
    the end of the test; ``max_translation_m``: the largest translation seen during the test; ``lifted_m``: how far
    the object's centre of mass rose in the world; ``n_contacts_end``: hand-object contacts at the end;
    ``reason``: why it failed ("" when passed).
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
            "params": self.params.to_dict(),
        }


def _model_for(scene: Scene, timestep: float | None) -> mujoco.MjModel:
    """The scene's model, or a copy of it at another timestep (kept on the scene, made once)."""
    if timestep is None or abs(timestep - scene.model.opt.timestep) < 1e-12:
        return scene.model
    cache = scene.__dict__.setdefault("_timestep_models", {})
    m = cache.get(float(timestep))
    if m is None:
        m = copy.deepcopy(scene.model)
        m.opt.timestep = float(timestep)
        cache[float(timestep)] = m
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


def lift_test(scene: Scene, state: SimState, params: LiftParams | None = None) -> LiftResult:
    """Run the lift test from ``state`` (a state of a session on ``scene``); the session is not touched."""
    params = params or LiftParams()
    params.validate()
    t0 = time.perf_counter()
    model = _model_for(scene, params.timestep)
    if np.shape(state.qpos) != (model.nq,) or np.shape(state.ctrl) != (model.nu,):
        raise LiftParamsError(
            f"the state is not of this scene ({scene.hand.name} on {scene.obj.name}): qpos {np.shape(state.qpos)}, "
            f"the scene has nq={model.nq}, nu={model.nu}",
            code="state_mismatch",
        )
    data = mujoco.MjData(model)
    data.qpos[:] = state.qpos
    data.qvel[:] = state.qvel
    data.ctrl[:] = state.ctrl
    set_object_hold(scene, data, False)
    mujoco.mj_forward(model, data)
    R0, p0 = _relative_pose(scene, data)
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
    k = params.control_every
    max_tr = 0.0
    step = 0
    base_act = scene.base_actuator_ids
    check_every = 10
    ctrl = data.ctrl
    while step < n_lift:
        n = min(k, n_lift - step)
        s = (step + n) / n_lift
        ctrl[base_act] = start + delta * (3 * s * s - 2 * s * s * s)
        mujoco.mj_step(model, data, nstep=n)
        step += n
        if step % check_every < n:
            _, p = _relative_pose(scene, data)
            max_tr = max(max_tr, float(np.linalg.norm(p - p0)))
    ctrl[base_act] = start + delta
    held = 0
    while held < n_hold:
        n = min(50, n_hold - held)
        mujoco.mj_step(model, data, nstep=n)
        held += n
        _, p = _relative_pose(scene, data)
        max_tr = max(max_tr, float(np.linalg.norm(p - p0)))
    R1, p1 = _relative_pose(scene, data)
    finite = bool(np.all(np.isfinite(data.qpos)))
    translation = float(np.linalg.norm(p1 - p0)) if finite else float("inf")
    rotation = _rotation_angle_deg(R0, R1) if finite else float("inf")
    reasons = []
    if not finite:
        reasons.append("simulation diverged")
    if translation >= params.max_translation_m:
        reasons.append(
            f"object moved {translation * 100:.1f} cm relative to the palm (limit {params.max_translation_m * 100:.1f} cm)"
        )
    if rotation >= params.max_rotation_deg:
        reasons.append(
            f"object turned {rotation:.1f} deg relative to the palm (limit {params.max_rotation_deg:.1f} deg)"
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
        sim_time_s=(n_settle + n_lift + n_hold) * dt,
        wall_time_s=time.perf_counter() - t0,
        reason="; ".join(reasons),
        final_object_pose=scene.object_pose(data),
    )
