"""``ufg capture`` end to end: MediaPipe 0.10.21 (legacy Hands, its bundled model) in ``.venv-capture`` tracks the
real hand video, streams it to a real studio server and exits 0; the server's K2J angles of the received frames agree
with K2J of the reference MediaPipe landmarks of the same video frames; Ctrl-C closes the session cleanly.

The capture venv is built by ``make capture-venv`` when missing (pip from the index; kept at the repo root so later
runs reuse it). Outside CI a build that cannot reach the index skips with the reason; in CI it fails."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from api_harness import running_studio
from conftest import REPO_ROOT, in_ci, require_shared

pytestmark = [pytest.mark.shared, pytest.mark.slow]

CLIP_FRAMES = 30
NETWORK_ERRORS = (
    "No matching distribution",
    "Could not find a version",
    "NewConnectionError",
    "Temporary failure in name resolution",
    "Network is unreachable",
    "ConnectTimeout",
    "ProxyError",
)


@pytest.fixture(scope="module")
def capture_python() -> str:
    """``.venv-capture/bin/python``, built with ``make capture-venv`` when missing."""
    python = REPO_ROOT / ".venv-capture" / "bin" / "python"
    if not (REPO_ROOT / ".venv-capture" / ".installed").exists():
        started = time.perf_counter()
        proc = subprocess.run(  # noqa: PLW1510 - the return code is asserted
            ["make", "--no-print-directory", "capture-venv"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=900,
        )
        out = proc.stdout + proc.stderr
        if proc.returncode != 0:
            reason = f"make capture-venv failed (rc {proc.returncode}): {out[-1500:]}"
            if in_ci() or not any(e in out for e in NETWORK_ERRORS):
                pytest.fail(reason, pytrace=False)
            pytest.skip(f"pip cannot reach the package index to build .venv-capture: {out[-400:]}")
        print(f"built .venv-capture in {time.perf_counter() - started:.1f} s")
    assert python.exists()
    return str(python)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("capture")) as s:
        yield s


@pytest.fixture(scope="module")
def video() -> Path:
    return require_shared("human", "hand_video", "human_hand_video.mp4")


@pytest.fixture(scope="module")
def clip(video, tmp_path_factory) -> Path:
    """The first :data:`CLIP_FRAMES` frames of the real hand video, written with opencv."""
    import cv2

    out = tmp_path_factory.mktemp("clip") / "clip.mp4"
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS)
    writer = None
    for _ in range(CLIP_FRAMES):
        ok, image = cap.read()
        assert ok, "the real video has fewer frames than the clip"
        if writer is None:
            h, w = image.shape[:2]
            writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
            assert writer.isOpened()
        writer.write(image)
    writer.release()
    cap.release()
    check = cv2.VideoCapture(str(out))
    assert int(check.get(cv2.CAP_PROP_FRAME_COUNT)) == CLIP_FRAMES
    check.release()
    return out


@pytest.fixture(scope="module")
def reference() -> dict[int, np.ndarray]:
    """MediaPipe world landmarks (metres) of the same video, frame index -> (21, 3) (the shared reference file)."""
    path = require_shared("human", "mediapipe_keypoints", "hand_video_keypoints.json")
    data = json.loads(path.read_text())
    return {
        f["frame"]: np.array(f["hands"][0]["world_landmarks_m"], dtype=float)
        for f in data["frames"]
        if f["hands"]
    }


class SessionWatch:
    """Collects the FrameUpdates of the next session created on the studio (from the session's worker thread)."""

    def __init__(self, registry) -> None:
        self.updates: list = []
        self.session = None
        self.created = threading.Event()
        self._lock = threading.Lock()
        registry.on_create(self._on_create)

    def _on_create(self, live) -> None:
        if self.session is not None:
            return
        self.session = live
        live.subscribe(self._on_update)
        self.created.set()

    def _on_update(self, update) -> None:
        with self._lock:
            self.updates.append(update)


def _ufg_capture(studio, source: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "server.cli",
        "capture",
        "--video",
        str(source),
        "--url",
        studio.url,
        "--token",
        studio.tokens["annotator"],
        "--hand",
        "inspire",
        "--object",
        "mug_small",
        "--json",
        *extra,
    ]


def _env(capture_python: str) -> dict[str, str]:
    return {**os.environ, "UFG_CAPTURE_PYTHON": capture_python}


def _palm_centred(kp: np.ndarray) -> np.ndarray:
    return kp - kp[[0, 5, 9, 13, 17]].mean(axis=0)


def test_ufg_capture_streams_the_real_video_and_k2j_angles_are_valid(studio, clip, reference, capture_python):
    from server.human.k2j import ANATOMICAL_RANGES, k2j

    watch = SessionWatch(studio.app.state.sessions)
    started = time.perf_counter()
    proc = subprocess.run(  # noqa: PLW1510 - the return code is asserted
        _ufg_capture(studio, clip),
        capture_output=True,
        text=True,
        timeout=180,
        env=_env(capture_python),
        cwd=REPO_ROOT,
    )
    wall = time.perf_counter() - started
    assert proc.returncode == 0, f"ufg capture failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    replies = [m for m in lines if "seq" in m]
    summary = next(m["summary"] for m in lines if "summary" in m)

    # MediaPipe found the hand in (nearly) every frame of the real clip and every frame got a real reply.
    assert summary["frames"] == CLIP_FRAMES, summary
    assert summary["frames_with_hand"] >= CLIP_FRAMES - 2, summary
    assert summary["errors"] == 0 and not any("error" in m for m in replies), replies
    assert len(replies) == summary["sent"] == summary["replies"] == summary["frames_with_hand"]
    assert [m["seq"] for m in replies] == sorted({m["seq"] for m in replies}), "seq = the video frame index"
    assert all(0 <= m["seq"] < CLIP_FRAMES for m in replies)
    assert all(m["latency_ms"] > 0 and m["round_trip_ms"] >= m["latency_ms"] for m in replies)
    assert all(abs(m["t"] - m["seq"] / 30.0) < 1e-6 for m in replies), "t = the frame's time in the video"

    # The server received those frames and ran K2J on them: valid angles, in the anatomical ranges (with slack: K2J
    # measures, it does not clip), that match K2J of the reference MediaPipe landmarks of the same video frames.
    assert watch.created.wait(5), "no session was created"
    live = watch.session
    assert live.handedness == "right" and live.hand == "inspire"
    updates = {u.frame.seq: u for u in watch.updates}
    assert sorted(updates) == [m["seq"] for m in replies]
    slack = np.radians(25.0)
    shape_rms, angle_rms = [], []
    for seq, update in updates.items():
        result = update.result
        assert result.ok, result.error
        assert update.frame.frame == "camera" and update.frame.handedness == "right"
        angles = np.asarray(result.angles, dtype=float).reshape(-1)
        assert angles.shape == (20,) and np.all(np.isfinite(angles))
        assert np.all(angles >= ANATOMICAL_RANGES[:, 0] - slack) and np.all(
            angles <= ANATOMICAL_RANGES[:, 1] + slack
        )
        kp = np.asarray(update.frame.keypoints, dtype=float)
        # placed in front of the camera: 0.2-3 m away, the palm's depth positive
        assert 0.2 < kp[[0, 5, 9, 13, 17], 2].mean() < 3.0, kp
        ref = reference[seq]
        shape_rms.append(np.sqrt(np.mean(np.sum((_palm_centred(kp) - _palm_centred(ref)) ** 2, axis=1))))
        angle_rms.append(np.sqrt(np.mean((angles - k2j(ref, "right").angles[0]) ** 2)))
    # legacy Hands (0.10.21) vs the Tasks API (1.2.3) on the same model weights: a few millimetres, a few degrees
    # (measured here: 0.8 mm and 0.8 deg median)
    assert np.median(shape_rms) < 0.003, shape_rms
    assert np.median(angle_rms) < np.radians(4.0), np.degrees(angle_rms)
    # the session was closed at the end (no --keep)
    assert live.closed and studio.app.state.sessions.find(live.id) is None
    print(
        f"ufg capture of {CLIP_FRAMES} frames: {wall:.1f} s wall; shape rms median {np.median(shape_rms) * 1e3:.2f} mm,"
        f" K2J angle rms median {np.degrees(np.median(angle_rms)):.2f} deg"
    )


def _ufg_capture_text(studio, source: Path) -> list[str]:
    return [a for a in _ufg_capture(studio, source) if a != "--json"]


def test_ctrl_c_closes_the_session_and_exits_0(studio, video, capture_python):
    """The human-readable run on the whole real video: once-a-second lines, then Ctrl-C (SIGINT to ``ufg``) stops it
    before the end; the session is closed and the summary printed."""
    watch = SessionWatch(studio.app.state.sessions)
    proc = subprocess.Popen(
        _ufg_capture_text(studio, video),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(capture_python),
        cwd=REPO_ROOT,
    )
    head: list[str] = []
    try:
        for line in proc.stdout:
            head.append(line)
            if " frames/s, hand in " in line:
                break
        assert head and " frames/s, hand in " in head[-1], "".join(head) + proc.stderr.read()[-3000:]
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    first, live = head[0], head[-1]
    assert (
        first.startswith("session ")
        and "inspire on mug_small, right hand from" in first
        and "621 frames" in first
    )
    assert "FORCE CLOSURE in" in live or "no closure (" in live, live
    assert "round trip " in live and "tracking " in live, live
    summary = [x for x in out.splitlines() if x.startswith(f"session {watch.session.id}: ")]
    assert summary, out
    frames = int(summary[-1].split(": ", 1)[1].split(" frames")[0])
    assert 1 <= frames < 621, summary
    assert watch.created.wait(5)
    assert watch.session.closed and studio.app.state.sessions.find(watch.session.id) is None


def test_a_dropped_stream_is_reopened_and_the_capture_goes_on(studio, video, capture_python):
    """The network drops mid-capture (the server resets the stream's TCP connection): ``ufg capture`` says so,
    reopens the stream after a second while MediaPipe keeps tracking, and the frames after the drop reach the same
    session; the summary counts the reconnect and the frames not sent meanwhile; exit 0."""
    from api_harness import drop_stream_connections

    watch = SessionWatch(studio.app.state.sessions)
    proc = subprocess.Popen(
        _ufg_capture(studio, video, "--max-frames", "150"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(capture_python),
        cwd=REPO_ROOT,
    )
    try:
        assert watch.created.wait(120), "no session was created"
        deadline = time.monotonic() + 120
        while len(watch.updates) < 10 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert len(watch.updates) >= 10, proc.stderr.read()[-3000:] if proc.poll() is not None else watch.updates
        assert drop_stream_connections(studio.server) == 1
        dropped_after = max(u.frame.seq for u in watch.updates)
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    assert "stream lost (" in err and "reconnecting in 1 s (attempt 1)" in err, err[-3000:]
    assert f"stream to session {watch.session.id} open again" in err, err[-3000:]
    summary = next(json.loads(x)["summary"] for x in out.splitlines() if x.startswith('{"summary"'))
    assert summary["frames"] == 150 and summary["reconnects"] >= 1 and summary["unsent"] >= 1, summary
    assert summary["sent"] + summary["unsent"] == summary["frames_with_hand"], summary
    after = [u.frame.seq for u in watch.updates if u.frame.seq > dropped_after + 1]
    assert after and max(after) > dropped_after + 20, "frames after the drop reached the same session"
    assert watch.session.closed  # closed at the end as usual (no --keep)


def test_bad_video_and_bad_capture_python_exit_2(capsys, tmp_path, monkeypatch, capture_python):
    from server.cli import main

    monkeypatch.setenv("UFG_CAPTURE_PYTHON", capture_python)
    missing = tmp_path / "nope.mp4"
    args = ["capture", "--video", str(missing), "--token", "t", "--hand", "inspire", "--object", "mug_small"]
    assert main(args) == 2
    assert f"--video {missing}: no such file" in capsys.readouterr().err
    monkeypatch.setenv("UFG_CAPTURE_PYTHON", str(tmp_path / "python"))
    assert main(args) == 2
    assert "UFG_CAPTURE_PYTHON" in capsys.readouterr().err
    monkeypatch.setenv("UFG_CAPTURE_PYTHON", "")  # as if .venv-capture had not been built
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ufg: error: ufg capture needs MediaPipe 0.10.21"), err
    assert "`make capture-venv`" in err and "numpy<2" in err and "/capture.html" in err


def test_no_camera_exits_2_pointing_to_video_and_the_webcam_page(capture_python):
    proc = subprocess.run(  # noqa: PLW1510 - the return code is asserted
        [
            capture_python,
            "-m",
            "server.capture_client",
            "--camera",
            "97",
            "--url",
            "http://studio.example:8000",
            "--token",
            "t",
            "--hand",
            "inspire",
            "--object",
            "mug_small",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "ufg: error: cannot open camera 97: no webcam at that index (try another --camera, --video FILE, or the "
        "browser capture page http://studio.example:8000/capture.html)"
    )


def test_undecodable_video_exits_2_from_the_capture_venv(tmp_path, capture_python):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    proc = subprocess.run(  # noqa: PLW1510 - the return code is asserted
        [
            capture_python,
            "-m",
            "server.capture_client",
            "--video",
            str(bad),
            "--token",
            "t",
            "--hand",
            "inspire",
            "--object",
            "mug_small",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]  # ffmpeg may log its own complaint first
    assert last.startswith("ufg: error: --video ") and last.endswith("opencv cannot decode it"), proc.stderr


def test_capture_venv_is_mediapipe_0_10_21_on_numpy_1_without_the_studio_stack(capture_python):
    """What `make capture-venv` promises: the legacy MediaPipe, numpy<2, our client importable, and none of the
    studio's heavy dependencies (they would not be needed, and some could not install next to numpy 1)."""
    code = (
        "import importlib.util, json, numpy, mediapipe, server.capture_client; "
        "print(json.dumps({'numpy': numpy.__version__, 'mediapipe': mediapipe.__version__, "
        "'absent': [m for m in ('mujoco', 'sqlalchemy', 'fastapi', 'trimesh') "
        "if importlib.util.find_spec(m) is None]}))"
    )
    proc = subprocess.run(
        [capture_python, "-c", code], check=False, capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["mediapipe"] == "0.10.21" and int(info["numpy"].split(".")[0]) == 1, info
    assert info["absent"] == ["mujoco", "sqlalchemy", "fastapi", "trimesh"], info


def test_capture_benchmark_runs_and_prints_its_lines(capture_python, video):
    """``bench/capture.py`` (the other benchmarks run in ``test_benchmarks.py``) on a few frames of the real video:
    it runs in the capture venv built above and prints the benchmark format."""
    from bench_lines import run_bench

    rows = run_bench("capture", "--frames", "10", env={"UFG_CAPTURE_PYTHON": capture_python})
    assert {row["case"] for row in rows} >= {"video, full speed", "video, 30 Hz round trip p99"}
