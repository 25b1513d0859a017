"""Auto-calibration: JAM's ``W`` and ``b`` for any hand from fingertip geometry, with no person holding postures.

The paper calibrates JAM from paired postures (the person and the robot hold the same fingertip contact), fitted by
least squares under the joint limits (:func:`server.retarget.calibration.fit_calibration`). Here the pairs are made
offline:

1. **Human postures**: named postures of the biomimetic hand model (``server.human.model``): open, spread, fist, the
   pinches of the thumb with each finger, tripod, lateral pinch, hook, power wrap (the pinches are closed by a small
   least-squares solve on the model so the tips really meet), each also on the way there from the open hand and
   jittered a little (seeded); plus the frames of real recordings (keypoints; fit on a training split, keep the
   held-out split for testing: :func:`split_frames`).
2. **Robot postures**: for each human posture, the robot joint vector whose fingertips best match the human's
   fingertip geometry, normalised by hand size (``server.retarget.fidelity``): the thumb-finger distances (weighted
   up as the human's close, so pinches close), the thumb-to-finger vectors and the fingertip directions from the palm
   centre and their closures (distance from it). Solved by damped least squares (Levenberg-Marquardt) with the
   model's own fingertip FK and Jacobians, in actuator space (``theta = J u``: a coupled hand is asked only what its
   linkage can do), inside the actuator ranges and joint limits, warm-started from the current JAM + RTJ answer and
   held near it by a small ridge (:func:`solve_fingertips`).
3. **Fit**: ``W`` (+ ``b``) per finger block by the paper's constrained least squares on those pairs (pinch
   postures counted ``pinch_repeat`` times), then the fingertip-consistency stage (:func:`geometry_fit`): a few
   Levenberg-Marquardt steps on the blocks lowering the same fingertip-geometry cost through the whole JAM + RTJ
   chain, never raising it. Stored as a calibration version with its residuals like a recorded one; the report adds
   the fingertip fidelity of the default and of the new mapping on the held-out frames, per finger
   (:class:`AutoReport`).

A hand whose thumb cannot oppose (a gripper-like import) is refused with :class:`ThumbCannotOpposeError` naming the
closest approach it reached. ``server.retarget.refine.FingertipRefiner`` is the optional per-frame step (a few
damped least-squares iterations from JAM + RTJ's answer on the same objective, inside the actuator ranges, with the
pinch closure), off by default (``Retargeter.for_hand(desc, refine=True)``, a session's ``refine``).

Pure numpy: the robot FK is any object with ``tips`` (finger -> ...), ``hand_size`` (metres) and ``tips_jac(theta)
-> ((k, 3), (k, 3, n))`` in the robot palm frame, e.g. ``server.sim.fk.RobotFK`` (MuJoCo).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.human.k2j import ANATOMICAL_RANGES, HUMAN_JOINT_NAMES, k2j_frames
from server.human.model import forward_kinematics
from server.retarget.calibration import calibration_hand, evaluate_calibration, fit_calibration
from server.retarget.errors import RetargetError
from server.retarget.fidelity import PINCH_DISTANCE, Fidelity, fidelity, human_tips
from server.retarget.mapping import FINGERS, FingerBlock
from server.retarget.retargeter import Retargeter
from server.retarget.samples import CalibrationSamples

Progress = Callable[[int, int, str], None]
"""``progress(done, total, what)``: called as the postures are solved."""

OPPOSE_LIMIT = 0.20
"""Closest thumb-fingertip approach, in hand sizes, that the robot must reach on the human's pinch postures for its
thumb to count as opposable (the model's pinches close to 0.12; a gripper's side-by-side thumb stays at its spacing)."""

NAMED_POSTURES: dict[str, dict[str, float]] = {
    # degrees; per finger abd, mcp, pip, dip; thumb cmc_abd, cmc_flex, mcp_flex, ip_flex. Unnamed angles are 0.
    "open": {},
    "spread": {"thumb_cmc_abd": 35, "index_mcp_abd": 15, "ring_mcp_abd": 12, "little_mcp_abd": 25},
    "fist": {"thumb_cmc_abd": -25, "thumb_cmc_flex": 40, "thumb_mcp_flex": 50, "thumb_ip_flex": 40,
             **{f"{f}_{j}": v for f in FINGERS[1:] for j, v in (("mcp_flex", 85), ("pip_flex", 100),
                                                                 ("dip_flex", 60))}},
    "hook": {"thumb_cmc_abd": 20, **{f"{f}_{j}": v for f in FINGERS[1:] for j, v in (("pip_flex", 90),
                                                                                    ("dip_flex", 60))}},
    "power_wrap": {"thumb_cmc_abd": -30, "thumb_cmc_flex": 40, "thumb_mcp_flex": 20, "thumb_ip_flex": 10,
                   **{f"{f}_{j}": v for f in FINGERS[1:] for j, v in (("mcp_flex", 50), ("pip_flex", 60),
                                                                       ("dip_flex", 30))}},
    "lateral_pinch": {"thumb_cmc_abd": 0, "thumb_cmc_flex": 10, "thumb_mcp_flex": 20, "thumb_ip_flex": 10,
                      **{f"{f}_{j}": v for f in FINGERS[1:] for j, v in (("mcp_flex", 60), ("pip_flex", 90),
                                                                          ("dip_flex", 40))}},
    "tripod": {"thumb_cmc_abd": -25, "thumb_cmc_flex": 35, "thumb_mcp_flex": 20, "thumb_ip_flex": 20,
               "index_mcp_flex": 45, "index_pip_flex": 45, "index_dip_flex": 20,
               "middle_mcp_flex": 45, "middle_pip_flex": 50, "middle_dip_flex": 20,
               "ring_mcp_flex": 60, "ring_pip_flex": 70, "little_mcp_flex": 60, "little_pip_flex": 70},
    **{f"pinch_{f}": {"thumb_cmc_abd": -20 - 8 * k, "thumb_cmc_flex": 30 + 10 * k, "thumb_mcp_flex": 20 + 5 * k,
                      "thumb_ip_flex": 20, f"{f}_mcp_flex": 40 + 10 * k, f"{f}_pip_flex": 50, f"{f}_dip_flex": 20}
       for k, f in enumerate(FINGERS[1:])},
}
"""The named human postures, degrees, before the contacts are closed (:func:`human_postures`)."""

_CONTACT = {  # posture -> (thumb tip meets: keypoint index or a pair averaged, the tip distance in hand sizes)
    **{f"pinch_{f}": ((4 + 4 * (k + 1),), 0.12) for k, f in enumerate(FINGERS[1:])},
    "tripod": ((8, 12), 0.10),
    "lateral_pinch": ((7,), 0.12),
}


@dataclass(frozen=True)
class AutoOptions:
    """Knobs of :func:`auto_calibrate`. Weights are per residual in hand sizes (distances, vectors) or unit vectors
    (directions); ``ridge`` per radian towards the warm start. ``heldout`` the share of real frames kept out of the
    fit (in blocks of ``block`` consecutive frames), ``jitter_deg`` / ``jitter_copies`` the seeded jitter of the
    named postures, ``iterations`` / ``damping`` the Levenberg-Marquardt solve; ``rounds`` re-solves from the
    previous fit, ``pinch_repeat`` counts a pinch posture that many times in the fit, ``tip_weight`` the fit's
    fingertip-consistency term at the solved fingertips (rad^2/mm^2, 0 = off), ``regularization`` a tiny ridge
    towards the current block for angles the postures barely move; ``geometry_steps`` / ``geometry_ridge`` the
    fingertip-consistency stage (:func:`geometry_fit`), ``cross_terms`` the extra columns it may use (0 none, 1
    :data:`CROSS_TERMS`, 2 the wider set; with the 60-step stage they lower every hand's thumb-finger error on
    the recording against 20 steps without them, docs/calibration.md); ``stratify`` splits the recording's pinch and other frames separately (:func:`split_frames`)."""




    seed: int = 0
    heldout: float = 0.3
    block: int = 20
    jitter_deg: float = 6.0
    jitter_copies: int = 2
    iterations: int = 25
    damping: float = 1e-3
    w_distance: float = 1.0
    w_pinch: float = 4.0
    w_vector: float = 0.4
    w_direction: float = 0.2
    w_closure: float = 1.0
    ridge: float = 0.03
    rounds: int = 1
    tip_weight: float = 0.0
    pinch_repeat: int = 4
    regularization: float = 1e-4
    geometry_steps: int = 60
    geometry_ridge: float = 1e-4
    max_frames: int | None = None
    cross_terms: int = 1
    stratify: bool = True


HAND_OPTIONS: dict[str, dict[str, Any]] = {
    # measured on the 621 recorded frames (docs/calibration.md, "Measured"): Shadow meets its JAM targets with the
    # defaults. The Inspire does too (mean 0.133, pinch gap 0.054) but its held-out mean is 0.176; half the weight
    # on the thumb-finger vectors gives 0.122, 0.046, held-out 0.150 (seeds 0-3 of the split: held-out 0.133-0.150
    # against 0.112-0.176, mean 0.122-0.140 against 0.131-0.150). A heavier closure term opens its pinch (x2: gap
    # 0.054 -> 0.122), so HNU's is not its.
    "inspire": {"w_vector": 0.2},
    "shadow": {},
    # with the defaults HNU's JAM follows the human's fingertips (mean 0.117, pinch gap 0.028) but its closure
    # correlation is 0.929 (< 0.95); weighing the fingertip closures (distance from the palm centre) more brings it
    # up and keeps mean and pinch in their targets: x2 mean 0.100, gap 0.023, r 0.951 (no margin); x2.5 0.098,
    # 0.023, r 0.954
    "hnu": {"w_closure": 2.5},
}
"""Per-hand :class:`AutoOptions` (a hand is data: a table keyed by hand name, a ``<hand>_left`` reads its right
hand's), applied under what a caller overrides by :func:`options_for`; a hand not named here (an imported one) gets
:data:`IMPORTED_OPTIONS`. The options used are stored with the calibration (``Calibration.auto_options``) and its
report."""

IMPORTED_OPTIONS: dict[str, Any] = {"w_closure": 2.5}
"""The row of a hand :data:`HAND_OPTIONS` does not name (an imported hand). Measured on the one imported real hand
at hand, the Menagerie Allegro (621 frames, JAM alone): the defaults give mean 0.056, pinch gap 0.023 but closure
r 0.908; ``w_closure`` 2.0: 0.082, 0.026, r 0.951; 2.5: 0.088, 0.026, r 0.956 (every target met, as for HNU)."""


def options_for(hand: str, overrides: dict[str, Any] | None = None, table: dict[str, dict[str, Any]] | None = None,
                ) -> AutoOptions:
    """The :class:`AutoOptions` that auto-calibrate ``hand``: the defaults, then the hand's row of
    :data:`HAND_OPTIONS` (``table``; :data:`IMPORTED_OPTIONS` for a hand it does not name), then ``overrides`` (a
    caller's seed, held-out share...). An unknown option name is a :class:`RetargetError` ``bad_option``."""
    rows = HAND_OPTIONS if table is None else table
    known = {f.name for f in fields(AutoOptions)}
    row = dict(rows.get(hand.removesuffix("_left"), IMPORTED_OPTIONS))
    merged = {**row, **(overrides or {})}
    unknown = sorted(set(merged) - known)
    if unknown:
        raise RetargetError(f"unknown auto-calibration options {unknown} for hand {hand!r} (known: "
                            f"{', '.join(sorted(known))})", code="bad_option")
    return AutoOptions(**merged)


# -- human postures --------------------------------------------------------------------------------------------------
def _angles(spec: dict[str, float]) -> np.ndarray:
    a = np.zeros(20)
    for name, deg in spec.items():
        a[HUMAN_JOINT_NAMES.index(name)] = np.radians(deg)
    return np.clip(a, ANATOMICAL_RANGES[:, 0], ANATOMICAL_RANGES[:, 1])


def model_tips(angles: np.ndarray) -> np.ndarray:
    """Fingertips ``(S, 5, 3)`` of the biomimetic model in its palm frame, hand sizes (= palm units)."""
    angles = np.atleast_2d(angles)
    S = angles.shape[0]
    kp = forward_kinematics(angles, np.eye(3), np.zeros(3), np.ones(S))
    return kp[:, [4, 8, 12, 16, 20]]


def _close_contact(a: np.ndarray, meets: tuple[int, ...], distance: float) -> np.ndarray:
    """Move the thumb (and a pinched finger) of posture ``a`` until the thumb tip is ``distance`` hand sizes from
    the keypoint(s) ``meets``: a damped least-squares solve on the model, inside the anatomical ranges."""
    free = list(range(4))
    for kp in meets:
        ray = (kp - 1) // 4
        if kp % 4 == 0 and ray > 0:
            free += list(range(4 * ray + 1, 4 * ray + 4))
    lo, hi = ANATOMICAL_RANGES[free, 0], ANATOMICAL_RANGES[free, 1]
    x = a.copy()

    def residual(v: np.ndarray) -> np.ndarray:
        y = x.copy()
        y[free] = v
        kp = forward_kinematics(y, np.eye(3), np.zeros(3), 1.0)[0]
        target = kp[list(meets)].mean(axis=0)
        gap = np.linalg.norm(kp[4] - target) - distance
        return np.concatenate([[gap * 10.0], 0.05 * (v - a[free])])

    v = x[free].copy()
    for _ in range(30):
        r = residual(v)
        J = np.empty((r.size, v.size))
        for k in range(v.size):
            dv = v.copy()
            dv[k] += 1e-6
            J[:, k] = (residual(dv) - r) / 1e-6
        step = np.linalg.solve(J.T @ J + 1e-4 * np.eye(v.size), -J.T @ r)
        v = np.clip(v + step, lo, hi)
        if np.linalg.norm(step) < 1e-7:
            break
    x[free] = v
    return x


@functools.cache
def _named_postures() -> dict[str, np.ndarray]:
    """The named postures as angle vectors, contacts closed (computed once; they depend on nothing else)."""
    out = {}
    for name, spec in NAMED_POSTURES.items():
        a = _angles(spec)
        out[name] = _close_contact(a, *_CONTACT[name]) if name in _CONTACT else a
        out[name].setflags(write=False)
    return out


def human_postures(rng: np.random.Generator, jitter_deg: float = 6.0, copies: int = 3) -> tuple[np.ndarray, list[str]]:
    """The named postures (contacts closed on the model), the way to each from the open hand (1/3, 2/3) and
    ``copies`` seeded jitters of each (``jitter_deg`` degrees, inside the ranges): ``(angles (S, 20), names)``."""
    rows, names = [], []
    for name, a in _named_postures().items():
        for t in (1 / 3, 2 / 3):
            rows.append(t * a)
            names.append(f"{name}@{t:.2f}")
        rows.append(a)
        names.append(name)
        for c in range(copies):
            j = a + rng.normal(0.0, np.radians(jitter_deg), 20)
            rows.append(np.clip(j, ANATOMICAL_RANGES[:, 0], ANATOMICAL_RANGES[:, 1]))
            names.append(f"{name}~{c}")
    return np.asarray(rows), names


def split_frames(count: int, seed: int = 0, heldout: float = 0.3, block: int = 20,
                 strata: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(train, test)`` frame indices: blocks of ``block`` consecutive frames (neighbours are nearly the same
    posture), a seeded share ``heldout`` of the blocks held out for testing. ``strata`` (bool ``(count,)``, e.g.
    the human's pinch frames) splits the blocks holding any such frame and the others separately, each by the same
    share, so that a seed never leaves (nearly) all pinches out of the fit or out of the test."""
    blocks = np.arange(count) // max(1, int(block))
    n_blocks = int(blocks.max()) + 1 if count else 0
    rng = np.random.default_rng(seed)
    if strata is None:
        groups = [np.arange(n_blocks)]
    else:
        marked = np.zeros(n_blocks, dtype=bool)
        marked[blocks[np.asarray(strata, dtype=bool)]] = True
        groups = [np.flatnonzero(marked), np.flatnonzero(~marked)]
    test_blocks: set[int] = set()
    for group in groups:
        test_blocks |= set(rng.permutation(group)[: round(heldout * group.size)].tolist())
    is_test = np.array([b in test_blocks for b in blocks], dtype=bool)
    return np.flatnonzero(~is_test), np.flatnonzero(is_test)


def pinch_frames(tips: np.ndarray) -> NDArray[np.bool_]:
    """Frames of human tips ``(T, 5, 3)`` (hand sizes) where the thumb-index distance is below
    :data:`~server.retarget.fidelity.PINCH_DISTANCE` (the fidelity measures' pinch frames)."""
    out: NDArray[np.bool_] = np.linalg.norm(tips[:, 0] - tips[:, 1], axis=-1) < PINCH_DISTANCE
    return out


def recording_split(keypoints: np.ndarray, options: AutoOptions | None = None,
                    handedness: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """The ``(train, test)`` split :func:`auto_calibrate` makes of a recording ``(T, 21, 3)``: indices into the
    frames with a usable hand (all of them for a clean recording), stratified by the human's pinch frames."""
    o = options or AutoOptions()
    _, valid, _ = k2j_frames(np.asarray(keypoints, dtype=float), handedness)
    tips = human_tips(np.asarray(keypoints, dtype=float)[valid], handedness)
    return split_frames(valid.size, o.seed, o.heldout, o.block, pinch_frames(tips) if o.stratify else None)


# -- the fingertip objective ------------------------------------------------------------------------------------------
class ThumbCannotOpposeError(RetargetError):
    """The hand's thumb cannot reach the fingertips (no thumb, or a gripper-like layout): no pinch to calibrate."""

    code = "thumb_cannot_oppose"


@dataclass
class TipObjective:
    """The fingertip-geometry residual of one robot configuration against one human posture (hand sizes).

    ``fingers`` the robot's tip order (``fk.tips``); ``size`` the robot hand size, metres."""

    fk: Any
    fingers: list[str]
    size: float
    options: AutoOptions = field(default_factory=AutoOptions)

    def __post_init__(self) -> None:
        self.thumb = self.fingers.index("thumb") if "thumb" in self.fingers else None
        self.others = np.array([k for k, f in enumerate(self.fingers) if f != "thumb"], dtype=int)
        self.rows = [FINGERS.index(f) for f in self.fingers]

    def prepare(self, target: np.ndarray) -> tuple[np.ndarray, ...]:
        """What the residual needs of one human posture ``target`` ``(5, 3)``: thumb-finger vectors and
        distances, their weights, fingertip directions and closures (distances from the palm centre)."""
        o = self.options
        H = np.asarray(target, dtype=float)[self.rows]
        closure = np.linalg.norm(H, axis=-1)
        uh = H / (closure[:, None] + 1e-9)
        if self.thumb is None:
            empty = np.zeros((0, 3))
            return empty, np.zeros(0), np.zeros(0), uh, closure
        vh = H[self.thumb] - H[self.others]
        dh = np.linalg.norm(vh, axis=-1)
        w = o.w_distance + o.w_pinch * np.exp(-dh / 0.2)
        return vh, dh, w, uh, closure

    def residual(self, theta: np.ndarray, target: np.ndarray | tuple[Any, ...], anchor: np.ndarray | None = None,
                 ridge: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Residual vector and its Jacobian w.r.t. ``theta`` ``(n,)``; ``target`` human tips ``(5, 3)`` (or
        :meth:`prepare`'s tuple of them). Terms: the thumb-finger distances (weighted up as the human's close),
        the thumb-finger vectors, the fingertip directions and closures from the palm centre; a ridge."""
        o = self.options
        vh, dh, w, uh, closure = target if isinstance(target, tuple) else self.prepare(target)
        pos, jac = self.fk.tips_jac(theta)
        P = pos * (1.0 / self.size)
        JP = jac * (1.0 / self.size)
        res, rows = [], []
        if self.thumb is not None:
            A = P[self.thumb] - P[self.others]  # (K, 3)
            JA = JP[self.thumb] - JP[self.others]  # (K, 3, n)
            d = np.sqrt(np.sum(A * A, axis=1)) + 1e-9
            res.append(w * (d - dh))
            rows.append(w[:, None] * np.matmul((A / d[:, None])[:, None, :], JA)[:, 0])
            res.append(o.w_vector * (A - vh).ravel())
            rows.append(o.w_vector * JA.reshape(-1, JA.shape[-1]))
        n = np.sqrt(np.sum(P * P, axis=1)) + 1e-9
        U = P / n[:, None]
        UJ = np.matmul(U[:, None, :], JP)[:, 0]  # d|p|/dtheta, (k, n)
        res.append(o.w_direction * (U - uh).ravel())
        rows.append(((o.w_direction / n)[:, None, None] * (JP - U[:, :, None] * UJ[:, None, :])).reshape(-1, JP.shape[-1]))
        if o.w_closure > 0:
            res.append(o.w_closure * (n - closure))
            rows.append(o.w_closure * UJ)
        if ridge > 0 and anchor is not None:
            res.append(ridge * (theta - anchor))
            rows.append(ridge * np.eye(theta.size))
        return np.concatenate(res), np.vstack(rows)


def solve_fingertips(objective: TipObjective, target: np.ndarray, u0: np.ndarray, J: np.ndarray,
                     ranges: np.ndarray, movable: np.ndarray, iterations: int = 25, damping: float = 1e-3,
                     ridge: float = 0.0) -> np.ndarray:
    """The actuator vector ``u``, inside its ``ranges`` ``(m, 2)``, whose joints ``theta = J u`` (RTJ's coupling,
    so a coupled hand is only asked what its linkage can do) put the fingertips closest to ``target`` (human tips
    ``(5, 3)``, hand sizes): projected Levenberg-Marquardt from ``u0``; only the ``movable`` actuators (bool
    ``(m,)``) move; a ``ridge`` per radian of joint motion holds it near ``u0``."""
    lo, hi = ranges[:, 0], ranges[:, 1]
    u: NDArray[np.float64] = np.clip(np.asarray(u0, dtype=float), lo, hi)
    anchor = J @ u
    idx = np.flatnonzero(movable)
    Jm_map = J[:, idx]
    lam = damping

    prepared = objective.prepare(target)

    def evaluate(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        r, Jt = objective.residual(J @ v, prepared, anchor, ridge)
        return r, Jt @ Jm_map, float(r @ r)

    r, Ju, cost = evaluate(u)
    for _ in range(iterations):
        A = Ju.T @ Ju
        g = Ju.T @ r
        step = np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-6 * np.eye(idx.size)), -g)
        cand = u.copy()
        cand[idx] = np.clip(u[idx] + step, lo[idx], hi[idx])
        r2, J2, c2 = evaluate(cand)
        if c2 < cost:
            done = cost - c2 < 1e-10 * max(1.0, cost)
            u, r, Ju, cost, lam = cand, r2, J2, c2, max(lam / 3.0, 1e-7)
            if done:
                break
        else:
            lam *= 4.0
            if lam > 1e6:
                break
    return u


def damped_steps(objective: TipObjective, target: np.ndarray, u0: np.ndarray, J: np.ndarray, ranges: np.ndarray,
                 movable: np.ndarray, steps: int = 3, damping: float = 1e-2, ridge: float = 0.05) -> np.ndarray:
    """``steps`` plain damped least-squares (Gauss-Newton with a Levenberg damping, no line search) steps of the
    fingertip objective from ``u0``, each clipped into the actuator ``ranges``: the per-frame refinement's budget
    version of :func:`solve_fingertips` (one FK + Jacobian per step)."""
    lo, hi = ranges[:, 0], ranges[:, 1]
    u: NDArray[np.float64] = np.clip(np.asarray(u0, dtype=float), lo, hi)
    anchor = J @ u
    idx = np.flatnonzero(movable)
    Jm_map = J[:, idx]
    prepared = objective.prepare(target)
    eye = 1e-6 * np.eye(idx.size)
    for _ in range(int(steps)):
        r, Jt = objective.residual(J @ u, prepared, anchor, ridge)
        Ju = Jt @ Jm_map
        A = Ju.T @ Ju
        step = np.linalg.solve(A + damping * (np.diag(np.diag(A)) + eye), -(Ju.T @ r))
        u[idx] = np.clip(u[idx] + step, lo[idx], hi[idx])
    return u


def _finger_actuators(desc: Any) -> np.ndarray:
    """Actuators that move a finger joint (not the wrist), bool ``(m,)``."""
    names = {j for spec in desc.fingers.values() for j in spec.joints}
    J = np.asarray(desc.coupling, dtype=float)
    finger_rows = np.array([n in names for n in desc.joint_names])
    rng = np.asarray(desc.actuator_ranges, dtype=float)
    moving: NDArray[np.bool_] = (np.abs(J[finger_rows]).sum(axis=0) > 1e-12) & (rng[:, 1] - rng[:, 0] > 1e-9)
    return moving


# -- the calibration ---------------------------------------------------------------------------------------------------
@dataclass
class AutoReport:
    """What :func:`auto_calibrate` did: the postures it solved, the per-finger fit (``Calibration.residuals``), and
    the fidelity of the mapping before (``baseline``) and after (``fitted``) on the held-out real frames (None
    without a recording), plus the thumb's closest approach to each fingertip on the model's pinch postures, and
    the :class:`AutoOptions` it ran with (``options``, as stored with the calibration)."""

    hand: str
    model_postures: int
    recording_frames: int
    heldout_frames: int
    seed: int
    thumb_reach: dict[str, float]
    baseline: Fidelity | None = None
    fitted: Fidelity | None = None
    train_baseline: Fidelity | None = None
    train_fitted: Fidelity | None = None
    least_squares_cost: float | None = None
    geometry_cost: float | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("baseline", "fitted", "train_baseline", "train_fitted"):
            v = getattr(self, k)
            d[k] = None if v is None else v.to_dict()
        return d


def robot_tips(fk: Any, theta: np.ndarray) -> np.ndarray:
    """Robot tips ``(T, k, 3)`` in hand sizes for joint vectors ``(T, n)`` (``fk.tips`` order)."""
    pos = getattr(fk, "tips_pos", None) or (lambda t: fk.tips_jac(t)[0])  # positions only where the FK can
    tips: NDArray[np.float64] = np.stack([pos(t) for t in np.atleast_2d(theta)]) / float(fk.hand_size)
    return tips


def auto_calibrate(
    desc: Any,
    fk: Any,
    keypoints: np.ndarray | None = None,
    handedness: str = "right",
    options: AutoOptions | None = None,
    progress: Progress | None = None,
    author: str = "",
    note: str = "",
) -> tuple[Any, AutoReport]:
    """Fit a calibration of ``desc`` from fingertip geometry (module docstring): ``(Calibration, AutoReport)``.

    ``fk`` the robot fingertip FK (``RobotFK(desc)``); ``keypoints`` ``(T, 21, 3)`` metres, a real recording whose
    training split joins the model's postures (its held-out split is what the report measures); ``options`` the
    knobs (:class:`AutoOptions`, the seed among them: the same seed gives the same calibration; default
    :func:`options_for` the hand, i.e. its row of :data:`HAND_OPTIONS` if it has one).
    """
    o = options or options_for(desc.name)
    fingers = list(fk.tips)
    if "thumb" not in fingers or len(fingers) < 2:
        raise ThumbCannotOpposeError(
            f"hand {desc.name!r} has no thumb opposite other fingers (fingers: {fingers}): auto-calibration matches "
            f"thumb-finger geometry; give it a mapping by hand (docs/calibration.md)"
        )
    rng = np.random.default_rng(o.seed)
    angles, names = human_postures(rng, o.jitter_deg, o.jitter_copies)
    targets = model_tips(angles)
    n_model = angles.shape[0]
    train = test = np.zeros(0, dtype=int)
    kp_valid = None
    if keypoints is not None:
        kp = np.asarray(keypoints, dtype=float)
        res, valid, _ = k2j_frames(kp, handedness)
        if valid.size < 2:
            raise RetargetError("the recording has fewer than 2 frames with a usable hand", code="too_few_samples")
        kp_valid = kp[valid]
        rec_tips = human_tips(kp_valid, handedness)
        train, test = split_frames(valid.size, o.seed, o.heldout, o.block,
                                   pinch_frames(rec_tips) if o.stratify else None)
        if o.max_frames is not None and train.size > o.max_frames:
            train = train[np.linspace(0, train.size - 1, o.max_frames).round().astype(int)]
        angles = np.vstack([angles, res.angles[train]])
        targets = np.concatenate([targets, rec_tips[train]])
        names += [f"frame {int(valid[t])}" for t in train]
    J = np.asarray(desc.coupling, dtype=float)
    ranges = np.asarray(desc.actuator_ranges, dtype=float)
    movable = _finger_actuators(desc)
    finger_joint = np.abs(J[:, movable]).sum(axis=1) > 1e-12
    objective = TipObjective(fk, fingers, float(fk.hand_size), o)
    S = angles.shape[0]
    rounds = max(1, int(o.rounds))
    calib = None
    for rnd in range(rounds):
        # round 1 starts from the current JAM; later rounds from the previous fit, so that among a redundant
        # hand's many fingertip solutions the ones a linear W can follow are chosen
        start = Retargeter.for_hand(desc, calibration=calib).from_angles(angles)[1]
        solved_u = np.empty_like(start)
        for s in range(S):
            solved_u[s] = solve_fingertips(objective, targets[s], start[s], J, ranges, movable, o.iterations,
                                           o.damping, o.ridge)
            if progress is not None:
                progress(rnd * S + s + 1, rounds * S, names[s])
        solved = solved_u @ J.T
        if rnd == 0:
            reach = _thumb_reach(fk, solved[:n_model], names[:n_model], fingers)
            if not reach or min(reach.values()) > OPPOSE_LIMIT:
                closest = ", ".join(f"{f} {d:.2f}" for f, d in reach.items())
                raise ThumbCannotOpposeError(
                    f"hand {desc.name!r}: its thumb cannot oppose the fingers; on the human pinch postures its thumb "
                    f"tip comes no closer than ({closest}) hand sizes to the fingertips (an opposable thumb reaches "
                    f"below {OPPOSE_LIMIT}); auto-calibration cannot match pinches on this hand, keep its default "
                    f"mapping or record a calibration (ufg calibrate record/fit)"
                )
        # pinches weigh more in the fit: a posture whose human thumb is near a fingertip counts pinch_repeat times
        t = FINGERS.index("thumb")
        near = np.min(np.linalg.norm(targets[:, 1:] - targets[:, t : t + 1], axis=-1), axis=1) < PINCH_DISTANCE
        rows = np.concatenate([np.arange(S)] + [np.flatnonzero(near)] * max(0, int(o.pinch_repeat) - 1))
        robot = solved[rows].copy()
        robot[:, ~finger_joint] = np.nan
        tips = {}
        if o.tip_weight > 0:
            pos = np.stack([fk.tips_jac(q)[0] for q in solved])[rows]
            tips = {f: pos[:, k] for k, f in enumerate(fingers)}
        samples = CalibrationSamples(human=angles[rows], robot=robot, robot_joint_names=list(desc.joint_names),
                                     fingertips=tips, notes=[names[r] for r in rows], hand=calibration_hand(desc),
                                     handedness="right")
        kw: dict[str, Any] = {}
        if o.tip_weight > 0:
            kw = {"fingertips": True, "weight": o.tip_weight, "tip_fk": fk.tip_fk, "tip_jac": fk.tip_fk_jac}
        calib = fit_calibration(desc, samples, author=author, regularization=o.regularization,
                                note=note or f"auto: fingertip geometry, seed {o.seed}, {S} postures", **kw)

    assert calib is not None  # rounds >= 1: the loop above fitted one
    ls_cost = geometry_cost = None
    g_steps, g_ridge, cross = o.geometry_steps, o.geometry_ridge, o.cross_terms
    if g_steps > 0:
        weights = np.where(near, float(max(1, o.pinch_repeat)), 1.0)
        start_blocks = with_cross_terms(calib.blocks, cross) if cross else calib.blocks
        blocks, ls_cost, geometry_cost = geometry_fit(desc, start_blocks, angles, targets, objective,
                                                      g_steps, g_ridge, weights)
        calib.blocks = blocks
    # the per-finger fit report: the final blocks against each solved pair once (joint RMS / max, radians)
    robot = solved.copy()
    robot[:, ~finger_joint] = np.nan
    pairs = CalibrationSamples(human=angles, robot=robot, robot_joint_names=list(desc.joint_names), notes=names,
                               hand=calibration_hand(desc), handedness="right")
    for f, fit in evaluate_calibration(desc, pairs, calib).items():
        if f in calib.residuals:
            fit.limits_active = fit.limits_active or calib.residuals[f].limits_active
            calib.residuals[f] = fit
    calib.sample_count = S
    calib.auto_options = asdict(o)
    report = AutoReport(hand=calib.hand, model_postures=n_model, recording_frames=int(train.size),
                        heldout_frames=int(test.size), seed=o.seed, thumb_reach=reach,
                        least_squares_cost=ls_cost, geometry_cost=geometry_cost, options=asdict(o))
    if kp_valid is not None and test.size:
        report.baseline, report.fitted = _compare(desc, fk, calib, kp_valid[test], handedness)
        report.train_baseline, report.train_fitted = _compare(desc, fk, calib, kp_valid[train], handedness)
    return calib, report


def geometry_fit(desc: Any, blocks: dict[str, Any], angles: np.ndarray, targets: np.ndarray,
                 objective: TipObjective, steps: int = 6, ridge: float = 1e-3,
                 weights: np.ndarray | None = None) -> tuple[dict[str, Any], float, float]:
    """The fingertip-consistency stage after the least squares: ``W``, ``b`` of every block moved (Levenberg-
    Marquardt, ``steps`` accepted-or-damped steps) to lower the mean fingertip-geometry cost of the whole JAM + RTJ
    chain, ``J clip(J+ clip(W x + b))``, over the postures ``angles`` ``(S, 20)`` / ``targets`` ``(S, 5, 3)``, with
    a ``ridge`` towards the least-squares blocks; ``weights`` ``(S,)`` per posture (default 1). Returns ``(blocks,
    cost before, cost after)``; never worse than the start on these postures."""
    names = list(blocks)
    index = {n: i for i, n in enumerate(desc.joint_names)}
    hidx = {n: i for i, n in enumerate(HUMAN_JOINT_NAMES)}
    layout = []  # (finger, robot rows, human cols, offset, size)
    offset = 0
    for f in names:
        b = blocks[f]
        rows = np.array([index[r] for r in b.robot])
        cols = np.array([hidx[h] for h in b.human])
        size = len(rows) * (len(cols) + 1)
        layout.append((f, rows, cols, offset, size))
        offset += size
    p0 = np.concatenate([np.hstack([blocks[f].W, blocks[f].b[:, None]]).ravel() for f in names])
    J = np.asarray(desc.coupling, dtype=float)
    Jp = np.linalg.pinv(J)
    lim = np.asarray(desc.limits, dtype=float)
    rng = np.asarray(desc.actuator_ranges, dtype=float)
    prepared = [objective.prepare(t) for t in targets]
    S = angles.shape[0]
    omega = np.ones(S) if weights is None else np.asarray(weights, dtype=float)
    total = float(omega.sum())
    X = np.hstack([angles, np.ones((S, 1))])

    def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        W = np.zeros((len(desc.joint_names), 20))
        bias = np.zeros(len(desc.joint_names))
        for _, rows, cols, off, size in layout:
            P = p[off : off + size].reshape(len(rows), len(cols) + 1)
            W[np.ix_(rows, cols)] = P[:, :-1]
            bias[rows] = P[:, -1]
        return W, bias

    def evaluate(p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        W, bias = unpack(p)
        raw = angles @ W.T + bias
        theta = np.clip(raw, lim[:, 0], lim[:, 1])
        uraw = theta @ Jp.T
        u = np.clip(uraw, rng[:, 0], rng[:, 1])
        real = u @ J.T
        in_t = (raw > lim[:, 0]) & (raw < lim[:, 1])
        in_u = (uraw > rng[:, 0]) & (uraw < rng[:, 1])
        A = np.zeros((p.size, p.size))
        g = np.zeros(p.size)
        cost = 0.0
        for s in range(S):
            r, Jt = objective.residual(real[s], prepared[s])
            M = (J * in_u[s]) @ (Jp * in_t[s])  # d theta_real / d theta_jam
            G = Jt @ M
            Jrow = np.empty((r.size, p.size))
            for _, rows, cols, off, size in layout:
                x = X[s, np.append(cols, 20)]
                Jrow[:, off : off + size] = (G[:, rows][:, :, None] * x[None, None, :]).reshape(r.size, size)
            A += omega[s] * (Jrow.T @ Jrow)
            g += omega[s] * (Jrow.T @ r)
            cost += omega[s] * float(r @ r)
        d = p - p0
        return cost / total + ridge * float(d @ d), A / total + ridge * np.eye(p.size), g / total + ridge * d

    p = p0.copy()
    cost, A, g = evaluate(p)
    start_cost = cost
    lam = 1e-3
    for _ in range(int(steps)):
        step = np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-9 * np.eye(p.size)), -g)
        c2, A2, g2 = evaluate(p + step)
        if c2 < cost:
            p, cost, A, g, lam = p + step, c2, A2, g2, max(lam / 3.0, 1e-7)
        else:
            lam *= 10.0
    out = {}
    for f, rows, cols, off, size in layout:
        P = p[off : off + size].reshape(len(rows), len(cols) + 1)
        out[f] = FingerBlock(human=blocks[f].human, robot=blocks[f].robot, W=P[:, :-1], b=P[:, -1])
    return out, float(start_cost), float(cost)


CROSS_TERMS = {
    "thumb": [f"{f}_mcp_flex" for f in FINGERS[1:]],
    **{f: ["thumb_cmc_abd", "thumb_cmc_flex"] for f in FINGERS[1:]},
}
CROSS_TERMS_WIDE = {
    "thumb": [f"{f}_{j}" for f in FINGERS[1:] for j in ("mcp_flex", "pip_flex")],
    **{f: ["thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp_flex", "thumb_ip_flex"] for f in FINGERS[1:]},
}
"""The human angles :func:`with_cross_terms` adds to each finger's block: the thumb reads how far each finger is
closed (which fingertip it is going to), a finger reads where the thumb is (a pinch)."""


def with_cross_terms(blocks: dict[str, Any], enabled: int = 1) -> dict[str, Any]:
    """``blocks`` with the :data:`CROSS_TERMS` columns appended at weight 0 (the geometry stage then fits them):
    still one linear ``W`` (JAM), less sparse than one block per finger."""
    if not enabled:
        return blocks
    out = {}
    for f, b in blocks.items():
        extra = [h for h in (CROSS_TERMS_WIDE if enabled == 2 else CROSS_TERMS).get(f, []) if h not in b.human]
        W = np.hstack([np.asarray(b.W, dtype=float), np.zeros((len(b.robot), len(extra)))])
        out[f] = FingerBlock(human=[*b.human, *extra], robot=b.robot, W=W, b=np.asarray(b.b, dtype=float))
    return out


def _thumb_reach(fk: Any, solved: np.ndarray, names: list[str], fingers: list[str]) -> dict[str, float]:
    """Per finger the closest thumb-tip approach (hand sizes) on that finger's pinch postures."""
    tips = robot_tips(fk, solved)
    t = fingers.index("thumb")
    out = {}
    for k, f in enumerate(fingers):
        rows = [s for s, n in enumerate(names) if n.split("@")[0].split("~")[0] == f"pinch_{f}"]
        if f != "thumb" and rows:
            out[f] = float(np.min(np.linalg.norm(tips[rows, t] - tips[rows, k], axis=-1)))
    return out


def _compare(desc: Any, fk: Any, calib: Any, kp: np.ndarray, handedness: str) -> tuple[Fidelity, Fidelity]:
    human = human_tips(kp, handedness)
    out = []
    for c in (None, calib):
        u = Retargeter.for_hand(desc, calibration=c, on_mismatch="mirror")(kp, handedness=handedness).u
        out.append(fidelity(human, robot_tips(fk, u @ np.asarray(desc.coupling, dtype=float).T), list(fk.tips)))
    return out[0], out[1]


__all__ = [
    "HAND_OPTIONS",
    "IMPORTED_OPTIONS",
    "NAMED_POSTURES",
    "OPPOSE_LIMIT",
    "AutoOptions",
    "AutoReport",
    "ThumbCannotOpposeError",
    "TipObjective",
    "auto_calibrate",
    "damped_steps",
    "geometry_fit",
    "human_postures",
    "model_tips",
    "options_for",
    "pinch_frames",
    "recording_split",
    "robot_tips",
    "solve_fingertips",
    "split_frames",
]
