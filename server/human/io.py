"""Reading keypoint files: ``.npy`` arrays, our keypoint JSON and MediaPipe Tasks JSON.

Formats (detected from the content, not the file name):

* **npy**: a numpy array ``(T, 21, 3)`` or ``(21, 3)``, metres, MediaPipe order (``np.save``). No handedness or
  frame information: ``handedness`` defaults to ``"right"``, ``frame`` to ``"world"``.
* **our JSON**: ``{"frame": "world" | "camera" | "wrist", "handedness": "right" | "left", "fps": 30.0,
  "frames": [[[x, y, z] x 21], ...]}`` (metres; ``fps`` optional; a frame may be ``null`` for "no hand"). A bare
  JSON list of frames is accepted too.
* **MediaPipe Tasks JSON**: ``{"meta": {...}, "frames": [{"frame": i, "hands": [{"handedness": "Right",
  "score": s, "world_landmarks_m": [[x, y, z] x 21], ...}]}]}`` (the shape written by our capture tools and of
  ``shared/data/human/mediapipe_keypoints``). ``world_landmarks_m`` (metres, origin near the hand's centre) is used;
  a frame with no hand becomes a per-frame error. With several hands in a frame, the one whose label matches the
  requested handedness is taken, else the highest score. MediaPipe's handedness label is unreliable (it depends on
  whether the image was mirrored): pass ``handedness`` to override it.

Every reader returns a :class:`KeypointRecording`: keypoints ``(T, 21, 3)`` with NaN rows for the frames in
``errors``, so frame numbers stay those of the file. Junk, truncated or absurdly large files raise
:class:`KeypointFileError` after reading at most a few bytes (the size and the header are checked first).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.errors import UserError
from server.human.keypoints import check_handedness

MAX_JSON_BYTES = 64 * 1024 * 1024
"""Largest JSON keypoint file read (~50k frames, half an hour at 30 fps); bigger ones should be ``.npy``."""
MAX_NPY_BYTES = 512 * 1024 * 1024
"""Largest ``.npy`` keypoint array read (~1M frames)."""
FRAME_KINDS = ("world", "camera", "wrist")
_NPY_MAGIC = b"\x93NUMPY"


class KeypointFileError(UserError):
    """A keypoint file that cannot be read (missing, junk, wrong format or shape)."""

    code = "bad_file"


@dataclass(frozen=True)
class KeypointRecording:
    """Keypoints read from a file.

    ``keypoints`` ``(T, 21, 3)`` float64 metres (NaN rows for the frames in ``errors``); ``handedness``
    ``"right"|"left"``; ``frame`` ``"world"|"camera"|"wrist"`` (the frame the coordinates are expressed in);
    ``errors`` ``{frame: message}`` for frames with no usable hand; ``source`` ``"npy"|"json"|"mediapipe"``;
    ``fps`` when the file states it.
    """

    keypoints: np.ndarray
    handedness: str
    frame: str
    errors: dict[int, str] = field(default_factory=dict)
    source: str = "npy"
    fps: float | None = None
    path: Path | None = None

    @property
    def n_frames(self) -> int:
        return int(self.keypoints.shape[0])


def read_keypoints(path: str | os.PathLike[str], handedness: str | None = None) -> KeypointRecording:
    """Read a keypoint file (``.npy``, our JSON or MediaPipe Tasks JSON; see the module docstring).

    ``handedness`` (``"right"|"left"``) overrides what the file says. Raises :class:`KeypointFileError` for a
    missing, unreadable or malformed file; frames with no usable hand are reported in ``errors`` instead.
    """
    p = Path(path)
    override = check_handedness(handedness) if handedness is not None else None
    try:
        size = p.stat().st_size
        with p.open("rb") as fh:
            head = fh.read(64)
    except FileNotFoundError:
        raise KeypointFileError(f"keypoint file not found: {p}", code="not_found") from None
    except IsADirectoryError:
        raise KeypointFileError(f"{p} is a directory, not a keypoint file") from None
    except OSError as exc:
        raise KeypointFileError(f"cannot read keypoint file {p}: {exc.strerror or exc}") from None
    if head.startswith(_NPY_MAGIC):
        return _read_npy(p, size, override)
    stripped = head.lstrip(b" \t\r\n\xef\xbb\xbf")
    if stripped[:1] in (b"{", b"["):
        return _read_json(p, size, override)
    if not head:
        raise KeypointFileError(f"{p} is empty")
    raise KeypointFileError(
        f"{p} is not a keypoint file: expected a .npy array (T x 21 x 3, metres) or a JSON document "
        f"(our keypoint JSON or MediaPipe Tasks JSON); it starts with bytes {head[:8]!r}"
    )


def _read_npy(p: Path, size: int, override: str | None) -> KeypointRecording:
    if size > MAX_NPY_BYTES:
        raise KeypointFileError(
            f"{p} is {size / 2**20:.0f} MiB, larger than the {MAX_NPY_BYTES >> 20} MiB limit"
        )
    fmt = np.lib.format
    try:
        with p.open("rb") as fh:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, _fortran, dtype = fmt.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, _fortran, dtype = fmt.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            offset = fh.tell()
    except (ValueError, OSError, SyntaxError, EOFError) as exc:
        raise KeypointFileError(f"{p} is not a valid .npy file: {exc}") from None
    if dtype.hasobject or dtype.kind not in "fiu":
        raise KeypointFileError(f"{p}: keypoints must be a numeric array, got dtype {dtype}")
    if not (len(shape) == 3 and shape[1:] == (21, 3)) and shape != (21, 3):
        raise KeypointFileError(
            f"{p}: keypoints must have shape (T, 21, 3) or (21, 3), got {shape}", code="shape"
        )
    expected = offset + int(np.prod(shape)) * dtype.itemsize
    if size < expected:
        raise KeypointFileError(f"{p} is truncated: {size} bytes, the header announces {expected}")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise KeypointFileError(f"{p} could not be loaded: {exc}") from None
    kp = np.asarray(arr, dtype=np.float64).reshape(-1, 21, 3)
    return KeypointRecording(kp, override or "right", "world", {}, "npy", None, p)


def _read_json(p: Path, size: int, override: str | None) -> KeypointRecording:
    if size > MAX_JSON_BYTES:
        raise KeypointFileError(
            f"{p} is {size / 2**20:.0f} MiB, larger than the {MAX_JSON_BYTES >> 20} MiB limit for JSON keypoint "
            f"files (save long recordings as .npy)"
        )
    try:
        doc = json.loads(p.read_bytes())
    except UnicodeDecodeError:
        raise KeypointFileError(f"{p} is not UTF-8 JSON text") from None
    except json.JSONDecodeError as exc:
        raise KeypointFileError(
            f"{p} is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except RecursionError:
        raise KeypointFileError(f"{p} is not a keypoint JSON file (nested too deeply)") from None
    if isinstance(doc, list):
        doc = {"frames": doc}
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise KeypointFileError(
            f'{p}: a keypoint JSON file needs a top-level "frames" list (our format: '
            f'{{"frame": "world", "handedness": "right", "frames": [[[x, y, z] x 21], ...]}}, or MediaPipe Tasks JSON)'
        )
    frames = doc["frames"]
    if not frames:
        raise KeypointFileError(f"{p} has no frames")
    if all(isinstance(f, dict) and "hands" in f for f in frames):
        return _from_mediapipe(p, doc, override)
    return _from_ours(p, doc, override)


def _fps(value: object) -> float | None:
    return (
        float(value)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
        else None
    )


def _points(value: object) -> np.ndarray | None:
    """``value`` as a finite-or-NaN float ``(21, 3)`` array, or ``None`` if it is not 21 triples of numbers."""
    if not isinstance(value, list) or len(value) != 21:
        return None
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return arr if arr.shape == (21, 3) else None


def _from_ours(p: Path, doc: dict[str, Any], override: str | None) -> KeypointRecording:
    kind = doc.get("frame", "world")
    if kind not in FRAME_KINDS:
        raise KeypointFileError(f'{p}: "frame" must be one of {", ".join(FRAME_KINDS)}, got {kind!r}')
    try:
        hand = override or check_handedness(doc.get("handedness", "right"))
    except UserError:
        raise KeypointFileError(
            f'{p}: "handedness" must be "right" or "left", got {doc.get("handedness")!r}'
        ) from None
    frames = doc["frames"]
    kp = np.full((len(frames), 21, 3), np.nan)
    errors: dict[int, str] = {}
    try:
        whole = np.asarray(frames, dtype=np.float64)  # fast path: every frame well formed
    except (TypeError, ValueError):
        whole = None
    if whole is not None and whole.shape == kp.shape:
        kp[:] = whole
    else:
        for i, f in enumerate(frames):
            if f is None:
                errors[i] = f"frame {i}: no hand"
                continue
            pts = _points(f)
            if pts is None:
                errors[i] = f"frame {i}: expected 21 points of 3 numbers [x, y, z] (metres)"
            else:
                kp[i] = pts
    return KeypointRecording(kp, hand, kind, errors, "json", _fps(doc.get("fps")), p)


def _from_mediapipe(p: Path, doc: dict[str, Any], override: str | None) -> KeypointRecording:
    frames = doc["frames"]
    labels: Counter[str] = Counter()
    for f in frames:
        for h in f.get("hands") or []:
            if isinstance(h, dict) and isinstance(h.get("handedness"), str):
                labels[h["handedness"].strip().lower()] += 1
    if override:
        hand = override
    elif labels:
        top = labels.most_common(1)[0][0]
        hand = top if top in ("right", "left") else "right"
    else:
        hand = "right"
    kp = np.full((len(frames), 21, 3), np.nan)
    errors: dict[int, str] = {}
    for i, f in enumerate(frames):
        hands = [h for h in (f.get("hands") or []) if isinstance(h, dict)]
        if not hands:
            errors[i] = f"frame {i}: no hand detected"
            continue
        matching = [h for h in hands if str(h.get("handedness", "")).strip().lower() == hand]
        pick = max(
            matching or hands,
            key=lambda h: score if isinstance(score := h.get("score"), (int, float)) else 0.0,
        )
        pts = _points(pick.get("world_landmarks_m", pick.get("world_landmarks")))
        if pts is None:
            errors[i] = f"frame {i}: the hand has no world_landmarks_m (21 points of [x, y, z] metres)"
        else:
            kp[i] = pts
    meta = given if isinstance(given := doc.get("meta"), dict) else {}
    return KeypointRecording(kp, hand, "world", errors, "mediapipe", _fps(meta.get("fps")), p)


def write_keypoints_json(
    path: str | os.PathLike[str], keypoints: np.ndarray, handedness: str = "right", frame: str = "world",
    fps: float | None = None,
) -> Path:  # fmt: skip
    """Write ``(T, 21, 3)`` keypoints (metres) as our keypoint JSON; NaN frames are written as ``null``."""
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 21, 3)
    if frame not in FRAME_KINDS:
        raise KeypointFileError(f"frame must be one of {', '.join(FRAME_KINDS)}, got {frame!r}")
    doc: dict[str, object] = {"frame": frame, "handedness": check_handedness(handedness)}
    if fps:
        doc["fps"] = float(fps)
    doc["frames"] = [None if not np.isfinite(f).all() else np.round(f, 7).tolist() for f in kp]
    out = Path(path)
    out.write_text(json.dumps(doc))
    return out


__all__ = ["KeypointFileError", "KeypointRecording", "read_keypoints", "write_keypoints_json"]
