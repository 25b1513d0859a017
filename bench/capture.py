"""``ufg capture`` benchmark: the real hand video (1280x720) tracked by MediaPipe 0.10.21 in ``.venv-capture`` and
streamed to a real studio server (uvicorn on 127.0.0.1, real SQLite, K2J -> JAM -> RTJ -> MuJoCo -> force closure).

Cases (one JSON line each):
- ``video, full speed``: ``ufg capture --video --rate 0`` on the first N frames (frames/s end to end). Baseline:
  MediaPipe alone (``Hands.process``) on the same frames in the same capture venv, no server (frames/s), so ``ratio``
  = value / baseline is the share of the tracking rate that streaming keeps. Target >= 30 frames/s (a webcam).
- ``video, 30 Hz round trip p99``: the same frames played at 30 frames/s like a camera; client round trip p99 (ms,
  frame sent -> reply). No baseline. Target <= 10 ms.
- ``tracking p50``: MediaPipe's own time per frame inside the client (ms). No baseline.

    make capture-venv && .venv/bin/python bench/capture.py [--frames 300] [--hand inspire] [--object mug_small]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import emit

VIDEO = (
    Path(os.environ.get("UFG_SHARED_DATA", ROOT.parent / "shared" / "data"))
    / "human"
    / "hand_video"
    / "human_hand_video.mp4"
)
CAPTURE_PYTHON = os.environ.get("UFG_CAPTURE_PYTHON") or str(ROOT / ".venv-capture" / "bin" / "python")

TRACK_ONLY = """
import sys, time, cv2
from server.capture_client import hand_tracker, landmarks, open_source
source = open_source(video=sys.argv[1])
tracker = hand_tracker()
n = found = 0
t0 = time.perf_counter()
for _, _, bgr in source.frames(int(sys.argv[2])):
    found += landmarks(tracker.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))) is not None
    n += 1
print(n / (time.perf_counter() - t0), found)
"""


def _line(
    case: str, value, unit: str, baseline=None, baseline_name=None, ratio=None, target=None, **extra
) -> None:
    emit("capture", case, value, unit, baseline, baseline_name, target, ratio=ratio, **extra)


def _capture(url: str, token: str, args, rate: float) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "capture",
        "--video",
        str(VIDEO),
        "--max-frames",
        str(args.frames),
    ]
    cmd += ["--rate", str(rate), "--url", url, "--token", token, "--hand", args.hand, "--object", args.object]
    proc = subprocess.run(  # noqa: PLW1510 - the return code is checked
        [*cmd, "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "UFG_CAPTURE_PYTHON": CAPTURE_PYTHON},
    )
    if proc.returncode != 0:
        raise SystemExit(f"ufg capture failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return next(json.loads(x)["summary"] for x in proc.stdout.splitlines() if x.startswith('{"summary"'))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--hand", default="inspire")
    parser.add_argument("--object", default="mug_small")
    args = parser.parse_args()
    if not Path(CAPTURE_PYTHON).exists():
        raise SystemExit(f"{CAPTURE_PYTHON} is missing: run `make capture-venv` first")
    if not VIDEO.exists():
        raise SystemExit(f"the real hand video is missing at {VIDEO} (set UFG_SHARED_DATA)")

    track = subprocess.run(  # noqa: PLW1510 - the return code is checked
        [CAPTURE_PYTHON, "-c", TRACK_ONLY, str(VIDEO), str(args.frames)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if track.returncode != 0:
        raise SystemExit(f"tracking baseline failed: {track.stderr[-2000:]}")
    track_fps = float(track.stdout.split()[-2])

    os.environ["UFG_DATA_DIR"] = tempfile.mkdtemp(prefix="ufg-bench-capture-")
    os.environ["UFG_VIEWER"] = "0"
    os.environ.pop("UFG_DATABASE_URL", None)
    from server.api import create_app
    from server.api.server import ServerThread
    from server.core.config import get_settings

    app = create_app(get_settings(fresh=True), viewer=False)
    with ServerThread(app) as srv:
        token = app.state.admin_token
        fast = _capture(srv.url, token, args, 0)
        paced = _capture(srv.url, token, args, 30)
    _line(
        "video, full speed",
        fast["frames_per_s"],
        "frames/s",
        round(track_fps, 2),
        "MediaPipe Hands.process alone, same frames, same venv",
        round(fast["frames_per_s"] / track_fps, 3),
        ">= 30",
        frames=fast["frames"],
        frames_with_hand=fast["frames_with_hand"],
        errors=fast["errors"],
    )
    _line(
        "video, 30 Hz round trip p99",
        paced["round_trip_ms_p99"],
        "ms",
        target="<= 10",
        p50_ms=paced["round_trip_ms_p50"],
        server_p99_ms=paced["server_ms_p99"],
        frames_per_s=paced["frames_per_s"],
    )
    _line("tracking p50", paced["track_ms_p50"], "ms", frames=paced["frames"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
