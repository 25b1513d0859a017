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
- ``8 sessions, 60 Hz`` (``multi8_60``): eight sessions in step;
- ``browser_60``: one session at 60 Hz while a headless chromium watches it in the viser viewer (p99, ms; its own
  server with the viewer; baseline = the same stream before the browser connects), unpinned and pinned with
  ``taskset`` (chromium on one core, the server's processes and this client on the other, the baseline too;
  target <= 8 ms pinned).

Session workers (issue 31): ``--workers N`` (default: the cores; 0 = off) starts a second server with
``ufg serve --workers N`` beside the in-process one; every case then also prints its ``..., session workers`` line,
whose baseline is the in-process server's figure of the same run (rounds interleaved, their order alternating),
with the machine's load at each round (``load_rounds``). Worker-mode targets: 4 sessions p99 <= 6 ms, 8 sessions
<= 12 ms, single 60 Hz <= 4 ms, full speed no slower than in process.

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

    .venv/bin/python bench/stream.py [--cases single_max,single_60,multi_60,multi8_60] [--hand inspire] [--viewer]
        [--runs 3] [--workers N] [--modes workers,threads,hybrid,slot] [--frames N] [--no-pin]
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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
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
    extra: list[Studio] = field(default_factory=list)  # the same run's --modes servers (lines beside this one's)
    n_workers: int = 0  # this server's --workers
    label: str = ""  # its lines' suffix (", session workers", ...)
    mode: str = "inproc"
    pin_browser: bool = True  # browser_60 runs pinned (taskset) as well as unpinned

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


WORKERS_BASELINE = ("the same case on the in-process server (--workers 0) of the same run, rounds interleaved "
                    "with this one's")


def _load() -> float:
    return round(os.getloadavg()[0], 2)


_BUSY: dict[int, list] = {}  # server id -> its streams of the case running
_IDLE: list = []  # the open streams of the case running: read while idle (see _keepalive, _kept_alive)


def _keepalive(streams: list | None = None) -> None:
    """Read what waits on the open streams (the server's pings are answered while reading): a stream left idle
    while the other server's round and the in-process baseline run (tens of seconds on a loaded machine) would
    otherwise miss uvicorn's 20 s ping timeout and be closed."""
    for stream in _IDLE if streams is None else streams:
        with contextlib.suppress(Exception):  # a closed stream fails its own round, with its error
            while stream.poll(0.001) is not None:
                continue


@contextlib.contextmanager
def _kept_alive(busy: list | None = None):
    """While the block runs, read the open streams but ``busy`` (those the block itself reads) once a second."""
    stop = threading.Event()

    def run() -> None:
        while not stop.wait(1.0):
            _keepalive([st for st in _IDLE if not any(st is b for b in (busy or []))])

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _modes(studio: Studio, r: int) -> list[Studio]:
    """The servers a round runs on (the in-process one and each ``--modes`` one), their order rotated by one each
    round and reversed on odd rounds (so none always runs right after the in-process baseline)."""
    every = [studio, *studio.extra]
    k = r % len(every)
    order = every[k:] + every[:k]
    return order if r % 2 == 0 else order[::-1]


MODES = {  # --modes: name -> (line suffix, extra environment of its `ufg serve --workers N`)
    "workers": (", session workers", {}),
    "threads": (", session workers, reader threads", {"UFG_SESSION_WORKER_THREADS": "1"}),
    "hybrid": (", session workers, first session in the server", {"UFG_SESSION_WORKERS_HERE": "1"}),
    "slot": (", session workers, server as a full slot", {"UFG_SESSION_WORKERS_HERE": "64"}),
}


def case_single_max(studio: Studio) -> list[dict]:
    """One session, each frame sent when the previous reply came: ``studio.runs`` rounds of (the 621 frames through
    the server(s), then the same frames in process), the median rate of each; one round's rate moves by 30 % or
    more between minutes here. With a worker-mode server (``--workers``), its line beside: same frames, same
    rounds, interleaved."""
    from server.client import replay

    opened = {id(st): st.new_stream() for st in _modes(studio, 0)}
    rates: dict[int, list[float]] = {k: [] for k in opened}
    p50: dict[int, list[float]] = {k: [] for k in opened}
    s50: dict[int, list[float]] = {k: [] for k in opened}
    base, loads = [], []
    for _, _, stream in opened.values():
        replay(stream, studio.frames[:60], rate=None)  # warm-up
    _IDLE[:] = [stream for _, _, stream in opened.values()]
    for r in range(studio.runs):
        loads.append(_load())
        for st in _modes(studio, r):
            _keepalive()
            stats = replay(opened[id(st)][2], studio.frames, rate=None, start_seq=1000 + 10_000 * r)
            rates[id(st)].append(stats.rate)
            p50[id(st)].append(stats.percentile(50))
            s50[id(st)].append(stats.percentile(50, server=True))
        base.append(studio.baseline_fps if r == 0 else baseline(studio.frames, studio.hand, studio.obj)[0])
    for client, sid, stream in opened.values():
        stream.close()
        client.close_session(sid)
    me = id(studio)
    out = [
        line(
            "single session, full speed",
            float(np.median(rates[me])),
            "frames/s",
            float(np.median(base)),
            BASELINE,
            ">= 500 frames/s",
            rate=True,
            p50_ms=round(float(np.median(p50[me])), 4),
            server_p50_ms=round(float(np.median(s50[me])), 4),
            rounds=studio.runs,
            rounds_fps=[round(x, 1) for x in rates[me]],
            baseline_rounds_fps=[round(x, 1) for x in base],
            load_rounds=loads,
            frames=stats.replies,
        )
    ]
    for ws in studio.extra:
        w = id(ws)
        out.append(line(
            f"single session, full speed{ws.label}", float(np.median(rates[w])), "frames/s",
            float(np.median(rates[me])), WORKERS_BASELINE, "no slower than in process (ratio >= 1)", rate=True,
            p50_ms=round(float(np.median(p50[w])), 4), server_p50_ms=round(float(np.median(s50[w])), 4),
            rounds=studio.runs, rounds_fps=[round(x, 1) for x in rates[w]],
            baseline_rounds_fps=[round(x, 1) for x in rates[me]], load_rounds=loads,
            workers=ws.n_workers, mode=ws.mode, frames=stats.replies,
        ))  # fmt: skip
    return out


def _rounds(studio: Studio, sessions: int, stream_once: Callable[[Studio], tuple[np.ndarray, np.ndarray, int, int]],
            stagger: bool = False):
    """``studio.runs`` rounds of (the stream at 60 Hz on each server, then the in-process paced baseline): on this
    shared machine one round's p99 moves by a millisecond or more, so each figure is the median over rounds and
    every round's is listed. Returns ``({server id: {p50, p99, s50, s99: [...]}, "base": {b50, b99}}, frames,
    dropped, loads)``."""
    keys = ("p50", "p99", "s50", "s99")
    out: dict = {id(st): {k: [] for k in keys} for st in _modes(studio, 0)}
    out["base"] = {"b50": [], "b99": []}
    frames: dict[int, int] = {}
    dropped: dict[int, int] = {}
    loads = []
    for r in range(studio.runs):
        loads.append(_load())
        for st in _modes(studio, r):
            with _kept_alive(_BUSY.get(id(st))):
                lat, server, frames[id(st)], dropped[id(st)] = stream_once(st)
            mine = out[id(st)]
            mine["p50"].append(float(np.percentile(lat, 50)))
            mine["p99"].append(float(np.percentile(lat, 99)))
            mine["s50"].append(float(np.percentile(server, 50)))
            mine["s99"].append(float(np.percentile(server, 99)))
        if r == 0 and not stagger and studio.paced and sessions in studio.paced:
            b50, b99 = studio.paced[sessions]
        else:
            with _kept_alive():
                b50, b99 = paced_baseline(studio.frames, studio.hand, studio.obj, sessions, stagger=stagger)
        out["base"]["b50"].append(b50)
        out["base"]["b99"].append(b99)
        _keepalive()
    return out, frames, dropped, loads


def _round_lines(label: str, target99: str, sessions: int, studio: Studio, out: dict, frames: dict, dropped: dict,
                 loads: list[float], stagger: bool = False, workers_target99: str = "-") -> list[dict]:
    (_, _), name, extra = _paced(studio, sessions)
    if stagger:
        name = name.replace("at 60 Hz", "at 60 Hz, staggered")
    me = id(studio)
    med = {k: float(np.median(v)) for k, v in out[me].items()}
    base = {k: float(np.median(v)) for k, v in out["base"].items()}
    rounds = {"rounds": studio.runs, "frames": frames[me], "dropped": dropped[me], "load_rounds": loads, **extra}
    lines = [
        line(f"{label}, p50", med["p50"], "ms", base["b50"], name, "-", rate=False,
             server_p50_ms=round(med["s50"], 4), rounds_ms=[round(x, 3) for x in out[me]["p50"]], **rounds),
        line(f"{label}, p99", med["p99"], "ms", base["b99"], name, target99, rate=False,
             server_p99_ms=round(med["s99"], 4), rounds_ms=[round(x, 3) for x in out[me]["p99"]],
             baseline_rounds_ms=[round(x, 3) for x in out["base"]["b99"]], **rounds),
    ]  # fmt: skip
    for ws in studio.extra:
        w = id(ws)
        wm = {k: float(np.median(v)) for k, v in out[w].items()}
        wr = {"rounds": studio.runs, "frames": frames[w], "dropped": dropped[w], "load_rounds": loads,
              "workers": ws.n_workers, "mode": ws.mode}  # fmt: skip
        for q, target in (("p50", "-"), ("p99", workers_target99)):
            lines.append(line(
                f"{label}, {q}{ws.label}", wm[q], "ms", med[q], WORKERS_BASELINE, target, rate=False,
                **{f"server_{q}_ms": round(wm["s" + q[1:]], 4)}, rounds_ms=[round(x, 3) for x in out[w][q]],
                baseline_rounds_ms=[round(x, 3) for x in out[me][q]], in_process_pipeline_ms=round(base["b" + q[1:]], 4),
                **wr,
            ))  # fmt: skip
    return lines


def case_single_60(studio: Studio) -> list[dict]:
    from server.client import replay

    opened = {id(st): st.new_stream() for st in _modes(studio, 0)}
    seq = [1000]

    def once(st: Studio):
        stats = replay(opened[id(st)][2], studio.frames, rate=60, start_seq=seq[0])
        seq[0] += 10_000
        return np.array(stats.latency_ms), np.array(stats.server_ms), stats.replies, stats.dropped

    for _, _, stream in opened.values():
        replay(stream, studio.frames[:30], rate=None)
    _IDLE[:] = [stream for _, _, stream in opened.values()]
    _BUSY.clear()
    _BUSY.update({k: [v[2]] for k, v in opened.items()})
    out, frames, dropped, loads = _rounds(studio, 1, once)
    for client, sid, stream in opened.values():
        stream.close()
        client.close_session(sid)
    return _round_lines("single session, 60 Hz", "<= 5 ms", 1, studio, out, frames, dropped, loads,
                        workers_target99="<= 4 ms")  # fmt: skip


def case_multi_60(studio: Studio, n: int = 4, stagger: bool = False) -> list[dict]:
    """``n`` sessions streaming at 60 Hz at once, one client thread each (of this process). All start together:
    their frames arrive in step, the worst case for the server's queue (the target's figure). ``stagger``: client
    ``i`` starts ``i / n`` of a frame period later, as independent webcams would be (an informative figure)."""
    from server.client import replay

    opened: dict[int, list] = {id(st): [] for st in _modes(studio, 0)}
    _IDLE.clear()
    for st in _modes(studio, 0):
        for _ in range(n):  # opened one by one, the ones open read meanwhile (16 take a while on a loaded machine)
            _keepalive()
            opened[id(st)].append(st.new_stream())
            replay(opened[id(st)][-1][2], studio.frames[:30], rate=None)
            _IDLE.append(opened[id(st)][-1][2])
    _BUSY.clear()
    _BUSY.update({k: [o[2] for o in v] for k, v in opened.items()})
    seq = [1000]

    def once(st: Studio):
        results: list = [None] * n
        mine = opened[id(st)]

        def run(i: int) -> None:
            if stagger:
                time.sleep(i / (60.0 * n))
            results[i] = replay(mine[i][2], studio.frames, rate=60, start_seq=seq[0])

        threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        seq[0] += 10_000
        lat = np.concatenate([r.latency_ms for r in results])
        server = np.concatenate([r.server_ms for r in results])
        return lat, server, int(lat.size), sum(r.dropped for r in results)

    out, frames, dropped, loads = _rounds(studio, n, once, stagger=stagger)
    for streams in opened.values():
        for client, sid, stream in streams:
            stream.close()
            client.close_session(sid)
    if stagger:
        return _round_lines(f"{n} sessions, 60 Hz each, staggered by 1/{n} frame", "-", n, studio, out, frames,
                            dropped, loads, stagger=True)  # fmt: skip
    target = {4: "<= 10 ms"}.get(n, "-")
    workers_target = {4: "<= 6 ms", 8: "<= 12 ms"}.get(n, "-")
    return _round_lines(f"{n} sessions, 60 Hz each", target, n, studio, out, frames, dropped, loads,
                        workers_target99=workers_target)  # fmt: skip


def case_multi8_60(studio: Studio) -> list[dict]:
    return case_multi_60(studio, n=8)


def case_multi_60_staggered(studio: Studio) -> list[dict]:
    return case_multi_60(studio, stagger=True)


CASES: dict[str, Callable[[Studio], list[dict]]] = {
    "first_frames": case_first_frames,
    "single_max": case_single_max,
    "single_60": case_single_60,
    "multi_60": case_multi_60,
    "multi8_60": case_multi8_60,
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


def case_browser_60(studio: Studio) -> Iterator[dict]:
    """p99 round trip at 60 Hz while one headless chromium draws the session in the viewer (hand + object + contacts
    every frame): on the in-process server and (with ``--workers``) a worker-mode one, each unpinned and pinned
    (``taskset``: chromium on one core, the server's processes and this client on the other; its baseline, the
    same stream before the browser connects, pinned the same way). Chromium's software WebGL takes 1.3-1.6 of
    two cores while the view moves: unpinned, the figure judges that more than the studio."""
    pins = [True, False] if (os.cpu_count() or 1) >= 2 and studio.pin_browser else [False]
    for pinned in pins:
        for workers, env in [(0, {})] + [(ws.n_workers, MODES[ws.mode][1]) for ws in studio.extra[:1]]:
            yield _browser_once(studio, workers, pinned, env)  # each line as it comes (a run takes minutes)


def _browser_once(studio: Studio, workers: int, pinned: bool, env: dict[str, str] | None = None) -> dict:
    import httpx
    from playwright.sync_api import sync_playwright

    from server.client import StudioClient, replay

    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run"]
    cpus = sorted(os.sched_getaffinity(0))
    browser_cpu, server_cpu = (str(cpus[0]), str(cpus[-1])) if pinned else (None, None)
    before = os.sched_getaffinity(0)
    with (
        tempfile.TemporaryDirectory(prefix="ufg-bench-viewer-") as data,
        running_server(Path(data), viewer=True, workers=workers, cpus=server_cpu, env=env) as (url, token),
    ):
        chromium = "/usr/bin/chromium"
        if pinned:
            wrapper = Path(data) / "chromium-pinned"
            wrapper.write_text(f'#!/bin/sh\nexec taskset -c {browser_cpu} {chromium} "$@"\n')
            wrapper.chmod(0o755)
            chromium = str(wrapper)
            os.sched_setaffinity(0, {int(server_cpu)})  # this client beside the server, off chromium's core
        try:
            viewer_url = httpx.get(f"{url}/api/health", timeout=10).json()["viewer_url"]
            client = StudioClient(url, token)
            sid = client.create_session(studio.hand, studio.obj)["id"]
            with client.stream(sid) as stream:
                replay(stream, studio.frames[:30], rate=None)
                load_alone = _load()
                alone = replay(stream, studio.frames, rate=60, start_seq=1000)
                _IDLE[:] = [stream]
                with _kept_alive(), sync_playwright() as p:  # the stream idles while chromium starts and signs in
                    browser = p.chromium.launch(executable_path=chromium, headless=True, args=flags)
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
                        _IDLE.clear()  # the keep-alive leaves the stream alone from here (it stops at the block's end)
                        time.sleep(1.1)
                        replay(stream, studio.frames[:30], rate=60, start_seq=5000)  # the first frames reach the page
                        load_watched = _load()
                        cpu0, t0 = _chromium_cpu_s(), time.perf_counter()
                        watched = replay(stream, studio.frames, rate=60, start_seq=6000)
                        chromium_cpu = (_chromium_cpu_s() - cpu0) / (time.perf_counter() - t0)
                    finally:
                        browser.close()
            client.close_session(sid)
        finally:
            os.sched_setaffinity(0, before)
    base = alone.percentile(99)
    label = "single session, 60 Hz, one browser watching the viewer"
    if workers:
        label += ", session workers"
    if pinned:
        label += f", pinned (chromium on cpu {browser_cpu}, server and client on cpu {server_cpu})"
    return line(
        label + ", p99",
        watched.percentile(99),
        "ms",
        base,
        "same server and stream, no browser connected" + (", pinned the same" if pinned else ""),
        "<= 8 ms" if pinned else "-",
        rate=False,
        p50_ms=round(watched.percentile(50), 4),
        frames=watched.replies,
        dropped=watched.dropped,
        server_p99_ms=round(watched.percentile(99, server=True), 4),
        chromium_cpu_cores=round(chromium_cpu, 2),
        cpu_cores=os.cpu_count(),
        workers=workers,
        load=load_watched,
        baseline_load=load_alone,
    )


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
def running_server(data: Path, viewer: bool, workers: int = 0, cpus: str | None = None,
                   env: dict[str, str] | None = None):
    """``ufg serve --workers N`` in its own process (as deployed: the client's threads do not share its GIL) on a
    fresh data folder (``cpus``: under ``taskset -c``, its workers too); yields ``(url, admin token)`` and stops it
    by its pid."""
    proc, port, log = start_server(data, viewer, workers, cpus, env)
    with serving(proc, port, log) as got:
        yield got


def start_server(data: Path, viewer: bool, workers: int = 0, cpus: str | None = None,
                 extra_env: dict[str, str] | None = None):
    """Start ``ufg serve`` (see :func:`running_server`); ``(process, port, log)``: :func:`serving` waits for it."""
    from server.api.server import free_port

    port = free_port()
    env = {**os.environ, "UFG_DATA_DIR": str(data)}
    env.pop("UFG_DATABASE_URL", None)
    for var in ("UFG_SESSION_WORKERS", "UFG_SESSION_WORKERS_HERE", "UFG_SESSION_WORKER_THREADS"):
        env.pop(var, None)
    env.setdefault("UFG_LIFT_WORKERS", "0")  # no capture here: no lift worker process spawning beside each server
    env.update(extra_env or {})
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--log-level", "warning",
           "--workers", str(workers)]  # fmt: skip
    if cpus is not None:
        cmd = ["taskset", "-c", cpus, *cmd]
    if not viewer:
        cmd.append("--no-viewer")
    log = data / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    return proc, port, log


@contextlib.contextmanager
def serving(proc: subprocess.Popen, port: int, log: Path):
    """Wait until the server ``proc`` answers; yields ``(url, admin token)``; stops it by its pid."""
    try:
        import httpx

        deadline = time.monotonic() + 300  # several servers and their workers start at once
        while True:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ufg serve did not start:\n{log.read_text()}")
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        token = re.search(r"shown only this once:\s+(ufg_\S+)", log.read_text()).group(1)
        try:
            yield f"http://127.0.0.1:{port}", token
        except BaseException:  # what the server said, before its folder goes
            print(f"--- {log} (tail) ---\n{log.read_text()[-3000:]}", file=sys.stderr)
            raise
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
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
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="a second server with this many session workers, measured beside the in-process one "
                        "in every case (0: the in-process server only; default: the cores)")
    parser.add_argument("--modes", default="workers",
                        help=f"the servers with --workers beside the in-process one: {', '.join(MODES)} (comma-separated)")
    parser.add_argument("--frames", type=int, default=0,
                        help="the first N frames of the recording per round (default: all 621; the smoke test's short run)")
    parser.add_argument("--no-pin", action="store_true", help="browser_60: unpinned only (no taskset runs)")
    parser.add_argument("--runs", type=int, default=3,
                        help="rounds of the full-speed and 60 Hz cases (stream + in-process baseline); "
                        "medians are reported")
    args = parser.parse_args(argv)
    if not RECORDING.is_file():
        print(f"real recording not found at {RECORDING} (set UFG_SHARED_DATA)", file=sys.stderr)
        return 2
    frames = np.load(RECORDING)
    if args.frames > 0:
        frames = frames[: max(60, args.frames)]
    fps, p50, p99 = baseline(frames, args.hand, args.object)
    cases = [name.strip() for name in args.cases.split(",")]
    paced = {}
    if "single_60" in cases:
        paced[1] = paced_baseline(frames, args.hand, args.object, 1)
    if "multi_60" in cases:
        paced[4] = paced_baseline(frames, args.hand, args.object, 4)
    if "multi8_60" in cases:
        paced[8] = paced_baseline(frames, args.hand, args.object, 8)
    with contextlib.ExitStack() as stack:
        data = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ufg-bench-stream-")))
        (data / "inproc").mkdir()
        started = [start_server(data / "inproc", args.viewer, 0)]  # both start at once: their starts overlap
        modes = [m.strip() for m in args.modes.split(",") if m.strip()] if args.workers > 0 else []
        for mode in modes:
            (data / mode).mkdir()
            n = max(1, args.workers - 1) if mode == "slot" else args.workers  # slot: the server is one of the N
            started.append(start_server(data / mode, args.viewer, n, extra_env=MODES[mode][1]))
        for proc, _, _ in started:  # stopped even when the other one fails to start
            stack.callback(_stop, proc)
        served = [stack.enter_context(serving(*s)) for s in started]
        runs = max(1, args.runs)
        studio = Studio(served[0][0], served[0][1], None, args.hand, args.object, frames, fps, p50, p99, paced, runs)
        studio.pin_browser = not args.no_pin
        for mode, (url, token) in zip(modes, served[1:], strict=True):
            studio.extra.append(Studio(url, token, None, args.hand, args.object, frames, fps, p50, p99, paced, runs,
                                       n_workers=max(1, args.workers - 1) if mode == "slot" else args.workers,
                                       label=MODES[mode][0], mode=mode))  # fmt: skip
        for name in cases:
            for result in CASES[name](studio):
                print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
