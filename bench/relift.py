"""Benchmark: ``ufg sim relift``, the stored grasps of a database judged again, end to end.

A fresh SQLite database holds ``--grasps`` captures of one hand's tabled scripted grasp of ``bottle_small`` (the
capture's record, as the studio stores it). Cases, per hand in ``--hands``:

* ``relift <hand> N grasps, 2 workers``: grasps re-judged per second by ``ufg sim relift`` (read 500 at a time,
  each rebuilt in its scene, lift-tested on 2 workers), side by side with ``lift_tests`` on the same captured
  state, 2 workers, as the baseline: the ratio is what reading and rebuilding cost on top of the lift tests;
* ``relift --apply <hand> N grasps, 2 workers``: the same with every stored verdict flipped beforehand, so that each
  grasp's new result is written back (compare-and-set + an audit entry): the baseline is the read-only run.

Rates are the best of ``--repeats`` runs (other engineers load this machine).

    .venv/bin/python bench/relift.py [--grasps 48] [--hands inspire,hnu,shadow] [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _report import emit


def _fill(url: str, record: dict, n: int) -> None:
    """``n`` copies of ``record`` as pending grasps of a new annotator in a new database at ``url``."""
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade
    from server.studio.core import ensure_hand, ensure_object

    engine = make_engine(url)
    upgrade(engine)
    with session_scope(engine) as s:
        queries.create_user(s, "bench", "annotator")
        ensure_hand(s, record["hand"])
        ensure_object(s, record["object_name"])
        queries.add_grasps(s, [{**record, "annotator": "bench", "status": "pending"}] * n)
    engine.dispose()


def _relift(url: str, *extra: str) -> dict:
    """Run ``ufg sim relift`` in this process; its JSON summary."""
    from server.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main(["sim", "relift", "--db", url, "--workers", "2", "--json", "--no-progress", *extra])
    return json.loads(out.getvalue())


def bench_hand(hand: str, n: int, work: Path, repeats: int) -> None:
    """The two cases for ``hand``: each the best of ``repeats`` runs (each on a database filled anew, untimed)."""
    from server.sim import build_scene, lift_tests
    from server.sim.capture import record_from_state
    from server.sim.grasps import GRASP_TABLE, execute_grasp, judge, power_grasp

    scene = build_scene(hand, "bottle_small")
    run = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE[hand]["bottle_small"]))
    quality, lift = judge(scene, run)
    record = record_from_state(scene, run.state, run.contacts, quality, lift, source="scripted").to_dict()
    lift_tests(scene, [run.state] * 2, workers=2)  # warm the lift model copy
    bare = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        lift_tests(scene, [run.state] * n, workers=2)
        bare = max(bare, n / (time.perf_counter() - t0))

    def best(rec: dict, *extra: str) -> float:
        rate = 0.0
        for i in range(repeats):
            url = f"sqlite:///{work / f'{hand}-{len(extra)}-{i}.sqlite3'}"
            _fill(url, rec, n)
            t0 = time.perf_counter()
            summary = _relift(url, *extra)
            rate = max(rate, n / (time.perf_counter() - t0))
            assert summary["grasps"] == n and len(summary["changed"]) == (n if extra else 0), summary
        return rate

    rate = best(record)
    emit("relift", f"relift {hand} {n} grasps, 2 workers", rate, "grasps/s", bare, "lift_tests, 2 workers, same state",
         ">= 50 lift tests/s on 2 cores", rate=True, digits=3, load_avg=os.getloadavg()[0])  # fmt: skip
    # every stored verdict flipped: each grasp's new result is written back
    applied = best({**record, "lift_passed": not record["lift_passed"]}, "--apply")
    emit("relift", f"relift --apply {hand} {n} grasps, 2 workers", applied, "grasps/s", rate,
         "the same read-only", None, rate=True, digits=3, load_avg=os.getloadavg()[0])  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grasps", type=int, default=48, help="stored grasps per hand")
    parser.add_argument("--hands", default="inspire,hnu,shadow")
    parser.add_argument("--repeats", type=int, default=3, help="runs per case; the fastest counts")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory(prefix="ufg-bench-relift-") as tmp:
        os.environ["UFG_DATA_DIR"] = tmp  # the CLI's settings: nothing of ./data is touched
        for hand in args.hands.split(","):
            bench_hand(hand, args.grasps, Path(tmp), args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
