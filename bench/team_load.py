"""A team's load on one studio server (issue 33): N annotators streaming the 621 real recorded frames at 30 Hz, each
over its own session (hands and objects mixed), a capture from each every k seconds, M reviewers accepting or
rejecting the pending grasps as they come, on SQLite and on the real PostgreSQL ``tests/pg.py`` starts.

The server is ``ufg serve`` in its own process (the load client's GIL and CPU are apart from the server's); the load
client is this process, one thread per annotator stream (``server.client.replay``, binary frames), one per
annotator's captures (``POST /api/sessions/{id}/captures``, not waiting for the verdict), one per reviewer. Each
server runs twice: lift tests in a lift worker (``UFG_LIFT_WORKERS=1``, the default) and inline in the request
(``UFG_LIFT_WORKERS=0``, as before issue 33), side by side: both servers up at once, their rounds interleaved
(``--rounds``, default 2; medians reported, every round's figure listed), so a neighbour's load on this shared
machine falls on both alike. ``--modes`` picks the servers run side by side: ``worker`` and ``inline`` (above),
``sessions`` (the lift worker and the live pipelines in two session workers, ``UFG_SESSION_WORKERS=2``) and
``base`` (the lift worker, on another checkout's code, ``--base-tree DIR``: the same cases on main's code, say,
``git archive main | tar -x -C DIR``), each line of a mode then carrying the ``base`` server's figures of the same
rounds (``base_p99_ms``, ``base_p50_ms``, ``base_alone_p99_ms``). ``--requests N``: first, per request kind (a
capture, a review, ``GET /api/grasps/{id}``, a reviewer's pending list) the server's own CPU and wall time over
``N`` sequential requests, the server in a process of its own on this code and on ``--base-tree``'s (rounds
interleaved): the Python each request runs beside the streams.

Cases (per backend and lift mode, one JSON line per figure): ``<backend> <mode> <N> annotators, <captures>``:
``stream p99`` (median over rounds of the client round trip, frame sent -> reply, over every frame of every annotator; baseline: the same N
streams without captures on the same server in the same run, so ``ratio`` = baseline / value; target: value at most
1.5x the baseline), ``stream p50``, and with captures ``capture-to-verdict p99`` (POST sent -> the ``verdict``
message on that annotator's stream; target <= 0.5 s). Each line carries ``captures_acknowledged`` /
``captures_stored`` (grasps of the case's sessions in the database; must be equal), ``reviews_acknowledged`` /
``reviews_stored`` (decisions whose row kept them), ``review_conflicts`` (409: someone decided first),
``verdicts_on_stream``, ``verdict_errors``, ``errors`` (stream errors and non-2xx replies other than a review's
409), ``lost`` (acknowledged but not stored), the load client's CPU (``client_cpu_cores``: its CPU seconds / wall
seconds) and the server's with its lift workers (``server_cpu_cores``), and ``uptime_load`` at the start.

    .venv/bin/python bench/team_load.py [--annotators 6,12] [--captures-every 1,2] [--reviewers 2] [--frames 621]
        [--backends sqlite,postgresql] [--modes worker,inline,sessions,base] [--base-tree DIR]
        [--requests N]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TREE = Path(os.environ.get("UFG_BENCH_TREE") or ROOT)  # whose server code a --requests child measures
sys.path.insert(0, str(TREE))

from _report import emit

RECORDING = (
    Path(os.environ.get("UFG_SHARED_DATA", ROOT.parent / "shared" / "data"))
    / "human"
    / "recorded_keypoints"
    / "human_joint_right.npy"
)
SCENES = [("inspire", "bottle_small"), ("inspire", "mug_small"), ("inspire", "bottle_large"),
          ("inspire", "spray_bottle_small"), ("inspire", "flashlight_small"), ("inspire", "mug_large")]  # fmt: skip
MODES: dict[str, dict[str, str]] = {
    "worker": {"UFG_LIFT_WORKERS": "1"},  # the default: lift tests in one lift worker
    "inline": {"UFG_LIFT_WORKERS": "0"},  # as before issue 33: lift tests in the capture request
    "sessions": {"UFG_LIFT_WORKERS": "1", "UFG_SESSION_WORKERS": "2"},  # and the pipelines in 2 session workers
    "base": {"UFG_LIFT_WORKERS": "1"},  # the default, on the code of --base-tree (a baseline: main, say)
}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of ``pid`` and its children (the lift workers), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    pids = [pid]
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        pids += [int(p) for p in task.read_text().split()]
    for p in pids:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass
    return total


class Server:
    """``ufg serve`` on ``data`` (and ``db_url``), lift workers ``workers``; admin token from its log."""

    def __init__(self, data: Path, db_url: str | None, settings: dict[str, str], tree: Path = ROOT) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = data / f"serve-{self.port}.log"
        data.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "UFG_DATA_DIR": str(data), "UFG_VIEWER": "0", **settings,
               "UFG_MAX_SESSIONS_PER_USER": "0"}  # fmt: skip
        env.pop("PYTHONPATH", None)
        env.pop("UFG_DATABASE_URL", None)
        if db_url:
            env["UFG_DATABASE_URL"] = db_url
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port), "--no-viewer",
               "--log-level", "warning"]  # fmt: skip
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tree)
        import httpx

        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ufg serve exited:\n{self.log.read_text()}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            self.stop()
            raise RuntimeError(f"ufg serve did not come up:\n{self.log.read_text()}")
        match = re.search(r"shown only this once:\s+(ufg_\S+)", self.log.read_text())
        if not match:
            self.stop()
            raise RuntimeError(f"no admin token in the log:\n{self.log.read_text()}")
        self.admin = match.group(1)

    def user(self, name: str, role: str) -> str:
        from server.client import StudioClient

        return StudioClient(self.url, self.admin).request("POST", "/api/users", json={"name": name, "role": role})[
            "token"
        ]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)


def run_case(server: Server, tokens: list[str], reviewer_tokens: list[str], frames: np.ndarray, n: int,
             every_s: float | None, tag: str) -> dict:  # fmt: skip
    """One case: ``n`` annotators (``tokens[i]``) stream ``frames`` at 30 Hz; a capture each every ``every_s`` s
    (None: none); the reviewers review while there are captures. Returns its figures."""
    from server.client import StudioClient, StudioError, replay

    clients = [StudioClient(server.url, tokens[i]) for i in range(n)]
    sessions = []
    for i, c in enumerate(clients):
        hand, obj = SCENES[i % len(SCENES)]
        sessions.append(c.create_session(hand, obj)["id"])
    lock = threading.Lock()
    verdict_at: dict[int, float] = {}
    verdict_state: dict[int, str] = {}
    posted: list[tuple[int, float]] = []  # (grasp id, POST sent at)
    reviews: list[tuple[int, int, str]] = []  # (grasp, version after, status)
    counts = {"http_errors": 0, "conflicts": 0}
    stats: list = [None] * n
    stop = threading.Event()
    duration = len(frames) / 30.0

    def stream(i: int) -> None:
        def on_reply(msg: dict) -> None:
            v = msg.get("verdict")
            if v is not None:
                with lock:
                    verdict_at[v["grasp_id"]] = time.perf_counter()
                    verdict_state[v["grasp_id"]] = v["lift_state"]

        with clients[i].stream(sessions[i]) as s:
            stats[i] = replay(s, frames, rate=30.0, on_reply=on_reply, binary=True)

    def capture(i: int) -> None:
        c = StudioClient(server.url, tokens[i])
        next_at = time.perf_counter() + 0.5 + every_s * (i / n)  # spread the annotators' captures
        end = time.perf_counter() + duration - 1.0  # the last verdicts still come on the open streams
        while not stop.is_set():
            wait = next_at - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if time.perf_counter() > end:
                return
            t0 = time.perf_counter()
            try:
                g = c.capture(sessions[i])
            except StudioError:
                with lock:
                    counts["http_errors"] += 1
            else:
                with lock:
                    posted.append((g["id"], t0))
            next_at += every_s

    def review(j: int) -> None:
        c = StudioClient(server.url, reviewer_tokens[j])
        seen: set[int] = set()
        while not stop.is_set():
            try:
                items = c.request("GET", "/api/grasps", params={"status": "pending", "limit": 10})["items"]
            except StudioError:
                with lock:
                    counts["http_errors"] += 1
                time.sleep(0.2)
                continue
            fresh = [g for g in items if g["id"] not in seen and g["session_id"] in sessions]
            for g in fresh[j::2] if len(reviewer_tokens) > 1 else fresh:
                seen.add(g["id"])
                decision = "accept" if g["id"] % 3 else "reject"
                try:
                    r = c.request("POST", f"/api/grasps/{g['id']}/{decision}",
                                  json={"version": g["version"], "note": f"team load {tag}"})  # fmt: skip
                except StudioError as exc:
                    with lock:
                        counts["conflicts" if exc.status == 409 else "http_errors"] += 1
                    continue
                with lock:
                    reviews.append((g["id"], r["version"], r["status"]))
            time.sleep(0.25)

    threads = [threading.Thread(target=stream, args=(i,)) for i in range(n)]
    if every_s:
        threads += [threading.Thread(target=capture, args=(i,)) for i in range(n)]
        threads += [threading.Thread(target=review, args=(j,)) for j in range(len(reviewer_tokens))]
    cpu0, srv0, t0 = time.process_time(), _cpu_s(server.proc.pid), time.perf_counter()
    for t in threads:
        t.start()
    for t in threads[:n]:
        t.join()
    stop.set()
    for t in threads[n:]:
        t.join(60)
    wall = time.perf_counter() - t0
    cpu, srv = time.process_time() - cpu0, _cpu_s(server.proc.pid) - srv0
    admin = StudioClient(server.url, server.admin)
    for sid, c in zip(sessions, clients, strict=True):
        c.close_session(sid)
    # what is stored: every grasp of these sessions, and whether each acknowledged review is there
    stored_ids, states = set(), {}
    for sid in sessions:
        for g in admin.request("GET", f"/api/sessions/{sid}/captures")["items"]:
            stored_ids.add(g["id"])
            states[g["id"]] = g
    reviews_stored = 0
    for gid, version, status in reviews:
        g = admin.request("GET", f"/api/grasps/{gid}")
        reviews_stored += int(g["version"] >= version and (g["version"] > version or g["status"] == status))
    lat = np.concatenate([np.asarray(s.latency_ms, dtype=float) for s in stats])
    waits = [verdict_at[gid] - t for gid, t in posted if gid in verdict_at]
    acked = {gid for gid, _ in posted}
    return {
        "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "frames": int(lat.size),
        "dropped": int(sum(s.dropped for s in stats)),
        "verdict_p50": float(np.percentile(waits, 50)) if waits else None,
        "verdict_p99": float(np.percentile(waits, 99)) if waits else None,
        "captures_acknowledged": len(acked), "captures_stored": len(stored_ids),
        "lost": len(acked - stored_ids),
        "verdicts_on_stream": len(waits),
        "verdict_errors": sum(1 for gid in acked if verdict_state.get(gid) == "error"),
        "verdicts_pending_at_end": sum(1 for g in states.values() if g["lift_state"] == "pending"),
        "reviews_acknowledged": len(reviews), "reviews_stored": reviews_stored,
        "review_conflicts": counts["conflicts"],
        "errors": int(sum(s.errors for s in stats)) + counts["http_errors"],
        "client_cpu_cores": round(cpu / wall, 3), "server_cpu_cores": round(srv / wall, 3),
    }  # fmt: skip


def _median(rounds: list[dict], key: str) -> float | None:
    values = [r[key] for r in rounds if r[key] is not None]
    return float(np.median(values)) if values else None


SUMMED = ("captures_acknowledged", "captures_stored", "lost", "verdicts_on_stream", "verdict_errors",
          "verdicts_pending_at_end", "reviews_acknowledged", "reviews_stored", "review_conflicts", "errors", "frames",
          "dropped")  # fmt: skip


def bench_backend(backend: str, urls: dict[str, str | None], work: Path, args, frames: np.ndarray) -> None:
    """Both lift modes' servers on ``backend`` at once (an idle one costs nothing), their rounds interleaved so a
    neighbour's load on this shared machine falls on both alike: per case and round, each mode's streams without
    captures, then with."""
    servers: dict[str, Server] = {}
    try:
        for mode, url in urls.items():
            tree = Path(args.base_tree) if mode == "base" else ROOT
            servers[mode] = Server(work / f"{backend}-{mode}", url, MODES[mode], tree)
        n_max = max(args.annotators)
        users = {}
        for mode, server in servers.items():
            users[mode] = ([server.user(f"annotator{i}", "annotator") for i in range(n_max)],
                           [server.user(f"reviewer{j}", "reviewer") for j in range(args.reviewers)])  # fmt: skip
            # a fresh server's first frames and captures pay one-time costs (imports, first contact frames, the
            # worker's first scene): a short unmeasured round of the largest case first
            run_case(server, *users[mode], frames[: args.warmup_frames], n_max, 1.0, "warm-up")
        for n, every in zip(args.annotators, args.captures_every, strict=True):
            load = os.getloadavg()[0]
            got: dict[str, dict[str, list[dict]]] = {m: {"base": [], "loaded": []} for m in servers}
            for _ in range(args.rounds):
                for mode, server in servers.items():
                    tag = f"{backend} {mode}"
                    got[mode]["base"].append(run_case(server, *users[mode], frames, n, None, tag))
                    got[mode]["loaded"].append(run_case(server, *users[mode], frames, n, every, tag))
            for mode in servers:
                base, loaded = got[mode]["base"], got[mode]["loaded"]
                label = f"{backend} lift {mode} {n} annotators"
                common = {"frames_per_stream": len(frames), "reviewers": args.reviewers, "rounds": args.rounds,
                          "uptime_load": round(load, 2)}  # fmt: skip
                b99, l99 = _median(base, "p99"), _median(loaded, "p99")
                emit("team_load", f"{label}, no captures: stream p99", b99, "ms", None, None,
                     "p99 <= 10 ms at 6 annotators", p50_ms=round(_median(base, "p50"), 4),
                     rounds_ms=[round(r["p99"], 3) for r in base], **common,
                     client_cpu_cores=_median(base, "client_cpu_cores"),
                     server_cpu_cores=_median(base, "server_cpu_cores"),
                     **{k: sum(r[k] for r in base) for k in ("frames", "dropped", "errors")})  # fmt: skip
                name = f"the same {n} streams without captures, same server, same run"
                extra = {k: sum(r[k] for r in loaded) for k in SUMMED}
                for other in ("inline", "base"):
                    if other in got and mode != other:  # the other servers' figures of the same rounds
                        extra[f"{other}_p99_ms"] = round(_median(got[other]["loaded"], "p99"), 4)
                        extra[f"{other}_p50_ms"] = round(_median(got[other]["loaded"], "p50"), 4)
                        extra[f"{other}_alone_p99_ms"] = round(_median(got[other]["base"], "p99"), 4)
                emit("team_load", f"{label}, a capture each every {every:g} s: stream p99", l99, "ms", b99, name,
                     "<= 1.5x without captures; <= 10 ms at 6 annotators", p50_ms=round(_median(loaded, "p50"), 4),
                     rounds_ms=[round(r["p99"], 3) for r in loaded], **common,
                     client_cpu_cores=_median(loaded, "client_cpu_cores"),
                     server_cpu_cores=_median(loaded, "server_cpu_cores"), **extra)  # fmt: skip
                emit("team_load", f"{label}, a capture each every {every:g} s: stream p50", _median(loaded, "p50"),
                     "ms", _median(base, "p50"), name, None, **common)  # fmt: skip
                v99 = _median(loaded, "verdict_p99")
                if v99 is not None:
                    emit("team_load", f"{label}, a capture each every {every:g} s: capture-to-verdict p99", v99, "s",
                         None, None, "<= 0.5 s; stored = acknowledged, 0 errors, 0 lost",
                         verdict_p50_s=round(_median(loaded, "verdict_p50"), 4),
                         rounds_s=[None if r["verdict_p99"] is None else round(r["verdict_p99"], 4) for r in loaded],
                         **common, **extra)  # fmt: skip
    finally:
        for server in servers.values():
            server.stop()


def gil_case(frames: np.ndarray, n: int, rounds: int) -> None:
    """The GIL convoy in one process, apart from this machine's neighbours and the network: one live pipeline's
    frames at 30 Hz beside a thread running 10 ms of pure Python every 60 ms (a capture's or a review's database
    and JSON work in the server), at Python's default switch interval (5 ms) and the server's
    (``UFG_GIL_SWITCH_MS``); rounds interleaved, medians reported."""
    from server.core.config import Settings
    from server.studio.sessions import build_pipeline

    pipe = build_pipeline("inspire", "bottle_small")
    for i, kp in enumerate(frames[:60]):
        pipe.process(kp, index=i)
    seq = [1000]

    def run(switch_s: float, busy: bool) -> float:
        before = sys.getswitchinterval()
        sys.setswitchinterval(switch_s)
        stop = threading.Event()

        def hog() -> None:
            while not stop.is_set():
                t = time.perf_counter()
                x = 0
                while time.perf_counter() - t < 0.010:
                    x += 1
                time.sleep(0.05)

        th = threading.Thread(target=hog) if busy else None
        if th is not None:
            th.start()
        lat = []
        try:
            for j in range(n):
                kp = frames[60 + j % max(1, len(frames) - 60)]
                t0 = time.perf_counter()
                seq[0] += 1
                pipe.process(kp, index=seq[0])
                lat.append((time.perf_counter() - t0) * 1e3)
                time.sleep(max(0.0, 1 / 30 - (time.perf_counter() - t0)))
        finally:
            stop.set()
            if th is not None:
                th.join()
            sys.setswitchinterval(before)
        return float(np.percentile(lat, 99))

    ours = Settings().gil_switch_ms / 1e3
    got: dict[tuple[float, bool], list[float]] = {}
    for _ in range(rounds):
        for switch in (0.005, ours):
            for busy in (False, True):
                got.setdefault((switch, busy), []).append(run(switch, busy))
    for switch in (0.005, ours):
        alone, busy = float(np.median(got[switch, False])), float(np.median(got[switch, True]))
        emit("team_load", f"GIL: frame p99 beside 10 ms Python bursts, switch interval {switch * 1e3:g} ms", busy,
             "ms", alone, "the same frames without the bursts", None, frames=n, rounds=rounds,
             rounds_ms=[round(x, 3) for x in got[switch, True]],
             alone_rounds_ms=[round(x, 3) for x in got[switch, False]])  # fmt: skip


def requests_child(n: int) -> dict[str, float]:
    """In this process (the code of ``TREE``): the real app under uvicorn on a fresh SQLite, one live session fed the
    real recording, then ``n`` captures (not waiting for the verdict), ``n`` accepts of them, ``n`` ``GET
    /api/grasps/{id}`` and ``n`` reviewers' ``GET /api/grasps?status=pending&limit=10``, one after another: per
    request the wall time and the server's CPU (this process's CPU less the client thread's: the request's Python,
    the part that holds the GIL beside the streams)."""
    import httpx

    from annotation_db.engine import session_scope
    from annotation_db.queries import create_user
    from server.api import create_app
    from server.api.server import ServerThread
    from server.core.config import get_settings
    from server.studio.sessions import KeypointFrame

    frames = np.load(RECORDING)
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="ufg-requests-") as tmp:
        os.environ.update(UFG_DATA_DIR=tmp, UFG_VIEWER="0", UFG_LIFT_WORKERS="1")
        os.environ.pop("UFG_DATABASE_URL", None)
        app = create_app(get_settings(fresh=True), viewer=False)
        with ServerThread(app) as srv:
            with session_scope(app.state.engine) as s:
                tokens = {role: create_user(s, role, role)[1] for role in ("annotator", "reviewer")}
            ann = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {tokens['annotator']}"})
            rev = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {tokens['reviewer']}"})
            sid = ann.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small"}).json()["id"]
            live = app.state.sessions.get(sid)
            for i, kp in enumerate(frames[:150]):
                live.process_now(KeypointFrame(seq=i + 1, keypoints=np.asarray(kp, dtype=float)))
            ids: list[int] = []

            def capture() -> None:
                r = ann.post(f"/api/sessions/{sid}/captures", json={})
                r.raise_for_status()
                ids.append(r.json()["id"])

            def measure(name: str, fn) -> None:
                for _ in range(3):
                    fn()  # warm
                p0, t0, w0 = time.process_time(), time.thread_time(), time.perf_counter()
                for _ in range(n):
                    fn()
                p1, t1, w1 = time.process_time(), time.thread_time(), time.perf_counter()
                out[f"{name} wall ms"] = 1e3 * (w1 - w0) / n
                out[f"{name} server CPU ms"] = 1e3 * ((p1 - p0) - (t1 - t0)) / n

            measure("capture", capture)
            time.sleep(1.0)  # their verdicts in
            queue = iter(list(ids))
            measure("review", lambda: rev.post(f"/api/grasps/{next(queue)}/accept", json={"version": 1}).raise_for_status())
            measure("get", lambda: rev.get(f"/api/grasps/{ids[0]}").raise_for_status())
            measure("list", lambda: rev.get("/api/grasps", params={"status": "pending", "limit": 10}).raise_for_status())
            ann.close()
            rev.close()
            app.state.lifts.close()
    return out


def requests_case(n: int, rounds: int, base_tree: str | None) -> None:
    """:func:`requests_child` of this code and of ``base_tree``'s (each in its own process, rounds interleaved);
    medians over rounds, one line per request kind, the base tree's figure as the baseline."""
    import json

    trees = {"this": ROOT, **({"base": Path(base_tree)} if base_tree else {})}
    got: dict[str, list[dict[str, float]]] = {k: [] for k in trees}
    for _ in range(rounds):
        for name, tree in trees.items():
            env = {**os.environ, "UFG_BENCH_TREE": str(tree)}
            env.pop("PYTHONPATH", None)
            res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--requests-child", str(n)],
                                 cwd=tree, env=env, capture_output=True, text=True, check=True)  # fmt: skip
            got[name].append(json.loads(res.stdout.strip().splitlines()[-1]))
    load = round(os.getloadavg()[0], 2)
    for key in got["this"][0]:
        value = float(np.median([r[key] for r in got["this"]]))
        base = float(np.median([r[key] for r in got["base"]])) if "base" in got else None
        emit("team_load", f"requests: {key} per request", value, "ms", base,
             None if base is None else "the same requests on --base-tree's code", None, requests=n, rounds=rounds,
             rounds_ms=[round(r[key], 3) for r in got["this"]], uptime_load=load,
             **({"base_rounds_ms": [round(r[key], 3) for r in got["base"]]} if base is not None else {}))  # fmt: skip


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--requests-child":
        import json

        print(json.dumps(requests_child(int(sys.argv[2]))))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--annotators", default="6,12", help="comma-separated N per case")
    parser.add_argument("--captures-every", default="1,2", help="seconds between one annotator's captures, per case")
    parser.add_argument("--reviewers", type=int, default=2)
    parser.add_argument("--frames", type=int, default=621, help="frames of the recording each annotator streams")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of each case (medians are reported)")
    parser.add_argument("--warmup-frames", type=int, default=90, help="frames of the unmeasured first round")
    parser.add_argument("--gil-frames", type=int, default=240, help="frames per run of the GIL case (0: skip it)")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--requests", type=int, default=0,
                        help="first, per request kind (capture, review, GET a grasp, list pending) the server's CPU "
                             "over this many requests, in a process of their own (and of --base-tree's code); "
                             "0: skip")  # fmt: skip
    parser.add_argument("--modes", default="worker,inline",
                        help="servers run side by side, rounds interleaved: worker (lift tests in a lift worker), "
                             "inline (in the request), sessions (and UFG_SESSION_WORKERS=2), base (worker, on the "
                             "code of --base-tree)")  # fmt: skip
    parser.add_argument("--base-tree", default=None,
                        help="a checkout of the code to compare with (`git archive main | tar -x -C DIR`), for the "
                             "base mode: the same venv, its own server")  # fmt: skip
    args = parser.parse_args()
    args.annotators = [int(x) for x in args.annotators.split(",")]
    args.captures_every = [float(x) for x in args.captures_every.split(",")]
    if len(args.captures_every) != len(args.annotators):
        parser.error("--captures-every needs one value per --annotators case")
    frames = np.load(RECORDING)[: args.frames]
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        parser.error(f"unknown modes {unknown}: choose from {sorted(MODES)}")
    if "base" in modes and not args.base_tree:
        parser.error("the base mode needs --base-tree")
    if args.requests:
        requests_case(args.requests, args.rounds, args.base_tree)
    if args.gil_frames:
        gil_case(frames, args.gil_frames, args.rounds)
    with tempfile.TemporaryDirectory(prefix="ufg-team-") as tmp:
        work = Path(tmp)
        for backend in args.backends.split(","):
            if backend == "sqlite":
                bench_backend("sqlite", dict.fromkeys(modes), work, args, frames)
            elif backend == "postgresql":
                sys.path.insert(0, str(ROOT / "tests"))
                try:
                    from pg import PgServer

                    pg = PgServer()
                except Exception as exc:  # noqa: BLE001
                    print(f"# postgresql skipped: {exc}", file=sys.stderr)
                    continue
                try:
                    from annotation_db.engine import make_engine
                    from annotation_db.migrate import upgrade

                    urls = {}
                    for mode in modes:
                        urls[mode] = pg.create_database()
                        engine = make_engine(urls[mode])
                        upgrade(engine)
                        engine.dispose()
                    bench_backend("postgresql", urls, work, args, frames)
                finally:
                    pg.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
