"""Benchmark: the seed dataset's generator (``ufg dataset generate``): validated functional grasps per hour.

Cases (a fresh data folder and SQLite database in a temporary directory; one generated instance of every family,
seed 0, plus what ``--categories`` leaves in):

* ``generate <hand>``: ``server.dataset.generate.generate`` on every instance for ``<hand>`` (``--per-object``
  grasps kept per object, 2 local worker processes): validated (stored) grasps per hour, with the candidates tried
  (executed, the last round's surplus included) per hour as the baseline (ratio = the pass rate) and the counts
  beside, ``per_category``: tried / validated per category and hand;
* ``engine local 1 vs 2 workers``: one fixed batch of ``--tasks`` candidates (Inspire on the bundled bottle and
  drill) on 1 and on 2 local processes, candidates per second; ratio = the speed-up (target >= 1.8x);
* ``engine ray vs local, 2 workers``: the same batch on a local Ray (``ray.init(num_cpus=2)``, its two actors
  started and warmed before timing) against the 2 local processes; ratio = local time / Ray time (1.0 = no
  overhead; target >= 0.9). The engine cases run interleaved (1 worker, 2 workers, Ray, ``--repeats`` times) and
  the fastest of each counts.

Every line carries the 1-minute load average (``load_avg``): the machine has 2 cores shared with other work.

    .venv/bin/python bench/generate.py [--hands inspire,shadow,hnu] [--per-object 3] [--tasks 24] [--repeats 3] [--no-ray]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _report import emit

BENCH = "generate"


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _tasks(n: int) -> list[dict]:
    objs = [("bottle_small", "bottle_wrap"), ("drill_small", "drill_grip")]
    return [{"hand": "inspire", "object": objs[i % 2][0], "template": objs[i % 2][1], "seed": 1, "index": i}
            for i in range(n)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hands", default="inspire,shadow,hnu")
    ap.add_argument("--categories", default="", help="comma-separated families (default: all)")
    ap.add_argument("--per-object", type=int, default=3)
    ap.add_argument("--tasks", type=int, default=24, help="candidates in the engine comparison batch")
    ap.add_argument("--no-ray", action="store_true", help="leave out the Ray line")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds of the engine batch; the fastest counts")
    args = ap.parse_args()

    tmp = tempfile.mkdtemp(prefix="ufg-bench-generate-")
    os.environ["UFG_DATA_DIR"] = tmp
    os.environ.pop("UFG_DATABASE_URL", None)
    from annotation_db.engine import make_engine
    from annotation_db.migrate import upgrade
    from server.dataset.engine import LocalEngine, RayEngine
    from server.dataset.generate import generate
    from server.objects.categories import family_categories
    from server.objects.families import generate_family

    cats = [c for c in args.categories.split(",") if c] or list(family_categories())
    generate_family(cats, 1, seed=0)
    db = make_engine()
    upgrade(db)
    local2 = LocalEngine(2)
    local2.map(_tasks(4))  # the worker processes started and their imports done before any timing
    for hand in [h for h in args.hands.split(",") if h]:
        s = generate(db, [hand], [f"{c}_s0000" for c in cats], per_object=args.per_object, seed=0, engine=local2)
        hours = s.seconds / 3600
        emit(BENCH, f"generate {hand}", s.validated / hours, "validated/h", s.executed / hours, "tried/h",
             ">= 20000 validated/h (Inspire)", rate=True, tried=s.executed, validated=s.validated,
             objects=len(cats), per_object=args.per_object, seconds=round(s.seconds, 1), load_avg=_load(),
             per_category=s.by_group)

    tasks = _tasks(args.tasks)
    one = LocalEngine(1)
    one.map(tasks[:2])  # scenes built, imports done
    local2.map(tasks[:4])
    engine = None
    if not args.no_ray:
        engine = RayEngine("local", num_cpus=2)  # its actors started, imports done
        engine.map(tasks[:4])  # each actor's scenes built, the bundles sent
    # interleaved: 1 worker, 2 local workers, Ray, again --repeats times; the fastest of each counts (the machine is
    # shared: every engine sees the same load)
    best: dict[str, float] = {}
    out: dict[str, list] = {}
    for _ in range(args.repeats):
        for name, eng in (("one", one), ("two", local2), ("ray", engine)):
            if eng is None:
                continue
            t0 = time.perf_counter()
            out[name] = eng.map(tasks)
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
    verdicts = {k: [r["ok"] for r in v] for k, v in out.items()}
    emit(BENCH, "engine local 1 vs 2 workers", len(tasks) / best["two"], "candidates/s", len(tasks) / best["one"],
         "1 worker", ">= 1.8x", rate=True, same_verdicts=verdicts["one"] == verdicts["two"], load_avg=_load(),
         repeats=args.repeats)  # fmt: skip
    local2.close()
    if engine is not None:
        import ray

        emit(BENCH, "engine ray vs local, 2 workers", len(tasks) / best["ray"], "candidates/s",
             len(tasks) / best["two"], "local 2 workers", "overhead <= 10 % (ratio >= 0.9)", rate=True,
             same_verdicts=verdicts["one"] == verdicts["ray"], load_avg=_load(), repeats=args.repeats,
             ray="2 actors (one CPU each), scenes kept, bundles put once")  # fmt: skip
        engine.close()
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
