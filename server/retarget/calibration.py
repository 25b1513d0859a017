"""Calibration: fitting JAM's per-finger ``W`` and ``b`` from paired postures, and the versioned calibration files.

Fitting (:func:`fit_calibration`), per finger block ``theta_RH[f] = W_f theta_HH[f] + b_f``:

* joint term: least squares over the samples that set the finger's robot joints,
  ``sum_s ||W_f x_s + b_f - y_s||^2`` (radians^2);
* subject to the outputs staying inside the joint limits on every sample (``lo <= W_f x_s + b_f <= hi``), a linear
  inequality-constrained least squares solved with SLSQP when the plain least-squares solution leaves the limits (in
  the noiseless, feasible case the plain solution is returned, so a known ``W`` is recovered exactly);
* optionally (``fingertips=True``) fingertip-position consistency: ``weight * sum_s ||FK_robot(W_f x_s + b_f) - p_s||^2``
  with ``p_s`` the fingertip target in the robot palm frame, in millimetres (``weight`` is in rad^2 per mm^2: the
  default 1e-3 makes a 10 mm fingertip error cost as much as a 0.32 rad joint error). ``p_s`` is the sample's
  measured fingertip target when it has one, else the human fingertip (biomimetic FK, ``server.human.model``, in the
  human palm frame) scaled by one human-to-robot size ratio fitted over the samples;
* optionally a ridge ``regularization * ||[W_f b_f] - [W0 b0]||^2`` towards the current block, for sample sets that do
  not move every human angle.

The fingertip FK is a callable ``tip_fk(finger, robot_joint_names, theta (S, r)) -> (S, 3)`` metres, robot palm frame;
``server.sim.fk.RobotFK(desc).tip_fk`` is the MuJoCo one. The fit stays pure numpy/scipy.

Files: ``settings.calibration_store/<hand>/v<N>.json`` (one per fitted version, never overwritten) and
``active.json`` (the active version; 0 or absent = the description's own mapping).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from server.core.config import get_settings
from server.human import model as human_model
from server.human.k2j import k2j
from server.retarget.errors import CalibrationNotFoundError, RetargetError
from server.retarget.mapping import FINGERS, HUMAN_INDEX, FingerBlock, JointMapping
from server.retarget.samples import CalibrationSamples

CALIBRATION_FORMAT = "ufg-calibration"
TipFK = Callable[[str, list[str], np.ndarray], np.ndarray]
TipJac = Callable[[str, list[str], np.ndarray], tuple[np.ndarray, np.ndarray]]
DEFAULT_TIP_WEIGHT = 1e-3


@dataclass
class FingerFit:
    """How well one finger's block fits: ``samples`` used; ``joint_rms`` / ``joint_max`` radians (fitted and clipped
    output vs the robot targets); ``fingertip_mm`` / ``fingertip_max_mm`` mean / max fingertip distance to the targets
    (None without a fingertip FK); ``limits_active`` True when the joint-limit constraints changed the solution."""

    samples: int
    joint_rms: float
    joint_max: float
    fingertip_mm: float | None = None
    fingertip_max_mm: float | None = None
    limits_active: bool = False


@dataclass
class Calibration:
    """A fitted JAM (plus the RTJ ``J`` in use) for one hand. ``version`` 0 = not saved yet."""

    hand: str
    blocks: dict[str, FingerBlock]
    J: np.ndarray | None = None
    residuals: dict[str, FingerFit] = field(default_factory=dict)
    sample_count: int = 0
    version: int = 0
    created_at: str = ""
    author: str = ""
    hand_version: int | None = None
    handedness: str = "right"
    fingertips: bool = False
    weight: float = 0.0
    regularization: float = 0.0
    tip_scale: float | None = None
    joint_names: list[str] = field(default_factory=list)
    actuator_names: list[str] = field(default_factory=list)
    note: str = ""
    auto_options: dict[str, Any] | None = None
    """The ``server.retarget.auto.AutoOptions`` an auto-calibration ran with (None: fitted from recorded pairs)."""

    @property
    def joint_rms(self) -> float | None:
        """Joint RMS (radians) over every fitted finger, weighted by each finger's samples x joints (one number for
        a database row's ``residual``); None when nothing was fitted."""
        num = den = 0.0
        for finger, fit in self.residuals.items():
            k = fit.samples * len(self.blocks[finger].robot) if finger in self.blocks else fit.samples
            num += fit.joint_rms**2 * k
            den += k
        return float(np.sqrt(num / den)) if den else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "hand": self.hand,
            "version": self.version,
            "hand_version": self.hand_version,
            "handedness": self.handedness,
            "created_at": self.created_at,
            "author": self.author,
            "note": self.note,
            "sample_count": self.sample_count,
            "fit": {
                "fingertips": self.fingertips,
                "weight": self.weight,
                "regularization": self.regularization,
                "tip_scale": self.tip_scale,
                "auto": None if self.auto_options is None else dict(self.auto_options),
            },
            "units": {"angles": "rad", "fingertip_error": "mm"},
            "joint_names": self.joint_names,
            "actuator_names": self.actuator_names,
            "blocks": {f: b.to_dict() for f, b in self.blocks.items()},
            "J": None if self.J is None else np.asarray(self.J).tolist(),
            "residuals": {f: asdict(r) for f, r in self.residuals.items()},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1) + "\n"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        if not isinstance(data, Mapping) or data.get("format") != CALIBRATION_FORMAT:
            raise RetargetError("not a calibration file (expected \"format\": \"ufg-calibration\")", code="calibration")
        try:
            fit = data.get("fit", {})
            return cls(
                hand=str(data["hand"]),
                blocks={str(f): FingerBlock.from_dict(b) for f, b in data["blocks"].items()},
                J=None if data.get("J") is None else np.asarray(data["J"], dtype=float),
                residuals={str(f): FingerFit(**r) for f, r in data.get("residuals", {}).items()},
                sample_count=int(data.get("sample_count", 0)),
                version=int(data.get("version", 0)),
                created_at=str(data.get("created_at", "")),
                author=str(data.get("author", "")),
                hand_version=data.get("hand_version"),
                handedness=str(data.get("handedness", "right")),
                fingertips=bool(fit.get("fingertips", False)),
                weight=float(fit.get("weight", 0.0)),
                regularization=float(fit.get("regularization", 0.0)),
                tip_scale=fit.get("tip_scale"),
                joint_names=list(data.get("joint_names", [])),
                actuator_names=list(data.get("actuator_names", [])),
                note=str(data.get("note", "")),
                auto_options=None if fit.get("auto") is None else dict(fit["auto"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, RetargetError):
                raise
            raise RetargetError(f"malformed calibration file: {exc}", code="calibration") from None

    @classmethod
    def from_json(cls, text: str) -> Calibration:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RetargetError(f"calibration file is not valid JSON ({exc.msg})", code="calibration") from None
        return cls.from_dict(data)


# -- fitting ---------------------------------------------------------------------------------------------------------
def _design(X: np.ndarray) -> np.ndarray:
    """``[X, 1]``: the affine design matrix, ``(S, h + 1)``."""
    return np.hstack([X, np.ones((X.shape[0], 1))])


def _check_rank(finger: str, block: FingerBlock, X: np.ndarray, regularization: float) -> None:
    h = len(block.human)
    if regularization > 0:
        return
    if X.shape[0] < h + 1:
        raise RetargetError(
            f"finger {finger}: {X.shape[0]} samples set all of {block.robot}, but fitting W ({len(block.robot)}x{h}) "
            f"and b needs at least {h + 1} samples with different postures (or use a regularization)",
            code="too_few_samples",
        )
    A = _design(X)
    if np.linalg.matrix_rank(A, tol=1e-9 * max(1.0, float(np.abs(A).max()))) < h + 1:
        constant = [block.human[k] for k in range(h) if np.ptp(X[:, k]) < 1e-9]
        why = f"the human angles {constant} do not vary" if constant else "the human angles are linearly dependent"
        raise RetargetError(
            f"finger {finger}: singular samples, {why} over the {X.shape[0]} samples; record postures that move every "
            f"mapped human joint, or use a regularization",
            code="singular",
        )


def _solve_block(
    finger: str,
    block: FingerBlock,
    X_fit: np.ndarray,
    Y_fit: np.ndarray,
    X_all: np.ndarray,
    limits: np.ndarray,
    regularization: float,
    tip_term: tuple[TipFK, TipJac | None, np.ndarray, np.ndarray, float] | None,
) -> tuple[np.ndarray, bool]:
    """Parameters ``P`` ``(r, h + 1)`` = ``[W_f | b_f]`` and whether the limit constraints were active."""
    r, h = len(block.robot), len(block.human)
    A = _design(X_fit)
    A_all = _design(X_all)
    P0 = np.hstack([block.W, block.b[:, None]])
    lam = float(regularization)
    if lam > 0:
        A_ls = np.vstack([A, np.sqrt(lam) * np.eye(h + 1)])
        Y_ls = np.vstack([Y_fit, np.sqrt(lam) * P0.T])
    else:
        A_ls, Y_ls = A, Y_fit
    P = np.linalg.lstsq(A_ls, Y_ls, rcond=None)[0].T  # (r, h + 1)
    lo, hi = limits[:, 0], limits[:, 1]
    out = A_all @ P.T
    feasible = bool(np.all(out >= lo - 1e-9) and np.all(out <= hi + 1e-9))
    if feasible and tip_term is None:
        return P, False

    S = max(1, A.shape[0])
    G = A_ls.T @ A_ls / S  # normal equations of the joint term, scaled per sample
    c = A_ls.T @ Y_ls / S

    def joint_cost(p: np.ndarray) -> tuple[float, np.ndarray]:
        Pm = p.reshape(r, h + 1)
        R = Pm @ G - c.T  # gradient / 2 per row
        value = float(np.sum(Pm * (Pm @ G)) - 2.0 * np.sum(Pm * c.T))
        return value, 2.0 * R.ravel()

    if tip_term is not None:
        tip_fk, tip_jac, X_tip, targets_mm, weight = tip_term
        A_tip = _design(X_tip)
        St = max(1, A_tip.shape[0])

        def cost(p: np.ndarray) -> float:
            value, _ = joint_cost(p)
            theta = np.clip(A_tip @ p.reshape(r, h + 1).T, lo, hi)
            d = tip_fk(finger, block.robot, theta) * 1000.0 - targets_mm
            return value + weight * float(np.sum(d * d)) / St

        def cost_and_grad(p: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = joint_cost(p)
            raw = A_tip @ p.reshape(r, h + 1).T
            theta = np.clip(raw, lo, hi)
            # tip_jac is not None: cost_and_grad is used only in its branch below (a closure loses the narrowing)
            pos, jac = tip_jac(finger, block.robot, theta)  # type: ignore[misc]  # (St, 3), (St, 3, r)
            d = pos * 1000.0 - targets_mm
            g_theta = 2.0 * weight / St * 1000.0 * np.einsum("sc,scj->sj", d, jac)
            g_theta *= (raw > lo) & (raw < hi)  # a clipped output does not move
            return value + weight * float(np.sum(d * d)) / St, grad + (g_theta.T @ A_tip).ravel()

        # scipy's minimize: fun -> value with jac a gradient function or None, or fun -> (value, gradient) with
        # jac=True
        fun: Callable[[np.ndarray], float | tuple[float, np.ndarray]]
        jac: Callable[[np.ndarray], np.ndarray] | bool | None
        if tip_jac is None:
            fun, jac = cost, None  # finite differences through the FK
        else:
            fun, jac = cost_and_grad, True
    else:

        def fun(p: np.ndarray) -> float:
            return joint_cost(p)[0]

        def jac(p: np.ndarray) -> np.ndarray:
            return joint_cost(p)[1]

    # lo <= A_all P^T <= hi, as A_all P^T - lo >= 0 and hi - A_all P^T >= 0; p = vec(P) row-major (r rows of h + 1)
    n_all = A_all.shape[0]
    eye_r = np.eye(r)
    D = np.kron(eye_r, A_all)  # (r * n_all, r * (h + 1)): stacked per robot joint
    lo_v = np.repeat(lo, n_all)
    hi_v = np.repeat(hi, n_all)
    constraints = [
        {"type": "ineq", "fun": lambda p: D @ p - lo_v, "jac": lambda p: D},
        {"type": "ineq", "fun": lambda p: hi_v - D @ p, "jac": lambda p: -D},
    ]
    start = P if feasible else _feasible_start(P, A_all, lo, hi)
    res = minimize(fun, start.ravel(), jac=jac, constraints=constraints, method="SLSQP",
                   options={"maxiter": 500, "ftol": 1e-12})
    P_new = res.x.reshape(r, h + 1)
    slack = np.concatenate([D @ res.x - lo_v, hi_v - D @ res.x]) if np.all(np.isfinite(res.x)) else np.array([-1.0])
    if slack.min() < -1e-6:
        raise RetargetError(
            f"finger {finger}: the constrained fit did not converge ({res.message}); check the samples for "
            f"contradictory postures or use a regularization",
            code="singular",
        )
    return P_new, bool(not feasible or slack.min() < 1e-7)


def _feasible_start(P: np.ndarray, A_all: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Shrink the least-squares block towards the constant mid-range mapping until every output is inside limits."""
    mid = 0.5 * (lo + hi)
    P_mid = np.zeros_like(P)
    P_mid[:, -1] = mid
    for t in np.linspace(1.0, 0.0, 41):
        Pt: NDArray[np.float64] = t * P + (1 - t) * P_mid
        out = A_all @ Pt.T
        if np.all(out >= lo - 1e-12) and np.all(out <= hi + 1e-12):
            return Pt
    return P_mid


def human_fingertips(samples: CalibrationSamples, palm_size: float | None = None) -> np.ndarray:
    """Human fingertips ``(S, 5, 3)`` metres in the human palm frame from the biomimetic FK of ``samples.human``.

    The palm size is the K2J one of each sample's keypoints when the samples have keypoints, else ``palm_size``.
    """

    S = len(samples)
    angles = np.nan_to_num(samples.human)
    if samples.keypoints is not None:
        sizes = k2j(samples.keypoints, handedness=samples.handedness).palm_size
    else:
        if palm_size is None:
            raise RetargetError(
                "human fingertip targets need keypoints in the samples or a human palm size", code="samples_format"
            )
        sizes = np.full(S, float(palm_size))
    R = np.broadcast_to(np.eye(3), (S, 3, 3)).copy()
    T = np.zeros((S, 3))
    points = human_model.forward_kinematics(angles, R, T, sizes)
    return points[:, [4, 8, 12, 16, 20], :]


def _tip_targets(
    samples: CalibrationSamples,
    fingers: list[str],
    robot_rows: dict[str, np.ndarray],
    tip_fk: TipFK,
    blocks: Mapping[str, FingerBlock],
    human_palm_size: float | None,
) -> tuple[dict[str, np.ndarray], float | None]:
    """Fingertip targets ``finger -> (S, 3)`` metres (NaN rows = none) and the human-to-robot size ratio used."""
    targets = {f: np.full((len(samples), 3), np.nan) for f in fingers}
    need_human = False
    for f in fingers:
        given = samples.fingertips.get(f)
        if given is not None:
            targets[f][:] = given
        if given is None or not np.all(np.isfinite(given)):
            need_human = True
    scale = None
    if not need_human:
        return targets, scale
    if samples.keypoints is None and human_palm_size is None:
        return targets, scale
    human = human_fingertips(samples, human_palm_size)
    # One similarity scale human -> robot, fitted at the admin-set robot targets: s = <p_r, p_h> / <p_h, p_h>.
    num = den = 0.0
    for f in fingers:
        rows = robot_rows[f]
        if rows.size == 0:
            continue
        theta = samples.robot_columns(blocks[f].robot)[rows]
        p_r = tip_fk(f, blocks[f].robot, theta)
        p_h = human[rows, FINGERS.index(f)]
        num += float(np.sum(p_r * p_h))
        den += float(np.sum(p_h * p_h))
    if den <= 0:
        return targets, scale
    scale = num / den
    for f in fingers:
        missing = ~np.all(np.isfinite(targets[f]), axis=1)
        targets[f][missing] = scale * human[missing, FINGERS.index(f)]
    return targets, scale


def fit_calibration(
    desc: Any,
    samples: CalibrationSamples,
    fingertips: bool = False,
    weight: float = DEFAULT_TIP_WEIGHT,
    tip_fk: TipFK | None = None,
    regularization: float = 0.0,
    tip_jac: TipJac | None = None,
    fingers: list[str] | None = None,
    human_palm_size: float | None = None,
    author: str = "",
    note: str = "",
) -> Calibration:
    """Fit JAM blocks for ``desc`` (a ``HandDescription``) from paired ``samples``; see the module docstring.

    The block structure (which human angles feed which robot joints) is the hand's current one (its ``[mapping.*]``
    blocks, else the default mapping). Fingers whose robot joints no sample sets keep their current block and get no
    residual entry. ``tip_fk`` enables fingertip errors in the report and is required with ``fingertips=True``;
    ``tip_jac`` (fingertip and its Jacobian ``(S, 3, r)``, e.g. ``RobotFK.tip_fk_jac``) gives the optimiser exact
    gradients instead of finite differences.
    """
    if fingertips and tip_fk is None:
        raise RetargetError("fingertips=True needs a robot fingertip FK (server.sim.fk)", code="calibration")
    if weight < 0 or regularization < 0:
        raise RetargetError("weight and regularization must be >= 0", code="calibration")
    samples.check_against(desc.joint_names, desc.limits, getattr(desc, "name", ""))
    current = JointMapping.from_description(desc)
    index = {n: i for i, n in enumerate(desc.joint_names)}
    limits_all = np.asarray(desc.limits, dtype=float)
    chosen = [f for f in current.blocks if fingers is None or f in fingers]
    if fingers is not None:
        unknown = [f for f in fingers if f not in current.blocks]
        if unknown:
            raise RetargetError(f"hand {desc.name!r} has no mapped fingers {unknown}", code="unknown_joint")

    rows_fit: dict[str, np.ndarray] = {}
    for f in chosen:
        block = current.blocks[f]
        cols = [HUMAN_INDEX[h] for h in block.human]
        X = samples.human[:, cols]
        Y = samples.robot_columns(block.robot)
        rows_fit[f] = np.flatnonzero(np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1))
    fitted = [f for f in chosen if rows_fit[f].size > 0]
    if not fitted:
        raise RetargetError(
            f"no sample sets all the robot joints of any mapped finger of {desc.name!r} "
            f"(mapped: { {f: current.blocks[f].robot for f in chosen} })",
            code="too_few_samples",
        )

    targets: dict[str, np.ndarray] = {}
    tip_scale = None
    if tip_fk is not None:
        targets, tip_scale = _tip_targets(samples, fitted, rows_fit, tip_fk, current.blocks, human_palm_size)
        if fingertips and not any(np.any(np.all(np.isfinite(t), axis=1)) for t in targets.values()):
            raise RetargetError(
                "fingertips=True but the samples give no fingertip targets and no keypoints (or human palm size) "
                "for the human fingertips",
                code="samples_format",
            )

    blocks = dict(current.blocks)
    residuals: dict[str, FingerFit] = {}
    for f in fitted:
        block = current.blocks[f]
        cols = [HUMAN_INDEX[h] for h in block.human]
        X_all_raw = samples.human[:, cols]
        X_all = np.unique(X_all_raw[np.all(np.isfinite(X_all_raw), axis=1)], axis=0)  # a repeated posture: one limit row
        rows = rows_fit[f]
        # numpy's ix_ stub wants index arrays of one dtype; a list of ints is fine
        X, Y = samples.human[np.ix_(rows, cols)], samples.robot_columns(block.robot)[rows]  # type: ignore[arg-type]
        _check_rank(f, block, X, regularization)
        limits = limits_all[[index[r] for r in block.robot]]
        tip_term = None
        tip_rows = np.zeros(0, dtype=int)
        if tip_fk is not None and f in targets:
            ok = np.all(np.isfinite(targets[f]), axis=1) & np.all(np.isfinite(X_all_raw), axis=1)
            tip_rows = np.flatnonzero(ok)
            if fingertips and tip_rows.size:
                tip_term = (tip_fk, tip_jac, X_all_raw[tip_rows], targets[f][tip_rows] * 1000.0, float(weight))
        P, active = _solve_block(f, block, X, Y, X_all, limits, regularization, tip_term)
        new = FingerBlock(human=block.human, robot=block.robot, W=P[:, :-1], b=P[:, -1])
        blocks[f] = new
        pred = np.clip(_design(X) @ P.T, limits[:, 0], limits[:, 1])
        err = pred - Y
        fit = FingerFit(
            samples=int(rows.size),
            joint_rms=float(np.sqrt(np.mean(err**2))),
            joint_max=float(np.max(np.abs(err))),
            limits_active=bool(active),
        )
        if tip_fk is not None and tip_rows.size:
            theta_tip = np.clip(_design(X_all_raw[tip_rows]) @ P.T, limits[:, 0], limits[:, 1])
            d = np.linalg.norm(tip_fk(f, block.robot, theta_tip) - targets[f][tip_rows], axis=1) * 1000.0
            fit.fingertip_mm = float(np.mean(d))
            fit.fingertip_max_mm = float(np.max(d))
        residuals[f] = fit

    return Calibration(
        hand=calibration_hand(desc),
        blocks=blocks,
        J=np.asarray(desc.coupling, dtype=float).copy(),
        residuals=residuals,
        sample_count=len(samples),
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        author=author,
        hand_version=getattr(desc, "version", None),
        handedness=str(getattr(desc, "handedness", "right")),
        fingertips=bool(fingertips),
        weight=float(weight) if fingertips else 0.0,
        regularization=float(regularization),
        tip_scale=tip_scale,
        joint_names=list(desc.joint_names),
        actuator_names=list(desc.actuator_names),
        note=note,
    )


def evaluate_calibration(
    desc: Any,
    samples: CalibrationSamples,
    calibration: Calibration | None = None,
    tip_fk: TipFK | None = None,
    human_palm_size: float | None = None,
) -> dict[str, FingerFit]:
    """How well ``calibration`` (None: the description's own blocks) maps ``samples`` it was not fitted on: per finger
    the joint RMS / max error of ``clip(W x + b)`` against the robot targets and, with ``tip_fk``, the fingertip error
    in mm against the samples' fingertip targets (measured, else the scaled human fingertips). ``limits_active`` says
    whether any mapped output sits on a joint limit."""
    samples.check_against(desc.joint_names, desc.limits, getattr(desc, "name", ""))
    jam = JointMapping.from_description(desc, calibration)
    index = {n: i for i, n in enumerate(desc.joint_names)}
    rows_by: dict[str, np.ndarray] = {}
    for f, block in jam.blocks.items():
        cols = [HUMAN_INDEX[h] for h in block.human]
        ok = np.all(np.isfinite(samples.human[:, cols]), axis=1)
        ok &= np.all(np.isfinite(samples.robot_columns(block.robot)), axis=1)
        if ok.any():
            rows_by[f] = np.flatnonzero(ok)
    if not rows_by:
        raise RetargetError("no sample sets all the robot joints of any mapped finger", code="too_few_samples")
    targets: dict[str, np.ndarray] = {}
    if tip_fk is not None:
        targets, _ = _tip_targets(samples, list(rows_by), rows_by, tip_fk, jam.blocks, human_palm_size)
    report: dict[str, FingerFit] = {}
    for f, rows in rows_by.items():
        block = jam.blocks[f]
        cols = [HUMAN_INDEX[h] for h in block.human]
        limits = np.asarray(desc.limits, dtype=float)[[index[r] for r in block.robot]]
        # numpy's ix_ stub wants index arrays of one dtype; a list of ints is fine
        raw = samples.human[np.ix_(rows, cols)] @ block.W.T + block.b  # type: ignore[arg-type]
        pred = np.clip(raw, limits[:, 0], limits[:, 1])
        err = pred - samples.robot_columns(block.robot)[rows]
        fit = FingerFit(
            samples=int(rows.size),
            joint_rms=float(np.sqrt(np.mean(err**2))),
            joint_max=float(np.max(np.abs(err))),
            limits_active=bool(np.any((raw <= limits[:, 0] + 1e-7) | (raw >= limits[:, 1] - 1e-7))),
        )
        if f in targets:
            ok = np.all(np.isfinite(targets[f][rows]), axis=1)
            if ok.any():
                # tip_fk is not None here: targets has entries only when it was given
                d = np.linalg.norm(tip_fk(f, block.robot, pred[ok]) - targets[f][rows][ok], axis=1) * 1000.0  # type: ignore[misc]
                fit.fingertip_mm, fit.fingertip_max_mm = float(np.mean(d)), float(np.max(d))
        report[f] = fit
    return report


def calibration_hand(desc: Any) -> str:
    """The name calibrations of ``desc`` are stored under: a mirrored variant (``inspire_left``) shares the
    calibrations of the hand it was mirrored from (same joint values, same ``W``, ``b``, ``J``)."""
    return str(getattr(desc, "mirrored_from", None) or desc.name)


# -- the calibration store -------------------------------------------------------------------------------------------
# The database (``annotation_db.queries.calibrations``, the arrays in its file store) is where calibrations live:
# versioned rows, one active per hand. A process that has it open installs it here as the calibration source
# (:func:`use_calibration_source`: ``server.studio.open_studio`` and the ``ufg`` commands do), and every reader
# below that is given no ``store`` folder asks it: the live sessions' ``Retargeter.for_hand(desc)``, the scripted
# grasps of the generator and the lift test, the viewer. Without a source (a process with no database: the
# generator's spawned workers, a bare library call) they read the files: the export/import form, and the snapshot
# the studio writes from the database for such processes (``server.studio.calibrations``). Nothing here imports
# the database: the source is passed in.
class CalibrationSource(Protocol):
    """Where the calibrations of a process come from (``server.studio.calibrations.CalibrationBook``)."""

    def versions(self, hand: str) -> list[int]: ...

    def active_version(self, hand: str) -> int: ...

    def load(self, hand: str, version: int) -> Calibration: ...


_SOURCE: CalibrationSource | None = None


def use_calibration_source(source: CalibrationSource | None) -> CalibrationSource | None:
    """Make ``source`` this process's calibrations (None: back to the files); returns the previous one."""
    global _SOURCE
    previous, _SOURCE = _SOURCE, source
    return previous


def calibration_source() -> CalibrationSource | None:
    """The installed source (None: the files)."""
    return _SOURCE


def _store(store: str | Path | None) -> Path:
    if store is not None:
        return Path(store)

    return get_settings().calibration_store


def _hand_dir(hand: str, store: str | Path | None) -> Path:
    if not hand or "/" in hand or "\\" in hand or hand.startswith("."):
        raise RetargetError(f"invalid hand name {hand!r}", code="calibration")
    return _store(store) / hand


def list_calibrations(hand: str, store: str | Path | None = None) -> list[int]:
    """Saved calibration versions of ``hand``, ascending (the installed source's when no ``store`` is given)."""
    if store is None and _SOURCE is not None:
        return _SOURCE.versions(hand)
    folder = _hand_dir(hand, store)
    if not folder.is_dir():
        return []
    versions = []
    for p in folder.glob("v*.json"):
        if p.stem[1:].isdigit():
            versions.append(int(p.stem[1:]))
    return sorted(versions)


def save_calibration(calibration: Calibration, store: str | Path | None = None) -> Calibration:
    """Write ``calibration`` as the next version ``v<N>.json`` of its hand (never overwrites); returns it with
    ``version`` set."""
    folder = _hand_dir(calibration.hand, store)
    folder.mkdir(parents=True, exist_ok=True)
    version = (list_calibrations(calibration.hand, store) or [0])[-1] + 1
    while True:
        calibration.version = version
        path = folder / f"v{version}.json"
        try:
            with open(path, "x") as fh:
                fh.write(calibration.to_json())
            return calibration
        except FileExistsError:
            version += 1


def write_calibration(calibration: Calibration, store: str | Path | None = None) -> Path:
    """Write ``calibration`` as exactly ``v<version>.json`` of its hand (the version the database gave it; >= 1).
    The same calibration again is a no-op; another one already under that version is refused (code
    ``calibration``), so a file is never overwritten."""
    version = int(calibration.version)
    if version < 1:
        raise RetargetError("a calibration file needs a version >= 1", code="calibration")
    folder = _hand_dir(calibration.hand, store)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"v{version}.json"
    try:
        with open(path, "x") as fh:
            fh.write(calibration.to_json())
    except FileExistsError:
        there = Calibration.from_json(path.read_text())
        there.version = version
        if there.to_dict() != calibration.to_dict():
            raise RetargetError(f"{path} holds another calibration of {calibration.hand!r} version {version}",
                                code="calibration") from None  # fmt: skip
    return path


def load_calibration(hand: str, version: int, store: str | Path | None = None) -> Calibration:
    """Version ``version`` of ``hand`` (the installed source's when no ``store`` is given)."""
    if store is None and _SOURCE is not None:
        return _SOURCE.load(hand, int(version))
    path = _hand_dir(hand, store) / f"v{int(version)}.json"
    if not path.is_file():
        have = list_calibrations(hand, store)
        raise CalibrationNotFoundError(f"hand {hand!r} has no calibration version {version} (versions: {have or 'none'})")
    calibration = Calibration.from_json(path.read_text())
    if calibration.hand != hand:
        raise RetargetError(f"{path} is a calibration of {calibration.hand!r}, not {hand!r}", code="calibration")
    calibration.version = int(version)
    return calibration


def chosen_version(hand: str, store: str | Path | None = None) -> int | None:
    """The version ``active.json`` names (0 included), or None when none was ever written: the database tells a
    cache that never chose from one that chose the description's own mapping by it."""
    if not (_hand_dir(hand, store) / "active.json").is_file():
        return None
    return active_version(hand, store)


def active_version(hand: str, store: str | Path | None = None) -> int:
    """The active calibration version of ``hand`` (0 = the description's own mapping; the installed source's when
    no ``store`` is given)."""
    if store is None and _SOURCE is not None:
        return _SOURCE.active_version(hand)
    path = _hand_dir(hand, store) / "active.json"
    if not path.is_file():
        return 0
    try:
        return int(json.loads(path.read_text())["version"])
    except (ValueError, KeyError, TypeError):
        raise RetargetError(f"{path} is corrupt: expected {{\"version\": N}}", code="calibration") from None


def activate_calibration(hand: str, version: int, store: str | Path | None = None, by: str = "") -> int:
    """Make ``version`` the active calibration of ``hand`` (0 = back to the description's mapping)."""
    version = int(version)
    if version < 0:
        raise RetargetError("calibration versions are >= 0", code="calibration")
    if version > 0:
        load_calibration(hand, version, store)  # must exist and parse
    folder = _hand_dir(hand, store)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".active.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"version": version, "activated_at": datetime.now(UTC).isoformat(
        timespec="seconds"), "by": by}) + "\n")
    tmp.replace(folder / "active.json")
    return version


def active_calibration(hand: str, store: str | Path | None = None) -> Calibration | None:
    """The active calibration of ``hand``, or None when the description's own mapping is in use."""
    version = active_version(hand, store)
    return load_calibration(hand, version, store) if version > 0 else None


def refuse_other_hand(calibration: Any, desc: Any) -> None:
    """Raise (code ``wrong_hand``) when ``calibration`` was fitted for another hand than ``desc`` (a mirrored
    ``<hand>_left`` shares its source hand's calibrations)."""
    fitted_for = str(getattr(calibration, "hand", "") or "")
    if fitted_for and fitted_for != calibration_hand(desc):
        raise RetargetError(
            f"calibration v{getattr(calibration, 'version', 0)} was fitted for hand {fitted_for!r}, not "
            f"{calibration_hand(desc)!r}: fit one for this hand (ufg calibrate auto {desc.name})",
            code="wrong_hand",
        )


def check_calibration(calibration: Calibration, desc: Any) -> list[str]:
    """Problems applying ``calibration`` to ``desc``: raises on another hand's calibration and on unknown joints;
    returns warnings (e.g. the hand description changed since the fit)."""
    refuse_other_hand(calibration, desc)
    JointMapping.from_blocks(desc.joint_names, desc.limits, calibration.blocks)
    warnings = []
    if calibration.hand_version is not None and calibration.hand_version != getattr(desc, "version", None):
        warnings.append(
            f"calibration v{calibration.version} was fitted on {calibration.hand} description version "
            f"{calibration.hand_version}, the hand is now version {getattr(desc, 'version', None)}"
        )
    if calibration.J is not None and np.asarray(calibration.J).shape != np.asarray(desc.coupling).shape:
        raise RetargetError(
            f"calibration J has shape {np.asarray(calibration.J).shape}, the hand's coupling "
            f"{np.asarray(desc.coupling).shape}",
            code="coupling",
        )
    return warnings


__all__ = [
    "FINGERS",
    "Calibration",
    "CalibrationSource",
    "FingerFit",
    "activate_calibration",
    "active_calibration",
    "active_version",
    "calibration_hand",
    "calibration_source",
    "check_calibration",
    "evaluate_calibration",
    "fit_calibration",
    "human_fingertips",
    "list_calibrations",
    "load_calibration",
    "refuse_other_hand",
    "save_calibration",
    "use_calibration_source",
]
