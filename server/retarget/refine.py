"""The optional per-frame fingertip refinement after JAM + RTJ, and its pinch closure.

:class:`FingertipRefiner` takes RTJ's actuator commands ``u`` and the human fingertips of the same frame (hand
sizes, K2J's palm frame) and moves the finger actuators a few projected Levenberg-Marquardt steps on the
fingertip-geometry objective of the auto-calibration (``server.retarget.auto.TipObjective``: thumb-finger
distances, weighted up as the human's close, thumb-finger vectors, fingertip directions and closures from the palm
centre, a ridge towards JAM's answer), inside the actuator ranges. A step is kept only if it lowers the objective,
so the result is never worse than the JAM answer it started from. Off by default, chosen per session.

The residual is written for the hot path (:class:`FastResidual`): one fingertip FK call per step, positions only
for a candidate (``fk.tips_pos`` where the FK has it), the Jacobians only at a kept one, reusing its kinematics
(``fk.tips_jac``), the thumb-finger vectors and the fingertips stacked into one array of rows (a constant
selection matrix), every norm, direction and Jacobian row computed in one vectorised pass, already in actuator
space (``J`` folded in), with no loop over fingers; a frame with no thumb-finger pair near a pinch skips the pinch
closure's arithmetic, and no Jacobian is computed after the last step.

**Pinch closure.** MediaPipe's tip keypoints sit at the nails' ends, so a human pinch whose pads touch still reads
0.15-0.3 hand sizes between thumb and fingertip (the recording's closest thumb-index approach is 0.159), while a
robot's fingertip sites touch at a few hundredths. Matched literally the robot's pinch would stay open. With
``closure=True`` (the default) the refinement's distance target for each thumb-finger pair is
:func:`pinch_closure` of the human's: unchanged above :data:`CLOSE_START`, blended smoothly (a smoothstep in the
human distance) towards :data:`CONTACT` below it, fully at contact at :data:`CLOSE_FULL` and closer. The thumb-finger
vector target is scaled to the same length, so both terms pull the same way. A pinch therefore closes beyond the
human's reading, by design (docs/calibration.md, "Pinch closure").

Pure numpy; the FK is any object with ``tips``, ``hand_size`` and ``tips_jac`` (optionally ``tips_pos``), e.g.
``server.sim.fk.RobotFK``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dposv

from server.retarget.auto import AutoOptions, _finger_actuators
from server.retarget.mapping import FINGERS

CLOSE_START = 0.26
"""Human thumb-finger tip distance (hand sizes) below which the pinch closure starts pulling the robot's pair
together (the recording's pinch frames, thumb-index below 0.40, read 0.16-0.40, mean 0.30)."""
CLOSE_FULL = 0.16
"""Human thumb-finger distance at and below which the robot's target is :data:`CONTACT` (the recording's closest)."""
CONTACT = 0.04
"""The robot's thumb-finger target distance at full closure, hand sizes (tip sites a few millimetres apart)."""


def pinch_closure(dh: np.ndarray, start: float = CLOSE_START, full: float = CLOSE_FULL,
                  contact: float = CONTACT) -> NDArray[np.float64]:
    """The robot's thumb-finger target distance for the human's ``dh`` (hand sizes): ``dh`` above ``start``;
    below it ``(1 - s) dh + s contact`` with ``s`` the smoothstep from 0 at ``start`` to 1 at ``full`` (C1, and
    monotone in ``dh`` for these constants)."""
    dh = np.asarray(dh, dtype=float)
    x = np.minimum(np.maximum((start - dh) * (1.0 / (start - full)), 0.0), 1.0)
    s = x * x * (3.0 - 2.0 * x)
    out: NDArray[np.float64] = (1.0 - s) * dh + s * contact
    return out


def _spd_solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    """``A x = b`` for a small symmetric positive definite ``A`` (LAPACK's Cholesky ``dposv``: a fraction of
    ``np.linalg.solve``'s call overhead at this size): ``(x, info)``, ``info != 0`` when ``A`` is not SPD."""
    _, x, info = dposv(A, b, overwrite_a=True, overwrite_b=False)
    return x, int(info)


class FastResidual:
    """The refinement's fingertip residual and its Jacobian in actuator space, vectorised (module docstring).

    Rows of ``Q = M P`` (``P`` the robot tips ``(k, 3)`` in hand sizes): the ``K`` thumb-finger vectors, then the
    ``k`` fingertips. Residual, in this order: the weighted norms of every row against their targets (thumb-finger
    distances, fingertip closures), ``w_vector`` times the thumb-finger vectors against the human's, ``w_direction``
    times the fingertip directions against the human's. The ridge towards JAM's answer (``ridge`` per radian of joint
    motion) is quadratic in ``u`` and enters the normal equations as the constant ``R = ridge^2 Jm^T Jm``."""

    def __init__(self, fk: Any, J: np.ndarray, movable: np.ndarray, options: AutoOptions | None = None,
                 ridge: float = 0.05, closure: bool = True) -> None:
        self.fk = fk
        self.options = o = options or AutoOptions()
        self.fingers = list(fk.tips)
        k = len(self.fingers)
        self.thumb = self.fingers.index("thumb") if "thumb" in self.fingers else None
        others = [i for i, f in enumerate(self.fingers) if f != "thumb"] if self.thumb is not None else []
        self.K = K = len(others)
        self.k = k
        M = np.zeros((K + k, k))
        for row, i in enumerate(others):
            M[row, self.thumb] = 1.0
            M[row, i] = -1.0
        M[K:] = np.eye(k)
        self.M = M
        self.Ms = M / float(fk.hand_size)  # metres -> hand sizes folded in
        self.rows = [FINGERS.index(f) for f in self.fingers]
        self.J = np.asarray(J, dtype=float)
        self.idx = np.flatnonzero(movable)
        self.Jm = np.ascontiguousarray(self.J[:, self.idx])  # d theta / d u_movable
        self.ridge = float(ridge)
        self.R = self.ridge**2 * (self.Jm.T @ self.Jm)
        self.closure = bool(closure)
        self.wv, self.wd, self.wc = float(o.w_vector), float(o.w_direction), float(o.w_closure)
        self.size = 4 * K + 4 * k  # residual rows: K + k norms, 3K vectors, 3k directions
        self._tips_pos = getattr(fk, "tips_pos", None)
        self._reorder = self.rows != list(range(5))
        self._w_rows = np.empty((1, self.size))  # the weights of every row but the distances (set per frame)
        self._w_rows[0, K : K + k] = self.wc
        self._w_rows[0, K + k : 4 * K + k] = self.wv
        self._w_rows[0, 4 * K + k :] = self.wd

    def prepare(self, human: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-row weights and weighted targets of human tips ``(T, 5, 3)`` (hand sizes), all frames at once:
        ``(w (T, R), w * target (T, R))`` over the rows of the residual (class docstring)."""
        H = np.asarray(human, dtype=float).reshape(-1, 5, 3)
        if self._reorder:
            H = H[:, self.rows]
        T, K, k = H.shape[0], self.K, self.k
        Qh = np.matmul(self.M, H)  # (T, K + k, 3)
        nh = np.sqrt(np.einsum("trc,trc->tr", Qh, Qh)) + 1e-9
        dh = nh[:, :K]
        o = self.options
        # the pinch closure moves only pairs closer than CLOSE_START: a frame without one keeps the human's targets
        close = self.closure and K > 0 and float(dh.min()) < CLOSE_START
        target = pinch_closure(dh) if close else dh
        w = np.repeat(self._w_rows, T, axis=0)
        w[:, :K] = o.w_distance + o.w_pinch * np.exp(-dh * 5.0)
        t = np.empty((T, self.size))
        t[:, :K] = target
        t[:, K : K + k] = nh[:, K:]
        t[:, K + k : 4 * K + k] = (Qh[:, :K] * (target / dh)[..., None] if close else Qh[:, :K]).reshape(T, -1)
        t[:, 4 * K + k :] = (Qh[:, K:] / nh[:, K:, None]).reshape(T, -1)
        t *= w
        return w, t

    def __call__(self, u: np.ndarray, w: np.ndarray, wt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At actuator commands ``u`` ``(m,)`` against one frame's prepared ``(w, w * target)``: ``(residual, its
        Jacobian w.r.t. the movable actuators, theta = J u)`` (the ridge is not in them: class docstring)."""
        r, state = self.evaluate(u, w, wt)
        return r, self.jacobian(state, w), state[0]

    def evaluate(self, u: np.ndarray, w: np.ndarray, wt: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """The residual at ``u`` (one fingertip FK call, positions only when the FK has ``tips_pos``) and what
        :meth:`jacobian` needs of it."""
        theta = self.J @ u
        pos = self._pos(theta)
        Q = self.Ms @ pos  # (K + k, 3) hand sizes
        nq = np.sqrt(np.einsum("rc,rc->r", Q, Q)) + 1e-9
        buf = np.empty(self.size)
        K, k = self.K, self.k
        buf[: K + k] = nq
        buf[K + k : 4 * K + k] = Q[:K].ravel()
        U = Q / nq[:, None]
        buf[4 * K + k :] = U[K:].ravel()
        buf *= w
        buf -= wt
        return buf, (theta, nq, U)

    def _pos(self, theta: np.ndarray) -> np.ndarray:
        pos: np.ndarray = self._tips_pos(theta) if self._tips_pos is not None else self.fk.tips_jac(theta)[0]
        return pos

    def jacobian(self, state: tuple[np.ndarray, ...], w: np.ndarray) -> np.ndarray:
        """The residual's Jacobian w.r.t. the movable actuators ``(rows, m')`` at :meth:`evaluate`'s state (the FK's
        Jacobians at that ``theta``; ``server.sim.fk.RobotFK`` reuses the kinematics :meth:`evaluate` ran)."""
        theta, nq, U = state
        jac = self.fk.tips_jac(theta)[1]
        K, k = self.K, self.k
        JQ3 = (self.Ms @ (jac.reshape(3 * k, -1) @ self.Jm).reshape(k, -1)).reshape(K + k, 3, -1)
        G = np.einsum("rc,rcm->rm", U, JQ3)  # d|q| / du, (K + k, m')
        Jr = np.empty((self.size, JQ3.shape[-1]))
        Jr[: K + k] = G
        Jr[K + k : 4 * K + k] = JQ3[:K].reshape(3 * K, -1)
        Jr[4 * K + k :] = ((JQ3[K:] - U[K:, :, None] * G[K:, None, :]) / nq[K:, None, None]).reshape(3 * k, -1)
        Jr *= w[:, None]
        return Jr


class FingertipRefiner:
    """Optional per-frame refinement after JAM + RTJ (module docstring): at most ``steps`` projected
    Levenberg-Marquardt steps of the fingertip objective from RTJ's actuator commands, inside the actuator ranges,
    each kept only if it lowers the objective (so never worse than JAM's answer), stopping early once a step gains
    less than ``tol`` of the cost; ``closure`` the pinch closure (:func:`pinch_closure`). Only the finger actuators
    move. ``fk`` as for :func:`server.retarget.auto.auto_calibrate`."""

    def __init__(self, desc: Any, fk: Any, steps: int = 2, damping: float = 1e-2, ridge: float = 0.05,
                 options: AutoOptions | None = None, closure: bool = True, tol: float = 0.05) -> None:
        self.J = np.asarray(desc.coupling, dtype=float)
        self.ranges = np.asarray(desc.actuator_ranges, dtype=float)
        self.movable = _finger_actuators(desc)
        self.residual = FastResidual(fk, self.J, self.movable, options, ridge, closure)
        self.idx = self.residual.idx
        self.lo, self.hi = self.ranges[self.idx, 0], self.ranges[self.idx, 1]
        self.steps, self.damping, self.ridge, self.tol = int(steps), float(damping), float(ridge), float(tol)
        self.closure = bool(closure)
        self._eps = np.full(self.idx.size, 1e-6 * float(damping))
        self._ulo, self._uhi = self.ranges[:, 0].copy(), self.ranges[:, 1].copy()
        self.last_steps = 0  # accepted steps of the last frame refined (diagnostics)

    def _refine(self, u0: np.ndarray, w: np.ndarray, wt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.minimum(np.maximum(u0, self._ulo), self._uhi)
        idx, R, res, n = self.idx, self.residual.R, self.residual, self.idx.size
        diag = slice(None, None, n + 1)
        start = u[idx]
        r, state = res.evaluate(u, w, wt)
        theta = state[0]
        cost = float(r @ r)  # the ridge is 0 at the start
        Ju = res.jacobian(state, w)
        JtJ = Ju.T @ Ju
        JtJ += R
        g = Ju.T @ r
        lam = self.damping
        accepted = 0
        for step_no in range(self.steps):
            A = JtJ.copy()
            A.flat[diag] *= 1.0 + lam  # Levenberg-Marquardt: the diagonal scaled by (1 + lambda)
            A.flat[diag] += self._eps
            step, info = _spd_solve(A, g)
            if info != 0:  # not positive definite (cannot happen with eps > 0; kept as a guard): stop here
                break
            moved = np.minimum(np.maximum(u[idx] - step, self.lo), self.hi)
            cand = u.copy()
            cand[idx] = moved
            r2, state2 = res.evaluate(cand, w, wt)
            d = moved - start
            Rd = R @ d
            c2 = float(r2 @ r2) + float(d @ Rd)
            if c2 < cost:  # kept only if it lowers the objective: never worse than JAM's answer
                gain = cost - c2
                u, r, state, theta, cost, lam = cand, r2, state2, state2[0], c2, lam * 0.3
                accepted += 1
                if gain < self.tol * cost or step_no == self.steps - 1:
                    break
                Ju = res.jacobian(state, w)  # fresh: keeping JAM's answer's Jacobian cost Inspire 0.02 hand sizes
                JtJ = Ju.T @ Ju
                JtJ += R
                g = Ju.T @ r + Rd
            else:
                lam *= 10.0
        self.last_steps = accepted
        return theta, u

    def refine(self, u: np.ndarray, human: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``u`` ``(m,)`` RTJ's commands, ``human`` the human tips ``(5, 3)`` in hand sizes -> refined
        ``(theta (n,), u (m,))``."""
        w, wt = self.residual.prepare(human)
        return self._refine(np.asarray(u, dtype=float), w[0], wt[0])

    def refine_frames(self, u: np.ndarray, human: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Refine ``(T, m)`` frames against human tips ``(T, 5, 3)``: ``(theta (T, n), u (T, m))``."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        w, wt = self.residual.prepare(human)
        if u.shape[0] == 1:  # a live session's one frame
            th, out1 = self._refine(u[0], w[0], wt[0])
            return th[None], out1[None]
        theta = np.empty((u.shape[0], self.J.shape[0]))
        out = np.empty_like(u)
        for t in range(u.shape[0]):
            theta[t], out[t] = self._refine(u[t], w[t], wt[t])
        return theta, out

    def cost(self, u: np.ndarray, human: np.ndarray, start: np.ndarray | None = None) -> float:
        """The objective at ``u`` ``(m,)`` against ``human`` ``(5, 3)``, its ridge towards the commands ``start``
        (default ``u``): what a kept step lowers."""
        w, wt = self.residual.prepare(human)
        u = np.asarray(u, dtype=float)
        r, _, _ = self.residual(u, w[0], wt[0])
        d = (u - (u if start is None else np.asarray(start, dtype=float)))[self.idx]
        return float(r @ r) + float(d @ self.residual.R @ d)


__all__ = ["CLOSE_FULL", "CLOSE_START", "CONTACT", "FastResidual", "FingertipRefiner", "pinch_closure"]
