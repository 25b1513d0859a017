"""Live stream benchmark: the 621 real recorded frames through a real studio server (uvicorn on 127.0.0.1, real
SQLite, the WebSocket stream, K2J -> JAM -> RTJ -> 8 MuJoCo steps -> contacts -> force closure), measured by the
Python stream client (round trip: frame sent -> reply received).

Cases (one JSON line each):
- ``fresh server, first frame with 2+ contacts``: the first session's first contact frame (the force-closure path
  runs for the first time in the server process; warmed up at startup) against the median of its first frames;
- ``single, full speed``: one session, each frame sent when the previous reply arrived (frames/s);
- ``single, 60 Hz``: one session paced at 60 frames/s (p50 and p99 round trip, ms);
- ``4 sessions, 60 Hz``: four sessions at once, each at 60 frames/s (p99 over all frames, ms); their clients start
  together, so the four frames of each period arrive in step (the worst case, the target's figure);
- ``4 sessions, 60 Hz, staggered``: the same with client ``i`` a quarter period after client ``i - 1``, as
  independent webcams would be (informative; its baseline is staggered the same way);
- ``browser_60``: one session at 60 Hz while a headless chromium watches it in the viser viewer (p99, ms; its own
  server with the viewer; baseline = the same stream before the browser connects; target <= 8 ms).

The full-speed and 60 Hz cases run ``--runs`` rounds (default 3; each round: the stream, then its in-process
baseline) and report the median over rounds, every round's figure listed in ``rounds_ms`` / ``baseline_rounds_ms``
(``rounds_fps`` / ``baseline_rounds_fps`` at full speed): on this shared 2-core machine one round's p99 moves by a
millisecond or more, a full-speed rate by 30 % or more, between minutes.

Baseline: ``FramePipeline.process`` on the same frames in this process (no network, no server), so ``ratio`` shows
what the server adds: back to back for the full-speed case, paced at 60 Hz (one thread per session) for the 60 Hz
cases (a frame after a 16 ms idle gap runs ~2x slower than back to back on this machine; the back-to-back figures
are in each line as ``back_to_back_p50_ms`` / ``back_to_back_p99_ms``). Targets: >= 500 frames/s single; p99 <= 5 ms at 60 Hz single; p99 <= 10 ms with 4 sessions.

Extending it (e.g. "with one browser watching the viewer"): write a function ``case(studio) -> list[dict]`` and
append it to :data:`CASES` (or pass ``--viewer`` to start the viser viewer inside the server for every case);
``Studio`` gives the URL, a token and ``new_stream()``.

    .venv/bin/python bench/stream.py [--cases single_max,single_60,multi_60] [--hand inspire] [--viewer] [--runs 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RECORDING = (
    Path(os.environ.get("UFG_SHARED_DATA", ROOT.parent / "shared" / "data"))
    / "human"
    / "recorded_keypoints"
    / "human_joint_right.npy"
)


@dataclass
class Studio:
    url: str
    token: str
    app: object  # None: the server runs in its own process
    hand: str
    obj: str
    frames: np.ndarray
    baseline_fps: float
    baseline_p50_ms: float
    baseline_p99_ms: float
    paced: dict[int, tuple[float, float]] | None = None  # sessions -> (p50, p99) ms of the in-process 60 Hz baseline
    runs: int = 1  # rounds of each 60 Hz case (stream, then its in-process baseline); medians are reported

    def client(self):
        from server.client import StudioClient

        return StudioClient(self.url, self.token)

    def new_stream(self):
        """A fresh session and an open stream to it: ``(client, session_id, stream)``."""
        client = self.client()
        sid = client.create_session(self.hand, self.obj)["id"]
        return client, sid, client.stream(sid)


def line(
    case: str,
    value: float,
    unit: str,
    baseline: float | None,
    baseline_name: str | None,
    target: str,
    rate: bool,
    **extra,
) -> dict:
    ratio = None
    if baseline:
        ratio = round(value / baseline if rate else baseline / value, 4) if value else None
    return {
        "bench": "stream",
        "case": case,
        "value": round(value, 4),
        "unit": unit,
        "baseline": None if baseline is None else round(baseline, 4),
        "baseline_name": baseline_name,
        "ratio": ratio,
        "target": target,
        **extra,
    }


BASELINE = "FramePipeline.process in-process, same frames (no server, no network)"
PACED_BASELINE = "FramePipeline.process in-process at 60 Hz, same frames and pacing (no server, no network)"


def _paced(studio: Studio, sessions: int) -> tuple[tuple[float, float], str, dict]:
    """The 60 Hz in-process baseline for ``sessions`` sessions: ``(p50, p99)``, its name, and the back-to-back
    figures as extra keys (the back-to-back baseline itself when no paced one was measured)."""
    extra = {"back_to_back_p50_ms": round(studio.baseline_p50_ms, 4),
             "back_to_back_p99_ms": round(studio.baseline_p99_ms, 4)}
    if not studio.paced or sessions not in studio.paced:
        return (studio.baseline_p50_ms, studio.baseline_p99_ms), BASELINE, extra
    name = PACED_BASELINE if sessions == 1 else PACED_BASELINE.replace("at 60 Hz", f"{sessions} threads at 60 Hz")
    return studio.paced[sessions], name, extra


def case_first_frames(studio: Studio) -> list[dict]:
    """The first session of a fresh server: the round trip of its first frame with two or more contacts (where the
    force-closure path first runs in the process) against the median of its first 60 frames, at 60 Hz. Meaningful
    only as the first case on the server (the default order)."""
    from server.client import replay

    client, sid, stream = studio.new_stream()
    replies: list[dict] = []
    with stream:
        stats = replay(stream, studio.frames[:60], rate=60, on_reply=lambda m: "q" in m and replies.append(m))
    client.close_session(sid)
    lat = np.asarray(stats.latency_ms)
    contacts = np.asarray([len(m.get("contacts", [])) for m in replies])
    first = int(np.argmax(contacts >= 2)) if np.any(contacts >= 2) else -1
    return [
        line(
            "fresh server, first frame with 2+ contacts",
            float(lat[first]) if first >= 0 else float("nan"),
            "ms",
            float(np.median(lat)),
            "median of the session's first 60 frames",
            "-",
            rate=False,
            frame=first,
            slowest_ms=round(float(lat.max()), 4),
            slowest_frame=int(lat.argmax()),
        )
    ]


def case_single_max(studio: Studio) -> list[dict]:
    """One session, each frame sent when the previous reply came: ``studio.runs`` rounds of (the 621 frames through
    the server, then the same frames in process), the median rate of each; one round's rate moves by 30 % or more
    between minutes here."""
    from server.client import replay

    client, sid, stream = studio.new_stream()
    rates, base, p50, s50 = [], [], [], []
    with stream:
        replay(stream, studio.frames[:60], rate=None)  # warm-up
        for r in range(studio.runs):
            stats = replay(stream, studio.frames, rate=None, start_seq=1000 + 10_000 * r)
            rates.append(stats.rate)
            p50.append(stats.percentile(50))
            s50.append(stats.percentile(50, server=True))
            base.append(studio.baseline_fps if r == 0 else baseline(studio.frames, studio.hand, studio.obj)[0])
    client.close_session(sid)
    return [
        line(
            "single session, full speed",
            float(np.median(rates)),
            "frames/s",
            float(np.median(base)),
            BASELINE,
            ">= 500 frames/s",
            rate=True,
            p50_ms=round(float(np.median(p50)), 4),
            server_p50_ms=round(float(np.median(s50)), 4),
            rounds=studio.runs,
            rounds_fps=[round(x, 1) for x in rates],
            baseline_rounds_fps=[round(x, 1) for x in base],
            frames=stats.replies,
        )
    ]


def _rounds(studio: Studio, sessions: int, stream_once: Callable[[], tuple[np.ndarray, np.ndarray, int, int]],
            stagger: bool = False):
    """``studio.runs`` rounds of (the stream at 60 Hz, then the in-process paced baseline): on this shared machine
    one round's p99 moves by a millisecond or more, so each figure is the median over rounds and every round's is
    listed. Returns ``(stream p50s, p99s, server p50s, p99s, baseline p50s, p99s, frames, dropped)``."""
    out: dict[str, list[float]] = {k: [] for k in ("p50", "p99", "s50", "s99", "b50", "b99")}
    frames = dropped = 0
    for r in range(studio.runs):
        lat, server, frames, dropped = stream_once()
        out["p50"].append(float(np.percentile(lat, 50)))
        out["p99"].append(float(np.percentile(lat, 99)))
        out["s50"].append(float(np.percentile(server, 50)))
        out["s99"].append(float(np.percentile(server, 99)))
        if r == 0 and not stagger and studio.paced and sessions in studio.paced:
            b50, b99 = studio.paced[sessions]
        else:
            b50, b99 = paced_baseline(studio.frames, studio.hand, studio.obj, sessions, stagger=stagger)
        out["b50"].append(b50)
        out["b99"].append(b99)
    return out, frames, dropped


def _round_lines(label: str, target99: str, sessions: int, studio: Studio, out: dict, frames: int, dropped: int,
                 stagger: bool = False) -> list[dict]:
    (_, _), name, extra = _paced(studio, sessions)
    if stagger:
        name = name.replace("at 60 Hz", "at 60 Hz, staggered")
    med = {k: float(np.median(v)) for k, v in out.items()}
    rounds = {"rounds": studio.runs, "frames": frames, "dropped": dropped, **extra}
    return [
        line(f"{label}, p50", med["p50"], "ms", med["b50"], name, "-", rate=False,
             server_p50_ms=round(med["s50"], 4), rounds_ms=[round(x, 3) for x in out["p50"]], **rounds),
        line(f"{label}, p99", med["p99"], "ms", med["b99"], name, target99, rate=False,
             server_p99_ms=round(med["s99"], 4), rounds_ms=[round(x, 3) for x in out["p99"]],
             baseline_rounds_ms=[round(x, 3) for x in out["b99"]], **rounds),
    ]  # fmt: skip


def case_single_60(studio: Studio) -> list[dict]:
    from server.client import replay

    client, sid, stream = studio.new_stream()
    seq = [1000]

    def once():
        stats = replay(stream, studio.frames, rate=60, start_seq=seq[0])
        seq[0] += 10_000
        return np.array(stats.latency_ms), np.array(stats.server_ms), stats.replies, stats.dropped

    with stream:
        replay(stream, studio.frames[:30], rate=None)
        out, frames, dropped = _rounds(studio, 1, once)
    client.close_session(sid)
    return _round_lines("single session, 60 Hz", "<= 5 ms", 1, studio, out, frames, dropped)


def case_multi_60(studio: Studio, n: int = 4, stagger: bool = False) -> list[dict]:
    """``n`` sessions streaming at 60 Hz at once, one client thread each (of this process). All start together:
    their frames arrive in step, the worst case for the server's queue (the target's figure). ``stagger``: client
    ``i`` starts ``i / n`` of a frame period later, as independent webcams would be (an informative figure)."""
    from server.client import replay

    opened = [studio.new_stream() for _ in range(n)]
    for _, _, stream in opened:
        replay(stream, studio.frames[:30], rate=None)
    seq = [1000]

    def once():
        results: list = [None] * n

        def run(i: int) -> None:
            if stagger:
                time.sleep(i / (60.0 * n))
            results[i] = replay(opened[i][2], studio.frames, rate=60, start_seq=seq[0])

        threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        seq[0] += 10_000
        lat = np.concatenate([r.latency_ms for r in results])
        server = np.concatenate([r.server_ms for r in results])
        return lat, server, int(lat.size), sum(r.dropped for r in results)

    out, frames, dropped = _rounds(studio, n, once, stagger=stagger)
    for client, sid, stream in opened:
        stream.close()
        client.close_session(sid)
    if stagger:
        return _round_lines(f"{n} sessions, 60 Hz each, staggered by 1/{n} frame", "-", n, studio, out, frames,
                            dropped, stagger=True)  # fmt: skip
    return _round_lines(f"{n} sessions, 60 Hz each", "<= 10 ms", n, studio, out, frames, dropped)


def case_multi_60_staggered(studio: Studio) -> list[dict]:
    return case_multi_60(studio, stagger=True)


CASES: dict[str, Callable[[Studio], list[dict]]] = {
    "first_frames": case_first_frames,
    "single_max": case_single_max,
    "single_60": case_single_60,
    "multi_60": case_multi_60,
    "multi_60_staggered": case_multi_60_staggered,
}


# ---------------------------------------------------------------------------------------------------------------
# Browser case (owned by the viewer, issue 6): one headless chromium watching the session in the viser viewer.
# Its own server with the viewer on (whatever --viewer says); baseline: the same 60 Hz stream on that server
# before any browser connects.


def _viewer_gui_row(page, label: str):
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
    )


def _chromium_cpu_s() -> float:
    """CPU seconds (user + system) used so far by every chromium process on this machine (/proc)."""
    total = 0
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if "chrom" in stat[stat.index("(") + 1 : stat.rindex(")")]:
            fields = stat[stat.rindex(")") + 2 :].split()
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def case_browser_60(studio: Studio) -> list[dict]:
    """p99 round trip at 60 Hz while one headless chromium draws the session in the viewer (hand + object + contacts
    every frame)."""
    import httpx
    from playwright.sync_api import sync_playwright

    from server.client import StudioClient, replay

    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run"]
    with (
        tempfile.TemporaryDirectory(prefix="ufg-bench-viewer-") as data,
        running_server(Path(data), viewer=True) as (url, token),
    ):
        viewer_url = httpx.get(f"{url}/api/health", timeout=10).json()["viewer_url"]
        client = StudioClient(url, token)
        sid = client.create_session(studio.hand, studio.obj)["id"]
        with client.stream(sid) as stream:
            replay(stream, studio.frames[:30], rate=None)
            alone = replay(stream, studio.frames, rate=60, start_seq=1000)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=flags)
                try:
                    page = browser.new_page(viewport={"width": 1280, "height": 800})
                    page.goto(viewer_url)
                    _viewer_gui_row(page, "API token").locator("input").fill(token, timeout=90_000)
                    page.get_by_role("button", name="Sign in", exact=True).click()
                    page.get_by_text("Signed in as").wait_for(timeout=15_000)
                    _viewer_gui_row(page, "Live session").locator("input[role=combobox]").click()
                    page.get_by_role("option", name=re.compile(rf"^#{sid} ")).click()
                    page.get_by_role("button", name="Start", exact=True).click()
                    page.get_by_text(re.compile(rf"Session #{sid}")).first.wait_for(timeout=30_000)
                    replay(stream, studio.frames[:30], rate=60, start_seq=5000)  # the first frames reach the page
                    cpu0, t0 = _chromium_cpu_s(), time.perf_counter()
                    watched = replay(stream, studio.frames, rate=60, start_seq=6000)
                    chromium_cpu = (_chromium_cpu_s() - cpu0) / (time.perf_counter() - t0)
                finally:
                    browser.close()
        client.close_session(sid)
    base = alone.percentile(99)
    return [
        line(
            "single session, 60 Hz, one browser watching the viewer, p99",
            watched.percentile(99),
            "ms",
            base,
            "same server and stream, no browser connected",
            "<= 8 ms",
            rate=False,
            p50_ms=round(watched.percentile(50), 4),
            frames=watched.replies,
            dropped=watched.dropped,
            server_p99_ms=round(watched.percentile(99, server=True), 4),
            chromium_cpu_cores=round(chromium_cpu, 2),
            cpu_cores=os.cpu_count(),
        )
    ]


CASES["browser_60"] = case_browser_60


def baseline(frames: np.ndarray, hand: str, obj: str) -> tuple[float, float, float]:
    from server.studio.sessions import build_pipeline

    pipe = build_pipeline(hand, obj)
    for kp in frames[:60]:
        pipe.process(kp)
    pipe = build_pipeline(hand, obj)
    times = []
    t0 = time.perf_counter()
    for kp in frames:
        t = time.perf_counter()
        pipe.process(kp)
        times.append((time.perf_counter() - t) * 1e3)
    wall = time.perf_counter() - t0
    return len(frames) / wall, float(np.percentile(times, 50)), float(np.percentile(times, 99))


def paced_baseline(frames: np.ndarray, hand: str, obj: str, sessions: int = 1, rate: float = 60.0,
                   stagger: bool = False) -> tuple[float, float]:
    """``(p50, p99)`` ms of ``FramePipeline.process`` in this process with the stream's pacing: ``sessions``
    pipelines (one thread each, like the server's workers) each given a frame every ``1 / rate`` s. A frame after
    a 16 ms pause runs slower than back to back (caches and CPU clocks go cold on an idle core), so this, not the
    back-to-back loop, is what the 60 Hz cases' server overhead is measured against. ``stagger``: thread ``i``
    starts ``i / sessions`` of a period later."""
    from server.studio.sessions import build_pipeline

    pipes = [build_pipeline(hand, obj) for _ in range(sessions)]
    for pipe in pipes:
        for kp in frames[:30]:
            pipe.process(kp)
    times: list[list[float]] = [[] for _ in pipes]

    def run(i: int) -> None:
        period = 1.0 / rate
        t0 = time.perf_counter() + (i * period / sessions if stagger else 0.0)
        for k, kp in enumerate(frames):
            delay = t0 + k * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t = time.perf_counter()
            pipes[i].process(kp, index=1000 + k)
            times[i].append((time.perf_counter() - t) * 1e3)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    flat = np.concatenate(times)
    return float(np.percentile(flat, 50)), float(np.percentile(flat, 99))


@contextlib.contextmanager
def running_server(data: Path, viewer: bool):
    """``ufg serve`` in its own process (as deployed: the client's threads do not share its GIL) on a fresh data
    folder; yields ``(url, admin token)`` and stops it by its pid."""
    from server.api.server import free_port

    port = free_port()
    env = {**os.environ, "UFG_DATA_DIR": str(data)}
    env.pop("UFG_DATABASE_URL", None)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--log-level", "warning"]
    if not viewer:
        cmd.append("--no-viewer")
    log = data / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    try:
        import httpx

        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ufg serve did not start:\n{log.read_text()}")
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        token = re.search(r"shown only this once:\s+(ufg_\S+)", log.read_text()).group(1)
        yield f"http://127.0.0.1:{port}", token
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated: {', '.join(CASES)}")
    parser.add_argument("--hand", default="inspire")
    parser.add_argument("--object", default="bottle_small")
    parser.add_argument("--viewer", action="store_true", help="start the viser viewer inside the server")
    parser.add_argument("--runs", type=int, default=3,
                        help="rounds of the full-speed and 60 Hz cases (stream + in-process baseline); "
                        "medians are reported")
    args = parser.parse_args(argv)
    if not RECORDING.is_file():
        print(f"real recording not found at {RECORDING} (set UFG_SHARED_DATA)", file=sys.stderr)
        return 2
    frames = np.load(RECORDING)
    fps, p50, p99 = baseline(frames, args.hand, args.object)
    cases = [name.strip() for name in args.cases.split(",")]
    paced = {}
    if "single_60" in cases:
        paced[1] = paced_baseline(frames, args.hand, args.object, 1)
    if "multi_60" in cases:
        paced[4] = paced_baseline(frames, args.hand, args.object, 4)
    with (
        tempfile.TemporaryDirectory(prefix="ufg-bench-stream-") as data,
        running_server(Path(data), args.viewer) as (
            url,
            token,
        ),
    ):
        studio = Studio(url, token, None, args.hand, args.object, frames, fps, p50, p99, paced, max(1, args.runs))
        for name in cases:
            for result in CASES[name](studio):
                print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
