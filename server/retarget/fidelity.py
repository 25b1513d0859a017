"""Retargeting fidelity: how closely a robot hand's fingertips reproduce the human's, frame-invariant.

Everything is measured in *hand sizes* in each hand's own palm frame (origin at the palm centre, ``x`` distal, ``z``
dorsal, ``y`` radial: K2J's frame for the human, ``desc.palm`` for the robot), so a small robot and a large person
compare directly:

* the human hand size is K2J's palm size, wrist -> middle-finger MCP (keypoints 0 -> 9);
* the robot hand size is palm base -> middle base: the palm body's origin to the middle finger's first joint at the
  rest pose (``server.sim.fk.RobotFK.hand_size``).

Measures (:func:`fidelity`), over the frames given:

* ``thumb_finger_error`` mean / p90: ``| |p_thumb - p_f|_robot - |p_thumb - p_f|_human |`` over the fingers the
  robot has (index .. little): does the thumb come to the fingers as the human's does;
* on the human's *pinch frames* (thumb-index distance below :data:`PINCH_DISTANCE`): the mean robot and human
  thumb-index distance and the mean per-frame gap between them; ``min_thumb_index`` the robot's closest
  thumb-index approach over all frames (can it pinch at all);
* ``inter_finger_angle_error`` (degrees): the angle between two fingertips' directions from the palm centre, robot
  vs human, mean over every finger pair;
* ``closure_correlation``: per finger the Pearson correlation, over the frames, of the fingertip's distance from the
  palm centre (how far the finger is closed), robot vs human; the mean over fingers.

Pure numpy: the fingertips come from the caller (the human model or K2J's keypoints, the robot's MuJoCo model).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.human.k2j import k2j
from server.human.keypoints import FINGERTIPS, mirror_keypoints
from server.retarget.mapping import FINGERS

PINCH_DISTANCE = 0.40
"""Human thumb-index tip distance, in hand sizes, below which a frame counts as a pinch (MediaPipe tip keypoints sit
on the nails' ends, so touching pads read ~0.2-0.35 hand sizes apart)."""


@dataclass
class Fidelity:
    """The measures of :func:`fidelity` (distances in hand sizes, angles in degrees); None where undefined."""

    frames: int
    thumb_finger_error: float
    thumb_finger_error_p90: float
    pinch_frames: int
    pinch_human: float | None
    pinch_robot: float | None
    pinch_gap: float | None
    min_thumb_index: float | None
    inter_finger_angle_error: float
    closure_correlation: float | None
    per_finger_error: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def human_tips(keypoints: np.ndarray, handedness: str = "right") -> np.ndarray:
    """Human fingertips ``(T, 5, 3)`` in the human palm frame, in hand sizes, from keypoints ``(T, 21, 3)`` metres
    (a left hand is mirrored into the right-hand convention, as K2J does)."""
    return tips_in_palm(keypoints, k2j(keypoints, handedness=handedness))


def tips_in_palm(keypoints: Any, res: Any) -> np.ndarray:
    """:func:`human_tips` from keypoints and their K2J result ``res`` (no second K2J)."""
    kp = np.asarray(keypoints, dtype=float).reshape(-1, 21, 3)
    if res.mirrored:
        kp = mirror_keypoints(kp)
    tips = kp[:, list(FINGERTIPS)] - res.palm_T[:, None, :]
    local = np.einsum("tkc,tcj->tkj", tips, res.palm_R)
    scaled: NDArray[np.float64] = local / res.palm_size[:, None, None]
    return scaled


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / den) if den > 1e-12 else None


def fidelity(human: np.ndarray, robot: np.ndarray, fingers: list[str] | tuple[str, ...] = FINGERS) -> Fidelity:
    """The fidelity measures (module docstring) of robot fingertips ``robot`` ``(T, len(fingers), 3)`` against the
    human's ``human`` ``(T, 5, 3)`` (all five, FINGERS order), both in their palm frames, in hand sizes. ``fingers``
    names the robot's tips (it must include the thumb for the thumb-finger measures)."""
    human = np.asarray(human, dtype=float)
    robot = np.asarray(robot, dtype=float)
    fingers = list(fingers)
    T = human.shape[0]
    H = human[:, [FINGERS.index(f) for f in fingers]]
    per_finger: dict[str, float] = {}
    errors = []
    pinch_frames, pinch_h, pinch_r, gap, min_ti = 0, None, None, None, None
    if "thumb" in fingers:
        k = fingers.index("thumb")
        for j, f in enumerate(fingers):
            if f == "thumb":
                continue
            dh = np.linalg.norm(H[:, j] - H[:, k], axis=-1)
            dr = np.linalg.norm(robot[:, j] - robot[:, k], axis=-1)
            e = np.abs(dr - dh)
            errors.append(e)
            per_finger[f] = float(e.mean())
            if f == "index":
                pinch = dh < PINCH_DISTANCE
                pinch_frames = int(pinch.sum())
                min_ti = float(dr.min())
                if pinch_frames:
                    pinch_h, pinch_r = float(dh[pinch].mean()), float(dr[pinch].mean())
                    gap = float(e[pinch].mean())
    all_err = np.concatenate(errors) if errors else np.zeros(1)
    uh = H / np.linalg.norm(H, axis=-1, keepdims=True)
    ur = robot / np.linalg.norm(robot, axis=-1, keepdims=True)
    angle_err = []
    for i in range(len(fingers)):
        for j in range(i + 1, len(fingers)):
            ah = np.arccos(np.clip(np.sum(uh[:, i] * uh[:, j], axis=-1), -1.0, 1.0))
            ar = np.arccos(np.clip(np.sum(ur[:, i] * ur[:, j], axis=-1), -1.0, 1.0))
            angle_err.append(np.abs(ar - ah))
    corr = [c for j in range(len(fingers))
            if (c := _pearson(np.linalg.norm(H[:, j], axis=-1), np.linalg.norm(robot[:, j], axis=-1))) is not None]
    return Fidelity(
        frames=T,
        thumb_finger_error=float(all_err.mean()),
        thumb_finger_error_p90=float(np.percentile(all_err, 90)),
        pinch_frames=pinch_frames,
        pinch_human=pinch_h,
        pinch_robot=pinch_r,
        pinch_gap=gap,
        min_thumb_index=min_ti,
        inter_finger_angle_error=float(np.degrees(np.mean(angle_err))) if angle_err else 0.0,
        closure_correlation=float(np.mean(corr)) if corr else None,
        per_finger_error=per_finger,
    )


__all__ = ["PINCH_DISTANCE", "Fidelity", "fidelity", "human_tips", "tips_in_palm"]
