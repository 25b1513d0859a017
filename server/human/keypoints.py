"""Hand keypoints: the MediaPipe 21-point layout, validation, mirroring and the palm frame.

Keypoints are ``(21, 3)`` or ``(T, 21, 3)`` arrays in metres, in MediaPipe's order::

    0 wrist
    1-4   thumb  CMC, MCP, IP, tip
    5-8   index  MCP, PIP, DIP, tip
    9-12  middle MCP, PIP, DIP, tip
    13-16 ring   MCP, PIP, DIP, tip
    17-20 little MCP, PIP, DIP, tip

The palm frame (shared with ``server.robots`` and ``server.sim``):

* origin = the **palm centre**, defined as the centroid of the wrist and the four finger MCP keypoints
  ``(0, 5, 9, 13, 17)``: the middle of the palm polygon, robust to the noise of any single keypoint;
* ``z`` = the paper's palm normal ``n = (p_ring - p_palm) x (p_index - p_palm)`` (ring MCP 13, index MCP 5),
  normalised; for a right hand it points out of the *back* of the hand (dorsal);
* ``x`` = the direction from the palm centre to the middle-finger MCP (9), projected on the palm plane (distal);
* ``y = z x x``: for a right hand it points radially, towards the thumb.

``palm_R`` has columns ``(x, y, z)`` expressed in the input frame; ``palm_T`` is the palm centre in the input frame.
A point ``p`` in the input frame has palm-frame coordinates ``palm_R.T @ (p - palm_T)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from server.errors import UserError

NUM_KEYPOINTS = 21

WRIST = 0
THUMB = (1, 2, 3, 4)
INDEX = (5, 6, 7, 8)
MIDDLE = (9, 10, 11, 12)
RING = (13, 14, 15, 16)
LITTLE = (17, 18, 19, 20)
FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
FINGER_KEYPOINTS: tuple[tuple[int, int, int, int], ...] = (THUMB, INDEX, MIDDLE, RING, LITTLE)
FINGERTIPS: tuple[int, ...] = (4, 8, 12, 16, 20)

PALM_CENTRE_KEYPOINTS: tuple[int, ...] = (0, 5, 9, 13, 17)
"""Keypoints whose centroid is the palm centre (the palm frame's origin)."""

KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip

# The 20 bones of the kinematic tree: (parent, child). Per finger: wrist -> first joint, then the three segments.
BONE_PARENTS = np.array([0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19])
BONE_CHILDREN = np.array([1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20])

PALM_SIZE_RANGE_M: tuple[float, float] = (0.04, 0.20)
"""Accepted wrist -> middle-finger-MCP length (the palm size), metres. Outside it the input is not a human hand in
metres (centimetres or millimetres, a wrong joint order, a detector failure)."""

MIN_BONE_FRACTION = 0.02
"""A bone shorter than this fraction of the palm size (about 2 mm on an adult hand) counts as zero-length: its
direction, and so every angle that uses it, would be noise."""

MIN_PALM_SINE = 0.1
"""The palm is degenerate when the index and ring MCPs, seen from the palm centre, are less than ~6 degrees apart
(sine below this), or when the middle MCP lies along the palm normal: the palm plane is then undefined."""


class KeypointError(UserError):
    """Keypoints that K2J cannot use. ``code`` is one of ``shape``, ``nan``, ``bone_length``, ``degenerate_palm``,
    ``zero_bone`` (and ``handedness`` for a bad handedness argument)."""

    code = "keypoints"


def bone_name(i: int) -> str:
    """Human-readable name of bone ``i`` (index into ``BONE_PARENTS``/``BONE_CHILDREN``)."""
    p, c = int(BONE_PARENTS[i]), int(BONE_CHILDREN[i])
    return f"{KEYPOINT_NAMES[p]} -> {KEYPOINT_NAMES[c]} (keypoints {p}->{c})"


def as_keypoint_array(kp: object) -> np.ndarray:
    """``kp`` as a float64 ``(T, 21, 3)`` array (a single ``(21, 3)`` frame becomes ``T = 1``); only the shape is
    checked. Raises :class:`KeypointError` (``shape``)."""
    try:
        arr = np.asarray(kp, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KeypointError(
            f"keypoints must be a numeric array of shape (21, 3) or (T, 21, 3), metres: {exc}", code="shape"
        ) from None
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (NUM_KEYPOINTS, 3):
        raise KeypointError(
            f"keypoints must have shape (21, 3) or (T, 21, 3) in MediaPipe order, got {tuple(np.shape(arr))}",
            code="shape",
        )
    if arr.shape[0] == 0:
        raise KeypointError("keypoints have no frames (shape (0, 21, 3))", code="shape")
    return arr


def frame_errors(kp: np.ndarray) -> dict[int, tuple[str, str]]:
    """Check every frame of a ``(T, 21, 3)`` array (metres) at once; returns ``{frame: (code, message)}`` for the bad
    frames only (empty when all are fine). Codes in order of checking: ``nan``, ``bone_length``, ``zero_bone``,
    ``degenerate_palm``; a frame gets the first that applies."""
    finite = np.isfinite(kp).all(axis=(1, 2))
    if finite.all() and kp.shape[0] > 0:
        bad = _geometry_errors(kp)
    else:
        safe = np.where(finite[:, None, None], kp, 0.0)
        bad = _geometry_errors(safe)
        for i in np.flatnonzero(~finite):
            nan_at = np.flatnonzero(~np.isfinite(kp[i]).all(axis=1))
            names = ", ".join(f"{j} ({KEYPOINT_NAMES[j]})" for j in nan_at[:4])
            more = f" and {len(nan_at) - 4} more" if len(nan_at) > 4 else ""
            bad[int(i)] = ("nan", f"frame {int(i)}: keypoint {names}{more} is NaN or infinite")
    return dict(sorted(bad.items()))


def _geometry_errors(kp: np.ndarray, chunk: int = 1024) -> dict[int, tuple[str, str]]:
    if kp.shape[0] > chunk:  # blocks keep the temporaries in cache
        bad: dict[int, tuple[str, str]] = {}
        for start in range(0, kp.shape[0], chunk):
            part = _geometry_errors(kp[start : start + chunk], chunk)
            bad.update(
                {
                    start + i: (c, m.replace(f"frame {i}:", f"frame {start + i}:", 1))
                    for i, (c, m) in part.items()
                }
            )
        return bad
    bad = {}
    size = np.linalg.norm(kp[:, 9] - kp[:, 0], axis=-1)
    lo, hi = PALM_SIZE_RANGE_M
    bones = np.linalg.norm(kp[:, BONE_CHILDREN] - kp[:, BONE_PARENTS], axis=-1)
    short = bones < MIN_BONE_FRACTION * size[:, None]
    centre = kp[:, PALM_CENTRE_KEYPOINTS].mean(axis=1)
    ring = kp[:, 13] - centre
    index = kp[:, 5] - centre
    normal = np.cross(ring, index)
    denom = np.linalg.norm(ring, axis=-1) * np.linalg.norm(index, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        sine = np.linalg.norm(normal, axis=-1) / denom
        z = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        middle = kp[:, 9] - centre
        in_plane = middle - np.sum(middle * z, axis=-1, keepdims=True) * z
        in_plane_frac = np.linalg.norm(in_plane, axis=-1) / size
    flat = ~(sine >= MIN_PALM_SINE) | ~(in_plane_frac >= 0.1)
    for frame in np.flatnonzero((size < lo) | (size > hi) | short.any(axis=1) | flat):
        i = int(frame)
        if not lo <= size[i] <= hi:
            msg = (
                f"frame {i}: wrist to middle-finger MCP is {size[i] * 100:.1f} cm, outside "
                f"{lo * 100:.0f}-{hi * 100:.0f} cm (keypoints must be a human hand in metres, MediaPipe order)"
            )
            bad[i] = ("bone_length", msg)
        elif short[i].any():
            j = int(np.flatnonzero(short[i])[0])
            msg = (
                f"frame {i}: bone {bone_name(j)} is {bones[i, j] * 1000:.2f} mm long "
                f"(under {MIN_BONE_FRACTION:.0%} of the palm size): two keypoints coincide"
            )
            bad[i] = ("zero_bone", msg)
        else:
            msg = (
                f"frame {i}: the palm is degenerate (index MCP, ring MCP and palm centre are nearly collinear, "
                "or the middle MCP lies on the palm normal): no palm plane"
            )
            bad[i] = ("degenerate_palm", msg)
    return bad


def validate_keypoints(kp: object) -> np.ndarray:
    """Return ``kp`` as a valid float64 ``(T, 21, 3)`` array (metres, MediaPipe order), or raise
    :class:`KeypointError` naming the first bad frame and what is wrong with it (codes ``shape``, ``nan``,
    ``bone_length``, ``zero_bone``, ``degenerate_palm``)."""
    arr = as_keypoint_array(kp)
    bad = frame_errors(arr)
    if bad:
        first = next(iter(bad))
        code, message = bad[first]
        extra = f" ({len(bad) - 1} more bad frames)" if len(bad) > 1 else ""
        raise KeypointError(message + extra, code=code)
    return arr


def check_handedness(handedness: str) -> str:
    """``"right"`` or ``"left"`` (case-insensitive), else :class:`KeypointError` (``handedness``)."""
    h = str(handedness).strip().lower()
    if h not in ("right", "left"):
        raise KeypointError(f"handedness must be 'right' or 'left', got {handedness!r}", code="handedness")
    return h


def mirror_keypoints(kp: np.ndarray) -> np.ndarray:
    """Reflect keypoints through the input frame's ``x = 0`` plane (``x -> -x``): a left hand becomes a right hand.
    Angles are invariant to which plane is used; the palm pose is that of the mirrored points."""
    out = np.array(kp, dtype=np.float64, copy=True)
    out[..., 0] *= -1.0
    return out


def palm_frame(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Palm frame of valid right-hand keypoints ``(T, 21, 3)``: ``(palm_R (T, 3, 3), palm_T (T, 3))``.

    ``palm_T`` is the palm centre (centroid of keypoints 0, 5, 9, 13, 17); ``palm_R`` columns are ``x`` (distal,
    towards the middle MCP, in the palm plane), ``y = z x x`` and ``z`` (the paper's normal
    ``(p_ring - p_palm) x (p_index - p_palm)``, dorsal for a right hand), all in the input frame.
    """
    centre = kp[:, PALM_CENTRE_KEYPOINTS].mean(axis=1)
    z = np.cross(kp[:, 13] - centre, kp[:, 5] - centre)
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = kp[:, 9] - centre
    x -= np.sum(x * z, axis=-1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1), centre


def palm_size(kp: np.ndarray) -> np.ndarray:
    """Palm size ``(T,)`` in metres: the wrist -> middle-finger-MCP length (keypoints 0 -> 9)."""
    sizes: NDArray[np.float64] = np.linalg.norm(kp[:, 9] - kp[:, 0], axis=-1)
    return sizes


def handedness_score(kp: np.ndarray) -> np.ndarray:
    """Per-frame chirality ``(T,)``: positive for a right hand, negative for a left one, NaN for invalid frames.

    Computed in the right-hand palm frame (whose normal ``(p_ring - p_palm) x (p_index - p_palm)`` is dorsal only for
    a right hand) from two anatomical facts: the thumb CMC lies on the palmar side of the palm plane, and fingers
    curl towards the palm. Score = ``-(z_cmc + 0.5 * mean z of the four fingertips)`` in palm units (on the real
    recording of a right hand: +0.14 or more in every frame). A mirrored hand flips the sign. MediaPipe's own label
    is not reliable (it depends on whether the image was mirrored); this is geometry only.
    """
    arr = as_keypoint_array(kp)
    out = np.full(arr.shape[0], np.nan)
    bad = frame_errors(arr)
    good = np.array([i for i in range(arr.shape[0]) if i not in bad], dtype=np.int64)
    if len(good) == 0:
        return out
    sub = arr[good]
    R, centre = palm_frame(sub)
    size = palm_size(sub)
    z = np.einsum("ti,tki->tk", R[:, :, 2], sub - centre[:, None, :]) / size[:, None]
    out[good] = -(z[:, 1] + 0.5 * z[:, [8, 12, 16, 20]].mean(axis=1))
    return out


def guess_handedness(kp: np.ndarray) -> str:
    """``"right"`` or ``"left"`` from the keypoints' geometry (the median of :func:`handedness_score`). Raises
    :class:`KeypointError` if no frame is valid."""
    score = handedness_score(kp)
    if not np.isfinite(score).any():
        raise KeypointError("cannot tell the handedness: no valid frame", code="handedness")
    return "right" if float(np.nanmedian(score)) >= 0.0 else "left"
