"""K2J (keypoints to joints): the paper's 20 human joint angles and the palm pose from 21 hand keypoints.

Angles are computed in the palm frame (see :mod:`server.human.keypoints`: origin = palm centre, ``x`` distal, ``z``
dorsal normal ``n = (p_ring - p_palm) x (p_index - p_palm)``, ``y = z x x`` radial for a right hand). Each ray
(thumb, index, middle, ring, little) has a *reference* vector, the paper's palm-to-base vector, taken along the
metacarpal: from the wrist (keypoint 0) to the ray's first joint (thumb CMC 1, finger MCPs 5/9/13/17), projected on
the palm plane. (From the palm centre instead, the reference of the ring and little fingers would sit 25-60 degrees
off their straight-finger direction, measured on the real recording; from the wrist it is within a few degrees.)

Fingers (index, middle, ring, little), keypoints MCP, PIP, DIP, tip; phalanx vectors ``v1, v2, v3``:

* ``*_mcp_abd``: signed angle, in the palm plane, from the reference to the finger's direction ``d`` there. ``d`` is
  the palm-plane projection of the proximal phalanx ``v1``, refined by the PIP and DIP bend planes (which contain
  the palm normal for a planar finger): a line fit to ``xy(v1)`` and to the planes' traces on the palm plane (see
  ``_PLANE_WEIGHT``), so it stays defined in a fist where ``v1`` alone points along the normal. Positive = *away
  from the middle finger* (radial for index and middle, ulnar for ring and little).
* ``*_mcp_flex``: angle from ``d`` (in the palm plane) to ``v1``; ``*_pip_flex``: from ``v1`` to ``v2``;
  ``*_dip_flex``: from ``v2`` to ``v3``; all measured in the finger's flexion plane (spanned by ``d`` and the palm
  normal), positive = flexion (towards the palm), negative = hyperextension.

Thumb (CMC 1, MCP 2, IP 3, tip 4; metacarpal ``v1``, phalanges ``v2, v3``):

* ``thumb_cmc_abd``: signed palm-plane angle from the reference (wrist -> CMC) to the projection of ``v1``;
  positive = radial, away from the index finger.
* ``thumb_cmc_flex``: angle from the palm plane to ``v1``, positive towards the palm side.
* ``thumb_mcp_flex`` (``v1 -> v2``) and ``thumb_ip_flex`` (``v2 -> v3``): in the thumb's own flexion plane, which
  contains ``v1`` and is turned 90 degrees about it relative to a finger's (the thumb is pronated: its nail faces
  sideways; on the real recording the measured bend axis is 88 degrees off, median). Positive = flexion, sweeping the
  tip across the palm towards the little finger.

Left hands are mirrored (``x -> -x`` in the input frame) into the right-hand convention first; the result says so
(``mirrored=True``) and its palm pose is that of the mirrored keypoints.

All angles are radians. :func:`k2j` is vectorised over frames; a single ``(21, 3)`` frame takes a specialised
scalar path (numpy call overhead dominates at this size) with the same results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.human.keypoints import (
    BONE_PARENTS,
    MIN_BONE_FRACTION,
    MIN_PALM_SINE,
    PALM_SIZE_RANGE_M,
    KeypointError,
    as_keypoint_array,
    check_handedness,
    frame_errors,
    mirror_keypoints,
    validate_keypoints,
)

HUMAN_JOINT_NAMES: tuple[str, ...] = (
    "thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp_flex", "thumb_ip_flex",
    "index_mcp_abd", "index_mcp_flex", "index_pip_flex", "index_dip_flex",
    "middle_mcp_abd", "middle_mcp_flex", "middle_pip_flex", "middle_dip_flex",
    "ring_mcp_abd", "ring_mcp_flex", "ring_pip_flex", "ring_dip_flex",
    "little_mcp_abd", "little_mcp_flex", "little_pip_flex", "little_dip_flex",
)  # fmt: skip
"""The 20 human joint angles (the paper's theta_HH), in the order of every angle vector."""

_RANGES_DEG: dict[str, tuple[float, float]] = {
    "thumb_cmc_abd": (-60.0, 45.0),
    "thumb_cmc_flex": (-30.0, 70.0),
    "thumb_mcp_flex": (-20.0, 70.0),
    "thumb_ip_flex": (-30.0, 90.0),
    "index_mcp_abd": (-35.0, 30.0),
    "index_mcp_flex": (-30.0, 95.0),
    "index_pip_flex": (-20.0, 110.0),
    "index_dip_flex": (-30.0, 110.0),
    "middle_mcp_abd": (-30.0, 30.0),
    "middle_mcp_flex": (-30.0, 100.0),
    "middle_pip_flex": (-20.0, 110.0),
    "middle_dip_flex": (-30.0, 110.0),
    "ring_mcp_abd": (-40.0, 30.0),
    "ring_mcp_flex": (-30.0, 110.0),
    "ring_pip_flex": (-20.0, 110.0),
    "ring_dip_flex": (-30.0, 110.0),
    "little_mcp_abd": (-45.0, 40.0),
    "little_mcp_flex": (-30.0, 120.0),
    "little_pip_flex": (-20.0, 110.0),
    "little_dip_flex": (-30.0, 110.0),
}

ANATOMICAL_RANGES: np.ndarray = np.radians(np.array([_RANGES_DEG[n] for n in HUMAN_JOINT_NAMES]))
"""``(20, 2)`` ``[lo, hi]`` radians per angle, rows in :data:`HUMAN_JOINT_NAMES` order: the range of motion of an
adult hand (active motion plus a margin for passive hyperextension), in this module's angle definitions (MCP flexion from the
palm plane, MediaPipe keypoints). Table, with the clinical ranges for comparison, in ``docs/human.md``."""
ANATOMICAL_RANGES.setflags(write=False)

ABDUCTION_SIGN: tuple[float, ...] = (1.0, 1.0, 1.0, -1.0, -1.0)
"""Per ray: +1 if positive abduction is a positive rotation about the palm normal ``z`` (radial), -1 if ulnar."""

_FINGER_SIGN = np.array(ABDUCTION_SIGN[1:])
_PLANE_WEIGHT = 1.0
"""How much the finger's bend planes count, against the proximal phalanx's own projection, in the estimate of the
finger's palm-plane direction ``d``: a 2-D line fit to ``p1 = xy(v1)`` and to the traces on the palm plane of the
PIP and DIP bend planes, ``t_i = |v1| xy(c_i x z)`` with ``c_i = v_i x v_(i+1) / (|v_i| |v_(i+1)|)`` (each a line,
so opposite bends do not cancel). A straight finger gives ``t_i = 0`` (``d`` = the projection of ``v1``); in a fist
``v1`` points along the normal and the bend planes decide. With 1, every abduction of the real recording stays within
-31..18 degrees with frame-to-frame jumps under 20 degrees (0, the projection of ``v1`` alone, gives -84..90 degrees
and jumps of ~150 in fists; 0.05 still lets 130-145 degree jumps through; 0.5-2 behave alike)."""
_FIT_PRIOR = 1e-6
"""Weight (palm units squared) of the reference direction in the fit of a finger's direction ``d``: it only decides
``d`` when the whole finger points along the palm normal (no projection at all), and biases nothing measurable
otherwise (< 0.02 degrees)."""


@dataclass(frozen=True)
class K2JResult:
    """K2J output over ``T`` frames.

    ``angles`` ``(T, 20)`` radians in :data:`HUMAN_JOINT_NAMES` order; ``palm_R`` ``(T, 3, 3)`` (columns = palm
    ``x, y, z`` in the input frame); ``palm_T`` ``(T, 3)`` palm centre, metres, input frame; ``palm_size`` ``(T,)``
    wrist -> middle-MCP length, metres; ``handedness`` as given; ``mirrored`` True when a left hand was mirrored
    into the right-hand convention (the palm pose is then that of the mirrored keypoints).
    """

    angles: np.ndarray
    palm_R: np.ndarray
    palm_T: np.ndarray
    palm_size: np.ndarray
    handedness: str
    mirrored: bool

    @property
    def n_frames(self) -> int:
        return int(self.angles.shape[0])

    def palm_quat_wxyz(self) -> np.ndarray:
        """Palm orientation as unit quaternions ``(T, 4)``, ``wxyz``, ``w >= 0``."""
        return rotation_to_quat_wxyz(self.palm_R)

    def angle_dict(self, frame: int = 0) -> dict[str, float]:
        """``{name: radians}`` for one frame."""
        return {n: float(a) for n, a in zip(HUMAN_JOINT_NAMES, self.angles[frame])}


def k2j(kp: object, handedness: str = "right") -> K2JResult:
    """K2J on ``(21, 3)`` or ``(T, 21, 3)`` keypoints in metres (MediaPipe order, any rigid frame).

    Raises :class:`~server.human.keypoints.KeypointError` if any frame is invalid (use :func:`k2j_frames` to skip
    bad frames instead). A single ``(21, 3)`` frame gives ``T = 1`` and runs the fast scalar path.
    """
    hand = handedness if handedness == "right" or handedness == "left" else check_handedness(handedness)
    mirrored = hand == "left"
    arr = kp if type(kp) is np.ndarray else np.asarray(kp, dtype=np.float64)
    if arr.shape == (21, 3) and arr.dtype.kind in "fiu":
        single = _k2j_single(arr if arr.dtype == np.float64 else arr.astype(np.float64), mirrored)
        if single is not None:
            angles, R, T, size = single
            return K2JResult(angles, R, T, np.array([size]), hand, mirrored)
        # invalid (or an overflowing sum): the full validation gives the precise error, or the batch path the answer
    arr = as_keypoint_array(arr)
    angles, R, T, sizes, ok = _k2j_batch(mirror_keypoints(arr) if mirrored else arr)
    if not ok.all():
        validate_keypoints(arr)  # raises with the first bad frame (the quick check is only a filter)
    return K2JResult(angles, R, T, sizes, hand, mirrored)


def k2j_frames(kp: object, handedness: str = "right") -> tuple[K2JResult, np.ndarray, dict[int, str]]:
    """K2J that rejects bad frames one by one instead of failing.

    Returns ``(result over the K valid frames, valid_index (K,) int, errors {frame: message})``. Only a wrong
    overall shape (or handedness) raises. ``result`` may have ``K = 0`` frames.
    """
    hand = check_handedness(handedness)
    mirrored = hand == "left"
    arr = as_keypoint_array(kp)
    angles, R, T, size, ok = _k2j_batch(mirror_keypoints(arr) if mirrored else arr)
    if ok.all():
        return K2JResult(angles, R, T, size, hand, mirrored), np.arange(arr.shape[0]), {}
    bad = frame_errors(arr)  # the authority on which frames are bad, and why
    valid = np.array([i for i in range(arr.shape[0]) if i not in bad], dtype=np.int64)
    errors = {i: msg for i, (_, msg) in bad.items()}
    result = K2JResult(angles[valid], R[valid], T[valid], size[valid], hand, mirrored)
    return result, valid, errors


_CHUNK = 1024
"""Frames per vectorised block: keeps the temporaries in cache (a 60k-frame batch in one block is ~5x slower)."""


def _k2j_batch(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised K2J on right-hand keypoints ``(T, 21, 3)``: ``(angles, palm_R, palm_T, palm_size, ok)``.

    ``ok`` ``(T,)`` is a quick validity check made from the quantities K2J computes anyway (finite, palm size,
    bone lengths, palm plane); rows where it is False hold garbage. :func:`~server.human.keypoints.frame_errors`
    stays the authority on bad frames and their messages.
    """
    if kp.shape[0] <= _CHUNK:
        return _k2j_block(kp)
    parts = [_k2j_block(kp[i : i + _CHUNK]) for i in range(0, kp.shape[0], _CHUNK)]
    return tuple(np.concatenate(x) for x in zip(*parts))  # type: ignore[return-value]


def _k2j_block(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _k2j_block_math(kp)


def _k2j_block_math(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    T = kp.shape[0]
    # palm frame (same formulas as keypoints.palm_frame), keeping the norms for the validity check
    centre = (kp[:, 0] + kp[:, 5] + kp[:, 9] + kp[:, 13] + kp[:, 17]) * 0.2
    r = kp[:, 13] - centre
    i = kp[:, 5] - centre
    n = np.stack(
        [
            r[:, 1] * i[:, 2] - r[:, 2] * i[:, 1],
            r[:, 2] * i[:, 0] - r[:, 0] * i[:, 2],
            r[:, 0] * i[:, 1] - r[:, 1] * i[:, 0],
        ],
        axis=-1,
    )
    nn = np.sqrt(np.sum(n * n, axis=-1))
    z = n / nn[:, None]
    m = kp[:, 9] - centre
    x = m - np.sum(m * z, axis=-1, keepdims=True) * z
    xn = np.sqrt(np.sum(x * x, axis=-1))
    x /= xn[:, None]
    y = np.stack(
        [
            z[:, 1] * x[:, 2] - z[:, 2] * x[:, 1],
            z[:, 2] * x[:, 0] - z[:, 0] * x[:, 2],
            z[:, 0] * x[:, 1] - z[:, 1] * x[:, 0],
        ],
        axis=-1,
    )
    R = np.stack([x, y, z], axis=-1)
    wm = kp[:, 9] - kp[:, 0]
    size = np.sqrt(np.sum(wm * wm, axis=-1))
    # the 20 bone vectors in the palm frame: V_j = sum_i B_i R_ij
    B = kp[:, 1:] - kp[:, _BONE_PARENT]
    V = B[..., 0:1] * R[:, None, 0, :] + B[..., 1:2] * R[:, None, 1, :] + B[..., 2:3] * R[:, None, 2, :]
    bone2 = np.sum(V * V, axis=-1)
    lo, hi = PALM_SIZE_RANGE_M
    ok = (
        (size >= lo)
        & (size <= hi)
        & (np.min(bone2, axis=-1) >= (MIN_BONE_FRACTION * size) ** 2)
        & (nn >= MIN_PALM_SINE * np.sqrt(np.sum(r * r, axis=-1) * np.sum(i * i, axis=-1)))
        & (xn >= 0.1 * size)
    )
    out = np.empty((T, 20))
    Vr = V.reshape(T, 5, 4, 3)  # rays thumb..little: [wrist -> base, segment 1, 2, 3]

    # --- fingers: (T, 4 fingers, 3 phalanges, 3)
    v = Vr[:, 1:, 1:]
    ref = Vr[:, 1:, 0, :2] / np.sqrt(np.sum(Vr[:, 1:, 0, :2] ** 2, axis=-1, keepdims=True))
    px, py = v[..., 0], v[..., 1]
    # traces on the palm plane of the finger's two bend planes: t_i = |v1| xy(c_i x z), c_i = v_i x v_i+1 / (|v_i||v_i+1|)
    nv = np.sqrt(bone2.reshape(T, 5, 4)[:, 1:, 1:])
    a, b, e = v[..., 0, :], v[..., 1, :], v[..., 2, :]
    k1 = 1.0 / nv[..., 1]
    k2 = nv[..., 0] / (nv[..., 1] * nv[..., 2])
    t1x = (a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]) * k1
    t1y = (a[..., 2] * b[..., 1] - a[..., 1] * b[..., 2]) * k1
    t2x = (b[..., 2] * e[..., 0] - b[..., 0] * e[..., 2]) * k2
    t2y = (b[..., 2] * e[..., 1] - b[..., 1] * e[..., 2]) * k2
    prior = _FIT_PRIOR * (size * size)[:, None]
    p1x, p1y = px[..., 0], py[..., 0]
    mu = _PLANE_WEIGHT
    sxx = p1x * p1x + mu * (t1x * t1x + t2x * t2x) + prior * ref[..., 0] ** 2
    syy = p1y * p1y + mu * (t1y * t1y + t2y * t2y) + prior * ref[..., 1] ** 2
    sxy = p1x * p1y + mu * (t1x * t1y + t2x * t2y) + prior * ref[..., 0] * ref[..., 1]
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    dx, dy = np.cos(phi), np.sin(phi)
    flip = np.where(dx * ref[..., 0] + dy * ref[..., 1] < 0.0, -1.0, 1.0)
    dx *= flip
    dy *= flip
    abd = np.arctan2(ref[..., 0] * dy - ref[..., 1] * dx, ref[..., 0] * dx + ref[..., 1] * dy)
    # phalanges in the flexion plane: u along d, w towards the palm (-z); flexion = signed angle between neighbours
    u = px * dx[..., None] + py * dy[..., None]
    w = -v[..., 2]
    ua, ub, wa, wb = u[..., :2], u[..., 1:], w[..., :2], w[..., 1:]
    fingers = out[:, 4:].reshape(T, 4, 4)
    fingers[..., 0] = abd * _FINGER_SIGN
    fingers[..., 1] = np.arctan2(w[..., 0], u[..., 0])
    fingers[..., 2:] = np.arctan2(ua * wb - wa * ub, ua * ub + wa * wb)

    # --- thumb: reference wrist -> CMC, metacarpal v1, phalanges v2, v3
    tref = Vr[:, 0, 0, :2] / np.sqrt(np.sum(Vr[:, 0, 0, :2] ** 2, axis=-1, keepdims=True))
    v1, v2, v3 = Vr[:, 0, 1], Vr[:, 0, 2], Vr[:, 0, 3]
    dxy = v1[:, :2] + 1e-6 * size[:, None] * tref
    dxy /= np.sqrt(np.sum(dxy * dxy, axis=-1, keepdims=True))
    tdx, tdy = dxy[:, 0], dxy[:, 1]
    out[:, 0] = np.arctan2(tref[:, 0] * tdy - tref[:, 1] * tdx, tref[:, 0] * tdx + tref[:, 1] * tdy)
    out[:, 1] = np.arctan2(-v1[:, 2], v1[:, 0] * tdx + v1[:, 1] * tdy)
    e1 = v1 / np.sqrt(bone2[:, 1:2])
    # thumb flexion plane basis: e1 and -h, h = z x d = (-dy, dx, 0)
    u2, w2 = np.sum(v2 * e1, axis=-1), v2[:, 0] * tdy - v2[:, 1] * tdx
    u3, w3 = np.sum(v3 * e1, axis=-1), v3[:, 0] * tdy - v3[:, 1] * tdx
    out[:, 2] = np.arctan2(w2, u2)
    out[:, 3] = np.arctan2(u2 * w3 - w2 * u3, u2 * u3 + w2 * w3)
    ok &= np.isfinite(out).all(axis=-1) & np.isfinite(kp).all(axis=(1, 2))
    return out, R, centre, size, ok


_BONE_PARENT = BONE_PARENTS  # bone i runs from keypoint _BONE_PARENT[i] to keypoint i + 1
_MIRROR = np.array([-1.0, 1.0, 1.0])


def _k2j_single(kp: np.ndarray, mirrored: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """K2J for one ``(21, 3)`` frame: the palm frame and the angles in pure-Python floats, the one linear step (the
    20 bone vectors into the palm frame) in numpy. ~10x faster than the batch path at this size.

    Returns ``(angles (1, 20), palm_R (1, 3, 3), palm_T (1, 3), size)``, or ``None`` if the frame fails any
    validation check (the caller then raises the precise error). Same definitions and results as the batch path.
    """
    if mirrored:
        kp = kp * _MIRROR
    f = kp.ravel().tolist()
    sqrt, atan2 = math.sqrt, math.atan2
    if not math.isfinite(sum(f)):
        return None
    wx, wy, wz = f[0], f[1], f[2]
    size = sqrt((f[27] - wx) ** 2 + (f[28] - wy) ** 2 + (f[29] - wz) ** 2)
    if not 0.04 <= size <= 0.20:
        return None
    # palm frame: centre = centroid of keypoints 0, 5, 9, 13, 17; z = (ring - c) x (index - c); x -> middle MCP
    cx = (wx + f[15] + f[27] + f[39] + f[51]) * 0.2
    cy = (wy + f[16] + f[28] + f[40] + f[52]) * 0.2
    cz = (wz + f[17] + f[29] + f[41] + f[53]) * 0.2
    rx, ry, rz = f[39] - cx, f[40] - cy, f[41] - cz
    ix, iy, iz = f[15] - cx, f[16] - cy, f[17] - cz
    nx, ny, nz = ry * iz - rz * iy, rz * ix - rx * iz, rx * iy - ry * ix
    nn = sqrt(nx * nx + ny * ny + nz * nz)
    if nn == 0.0 or nn < MIN_PALM_SINE * sqrt((rx * rx + ry * ry + rz * rz) * (ix * ix + iy * iy + iz * iz)):
        return None
    zx, zy, zz = nx / nn, ny / nn, nz / nn
    mx, my, mz = f[27] - cx, f[28] - cy, f[29] - cz
    mdz = mx * zx + my * zy + mz * zz
    xx, xy, xz = mx - mdz * zx, my - mdz * zy, mz - mdz * zz
    xn = sqrt(xx * xx + xy * xy + xz * xz)
    if xn < 0.1 * size:
        return None
    xx, xy, xz = xx / xn, xy / xn, xz / xn
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    R = np.array([[[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]]])
    # the 20 bone vectors (wrist -> ray base, then the three segments of each ray) in the palm frame
    V = ((kp[1:] - kp[_BONE_PARENT]) @ R[0]).tolist()
    out = [0.0] * 20
    prior = _FIT_PRIOR * size * size
    mu = _PLANE_WEIGHT
    shortest = size
    for k in range(4, 20, 4):
        (fx, fy, fz), (ax, ay, az), (bx, by, bz), (ex, ey, ez) = V[k], V[k + 1], V[k + 2], V[k + 3]
        fn = sqrt(fx * fx + fy * fy)
        na = sqrt(ax * ax + ay * ay + az * az)
        nb = sqrt(bx * bx + by * by + bz * bz)
        ne = sqrt(ex * ex + ey * ey + ez * ez)
        shortest = min(shortest, sqrt(fn * fn + fz * fz), na, nb, ne)
        if shortest < MIN_BONE_FRACTION * size:
            return None
        fx, fy = fx / fn, fy / fn
        k1, k2 = 1.0 / nb, na / (nb * ne)
        t1x, t1y = (az * bx - ax * bz) * k1, (az * by - ay * bz) * k1
        t2x, t2y = (bz * ex - bx * ez) * k2, (bz * ey - by * ez) * k2
        sxx = ax * ax + mu * (t1x * t1x + t2x * t2x) + prior * fx * fx
        syy = ay * ay + mu * (t1y * t1y + t2y * t2y) + prior * fy * fy
        sxy = ax * ay + mu * (t1x * t1y + t2x * t2y) + prior * fx * fy
        phi = 0.5 * atan2(2.0 * sxy, sxx - syy)
        dx, dy = math.cos(phi), math.sin(phi)
        if dx * fx + dy * fy < 0.0:
            dx, dy = -dx, -dy
        abd = atan2(fx * dy - fy * dx, fx * dx + fy * dy)
        u1, u2, u3 = ax * dx + ay * dy, bx * dx + by * dy, ex * dx + ey * dy
        out[k] = abd if k < 12 else -abd
        out[k + 1] = atan2(-az, u1)
        out[k + 2] = atan2(-u1 * bz + az * u2, u1 * u2 + az * bz)
        out[k + 3] = atan2(-u2 * ez + bz * u3, u2 * u3 + bz * ez)
    # thumb
    (tx, ty, tz), (ax, ay, az), (bx, by, bz), (ex, ey, ez) = V[0], V[1], V[2], V[3]
    tn = sqrt(tx * tx + ty * ty)
    an = sqrt(ax * ax + ay * ay + az * az)
    if min(
        sqrt(tn * tn + tz * tz), an, sqrt(bx * bx + by * by + bz * bz), sqrt(ex * ex + ey * ey + ez * ez)
    ) < (MIN_BONE_FRACTION * size):
        return None
    tx, ty = tx / tn, ty / tn
    dx, dy = ax + 1e-6 * size * tx, ay + 1e-6 * size * ty
    dn = sqrt(dx * dx + dy * dy)
    dx, dy = dx / dn, dy / dn
    out[0] = atan2(tx * dy - ty * dx, tx * dx + ty * dy)
    out[1] = atan2(-az, ax * dx + ay * dy)
    u2, w2 = (bx * ax + by * ay + bz * az) / an, bx * dy - by * dx
    u3, w3 = (ex * ax + ey * ay + ez * az) / an, ex * dy - ey * dx
    out[2] = atan2(w2, u2)
    out[3] = atan2(u2 * w3 - w2 * u3, u2 * u3 + w2 * w3)
    return np.array([out]), R, np.array([[cx, cy, cz]]), size


def rotation_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` ``wxyz`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd's method: take the largest of 4 candidate components for numerical stability
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    for i in range(m.shape[0]):
        a = m[i]
        if k[i] == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[i], 0.0))
            q[i] = (0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s)
        elif k[i] == 1:
            s = 2.0 * math.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 0.0))
            q[i] = ((a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s)
        elif k[i] == 2:
            s = 2.0 * math.sqrt(max(1.0 - a[0, 0] + a[1, 1] - a[2, 2], 0.0))
            q[i] = ((a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s)
        else:
            s = 2.0 * math.sqrt(max(1.0 - a[0, 0] - a[1, 1] + a[2, 2], 0.0))
            q[i] = ((a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


__all__ = [
    "ABDUCTION_SIGN",
    "ANATOMICAL_RANGES",
    "HUMAN_JOINT_NAMES",
    "K2JResult",
    "KeypointError",
    "k2j",
    "k2j_frames",
    "rotation_to_quat_wxyz",
]
