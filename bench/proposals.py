"""Benchmark: model proposals (``POST /api/proposals``'s work, ``server.studio.proposals.propose``), end to end.

A fresh data dir: scripted grasps of ``--hand`` on three bundled objects judged in MuJoCo, stored in SQLite and
exported (``ufg learn seed``), a model trained on them for ``--steps`` steps (``--preset``), activated. Cases:

* ``propose N <hand> on <object>, lift worker``: seconds for ``N`` proposals sampled and each planned, closed,
  squeezed and judged in MuJoCo (force closure, penetration, parts, lift test) in a lift worker process (the
  server's path: ``UFG_LIFT_WORKERS=1``), ranked and stored as pending grasps (the target: 16 in at most 2 s on
  CPU); ``inline_s`` the same judged in this process. The baseline: the sampling and judging here without ranking
  and storing (``ufg learn sample --validate``'s loop, what ``ufg learn eval`` runs).
* ``first of N proposals visible``: seconds until the first judged proposal is handed on (``propose``'s
  ``on_item``: what the job's poll and the viewer show; the target: at most 1 s); the baseline the same inline.
* ``held of N proposals``: the share that held in the lift test (a tiny, briefly trained model: expect few).

* ``stream p99 at 60 Hz while proposals are judged, lift <mode>``: one live session on a real server (``ufg serve``
  in its own process on this data dir, as bench/stream.py's ``running_server``) streaming the real recording
  (``../shared/data/human/recorded_keypoints``, ``--stream-frames`` of it) at 60 Hz; its round-trip p99 while a
  client keeps asking for ``--stream-n`` proposals (``POST /api/proposals``) in a loop, against the same stream on
  the same server with no proposals (the baseline, measured just before): ``ratio`` = alone / with, so < 1 is the
  stall proposals cause. The servers of both modes are up at once and their rounds interleaved (as
  bench/team_load.py), so both see the same load drift. ``--stream-rounds`` rounds of (alone, with) on each server,
  the medians reported and every
  round's p99 listed (``rounds_ms``, ``baseline_rounds_ms``): on this shared 2-core machine one round's p99 moves by
  milliseconds. One line per ``--stream-modes`` entry: ``worker`` (``UFG_LIFT_WORKERS=1``: the judging in
  the lift worker process) and ``inline`` (``UFG_LIFT_WORKERS=0``: in the serving process); for comparisons,
  ``worker-nofreeze`` (``UFG_GC_FREEZE=0``: full garbage collections walk every startup object, ~40-140 ms of GIL
  each), ``worker-nice19`` (``UFG_LIFT_WORKER_NICE=19``: the worker at the lowest CPU priority) and ``base``: the
  server of another source tree (``--baseline-tree DIR``, e.g. ``git archive <commit> | tar -x -C DIR`` plus
  ``server/grasp/_polar.so``), lift worker on, interleaved with the others in the same run: a change against its
  baseline on the same load.

Times are the best of ``--repeats`` runs, each with its own seed (other engineers load this machine).

    .venv/bin/python bench/proposals.py [--hand inspire] [--object mug_small] [-n 16] [--preset tiny] [--steps 20]
        [--stream-modes worker,inline] [--stream-rounds 3] [--baseline-tree DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _report import emit

TRAIN_OBJECTS = ["mug_small", "mug_large", "bottle_small"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hand", default="inspire")
    ap.add_argument("--object", default="mug_small", dest="obj")
    ap.add_argument("-n", type=int, default=16)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stream-modes", default="worker,inline",
                    help="comma-separated modes of the stream case (worker, inline, worker-nofreeze, worker-nice19, "
                         "base); empty: no stream case")
    ap.add_argument("--baseline-tree", type=Path, default=None,
                    help="the 'base' mode's server runs this source tree's code (e.g. git archive of main "
                         "extracted), lift worker on: the change against its baseline, interleaved in one run")
    ap.add_argument("--stream-n", type=int, default=16, help="proposals per request in the stream case")
    ap.add_argument("--stream-frames", type=int, default=621, help="frames of the recording per stream phase")
    ap.add_argument("--stream-rounds", type=int, default=3,
                    help="rounds of (alone, beside proposals) per mode; one round's p99 moves by milliseconds here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="ufg-bench-proposals-") as tmp:
        os.environ["UFG_DATA_DIR"] = str(Path(tmp) / "data")
        os.environ.pop("UFG_DATABASE_URL", None)
        from annotation_db.engine import make_engine
        from annotation_db.migrate import upgrade
        from server.cli import main as ufg
        from server.cli.learn import seed_export
        from server.core.config import get_settings

        settings = get_settings(fresh=True)
        seed_export(args.hand, Path(tmp) / "export", TRAIN_OBJECTS, [0.0, 180.0], progress=False)
        with contextlib.redirect_stdout(io.StringIO()):
            train = ["learn", "train", "--data", str(Path(tmp) / "export"), "--preset", args.preset]
            assert ufg([*train, "--out", "bench", "--max-steps", str(args.steps), "--no-progress"]) == 0
            assert ufg(["learn", "activate", "bench"]) == 0
        engine = make_engine(settings.database_url)
        upgrade(engine)

        from server.learn.sample import grasp_scene, sample_grasps, validate
        from server.studio.lifts import LiftRunner
        from server.studio.proposals import _loaded, propose, resolve_model

        lift = settings.lift_params()
        info = resolve_model(None)
        env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
        runner = LiftRunner(engine, None, workers=1, nice=settings.lift_worker_nice, env=env).start()
        try:
            # warm: the model, scenes and encoders, here and in the worker
            propose(engine, args.hand, args.obj, 1, seed=10**6, lift_params=lift)
            propose(engine, args.hand, args.obj, 1, seed=10**6 + 1, lift_params=lift, lifts=runner)
            best = first = judge_only = inline_best = inline_first = float("inf")
            held = 0
            for r in range(args.repeats):
                for mode, lifts in (("worker", runner), ("inline", None)):
                    seen: list[float] = []
                    t0 = time.perf_counter()
                    reply = propose(engine, args.hand, args.obj, args.n, seed=2 * r + (mode == "inline"),
                                    lift_params=lift, lifts=lifts,
                                    on_item=lambda _i, _v, seen=seen, t0=t0: seen.append(time.perf_counter() - t0))  # fmt: skip
                    took = time.perf_counter() - t0
                    if mode == "worker":
                        best, first, held = min(best, took), min(first, seen[0]), reply["held"]
                    else:
                        inline_best, inline_first = min(inline_best, took), min(inline_first, seen[0])
                loaded, cache = _loaded(info)
                t0 = time.perf_counter()
                prop = sample_grasps(loaded, args.hand, args.obj, args.n, r, cache)
                scene = grasp_scene(args.hand, args.obj, cache)
                ha = cache[("hand", args.hand)]
                for i in range(args.n):
                    validate(scene, ha, prop.pos[i], prop.R[i], prop.theta[i], lift_params=lift)
                judge_only = min(judge_only, time.perf_counter() - t0)
        finally:
            runner.close()
        engine.dispose()
        modes = [m.strip() for m in args.stream_modes.split(",") if m.strip()]
        streamed = stream_cases(args, Path(tmp) / "data", modes) if modes else []

    what = f"{args.hand} on {args.obj}, {args.preset} preset, {args.steps} steps"
    load = os.getloadavg()[0]
    emit("proposals", f"propose {args.n} {what}, lift worker", best, "s", judge_only,
         "sample + judge in this process, no ranking or storing",
         f"{args.n} judged proposals in <= 2 s on CPU" if args.n == 16 else None, load_1min=round(load, 2),
         inline_s=round(inline_best, 4))  # fmt: skip
    emit("proposals", f"first of {args.n} proposals visible, {what}, lift worker", first, "s", inline_first,
         "the same, judged inline in this process",
         "first proposal visible in <= 1 s (each is handed on as soon as it is judged: the job's items, the viewer)",
         load_1min=round(load, 2))  # fmt: skip
    emit("proposals", f"held of {args.n} proposals, {what}", held / args.n, "fraction", None, None, None, rate=True)
    for row in streamed:
        emit("proposals", **row)
    return 0


def stream_cases(args, data: Path, modes: list[str]) -> list[dict]:
    """One live session at 60 Hz on a fresh ``ufg serve`` of a copy of ``data`` per lift mode, all the servers up at
    once: each round, for each mode in turn, the stream alone, then while a client asks for proposals in a loop
    (module docstring), so the modes see the same load drift. Returns :func:`emit`'s keyword arguments, one per
    mode."""
    import shutil

    import numpy as np
    from stream import RECORDING, running_server

    from server.client import StudioClient, replay

    for mode in modes:
        if mode not in ("worker", "inline", "worker-nofreeze", "worker-nice19", "base"):
            raise SystemExit(f"--stream-modes: worker, inline, worker-nofreeze, worker-nice19 or base, got {mode!r}")
        if mode == "base" and (args.baseline_tree is None or not (args.baseline_tree / "server").is_dir()):
            raise SystemExit("--stream-modes base needs --baseline-tree DIR (a source tree with server/ in it)")
    frames = np.load(RECORDING)[: args.stream_frames]
    body = {"hand": args.hand, "object": args.obj, "n": args.stream_n}
    old = {k: os.environ.get(k) for k in ("UFG_LIFT_WORKERS", "UFG_GC_FREEZE", "UFG_LIFT_WORKER_NICE")}
    live: dict[str, dict] = {}
    try:
        with contextlib.ExitStack() as stack:
            for mode in modes:
                # each mode its own copy of the data dir (the trained model, no users yet): a fresh server prints
                # its admin token
                fresh = data.parent / f"data-{mode}"
                shutil.copytree(data, fresh)
                os.environ["UFG_LIFT_WORKERS"] = "0" if mode == "inline" else "1"
                os.environ["UFG_GC_FREEZE"] = "0" if mode == "worker-nofreeze" else "1"
                os.environ["UFG_LIFT_WORKER_NICE"] = "19" if mode == "worker-nice19" else (old["UFG_LIFT_WORKER_NICE"] or "5")
                if mode == "base":
                    url, token = stack.enter_context(serving_from(args.baseline_tree.resolve(), fresh))
                else:
                    url, token = stack.enter_context(running_server(fresh, viewer=False))
                client = stack.enter_context(StudioClient(url, token, timeout=300))
                client.request("POST", "/api/proposals", json={**body, "n": 1})  # warm: torch, the model, the scenes
                live[mode] = {"url": url, "token": token, "client": client, "alone": [], "busy": [], "took": [],
                              "done": 0, "errors": []}  # fmt: skip
            for mode in modes:
                live[mode]["sid"] = live[mode]["client"].create_session(args.hand, args.obj)["id"]

            def ask(m: dict, stop: threading.Event) -> None:
                with StudioClient(m["url"], m["token"], timeout=300) as other:
                    while not stop.is_set():
                        try:
                            t0 = time.perf_counter()
                            other.request("POST", "/api/proposals", json=body)
                            m["took"].append(time.perf_counter() - t0)
                            m["done"] += 1
                        except Exception as exc:  # noqa: BLE001 (counted and shown in the line)
                            m["errors"].append(str(exc)[:200])
                            return

            for r in range(args.stream_rounds):  # alone, then beside proposals; the medians are reported
                for mode in modes:
                    m = live[mode]
                    # the stream opened for this round only: one left idle while the other server's phases run
                    # (and its last proposal request finishes) would miss its pings and be closed
                    with m["client"].stream(m["sid"]) as stream:
                        replay(stream, frames[:30], rate=None, start_seq=20_000 * r)
                        m["alone"].append(replay(stream, frames, rate=60, start_seq=1000 + 20_000 * r))
                        stop = threading.Event()
                        asker = threading.Thread(target=ask, args=(m, stop), daemon=True)
                        asker.start()
                        time.sleep(0.2)  # the first request is being judged when the stream starts
                        m["busy"].append(replay(stream, frames, rate=60, start_seq=11_000 + 20_000 * r))
                        stop.set()
                    asker.join(300)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    def med(stats: list, q: float, server: bool = False) -> float:
        return float(np.median([st.percentile(q, server) for st in stats]))

    rows = []
    for mode in modes:
        m = live[mode]
        busy, alone = m["busy"], m["alone"]
        rows.append({
            "case": f"stream p99 at 60 Hz while proposals are judged ({args.stream_n} a request, in a loop), "
                    f"lift {mode}, {args.hand} on {args.obj}",
            "mode": mode,
            "value": med(busy, 99),
            "unit": "ms",
            "baseline": med(alone, 99),
            "baseline_name": "the same session and server just before, no proposals (median over rounds)",
            "target": "stream p99 within its target (<= 5 ms at 60 Hz single, bench/stream.py) while proposals run",
            "load_1min": round(os.getloadavg()[0], 2),
            "rounds": len(busy),
            "rounds_ms": [round(st.percentile(99), 3) for st in busy],
            "baseline_rounds_ms": [round(st.percentile(99), 3) for st in alone],
            "p50_ms": round(med(busy, 50), 4),
            "alone_p50_ms": round(med(alone, 50), 4),
            "server_p99_ms": round(med(busy, 99, True), 4),
            "alone_server_p99_ms": round(med(alone, 99, True), 4),
            "max_ms": round(max(max(st.latency_ms) for st in busy), 3),
            "alone_max_ms": round(max(max(st.latency_ms) for st in alone), 3),
            "frames": busy[-1].replies,
            "dropped": max(st.dropped for st in busy),
            "proposal_requests": m["done"],
            "proposal_request_s_p50": round(float(np.median(m["took"])), 3) if m["took"] else None,
            "proposal_errors": m["errors"],
            "lift_workers": 0 if mode == "inline" else 1,
            "gc_freeze": mode not in ("worker-nofreeze", "base"),
            "worker_nice": 19 if mode == "worker-nice19" else int(old["UFG_LIFT_WORKER_NICE"] or 5),
            "code": str(args.baseline_tree) if mode == "base" else "this tree",
            "servers_up": len(modes),
        })  # fmt: skip
    return rows


@contextlib.contextmanager
def serving_from(tree: Path, data: Path):
    """``ufg serve`` of another source tree's code (``--baseline-tree``) on ``data``, as bench/stream.py's
    ``running_server`` serves this one's: yields ``(url, admin token)``."""
    import subprocess

    from stream import serving

    from server.api.server import free_port

    port = free_port()
    env = {**os.environ, "UFG_DATA_DIR": str(data), "PYTHONPATH": str(tree)}
    env.pop("UFG_DATABASE_URL", None)
    env.pop("UFG_SESSION_WORKERS", None)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--log-level", "warning", "--workers",
           "0", "--no-viewer"]  # fmt: skip
    log = data / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tree)
    with serving(proc, port, log) as got:
        yield got


if __name__ == "__main__":
    raise SystemExit(main())
