"""Sampling grasps from a trained CVAE and validating them in MuJoCo.

:func:`sample_grasps`: z ~ N(0, I) from a seeded generator -> ``n`` grasps of one hand on one object, in the object
frame (palm translation metres, rotation matrix, theta_RH radians within the joint limits). Same model, seed and
object: the same grasps.

:func:`validate`: each grasp is executed the way a validated grasp was judged (:func:`plan_grasp`): the palm at the
pose and the fingers at the predicted joint values, then each finger squeezes on in the hand's closing direction until
it touches (:func:`server.sim.grasps.execute_grasp`), released and settled, and is judged with force closure +
epsilon, penetration (also the interpenetration it starts with: ``Verdict.start_penetration_m``), functional-part
contacts and the lift test (:func:`server.sim.grasps.judge`); the record is what ``ufg sim lift`` re-judges.

:func:`sample_ranked`: sampling-time selection. ``k`` latent draws per requested grasp, each given a cheap physics
pre-check (:func:`precheck`: the same close and squeeze in MuJoCo, then force closure + epsilon of the contacts, and
no lift test), the best-judged draw of each ``k`` kept. :func:`rank_draws` is the selection alone, so a baseline
(e.g. retrieval's ``k`` retrieved grasps per request, :mod:`server.learn.evaluate`) gets the same budget.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from server.errors import UserError
from server.grasp import evaluate
from server.learn.model import rotation_6d_to_matrix
from server.learn.train import HandAssets, LoadedModel, ObjectAssets, object_input
from server.retarget.actuation import Actuation
from server.robots.description import matrix_to_quat, quat_to_matrix
from server.sim.contacts import contact_arrays, max_penetration
from server.sim.grasps import ScriptedGrasp, _squeeze_offsets, closing_posture, execute_grasp
from server.sim.scene import build_scene
from server.sim.session import SimSession
from server.sim.verdict import Verdict, execute_and_judge

__all__ = [
    "Proposal",
    "Verdict",
    "grasp_scene",
    "plan_grasp",
    "precheck",
    "rank_draws",
    "sample_grasps",
    "sample_ranked",
    "validate",
]


@dataclass
class Proposal:
    """``n`` grasps: ``pos`` (n, 3) m, ``R`` (n, 3, 3), ``theta`` (n, j) rad (``joint_names`` order), object frame;
    ``latent`` (n, latent size): the prior draws z they were decoded from."""

    hand: str
    object: str
    joint_names: list[str]
    pos: np.ndarray
    R: np.ndarray
    theta: np.ndarray
    time_s: float = 0.0
    latent: np.ndarray | None = None
    #: :func:`sample_ranked` only: the kept draws' pre-check scores (:func:`precheck`) and the seconds spent on them
    scores: list[tuple] | None = None
    precheck_s: float = 0.0

    def __len__(self) -> int:
        return len(self.pos)

    def rows(self) -> list[dict]:
        return [
            {
                "hand": self.hand,
                "object": self.object,
                "index": i,
                "pose_frame": "palm",
                "base_pos": self.pos[i].tolist(),
                "base_quat_wxyz": matrix_to_quat(self.R[i]).tolist(),
                "joint_names": self.joint_names,
                "joint_values": self.theta[i].tolist(),
            }
            for i in range(len(self))
        ]


def sample_grasps(
    loaded: LoadedModel,
    hand: str,
    obj: str,
    n: int = 64,
    seed: int = 0,
    assets: dict | None = None,
    z_scale: float | None = None,
    prior: str | None = None,
) -> Proposal:
    """``n`` grasps of ``hand`` on ``obj`` from ``loaded``'s prior (see module docstring). ``prior`` (default the
    config's ``prior``, else ``"normal"``): ``"normal"`` draws z from N(0, I) (the paper's CVAE); ``"aggregate"``
    from the training grasps' posteriors (:func:`server.learn.train.posterior_bank`): a training grasp of the
    object's category (of any category where the model saw none) picked at random, z from its q(z | grasp); a model
    stored without them falls back to N(0, I). ``assets``: a cache
    ``{("hand"|"object", name): HandAssets|ObjectAssets}`` shared between calls; it also keeps the encoded hand and
    object features, so a second call for the same hand and object only decodes (``time_s`` says what each took)."""
    model = loaded.model
    model.head(hand)  # refuses a hand the model was not trained for
    cfg = model.cfg
    assets = assets if assets is not None else {}
    ha = assets.get(("hand", hand)) or HandAssets.build(
        hand, cfg["n_hand"], cfg["n_keypoints"], int(cfg["seed"])
    )
    oa = assets.get(("object", obj)) or ObjectAssets.build(obj, cfg["n_obj"], int(cfg["seed"]))
    assets[("hand", hand)], assets[("object", obj)] = ha, oa
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(seed))
    key = ("features", id(model), hand, obj)
    with torch.no_grad():
        if key not in assets:
            # the conditioning: one fixed draw of the object's points (the seed only picks the latent draws), so
            # the encoders' output is kept for further samples of this hand on this object
            obj_pts, c, _ = object_input(oa, int(cfg["n_obj"]), np.random.default_rng(0), 0.0)
            assets[key] = (*model.encode(ha.rest[None], obj_pts, category=oa.category), c)
        fh, fo, c = assets[key]
        scale = float(cfg.get("z_scale", 1.0) if z_scale is None else z_scale)
        z = scale * _draw_z(model, hand, oa.category, n, gen, prior or str(cfg.get("prior", "normal")))
        t, r6, theta = model.decode(hand, fh, fo, z)
        R = rotation_6d_to_matrix(r6)
    lim = ha.limits.numpy()
    theta_np = np.clip(theta.double().numpy(), lim[:, 0], lim[:, 1])
    return Proposal(
        hand,
        obj,
        list(ha.desc.joint_names),
        t.double().numpy() + c,
        R.double().numpy(),
        theta_np,
        time.perf_counter() - t0,
        z.double().numpy(),
    )


def _draw_z(model, hand: str, category: str, n: int, gen: torch.Generator, prior: str) -> torch.Tensor:
    eps = torch.randn((n, model.latent), generator=gen)
    bank = model.z_bank
    if prior == "normal" or bank is None:
        return eps
    if prior != "aggregate":
        raise UserError(f"unknown prior {prior!r}: use normal or aggregate", code="prior")
    rows = [i for i, (h, c) in enumerate(zip(bank["hand"], bank["category"], strict=True)) if h == hand]
    same = [i for i in rows if bank["category"][i] == category]
    pool = torch.tensor(same or rows or list(range(len(bank["hand"]))))
    pick = pool[torch.randint(len(pool), (n,), generator=gen)]
    return bank["mu"][pick] + float(model.cfg.get("prior_std_scale", 1.0)) * bank["std"][pick] * eps


def grasp_scene(hand: str, obj: str, cache: dict | None = None):
    key = ("scene", hand, obj)
    if cache is not None and key in cache:
        return cache[key]
    scene = build_scene(hand, obj)
    if cache is not None:
        cache[key] = scene
    return scene


def _commanded_palm(
    ha: HandAssets, R: np.ndarray, T: np.ndarray, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The palm pose to command through the six base joints (their map assumes the hand's joints between root and
    palm, a wrist, at ``qpos0``) so that the palm lands at ``(R, T)`` with joints ``theta``."""
    fk = ha.fk
    with torch.no_grad():
        eye = torch.eye(3, dtype=torch.float64)[None]
        zero = torch.zeros(1, 3, dtype=torch.float64)
        xp, xm = fk.fk(fk.qpos(torch.tensor(theta[None])).double())
        q0 = fk.fk.qpos0[None].double()
        xp0, xm0 = fk.fk(q0)
    del eye, zero
    pb = fk.palm_body
    Rp = fk.palm_R.double().numpy()
    pp = fk.palm_pos.double().numpy()

    def palm(xpos, xmat):
        Rb = xmat[0, pb].numpy()
        return Rb @ Rp, xpos[0, pb].numpy() + Rb @ pp

    Ra, ta = palm(xp, xm)
    R0, t0 = palm(xp0, xm0)
    # root pose W with W * (Ra, ta) = (R, T); commanded = W * (R0, t0)
    RW = R @ Ra.T
    tW = T - RW @ ta
    return RW @ R0, RW @ t0 + tW


#: how far open of theta a proposed grasp's closing drives start (:func:`plan_grasp`), in units of each drive's
#: full-force squeeze offset (``server.sim.grasps._squeeze_offsets``): measured on the seed set's 144 stored test
#: grasps (ceiling 92.4 % at 0.3, 93.1 % at 0, 91.7 % at 0.6) and on 40 of the CVAE's proposals (held 30 at 0.3,
#: 21 at 0)
BACKOFF = 0.3


def plan_grasp(
    scene,
    ha: HandAssets,
    pos: np.ndarray,
    R: np.ndarray,
    theta: np.ndarray,
    overshoot: float = 1.0,
    past: str = "travel",
    thumb_abduction: float = -1.3,
):
    """The :class:`~server.sim.grasps.ScriptedGrasp` that executes one grasp given as the paper's grasp vector
    (palm pose in the object frame, joints theta_RH) in ``scene`` (plain numpy: a lift worker executes it,
    ``server.sim.lift_jobs.judge_proposal``).

    It is executed the way a validated grasp was judged: the palm at the pose, the fingers at theta
    (``ScriptedGrasp.start_q``: no approach from an open hand; the closing drives :data:`BACKOFF` open of it), then
    each actuator closes and squeezes on in the hand's own closing direction (``closing_posture``'s open -> power
    posture; a drive those postures leave alone, the thumb's rotation, holds theta's value) until its finger
    touches, released and settled, as :func:`server.sim.grasps.execute_grasp` closes any grasp. A stored grasp is
    the state its generator's run captured after the squeeze and the settle, relative to the object where the
    settle left it (often a centimetre or more from its home pose); approaching that pose again with the fingers
    open swept them through where the object now sits, and closing from a fixed open posture turned the thumb's
    rotation away from the object: the seed set's stored test grasps, all validated, held 71.5 % of the time
    re-executed that way, 92.4 % now (bench/learn.py's ceiling line). ``past``: how far past theta a drive's target
    goes: ``"travel"`` (its travel from the open posture again, times ``overshoot``) or ``"power"`` (the power
    posture's travel)."""

    home = scene.object_home
    Ro = quat_to_matrix(home[3:])
    Rw, Tw = Ro @ R, Ro @ pos + home[:3]
    Rc, Tc = _commanded_palm(ha, Rw, Tw, theta)
    act = Actuation.from_description(scene.description)
    lo, hi = act.actuator_ranges[:, 0], act.actuator_ranges[:, 1]
    u = np.clip(act.J_pinv @ theta, lo, hi)
    u_open, u_power = closing_posture(scene, thumb_abduction)
    closing = np.sign(u_power - u_open)
    # where the closing starts from: the open posture, or theta for a drive the closing leaves alone or one
    # already past the open posture on the open side
    start = np.where((closing == 0) | (closing * (u_open - u) > 0), u, u_open)
    push = (u - start) if past == "travel" else np.where(closing == 0, 0.0, u_power - start)
    u_close = np.clip(u + overshoot * push, lo, hi)
    # the fingers start a little open of theta (BACKOFF of each drive's squeeze travel) and close the last stretch
    # to contact, as the generator's closed towards its target posture: a stored grasp's fingers touch again where
    # they touched, a proposal's that sit a few millimetres inside the object start outside it
    u_start = np.clip(u - closing * BACKOFF * _squeeze_offsets(scene, 1.0), lo, hi)
    theta_start = theta + act.joints(u_start) - act.joints(u)
    order = {n: i for i, n in enumerate(ha.desc.joint_names)}
    q = np.array([theta_start[order[n]] for n in scene.hand.joint_names], dtype=float)
    u = u_start
    return ScriptedGrasp(
        hand=scene.hand.name,
        object=scene.obj.name,
        kind="learned",
        palm_R=Rc,
        palm_T=Tc,
        approach_T=Tc,
        u_open=u,
        u_close=u_close,
        start_q=q,
    )


def validate(
    scene,
    ha: HandAssets,
    pos: np.ndarray,
    R: np.ndarray,
    theta: np.ndarray,
    overshoot: float = 1.0,
    lift_params: Any = None,
    past: str = "travel",
    thumb_abduction: float = -1.3,
) -> Verdict:
    """Execute and judge one grasp (object frame) in ``scene`` (see the module docstring): :func:`plan_grasp`, then
    :func:`server.sim.verdict.execute_and_judge`."""
    grasp = plan_grasp(scene, ha, pos, R, theta, overshoot, past, thumb_abduction)
    return execute_and_judge(scene, grasp, lift_params)


PRECHECK_PARTS = True


def precheck(scene, ha: HandAssets, pos: np.ndarray, R: np.ndarray, theta: np.ndarray) -> tuple:
    """The cheap pre-check a draw is ranked by: the grasp planned (:func:`plan_grasp`) and closed and squeezed in
    ``scene`` (:func:`server.sim.grasps.execute_grasp`), then the force closure and epsilon of its contacts; no lift
    test. The score, larger is better: ``(starts within the penetration limit, force closure, functional parts
    touched, fingers touching, epsilon, -penetration m)``: a draw that starts deeper inside the object than
    ``server.learn.evaluate.MAX_START_PENETRATION_M`` fails whatever its lift, so it ranks below every other."""

    run = execute_grasp(scene, plan_grasp(scene, ha, pos, R, theta), session=SimSession(scene))
    pts, nrm, _ = contact_arrays(run.contacts)
    data = run.session.data
    q = evaluate(
        pts, nrm, scene.object_com(data), scene.obj.radius, object_rotation=scene.object_rotation(data)
    )
    fingers = len({c.finger for c in run.contacts})
    parts = len({c.part for c in run.contacts if c.part}) if PRECHECK_PARTS else 0
    from server.learn.evaluate import MAX_START_PENETRATION_M

    return (
        bool(run.start_penetration <= MAX_START_PENETRATION_M),
        bool(q.force_closure),
        parts,
        fingers,
        round(float(q.epsilon), 6),
        -float(max_penetration(run.contacts)),
    )


def rank_draws(
    scene, ha: HandAssets, pos: np.ndarray, R: np.ndarray, theta: np.ndarray, k: int
) -> tuple[np.ndarray, list[tuple]]:
    """Sampling-time selection over ``len(pos) // k`` groups of ``k`` consecutive draws: ``(the index of each
    group's best draw by :func:`precheck` (the first on a tie), its score)``."""
    k = max(1, int(k))
    keep, scores = [], []
    for g in range(len(pos) // k):
        best, best_score = g * k, None
        for i in range(g * k, (g + 1) * k):
            sc = precheck(scene, ha, pos[i], R[i], theta[i]) if k > 1 else ()
            if best_score is None or sc > best_score:
                best, best_score = i, sc
        keep.append(best)
        scores.append(best_score or ())
    return np.asarray(keep, dtype=int), scores


def sample_ranked(
    loaded: LoadedModel,
    hand: str,
    obj: str,
    n: int = 8,
    seed: int = 0,
    k: int = 8,
    assets: dict | None = None,
    z_scale: float | None = None,
    prior: str | None = None,
) -> Proposal:
    """``n`` grasps, each the best of ``k`` prior draws by :func:`precheck` (``n * k`` draws with ``seed`` from
    :func:`sample_grasps`, group i = draws ``i k .. i k + k - 1``). Same model, seed, ``k`` and object: the same
    grasps. ``time_s`` is the sampling's, ``precheck_s`` the pre-checks'."""
    assets = assets if assets is not None else {}
    draws = sample_grasps(loaded, hand, obj, n * max(1, int(k)), seed, assets, z_scale, prior)
    t0 = time.perf_counter()
    keep, scores = rank_draws(
        grasp_scene(hand, obj, assets), assets[("hand", hand)], draws.pos, draws.R, draws.theta, k
    )
    return Proposal(
        hand,
        obj,
        draws.joint_names,
        draws.pos[keep],
        draws.R[keep],
        draws.theta[keep],
        draws.time_s,
        None if draws.latent is None else draws.latent[keep],
        scores,
        time.perf_counter() - t0,
    )
