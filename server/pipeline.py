"""The per-frame path of the studio: one keypoint frame -> :class:`FrameResult`.

    keypoints (21, 3) -> K2J (20 human angles theta_HH + palm pose R, T)
                      -> JAM (theta_RH = W theta_HH + b, clipped)      } server.retarget.Retargeter
                      -> RTJ (u = J+ theta_RH, clipped)                 }
                      -> palm placement (keypoint frame -> sim world)     PalmPlacement
                      -> MuJoCo step (six base joints track R, T; actuators track u)   server.sim.SimSession
                      -> hand-object contacts                                          server.sim.contacts
                      -> force closure + epsilon (6-ray cones, mu 0.5)                 server.grasp.quality

It owns no I/O: the API stream, the viewer and ``ufg sim replay`` feed it frames and read its results.

The human palm pose comes in the keypoints' frame (camera, MediaPipe world or wrist frame). :class:`PalmPlacement`
maps it into the sim world near the object: ``R_sim = R_w R_h`` and ``T_sim = offset + scale * R_w (T_h - ref)``.
By default (:meth:`FramePipeline.anchor`) the first valid frame's palm lands on the scripted approach pose for the
hand and object (``server.sim.grasps.approach_pose``), so a recording of a hand closing in front of a camera closes
the robot hand around the object; an annotator can set rotation, offset and scale.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.errors import UserError
from server.grasp.quality import evaluate
from server.grasp.rotations import rotation_exp, rotation_log
from server.retarget import Retargeter
from server.sim.contacts import Contact, contact_arrays, fingers_in_contact, max_penetration
from server.sim.grasps import approach_pose
from server.sim.scene import Scene
from server.sim.session import SimSession, SimState

#: Keypoint frame -> sim world rotations for the frames keypoints come in. ``camera``: OpenCV/MediaPipe image axes
#: (x right, y down, z away from the camera) seen by a camera looking along world +y, so "up" in the image is world
#: +z. ``world`` (MediaPipe world landmarks) uses the same axes; ``wrist`` (a wrist-centred frame) is taken as is.
FRAME_ROTATIONS: dict[str, np.ndarray] = {
    "camera": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "world": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "wrist": np.eye(3),
}


class PlacementError(UserError):
    code = "placement"


@dataclass(frozen=True)
class PalmPlacement:
    """Map a human palm pose (keypoint frame, metres) into the sim world: ``R_sim = rotation @ R_h``,
    ``T_sim = offset + scale * rotation @ (T_h - reference)``.

    ``scale`` shrinks or enlarges the human's hand travel (not the hand); ``reference`` is the human palm position that
    lands on ``offset``.
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    reference: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = np.asarray(self.rotation, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise PlacementError("placement rotation must be a proper 3x3 rotation matrix")
        off = np.asarray(self.offset, dtype=float).reshape(3)
        ref = np.asarray(self.reference, dtype=float).reshape(3)
        if not (np.all(np.isfinite(off)) and np.all(np.isfinite(ref))):
            raise PlacementError("placement offset and reference must be finite")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise PlacementError(f"placement scale must be > 0, got {self.scale}")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "reference", ref)

    def apply(self, palm_R: np.ndarray, palm_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Human palm ``(R (3,3), T (3,))`` in the keypoint frame -> the palm target in the sim world."""
        R = self.rotation @ palm_R
        T = self.offset + self.scale * (self.rotation @ (np.asarray(palm_T) - self.reference))
        return R, T

    @classmethod
    def for_frame(
        cls, frame: str, offset: np.ndarray, reference: np.ndarray | None = None, scale: float = 1.0
    ) -> PalmPlacement:
        """Absolute orientation: the keypoint frame's axes turned into the sim world by :data:`FRAME_ROTATIONS`
        (``camera``/``world``: image up = world up; ``wrist``: as is), ``reference`` (the human palm position,
        default the frame's origin) placed at ``offset``."""
        if frame not in FRAME_ROTATIONS:
            raise PlacementError(f"unknown keypoint frame {frame!r}: use one of {', '.join(FRAME_ROTATIONS)}")
        ref = np.zeros(3) if reference is None else np.asarray(reference, dtype=float)
        return cls(
            rotation=FRAME_ROTATIONS[frame],
            offset=np.asarray(offset, dtype=float),
            scale=scale,
            reference=ref,
        )

    @classmethod
    def anchored(
        cls,
        human_R: np.ndarray,
        human_T: np.ndarray,
        target_R: np.ndarray,
        target_T: np.ndarray,
        scale: float = 1.0,
    ) -> PalmPlacement:
        """The placement that puts the human palm pose ``(human_R, human_T)`` exactly on ``(target_R, target_T)``."""
        R = np.asarray(target_R, dtype=float) @ np.asarray(human_R, dtype=float).T
        return cls(
            rotation=_orthonormal(R), offset=np.asarray(target_T), scale=scale, reference=np.asarray(human_T)
        )

    def to_dict(self) -> dict:
        return {
            "rotation": self.rotation.tolist(),
            "offset": self.offset.tolist(),
            "scale": float(self.scale),
            "reference": self.reference.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PalmPlacement:
        return cls(
            rotation=np.asarray(d.get("rotation", np.eye(3)), dtype=float),
            offset=np.asarray(d.get("offset", np.zeros(3)), dtype=float),
            scale=float(d.get("scale", 1.0)),
            reference=np.asarray(d.get("reference", np.zeros(3)), dtype=float),
        )


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    out = u @ vt
    if np.linalg.det(out) < 0:
        u[:, -1] *= -1
        out = u @ vt
    return out


@dataclass(frozen=True)
class GraspQualitySummary:
    """Force closure of the current contacts (the paper's 6-ray friction cones, ``mu``; wrench torques about the
    object's centre of mass, divided by ``torque_length`` metres) and the Ferrari-Canny epsilon (0 when not closed)."""

    force_closure: bool
    epsilon: float
    n_contacts: int
    torque_length: float
    mu: float
    rays: int
    weakest_direction: np.ndarray | None = field(default=None, compare=False, repr=False)
    support: np.ndarray | None = field(default=None, compare=False, repr=False)  # see GraspQuality.support


@dataclass
class FrameResult:
    """Everything one frame produced. ``ok=False`` with ``error`` when the keypoints were rejected (the sim was not
    stepped, the previous targets still hold). Angles in radians, poses in metres (palm targets in the sim world),
    ``timings_ms`` per stage. ``calibration_version``: the JAM/RTJ calibration that made ``theta``/``u`` (the
    retargeter's, 0 = the hand description's own mapping): store it with any grasp captured from this frame."""

    index: int
    ok: bool
    error: str = ""
    angles: np.ndarray | None = None
    theta: np.ndarray | None = None
    u: np.ndarray | None = None
    residual: float = 0.0
    human_palm_R: np.ndarray | None = None
    human_palm_T: np.ndarray | None = None
    palm_R: np.ndarray | None = None
    palm_T: np.ndarray | None = None
    state: SimState | None = None
    contacts: list[Contact] = field(default_factory=list)
    quality: GraspQualitySummary | None = None
    max_penetration: float = 0.0
    fingers: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    calibration_version: int = 0

    @property
    def force_closure(self) -> bool:
        return bool(self.quality and self.quality.force_closure)

    @property
    def epsilon(self) -> float:
        return float(self.quality.epsilon) if self.quality else 0.0

    def to_dict(self, joint_names: list[str] | None = None, with_contacts: bool = True) -> dict:
        """JSON-ready (one line of ``ufg sim replay --out``)."""
        d: dict[str, Any] = {"frame": self.index, "ok": self.ok}
        if not self.ok:
            d["error"] = self.error
            return d
        assert self.state is not None and self.u is not None and self.theta is not None
        assert self.palm_T is not None and self.palm_R is not None
        d.update(
            {
                "time": self.state.time,
                "force_closure": self.force_closure,
                "epsilon": self.epsilon,
                "n_contacts": len(self.contacts),
                "fingers": self.fingers,
                "max_penetration": self.max_penetration,
                "residual": float(self.residual),
                "calibration_version": int(self.calibration_version),
                "theta": self.theta.tolist(),
                "u": self.u.tolist(),
                "q": self.state.q,
                "palm_target": {"pos": self.palm_T.tolist(), "R": self.palm_R.tolist()},
                "base_pose": self.state.to_dict()["base_pose"],
                "object_pose": self.state.to_dict()["object_pose"],
                "timings_ms": self.timings_ms,
            }
        )
        if self.quality is not None:
            d["torque_length"] = self.quality.torque_length
        if with_contacts:
            d["contacts"] = [c.to_dict() for c in self.contacts]
        return d


def evaluate_contacts(
    scene: Scene,
    session: SimSession,
    contacts: list[Contact],
    mu: float = 0.5,
    rays: int = 6,
    hint: np.ndarray | None = None,
    seeds: np.ndarray | None = None,
) -> GraspQualitySummary:
    """Force closure + epsilon of ``contacts`` about the object's centre of mass, torques over the object's radius,
    friction cones fixed in the object frame (its present orientation), so the value does not change when the whole
    scene turns.

    Uses ``server.grasp.quality.evaluate``; fewer than two contacts can never be force closure and are answered
    without calling it. ``hint``: a wrench direction that may prove "no force closure" with one product (the
    previous frame's ``weakest_direction``; the answer is the same without it). ``seeds``: the previous
    force-closed frame's certifying wrenches, where the hull search starts without the compiled polar search
    (same decision, epsilon to round-off).
    """
    L = float(scene.obj.radius)
    if len(contacts) < 2:
        return GraspQualitySummary(False, 0.0, len(contacts), L, mu, rays)

    pts, nrm, _ = contact_arrays(contacts)
    data = session.data
    q = evaluate(
        pts,
        nrm,
        scene.object_com(data),
        L,
        mu=mu,
        rays=rays,
        object_rotation=scene.object_rotation(data),
        hint=hint,
        seeds=seeds,
    )
    return GraspQualitySummary(
        bool(q.force_closure),
        float(q.epsilon),
        int(q.n_contacts),
        float(q.torque_length),
        float(q.mu),
        int(q.rays),
        q.weakest_direction,
        q.support,
    )


class FramePipeline:
    """K2J -> JAM -> RTJ -> MuJoCo step -> contacts -> force closure, one frame at a time.

    ``scene``: a :class:`server.sim.Scene`; ``retargeter``: a ``server.retarget.Retargeter`` for the scene's hand
    (omitted: ``Retargeter.for_hand(scene.description)``, the store's active calibration and measured joint roles
    for fingers without a mapping block; ``calibration_version`` says which); ``placement``: human palm -> sim world (None = anchor the first
    valid frame on the scripted approach pose, see :meth:`anchor`); ``substeps`` MuJoCo steps per frame;
    ``mu``/``rays`` the friction cone used for force closure; ``quality=False`` skips force closure;
    ``warm_start``: hand each frame's force-closure check the previous frame's separating direction (an open grasp
    often stays open: one product instead of a hull) or, after a force-closed frame, its certifying wrenches (the
    hull search starts there); the decisions are the same either way, epsilon the same to round-off.
    ``blend_frames``: after :meth:`start_at` (a live session put at a stored grasp, a model proposal being fixed),
    the tracked hand takes over over this many frames: palm pose and actuator targets blended from the start pose to
    the tracked ones (slerp / linear, weight ``k / blend_frames`` at the ``k``-th frame) instead of jumping; 0 or 1:
    the first frame is the tracked hand's. Outside a blend a frame pays one comparison for it.
    """

    def __init__(
        self,
        scene: Scene,
        retargeter: Retargeter | None = None,
        placement: PalmPlacement | None = None,
        substeps: int = 8,
        mu: float = 0.5,
        rays: int = 6,
        quality: bool = True,
        handedness: str = "right",
        session: SimSession | None = None,
        warm_start: bool = True,
        blend_frames: int = 8,
    ) -> None:
        if retargeter is None:
            if scene.description is None:
                raise PlacementError("a retargeter is needed for a scene built without a hand description")
            retargeter = Retargeter.for_hand(scene.description)
        self.scene = scene
        self.retargeter = retargeter
        self.placement = placement
        self.substeps = int(substeps)
        self.mu = float(mu)
        self.rays = int(rays)
        self.quality = bool(quality)
        self.handedness = handedness
        self.session = session if session is not None else SimSession(scene)
        self._count = 0
        self._teleported = False
        #: the last frame's direction of no support when it was not in force closure (frames are temporally
        #: coherent, so it often proves the next frame open too: one product instead of a hull; never changes an
        #: answer, see ``server.grasp.closure.closure_of``)
        self._separating: np.ndarray | None = None
        #: the last frame's certifying wrench subset when it was force-closed: the next hull search starts there
        self._support: np.ndarray | None = None
        self.warm_start = bool(warm_start)
        self._approach: tuple[np.ndarray, np.ndarray] | None = None
        if int(blend_frames) < 0:
            raise PlacementError(f"blend_frames must be >= 0, got {blend_frames}")
        self.blend_frames = int(blend_frames)
        #: the pose the tracked hand takes over from (start_at): (R, T, u, frames blended so far); None: no blend
        self._blend: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None

    @property
    def calibration_version(self) -> int:
        """The retargeter's calibration version (0 = the hand description's own mapping)."""
        return int(self.retargeter.calibration_version or 0)

    def anchor(self, human_R: np.ndarray, human_T: np.ndarray, scale: float = 1.0) -> PalmPlacement:
        """Set the placement so this human palm pose lands on the scripted approach pose for the scene's hand and
        object category (palm facing the object, fingers open around it)."""
        target_R, target_T = self.approach()
        self.placement = PalmPlacement.anchored(human_R, human_T, target_R, target_T, scale=scale)
        return self.placement

    def approach(self) -> tuple[np.ndarray, np.ndarray]:
        """The scripted approach pose ``(R, T)`` (``server.sim.grasps.approach_pose``, ~3 ms: a scripted power
        grasp), computed once: call it when the session is created so the first frame does not wait for it."""
        if self._approach is None:
            R, T = approach_pose(self.scene)
            self._approach = (np.array(R, dtype=float), np.array(T, dtype=float))
        return self._approach

    def start_at(self, palm_R: np.ndarray, palm_T: np.ndarray, u: np.ndarray) -> None:
        """The session's hand is at palm ``(palm_R, palm_T)`` (sim world) with actuator targets ``u`` (a stored
        grasp restored into :attr:`session`): the first tracked palm is anchored there (when no placement is set)
        rather than on the scripted approach pose, and the next :attr:`blend_frames` frames blend from it to the
        tracked hand (no teleport on the first frame)."""
        R0 = _orthonormal(np.asarray(palm_R, dtype=float))
        T0 = np.array(palm_T, dtype=float).reshape(3)
        self._approach = (R0, T0)
        self._blend = (R0, T0, np.array(u, dtype=float), 0) if self.blend_frames > 1 else None
        self._teleported = self._blend is not None

    def _blended(self, R: np.ndarray, T: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ``k``-th frame of a blend: ``k / blend_frames`` of the way from the start pose to the tracked one."""
        assert self._blend is not None
        R0, T0, u0, k = self._blend
        k += 1
        self._blend = None if k >= self.blend_frames else (R0, T0, u0, k)
        w = k / self.blend_frames
        if w >= 1.0:
            return R, T, u
        return R0 @ rotation_exp(w * rotation_log(R0.T @ R)), T0 + w * (T - T0), u0 + w * (u - u0)

    def process(
        self, keypoints: np.ndarray, index: int | None = None, handedness: str | None = None
    ) -> FrameResult:
        """One frame ``(21, 3)`` metres. Rejected keypoints give ``ok=False`` (no exception, no step)."""
        idx = self._count if index is None else int(index)
        self._count += 1
        t0 = time.perf_counter()
        try:
            rr = self.retargeter(keypoints, handedness or self.handedness)
        except UserError as exc:
            return FrameResult(
                index=idx, ok=False, error=str(exc), calibration_version=self.calibration_version
            )
        t1 = time.perf_counter()
        hR, hT = rr.palm_R[0], rr.palm_T[0]
        if self.placement is None:
            self.anchor(hR, hT)
        assert self.placement is not None
        R, T = self.placement.apply(hR, hT)
        u = rr.u[0]
        if not self._teleported:
            # the first frame puts the palm there directly instead of flying in from the home pose
            self.session.teleport(R, T, u)
            self._teleported = True
        if self._blend is not None:  # taking over from a stored grasp (start_at): a few frames, then never again
            R, T, u = self._blended(R, T, u)
        state = self.session.step(R, T, u, substeps=self.substeps)
        t2 = time.perf_counter()
        contacts = self.session.contacts()
        t3 = time.perf_counter()
        quality = (
            evaluate_contacts(
                self.scene,
                self.session,
                contacts,
                self.mu,
                self.rays,
                hint=self._separating,
                seeds=self._support,
            )
            if self.quality
            else None
        )
        if self.warm_start and quality is not None and quality.weakest_direction is not None:
            self._separating = None if quality.force_closure else quality.weakest_direction
            self._support = quality.support if quality.force_closure else None
        t4 = time.perf_counter()
        return FrameResult(
            index=idx,
            ok=True,
            angles=rr.angles[0],
            theta=rr.theta[0],
            u=u,
            residual=float(rr.residual[0]),
            human_palm_R=hR,
            human_palm_T=hT,
            palm_R=R,
            palm_T=T,
            state=state,
            contacts=contacts,
            quality=quality,
            max_penetration=max_penetration(contacts),
            fingers=fingers_in_contact(contacts),
            timings_ms={
                "retarget": (t1 - t0) * 1e3,
                "sim": (t2 - t1) * 1e3,
                "contacts": (t3 - t2) * 1e3,
                "quality": (t4 - t3) * 1e3,
                "total": (t4 - t0) * 1e3,
            },
            calibration_version=self.calibration_version,
        )

    def snapshot(self) -> tuple[SimState, list[Contact], GraspQualitySummary]:
        """The session's current ``(state, contacts, quality)``: what a capture stores (force closure and epsilon
        recomputed without the warm start, so they depend on this state alone)."""
        state = self.session.state()
        contacts = self.session.contacts()
        quality = evaluate_contacts(self.scene, self.session, contacts, self.mu, self.rays)
        return state, contacts, quality

    def run(self, frames: Iterable[np.ndarray]) -> Iterator[FrameResult]:
        """Process a sequence of ``(21, 3)`` frames in order."""
        for i, kp in enumerate(frames):
            yield self.process(kp, index=i)


@dataclass(frozen=True)
class ReplaySummary:
    """What ``ufg sim replay`` prints: frame counts, force closure counts, epsilon, per-frame time (ms), and in how
    many frames a finger touched each of the object's functional parts (``frames_on_parts``)."""

    frames: int
    valid_frames: int
    frames_in_contact: int
    frames_in_force_closure: int
    max_epsilon: float
    max_penetration: float
    wall_time_s: float
    frame_ms_p50: float
    frame_ms_p99: float
    frames_on_parts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def summarize(results: list[FrameResult], wall_time_s: float) -> ReplaySummary:
    ok = [r for r in results if r.ok]
    totals = np.array([r.timings_ms["total"] for r in ok]) if ok else np.zeros(1)
    on_parts: dict[str, int] = {}
    for r in ok:
        for part in {c.part for c in r.contacts if c.part is not None}:
            on_parts[part] = on_parts.get(part, 0) + 1
    return ReplaySummary(
        frames=len(results),
        valid_frames=len(ok),
        frames_in_contact=sum(1 for r in ok if r.contacts),
        frames_in_force_closure=sum(1 for r in ok if r.force_closure),
        max_epsilon=max((r.epsilon for r in ok), default=0.0),
        max_penetration=max((r.max_penetration for r in ok), default=0.0),
        wall_time_s=float(wall_time_s),
        frame_ms_p50=float(np.percentile(totals, 50)),
        frame_ms_p99=float(np.percentile(totals, 99)),
        frames_on_parts=dict(sorted(on_parts.items())),
    )
