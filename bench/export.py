"""Benchmark: annotation database inserts and training-set exports, on SQLite and PostgreSQL.

Prints one JSON line per case: {"bench", "case", "value", "unit", "baseline", "baseline_name", "ratio", "target"}.

- insert: N synthetic grasps through ``queries.add_grasps`` (validated; batches of 1000, each one binary COPY on
  PostgreSQL, one executemany on SQLite; a commit every 5000), rows/s. Baseline: one ORM ``add_grasp`` per
  transaction on a small sample (the naive capture loop).
- export parquet / npz: the N grasps exported by ``export_dataset`` in a fresh subprocess (seconds and that
  process's peak RSS). Baseline: a whole-table load (all ORM rows in memory, decoded, then ``numpy.savez``), in a
  subprocess too.

Usage: ``.venv/bin/python bench/export.py [--n 100000] [--backends sqlite,postgresql]``. PostgreSQL is the
throwaway server of ``tests/pg.py`` (Debian's postgresql package); it is skipped with a note if it cannot start.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np
from _report import emit

from annotation_db import queries
from annotation_db.engine import make_engine, session_scope
from annotation_db.migrate import upgrade
from annotation_db.synthetic import seed_library, synthetic_records

CATEGORIES = {"mug": 40, "bottle": 30, "knife": 20, "drill": 10}


def emit_case(
    case: str,
    value: float,
    unit: str,
    baseline: float | None,
    baseline_name: str | None,
    target: str,
    higher_is_better: bool,
) -> None:
    emit("export", case, value, unit, baseline, baseline_name, target, rate=higher_is_better, ratio_digits=3)


def fill(url: str, n: int) -> tuple[float, float]:
    """Insert n grasps (batched) and a naive-loop sample; returns (rows/s batched, rows/s naive)."""
    engine = make_engine(url)
    upgrade(engine)
    rng = np.random.default_rng(0)
    with session_scope(engine) as s:
        lib = seed_library(s, categories=CATEGORIES)
    pool = list(synthetic_records(rng, lib, 2000))
    naive_n = min(300, max(50, n // 300))
    t0 = time.perf_counter()
    for rec in pool[:naive_n]:
        with session_scope(engine) as s:
            queries.add_grasp(s, {**rec, "status": "pending"})
    naive = naive_n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    done = 0
    while done < n:
        chunk = min(5000, n - done)
        with session_scope(engine) as s:
            queries.add_grasps(s, (pool[(done + i) % len(pool)] for i in range(chunk)), batch=1000)
        done += chunk
    batched = n / (time.perf_counter() - t0)
    engine.dispose()
    return batched, naive


CHILD = r"""
import resource, sys, time, json
sys.path.insert(0, sys.argv[4])
url, mode, out = sys.argv[1], sys.argv[2], sys.argv[3]
from annotation_db.engine import make_engine
engine = make_engine(url)
t0 = time.perf_counter()
if mode in ("parquet", "npz"):
    from annotation_db.export import ExportQuery, export_dataset
    rows = export_dataset(engine, out, ExportQuery(hand="shadow", fmt=mode)).rows
else:
    import numpy as np, sqlalchemy as sa
    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp
    from annotation_db.arrays import decode_array
    with session_scope(engine, readonly=True) as s:
        grasps = s.scalars(sa.select(Grasp).where(Grasp.status == "accepted").order_by(Grasp.id)).all()
        joints = np.stack([decode_array(g.joint_values) for g in grasps])
        pos = np.stack([decode_array(g.base_pos) for g in grasps])
        quat = np.stack([decode_array(g.base_quat_wxyz) for g in grasps])
        acts = np.stack([decode_array(g.actuator_values) for g in grasps])
        contacts = [decode_array(g.contacts) for g in grasps]
        np.savez(out + ".npz", joint_values=joints, base_pos=pos, base_quat_wxyz=quat, actuator_values=acts,
                 contacts=np.concatenate(contacts), ids=np.array([g.id for g in grasps]))
        rows = len(grasps)
seconds = time.perf_counter() - t0
print(json.dumps({"seconds": seconds, "rows": rows, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run_child(url: str, mode: str, out: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, url, mode, out, str(REPO)],
        capture_output=True,
        text=True,
        check=False,
        timeout=1800,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{mode} export failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_backend(name: str, url: str, n: int, work: Path) -> None:
    batched, naive = fill(url, n)
    emit_case(
        f"{name} insert {n} grasps",
        batched,
        "grasps/s",
        naive,
        "one ORM add_grasp per transaction (sample)",
        ">= 5000 grasps/s",
        True,
    )
    base = run_child(url, "whole_table", str(work / f"{name}_baseline"))
    for fmt in ("parquet", "npz"):
        r = run_child(url, fmt, str(work / f"{name}_{fmt}"))
        assert r["rows"] == n, r
        emit_case(
            f"{name} export {fmt} {n} grasps",
            r["seconds"],
            "s",
            base["seconds"],
            "whole-table ORM load + numpy.savez (fewer columns)",
            "<= 10 s",
            False,
        )
        emit_case(
            f"{name} export {fmt} peak RSS",
            r["rss_mb"],
            "MB",
            base["rss_mb"],
            "whole-table ORM load + numpy.savez (fewer columns)",
            "<= 500 MB",
            False,
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--backends", default="sqlite,postgresql")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="ufg-bench-") as tmp:
        work = Path(tmp)
        for backend in args.backends.split(","):
            if backend == "sqlite":
                bench_backend("sqlite", f"sqlite:///{work / 'bench.sqlite3'}", args.n, work)
            elif backend == "postgresql":
                sys.path.insert(0, str(REPO / "tests"))
                try:
                    from pg import PgServer

                    server = PgServer()
                except Exception as exc:  # noqa: BLE001
                    print(f"# postgresql skipped: {exc}", file=sys.stderr)
                    continue
                try:
                    import psycopg

                    with psycopg.connect(
                        server.url("postgres").replace("postgresql+psycopg", "postgresql"), autocommit=True
                    ) as c:
                        c.execute("CREATE DATABASE bench")
                    bench_backend("postgresql", server.url("bench"), args.n, work)
                finally:
                    server.stop()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
