"""The force-closure indicator text and the stream statistics shown in the viewer.

The indicator reads the grasp-quality result of the frame on screen (``server.pipeline.FrameResult``: the paper's
6-ray friction cones, mu 0.5, wrench hull; epsilon = the Ferrari-Canny radius of the largest ball about the origin
inside the hull, torques over the object's radius L):

    FORCE CLOSURE · ε 0.042 · 4 contacts        (green)
    NO FORCE CLOSURE · 1 contact                (red)

Below it, which fingers touch the object's functional parts (:func:`functional_text`): ``on trigger: index · on
handle: middle, ring``.

Public: :func:`indicator_text`, :func:`indicator_color`, :func:`functional_text`, :class:`StreamStats`.
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np

GREEN = (34, 160, 70)
RED = (200, 40, 40)
GREY = (120, 120, 120)


def _contacts(n: int) -> str:
    return f"{n} contact" if n == 1 else f"{n} contacts"


def indicator_text(force_closure: bool | None, epsilon: float, n_contacts: int) -> str:
    """``"FORCE CLOSURE · ε 0.042 · 4 contacts"`` / ``"NO FORCE CLOSURE · 1 contact"``; ``force_closure=None``
    (no frame yet) gives ``"NO FRAME YET"``. ``epsilon`` is dimensionless (wrench units, torques over L)."""
    if force_closure is None:
        return "NO FRAME YET"
    if force_closure:
        return f"FORCE CLOSURE · ε {epsilon:.3f} · {_contacts(int(n_contacts))}"
    return f"NO FORCE CLOSURE · {_contacts(int(n_contacts))}"


def functional_text(functional: dict[str, list[str]] | None) -> str:
    """``{part: [fingers]}`` (``server.sim.contacts.functional_contacts``, a grasp's ``meta.functional``) ->
    ``"on trigger: index · on handle: middle, ring"``; ``""`` when no finger is on a part."""
    return " · ".join(f"on {part}: {', '.join(fingers)}" for part, fingers in (functional or {}).items())


def indicator_color(force_closure: bool | None) -> tuple[int, int, int]:
    """RGB 0..255: green for force closure, red without, grey before the first frame."""
    if force_closure is None:
        return GREY
    return GREEN if force_closure else RED


class StreamStats:
    """Frames per second and latency (server receive -> result ready, milliseconds) over a sliding window of the
    last ``window_s`` seconds. Thread-safe: the session worker calls :meth:`add`, the viewer reads."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = float(window_s)
        self._samples: collections.deque[tuple[float, float]] = collections.deque()
        self._lock = threading.Lock()
        self.total = 0

    def add(self, latency_ms: float, now: float | None = None) -> None:
        now = time.perf_counter() if now is None else now
        with self._lock:
            self._samples.append((now, float(latency_ms)))
            self.total += 1
            self._trim(now)

    def _trim(self, now: float) -> None:
        while self._samples and now - self._samples[0][0] > self.window_s:
            self._samples.popleft()

    def snapshot(self, now: float | None = None) -> dict[str, float]:
        """``{"fps", "p50_ms", "p99_ms", "frames"}`` over the window (zeros when empty)."""
        now = time.perf_counter() if now is None else now
        with self._lock:
            self._trim(now)
            samples = list(self._samples)
            total = self.total
        if not samples:
            return {"fps": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "frames": float(total)}
        lat = np.array([s[1] for s in samples])
        fps = 0.0
        if len(samples) > 1:
            fps = (len(samples) - 1) / max(samples[-1][0] - samples[0][0], 1e-9)
        return {
            "fps": float(fps),
            "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)),
            "frames": float(total),
        }

    def text(self, now: float | None = None) -> str:
        s = self.snapshot(now)
        return f"{s['fps']:.1f} frames/s · latency p50 {s['p50_ms']:.2f} ms · p99 {s['p99_ms']:.2f} ms"
