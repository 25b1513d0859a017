"""``ufg capture``: track a hand on a webcam or in a video file with MediaPipe Hands and stream it to a live session.

A process of its own, run in ``.venv-capture`` (``make capture-venv``): MediaPipe 0.10.21, the last release that
bundles its hand model (legacy ``mp.solutions.hands``, offline), pins numpy<2 and opencv-contrib-python, so it cannot
live in the studio's environment (numpy>=2). This module imports only the stdlib, numpy (1.x or 2.x), opencv,
mediapipe and our pure client (``server.client``: httpx + websockets); never MuJoCo, SQLAlchemy or ``server.sim``.

    .venv-capture/bin/python -m server.capture_client --video clip.mp4 --token T --hand inspire --object mug_small

Per frame: MediaPipe's *world landmarks* (metres, the hand's shape and orientation, centred near the hand) are moved
to the hand's estimated position in the camera frame (:func:`camera_keypoints`: pinhole, focal length ~ image width,
depth from the palm's apparent size), and sent as a JSON keypoint frame ``{seq, t, frame: "camera", handedness,
keypoints}`` (``docs/api.md``). The server runs K2J -> JAM -> RTJ -> MuJoCo -> force closure and answers; this client
prints force closure and latency once a second. ``seq`` is the video/camera frame index, ``t`` the frame's time
(seconds: video position, or since the start for a camera).

Handedness comes from ``--handedness`` (default right), not MediaPipe's label, which depends on whether the image
is mirrored. Ctrl-C (SIGINT) or the end of the video stops it cleanly: the session is closed (unless ``--keep``) and a
summary printed; exit code 0. Bad input (no camera, unreadable video, no token, the studio refusing) prints
``ufg: error: ...`` and exits 2. A stream that drops (the network, a restarting proxy) is reopened with backoff
(:class:`_Link`, 1, 2, 4, 8 then every 10 s) while tracking goes on; the frames seen meanwhile are not sent
(``unsent`` in the summary). A closed or no longer live session ends the capture (exit 2, the server's reason).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, Self

import numpy as np

from server.client import FINAL_CLOSES, RETRY_S, StudioClient, StudioError
from server.errors import UserError

# MediaPipe's C++ side logs through glog/absl and opencv through its own logger: keep warnings about model signatures
# and V4L probing off the user's terminal (set these variables yourself to see them).
os.environ.setdefault("GLOG_minloglevel", "2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")

#: Keypoints of the palm centre (wrist + four MCPs), as in ``server.human.keypoints.palm_frame``.
PALM_POINTS = (0, 5, 9, 13, 17)
#: Bones whose metric length against their length in pixels gives the hand's depth (stiff palm bones only).
SIZE_BONES = ((0, 5), (0, 17), (5, 17), (0, 9))


class CaptureError(UserError):
    """The capture client cannot run: no camera, an unreadable video, MediaPipe missing, bad options."""

    code = "capture"


# -- geometry ----------------------------------------------------------------------------------------------------
def camera_keypoints(
    world: np.ndarray, image: np.ndarray, width: int, height: int, focal_px: float | None = None
) -> np.ndarray:
    """MediaPipe world landmarks placed at the hand's estimated position in the camera frame.

    ``world`` (21, 3): MediaPipe's world landmarks, metres, camera axes (x right, y down, z away from the camera),
    origin near the hand's centre. ``image`` (21, 2+): the image landmarks, normalised to [0, 1] by ``width`` and
    ``height`` pixels. Pinhole model with the principal point at the image centre and focal length ``focal_px``
    (default ``width``: a ~53 degree webcam): depth ``Z = f * metric / pixels`` over :data:`SIZE_BONES`, then the palm
    centre (:data:`PALM_POINTS`) goes to ``((u - cx) Z / f, (v - cy) Z / f, Z)``. Returns (21, 3) metres, camera
    frame; the shape is ``world``'s, only translated. The same estimate as the webcam page (``web/js/capture.js``).
    """
    world = np.asarray(world, dtype=float).reshape(21, 3)
    image = np.asarray(image, dtype=float).reshape(21, -1)[:, :2]
    if width <= 0 or height <= 0:
        raise CaptureError(f"image size must be positive, got {width} x {height}", code="bad_image")
    f = float(focal_px or width)
    pix = image * np.array([width, height], dtype=float)
    a, b = np.array(SIZE_BONES).T
    metric = float(np.linalg.norm(world[a] - world[b], axis=1).sum())
    pixels = float(np.linalg.norm(pix[a] - pix[b], axis=1).sum())
    depth = f * metric / pixels if pixels > 1.0 else 0.5
    centre_px = pix[list(PALM_POINTS)].mean(axis=0) - np.array([width / 2.0, height / 2.0])
    target = np.array([centre_px[0] * depth / f, centre_px[1] * depth / f, depth])
    return world - world[list(PALM_POINTS)].mean(axis=0) + target


def landmarks(result) -> tuple[np.ndarray, np.ndarray] | None:
    """The first hand of a legacy ``mp.solutions.hands`` result as ``(world (21,3) m, image (21,3) normalised)``,
    or None when no hand was found."""
    worlds = getattr(result, "multi_hand_world_landmarks", None)
    images = getattr(result, "multi_hand_landmarks", None)
    if not worlds or not images:
        return None
    world = np.array([[p.x, p.y, p.z] for p in worlds[0].landmark], dtype=float)
    image = np.array([[p.x, p.y, p.z] for p in images[0].landmark], dtype=float)
    return world, image


# -- sources -----------------------------------------------------------------------------------------------------
@dataclass
class Source:
    """An opened camera or video file (``cv2.VideoCapture``); ``fps`` is the file's (or 0 when unknown)."""

    capture: Any  # a cv2.VideoCapture (cv2 is in the capture venv only, and ships no types)
    name: str
    is_video: bool
    fps: float
    width: int
    height: int
    n_frames: int

    def frames(
        self, max_frames: int = 0, rate: float | None = None
    ) -> Iterator[tuple[int, float, np.ndarray]]:
        """``(index, t seconds, BGR image)`` until the video ends (no looping) or ``max_frames`` (0 = no limit).
        ``rate`` (frames/s) paces a video file like a camera; None reads as fast as the caller takes frames."""
        t0 = time.perf_counter()
        index = 0
        while not max_frames or index < max_frames:
            if rate:
                delay = t0 + index / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            ok, image = self.capture.read()
            if not ok or image is None:
                return
            t = index / self.fps if self.is_video and self.fps > 0 else time.perf_counter() - t0
            yield index, t, image
            index += 1

    def close(self) -> None:
        self.capture.release()


def open_source(camera: int | None = None, video: str | None = None, studio_url: str = "") -> Source:
    """Open ``video`` (a file) or ``camera`` (an index); raises :class:`CaptureError` naming what failed (with the
    studio's webcam page, at ``studio_url``, as the way out when there is no camera)."""
    import cv2

    if video is not None:
        if not os.path.isfile(video):
            raise CaptureError(f"--video {video}: no such file", code="no_video")
        cap = cv2.VideoCapture(video)
        name = video
    else:
        index = 0 if camera is None else int(camera)
        cap = cv2.VideoCapture(index)
        name = f"camera {index}"
    if not cap.isOpened():
        cap.release()
        if video is not None:
            raise CaptureError(f"--video {video}: opencv cannot decode it", code="bad_video")
        raise CaptureError(
            f"cannot open {name}: no webcam at that index (try another --camera, --video FILE, or the browser "
            f"capture page {studio_url.rstrip('/')}/capture.html)",
            code="no_camera",
        )
    return Source(
        capture=cap,
        name=name,
        is_video=video is not None,
        fps=float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
        width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        n_frames=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if video is not None else 0,
    )


def hand_tracker(model_complexity: int = 1, min_detection_confidence: float = 0.5, static: bool = False):
    """A legacy MediaPipe Hands tracker (bundled models, no download); :class:`CaptureError` without mediapipe."""
    try:
        from mediapipe.python.solutions import hands as mp_hands
    except ImportError as exc:
        raise CaptureError(
            f"MediaPipe 0.10.21 is not importable here ({exc}): run `make capture-venv` and use "
            ".venv-capture/bin/python (ufg capture does that by itself)",
            code="missing_mediapipe",
        ) from None
    return mp_hands.Hands(
        static_image_mode=static,
        max_num_hands=1,
        model_complexity=model_complexity,
        min_detection_confidence=min_detection_confidence,
        min_tracking_confidence=0.5,
    )


# -- statistics --------------------------------------------------------------------------------------------------
@dataclass
class CaptureStats:
    """Counts and latencies of one capture (whole run, and the current one-second window for the live line)."""

    frames: int = 0
    hands: int = 0
    sent: int = 0
    replies: int = 0
    errors: int = 0
    force_closure: int = 0
    max_epsilon: float = 0.0
    round_trip_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    track_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    last_error: str = ""
    reconnects: int = 0
    unsent: int = 0  # frames with a hand tracked while the stream was down

    def add_reply(self, reply: dict, round_trip_ms: float) -> None:
        if "error" in reply:
            self.errors += 1
            err = reply["error"]
            self.last_error = f"{err.get('code')}: {err.get('reason')}" if isinstance(err, dict) else str(err)
            return
        self.replies += 1
        self.force_closure += bool(reply.get("force_closure"))
        self.max_epsilon = max(self.max_epsilon, float(reply.get("epsilon") or 0.0))
        self.round_trip_ms.append(round_trip_ms)
        self.server_ms.append(float(reply.get("latency_ms") or 0.0))

    def to_dict(self) -> dict:
        def pct(values: list[float], q: float) -> float | None:
            return round(float(np.percentile(values, q)), 3) if values else None

        return {
            "frames": self.frames,
            "frames_with_hand": self.hands,
            "sent": self.sent,
            "replies": self.replies,
            "errors": self.errors,
            "force_closure_frames": self.force_closure,
            "max_epsilon": self.max_epsilon,
            "round_trip_ms_p50": pct(self.round_trip_ms, 50),
            "round_trip_ms_p99": pct(self.round_trip_ms, 99),
            "server_ms_p50": pct(self.server_ms, 50),
            "server_ms_p99": pct(self.server_ms, 99),
            "track_ms_p50": pct(self.track_ms, 50),
            "wall_s": round(self.wall_s, 3),
            "frames_per_s": round(self.frames / self.wall_s, 2) if self.wall_s > 0 else 0.0,
            "reconnects": self.reconnects,
            "unsent": self.unsent,
        }


def live_line(window: CaptureStats, seconds: float, elapsed: float) -> str:
    """The once-a-second status line: tracking rate, detections, force closure, latencies."""
    d = window.to_dict()
    fc = (
        f"FORCE CLOSURE in {window.force_closure}/{window.replies} (eps max {window.max_epsilon:.4f})"
        if window.force_closure
        else f"no closure ({window.replies} replies)"
    )
    rt = f"{d['round_trip_ms_p50']:.1f}" if d["round_trip_ms_p50"] is not None else "-"
    sv = f"{d['server_ms_p50']:.1f}" if d["server_ms_p50"] is not None else "-"
    tr = f"{d['track_ms_p50']:.0f}" if d["track_ms_p50"] is not None else "-"
    line = (
        f"{elapsed:6.1f} s: {window.frames / seconds:5.1f} frames/s, hand in {window.hands}/{window.frames}, {fc}; "
        f"round trip {rt} ms, server {sv} ms, tracking {tr} ms"
    )
    if window.errors:
        line += f"; {window.errors} error(s), last {window.last_error}"
    return line


# -- the stream, reopened after a drop ---------------------------------------------------------------------------


class _Link:
    """The session's stream for the capture loop: a dropped connection (network, a proxy restart; 4409 while the
    server still holds the dropped one) is reopened with backoff while tracking goes on, and the frames seen
    meanwhile are not sent (``unsent``). The first open and the :data:`FINAL_CLOSES` raise."""

    def __init__(self, client, session_id: int, handedness: str, stats: CaptureStats) -> None:
        self.client, self.session_id, self.handedness, self.stats = client, session_id, handedness, stats
        self.stream = self._open()
        self.attempt = 0
        self.retry_at = 0.0

    def _open(self):
        return self.client.stream(self.session_id, frame="camera", handedness=self.handedness)

    def _lost(self, exc: Exception) -> None:
        if self.stream is not None:
            with contextlib.suppress(Exception):
                self.stream.close()
        self.stream = None
        wait = RETRY_S[min(self.attempt, len(RETRY_S) - 1)]
        self.attempt += 1
        self.retry_at = time.perf_counter() + wait
        print(f"stream lost ({exc}): reconnecting in {wait:g} s (attempt {self.attempt})", file=sys.stderr,
              flush=True)  # fmt: skip

    def round_trip(self, index: int, kp: np.ndarray, t: float) -> dict | None:
        """The reply to this frame, or None when the stream is down (the frame is not sent)."""

        if self.stream is None:
            if time.perf_counter() < self.retry_at:
                return None
            try:
                self.stream = self._open()
            except StudioError as exc:
                if exc.code in FINAL_CLOSES:
                    raise
                self._lost(exc)
                return None
            self.attempt = 0
            self.stats.reconnects += 1
            print(f"stream to session {self.session_id} open again", file=sys.stderr, flush=True)
        try:
            return self.stream.round_trip(index, kp, t=t)
        except StudioError as exc:
            if exc.code in FINAL_CLOSES:
                raise
            self._lost(exc)
            return None

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
            self.stream = None


# -- the capture loop --------------------------------------------------------------------------------------------
class _Stop:
    """SIGINT / SIGTERM set ``requested`` (the loop finishes the current frame, then closes cleanly); a second
    signal aborts with KeyboardInterrupt."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Callable[[int, FrameType | None], Any] | int | signal.Handlers | None] = {}

    def __enter__(self) -> Self:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def run_capture(args: argparse.Namespace) -> int:
    """Open the source, a session and its stream; track, send, print; close. Returns the exit code (0)."""

    if not args.token:
        raise CaptureError("an API token is needed: --token T or UFG_TOKEN", code="no_token")
    if args.max_frames < 0:
        raise CaptureError(f"--max-frames must be >= 0, got {args.max_frames}", code="bad_option")
    handedness = args.handedness or "right"
    source = open_source(camera=args.camera, video=args.video, studio_url=args.url)
    tracker = None
    client = None
    try:
        tracker = hand_tracker(args.model_complexity, args.min_detection_confidence)
        calibration: int | str = args.calibration
        if isinstance(calibration, str) and calibration.isdigit():
            calibration = int(calibration)
        client = StudioClient(args.url, args.token)
        session = client.create_session(
            args.hand, args.object, calibration=calibration, handedness=handedness, mode="capture"
        )
        sid = session["id"]
        size = f"{source.width}x{source.height}"
        rate = _video_rate(args, source)
        pace = f", played at {rate:g} frames/s" if rate else ", played as fast as tracking goes"
        extent = f", {source.n_frames} frames at {source.fps:g} fps{pace}" if source.is_video else ""
        print(
            f"session {sid}: {args.hand} on {args.object}, {handedness} hand from {source.name} ({size}{extent}); "
            f"{'end of video' if source.is_video else 'Ctrl-C'} stops",
            flush=True,
        )
        stats = _stream(args, client, sid, source, tracker, handedness)
        summary = {"session": sid, **stats.to_dict()}
        if args.json:
            print(json.dumps({"summary": summary}), flush=True)
        else:
            d = summary
            print(
                f"session {sid}: {stats.frames} frames, hand in {stats.hands}, {stats.replies} replies, "
                f"{stats.errors} errors, force closure in {stats.force_closure} (max eps {stats.max_epsilon:.4f}); "
                f"round trip p50 {d['round_trip_ms_p50']} ms, p99 {d['round_trip_ms_p99']} ms; tracking p50 "
                f"{d['track_ms_p50']} ms; {d['frames_per_s']} frames/s"
                + (f"; stream reopened {stats.reconnects} time(s), {stats.unsent} frame(s) not sent while it was "
                   "down" if stats.reconnects or stats.unsent else ""),
                flush=True,
            )
        if args.keep:
            print(f"session {sid} left open: capture with POST /api/sessions/{sid}/captures", flush=True)
        else:
            client.close_session(sid)
    finally:
        if tracker is not None:
            tracker.close()
        source.close()
        if client is not None:
            client.close()
    return 0


def _stream(args, client, session_id: int, source: Source, tracker, handedness: str) -> CaptureStats:
    import cv2

    stats, window = CaptureStats(), CaptureStats()
    t0 = last_print = time.perf_counter()
    parent = os.getppid()
    link = _Link(client, session_id, handedness, stats)
    with _Stop() as stop, contextlib.closing(link):
        for index, t, bgr in source.frames(args.max_frames, _video_rate(args, source)):
            if stop.requested or os.getppid() != parent:  # Ctrl-C, or `ufg capture` (our parent) is gone
                break
            stats.frames += 1
            window.frames += 1
            started = time.perf_counter()
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            rgb.flags.writeable = False
            found = landmarks(tracker.process(rgb))
            track_ms = (time.perf_counter() - started) * 1e3
            stats.track_ms.append(track_ms)
            window.track_ms.append(track_ms)
            if found is not None:
                stats.hands += 1
                window.hands += 1
                kp = camera_keypoints(found[0], found[1], bgr.shape[1], bgr.shape[0], args.focal_px)
                sent = time.perf_counter()
                reply = link.round_trip(index, kp, t=t)
                rt_ms = (time.perf_counter() - sent) * 1e3
                if reply is None:  # the stream is down: reconnecting
                    stats.unsent += 1
                else:
                    stats.sent += 1
                    stats.add_reply(reply, rt_ms)
                    window.add_reply(reply, rt_ms)
                    if args.json:
                        print(json.dumps(_reply_line(reply, rt_ms)), flush=True)
                    elif "error" in reply and window.errors == 1:
                        print(f"frame {index}: error {stats.last_error}", flush=True)
            if args.preview and _show_preview(bgr, found):
                break
            now = time.perf_counter()
            if now - last_print >= 1.0:
                if not args.json:
                    print(live_line(window, now - last_print, now - t0), flush=True)
                window, last_print = CaptureStats(), now
    stats.wall_s = time.perf_counter() - t0
    if args.preview:
        cv2.destroyAllWindows()
    return stats


def _video_rate(args, source: Source) -> float | None:
    """Frames/s to play a video at: ``--rate`` (0 = as fast as tracking goes), default the file's own fps."""
    if not source.is_video:
        return None
    if args.rate is None:
        return source.fps if source.fps > 0 else None
    if args.rate < 0:
        raise CaptureError(f"--rate must be >= 0 frames/s, got {args.rate:g}", code="bad_option")
    return args.rate or None


def _reply_line(reply: dict, round_trip_ms: float) -> dict:
    keys = (
        "seq",
        "t",
        "force_closure",
        "epsilon",
        "latency_ms",
        "fingers",
        "penetration",
        "dropped",
        "error",
    )
    line = {k: reply[k] for k in keys if k in reply}
    if "contacts" in reply:
        line["contacts"] = len(reply["contacts"])
    line["round_trip_ms"] = round(round_trip_ms, 3)
    return line


def _show_preview(bgr: np.ndarray, found: tuple[np.ndarray, np.ndarray] | None) -> bool:
    """Draw the tracked landmarks in a window; True when the user pressed q or Esc."""
    import cv2

    view = bgr.copy()
    if found is not None:
        h, w = view.shape[:2]
        for x, y in found[1][:, :2] * np.array([w, h]):
            cv2.circle(view, (int(x), int(y)), 4, (0, 255, 0), -1)
    cv2.imshow("ufg capture (q: stop)", view)
    return (cv2.waitKey(1) & 0xFF) in (ord("q"), 27)


# -- command line ------------------------------------------------------------------------------------------------
def add_capture_options(p: argparse.ArgumentParser) -> None:
    """The options of ``ufg capture`` (shared by ``server.cli.api`` and this module's own ``main``)."""
    src = p.add_mutually_exclusive_group()
    src.add_argument("--camera", type=int, default=None, help="camera index (default 0)")
    src.add_argument("--video", default=None, help="a video file instead of a camera (played once, no loop)")
    p.add_argument("--url", default=os.environ.get("UFG_URL", "http://127.0.0.1:8000"), help="studio URL")
    p.add_argument("--token", default=os.environ.get("UFG_TOKEN"), help="API token (default: UFG_TOKEN)")
    p.add_argument("--hand", required=True, help="robot hand (e.g. inspire, shadow, inspire_left)")
    p.add_argument("--object", required=True, help="object (e.g. bottle_small)")
    p.add_argument("--calibration", default="active", help="'active', 'default' or a version number")
    p.add_argument(
        "--handedness",
        default=None,
        choices=("right", "left"),
        help="your hand's side (default right; MediaPipe's own label depends on mirroring and is ignored)",
    )
    p.add_argument(
        "--keep", action="store_true", help="leave the session open at the end (to capture from it)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON line per reply and a JSON summary")
    p.add_argument("--max-frames", type=int, default=0, help="stop after so many frames (0 = no limit)")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="--video only: frames/s to play it at (default the file's fps, like a camera; 0 = as fast as possible)",
    )
    p.add_argument(
        "--model-complexity", type=int, default=1, choices=(0, 1), help="MediaPipe hand model: 0 lite, 1 full"
    )
    p.add_argument(
        "--min-detection-confidence", type=float, default=0.5, help="MediaPipe palm detection threshold"
    )
    p.add_argument(
        "--focal-px",
        type=float,
        default=None,
        help="camera focal length in pixels (default: the image width)",
    )
    p.add_argument(
        "--preview", action="store_true", help="show the video with the tracked landmarks (q stops)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="ufg capture",
        description="track a hand (webcam or video) with MediaPipe and stream it to the studio",
    )
    add_capture_options(parser)
    args = parser.parse_args(argv)
    try:
        return run_capture(args)
    except UserError as exc:
        print(f"ufg: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ufg capture: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
