"""The biomimetic human hand model: forward kinematics (FK) from the 20 K2J angles and a palm pose to 21 keypoints.

FK is the exact inverse of :func:`server.human.k2j.k2j`: ``k2j(forward_kinematics(angles, R, T, s))`` returns
``angles, R, T, s`` for any pose inside :data:`~server.human.k2j.ANATOMICAL_RANGES` (round trip error below
1e-6 degrees; see ``tests/test_human_model.py``).

Geometry, in the palm frame (``x`` distal, ``y`` radial for a right hand, ``z`` dorsal; origin = palm centre) and in
*palm units* (1 = the palm size, wrist -> middle-finger-MCP length), so every segment scales with the measured palm
size (the paper's "human proportions"):

* the palm: wrist, thumb CMC and the four MCPs at :data:`PALM_LAYOUT`, the median palm-frame layout of the real
  recording (dex-retargeting ``human_joint_right``, 621 frames of MediaPipe world landmarks, a right hand), adjusted
  by < 0.002 so that the frame's own constraints hold exactly (centroid of 0/5/9/13/17 at the origin, index and
  ring MCPs in the palm plane, middle MCP on ``+x``);
* segment lengths :data:`SEGMENT_LENGTHS` (per ray: first segment, second, third), the medians of the same
  recording: thumb metacarpal 0.35, proximal 0.37, distal 0.31; index 0.30/0.21/0.31; middle 0.40/0.27/0.29;
  ring 0.33/0.25/0.26; little 0.23/0.23/0.21 (``x 0.097 m`` for that hand);
* joints: each finger's MCP is a universal joint (abduction about the palm normal, then flexion about the in-plane
  axis ``h = z x d``); PIP and DIP are hinges parallel to that flexion axis, so a finger is a planar chain. The thumb
  CMC is a universal joint the same way; its MCP and IP hinges are turned 90 degrees about the metacarpal
  (axis ``h x e1``), so the thumb flexes across the palm.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.human.k2j import ABDUCTION_SIGN, ANATOMICAL_RANGES
from server.human.keypoints import FINGERTIPS

_LAYOUT_RAW = np.array(
    [
        [-0.696, 0.266, 0.008],  # 0 wrist
        [-0.347, 0.470, -0.138],  # 1 thumb CMC
        [0.325, 0.262, 0.0],  # 5 index MCP
        [0.267, 0.0, 0.053],  # 9 middle MCP
        [0.152, -0.204, 0.0],  # 13 ring MCP
        [-0.048, -0.324, -0.061],  # 17 little MCP
    ]
)
PALM_LAYOUT: np.ndarray = _LAYOUT_RAW / np.linalg.norm(_LAYOUT_RAW[3] - _LAYOUT_RAW[0])
"""``(6, 3)`` palm-frame positions, palm units, of keypoints 0 (wrist), 1 (thumb CMC), 5, 9, 13, 17 (MCPs)."""
PALM_LAYOUT.setflags(write=False)

SEGMENT_LENGTHS: np.ndarray = np.array(
    [
        [0.346, 0.371, 0.306],  # thumb: CMC->MCP (metacarpal), MCP->IP, IP->tip
        [0.303, 0.213, 0.309],  # index: MCP->PIP, PIP->DIP, DIP->tip
        [0.400, 0.273, 0.288],  # middle
        [0.330, 0.253, 0.257],  # ring
        [0.232, 0.229, 0.207],  # little
    ]
)
"""``(5, 3)`` segment lengths in palm units, rays thumb..little, proximal to distal."""
SEGMENT_LENGTHS.setflags(write=False)

_RAY_BASE = (1, 5, 9, 13, 17)
_LAYOUT_ROW = {0: 0, 1: 1, 5: 2, 9: 3, 13: 4, 17: 5}


def _reference_directions() -> np.ndarray:
    """``(5, 2)`` palm-plane unit references (wrist -> ray base) of the model, rays thumb..little."""
    ref = PALM_LAYOUT[1:, :2] - PALM_LAYOUT[0, :2]
    unit: NDArray[np.float64] = ref / np.linalg.norm(ref, axis=-1, keepdims=True)
    return unit


_REFS = _reference_directions()


def forward_kinematics(
    angles: np.ndarray, palm_R: np.ndarray, palm_T: np.ndarray, palm_size: np.ndarray | float
) -> np.ndarray:
    """Keypoints ``(T, 21, 3)`` in metres, in the frame of ``palm_R``/``palm_T``.

    ``angles`` ``(T, 20)`` or ``(20,)`` radians (:data:`~server.human.k2j.HUMAN_JOINT_NAMES` order); ``palm_R``
    ``(T, 3, 3)`` or ``(3, 3)`` palm axes as columns; ``palm_T`` ``(T, 3)`` or ``(3,)`` palm centre, metres;
    ``palm_size`` ``(T,)`` or scalar, metres (wrist -> middle MCP). The hand is a right hand; mirror the output
    (``x -> -x``) for a left one.
    """
    angles = np.atleast_2d(np.asarray(angles, dtype=np.float64))
    T = angles.shape[0]
    R = np.broadcast_to(np.asarray(palm_R, dtype=np.float64), (T, 3, 3))
    origin = np.broadcast_to(np.asarray(palm_T, dtype=np.float64), (T, 3))
    size = np.broadcast_to(np.asarray(palm_size, dtype=np.float64), (T,))
    local = _local_keypoints(angles)
    keypoints: NDArray[np.float64] = origin[:, None, :] + size[:, None, None] * np.matmul(local, np.swapaxes(R, -1, -2))
    return keypoints


def _local_keypoints(angles: np.ndarray) -> np.ndarray:
    """Keypoints ``(T, 21, 3)`` in the palm frame, palm units."""
    T = angles.shape[0]
    out = np.empty((T, 21, 3))
    for kp, row in _LAYOUT_ROW.items():
        out[:, kp] = PALM_LAYOUT[row]
    a = angles.reshape(T, 5, 4)
    sign = np.asarray(ABDUCTION_SIGN)
    theta = sign * a[..., 0]  # rotation about +z, (T, 5)
    c, s = np.cos(theta), np.sin(theta)
    dx = c * _REFS[:, 0] - s * _REFS[:, 1]
    dy = s * _REFS[:, 0] + c * _REFS[:, 1]
    # fingers: planar chains in span(d, -z); cumulative flexion angles
    cum = np.cumsum(a[:, 1:, 1:], axis=-1)  # (T, 4, 3)
    cc, sc = np.cos(cum), np.sin(cum)
    seg = np.stack([cc * dx[:, 1:, None], cc * dy[:, 1:, None], -sc], axis=-1)  # (T, 4, 3, 3) unit segments
    seg *= SEGMENT_LENGTHS[1:, :, None]
    base = PALM_LAYOUT[2:]  # (4, 3)
    chain = base[None, :, None, :] + np.cumsum(seg, axis=2)  # (T, 4, 3, 3)
    for f in range(4):
        b = _RAY_BASE[f + 1]
        out[:, b + 1 : b + 4] = chain[:, f]
    # thumb
    tdx, tdy = dx[:, 0], dy[:, 0]
    f1, f2, f3 = a[:, 0, 1], a[:, 0, 2], a[:, 0, 3]
    e1 = np.stack([np.cos(f1) * tdx, np.cos(f1) * tdy, -np.sin(f1)], axis=-1)
    minus_h = np.stack([tdy, -tdx, np.zeros(T)], axis=-1)  # -(z x d)
    c2, s2 = np.cos(f2), np.sin(f2)
    c3, s3 = np.cos(f2 + f3), np.sin(f2 + f3)
    e2 = c2[:, None] * e1 + s2[:, None] * minus_h
    e3 = c3[:, None] * e1 + s3[:, None] * minus_h
    L = SEGMENT_LENGTHS[0]
    out[:, 2] = PALM_LAYOUT[1] + L[0] * e1
    out[:, 3] = out[:, 2] + L[1] * e2
    out[:, 4] = out[:, 3] + L[2] * e3
    return out


def fingertips(
    angles: np.ndarray, palm_R: np.ndarray, palm_T: np.ndarray, palm_size: np.ndarray | float
) -> np.ndarray:
    """Fingertip keypoints 4, 8, 12, 16, 20 ``(T, 5, 3)`` in metres (same arguments as :func:`forward_kinematics`)."""
    return forward_kinematics(angles, palm_R, palm_T, palm_size)[:, list(FINGERTIPS)]


def sample_angles(n: int, rng: np.random.Generator | int | None = None, margin: float = 0.0) -> np.ndarray:
    """``(n, 20)`` angles drawn uniformly and independently inside the anatomical ranges (radians), shrunk by
    ``margin`` radians at each end. For tests, calibration sampling and benchmarks."""
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    lo = ANATOMICAL_RANGES[:, 0] + margin
    hi = ANATOMICAL_RANGES[:, 1] - margin
    return gen.uniform(lo, hi, size=(int(n), 20))


def random_rotations(n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """``(n, 3, 3)`` uniformly random rotation matrices (from normalised Gaussian quaternions)."""
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    q = gen.normal(size=(int(n), 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


__all__ = [
    "PALM_LAYOUT",
    "SEGMENT_LENGTHS",
    "fingertips",
    "forward_kinematics",
    "random_rotations",
    "sample_angles",
]
