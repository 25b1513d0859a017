"""Benchmark: ``ufg db backup`` (``annotation_db.backup``) on a SQLite studio: time, what it costs the writers, and
what linking to the previous backup saves.

Cases (one JSON line each):

- ``backup, N grasps + S MB store``: seconds for a backup of a data folder with N synthetic grasps and S MB of
  file-store blobs. Baseline: ``shutil.copytree`` of the same data folder (what an admin might do by hand; not
  consistent while the server writes, no checksums), so ``ratio`` < 1 is what the snapshot, hashing and manifest
  cost on top of the copying.
- ``backup linked to the previous one``: the same backup with ``link_dest`` = the first (the store unchanged:
  every blob hard-linked). Baseline: the full backup; ratio = speed-up.
- ``grasp commit p99 during a backup``: a writer commits one grasp every 5 ms (a busy capture loop) while a backup
  runs; p99 commit latency in ms. Baseline: the same writer with no backup running.

    .venv/bin/python bench/backup.py [--grasps 50000] [--store-mb 100]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np
from _report import emit

from annotation_db import queries
from annotation_db.backup import backup
from annotation_db.engine import make_engine, session_scope
from annotation_db.filestore import FileStore
from annotation_db.migrate import upgrade
from annotation_db.synthetic import seed_library, synthetic_records


def populate(data: Path, grasps: int, store_mb: int):
    engine = make_engine(f"sqlite:///{data / 'ufg.sqlite3'}")
    upgrade(engine)
    rng = np.random.default_rng(0)
    with session_scope(engine) as s:
        lib = seed_library(s, categories={"mug": 20, "bottle": 10})
    records = synthetic_records(rng, lib, grasps, status="accepted")
    with session_scope(engine) as s:
        queries.add_grasps(s, records)
    store = FileStore(data / "files")
    with session_scope(engine) as s:
        for i in range(store_mb):
            queries.store_file(s, store, rng.bytes(1 << 20), name=f"mesh{i}.obj")
    return engine, lib


def commit_latencies(engine, lib, seconds: float, during=None) -> np.ndarray:
    """Commit one grasp every 5 ms for ``seconds`` (or while ``during`` runs in another thread); latencies (ms)."""
    records = synthetic_records(np.random.default_rng(1), lib, 100_000, status="pending")
    out: list[float] = []
    done = threading.Event()
    runner = None
    if during is not None:
        runner = threading.Thread(target=lambda: (during(), done.set()))
        runner.start()
    deadline = time.perf_counter() + seconds
    while (not done.is_set()) if during is not None else time.perf_counter() < deadline:
        t0 = time.perf_counter()
        with session_scope(engine) as s:
            queries.add_grasp(s, next(records))
        out.append((time.perf_counter() - t0) * 1e3)
        time.sleep(0.005)
    if runner is not None:
        runner.join()
    return np.array(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grasps", type=int, default=50_000)
    parser.add_argument("--store-mb", type=int, default=100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="ufg-bench-backup-") as tmp:
        root = Path(tmp)
        data = root / "data"
        data.mkdir()
        engine, lib = populate(data, args.grasps, args.store_mb)
        size = f"{args.grasps} grasps + {args.store_mb} MB store"

        t0 = time.perf_counter()
        shutil.copytree(data, root / "plain-copy")
        plain = time.perf_counter() - t0
        t0 = time.perf_counter()
        backup(engine, data, root / "b1")
        full = time.perf_counter() - t0
        emit("backup", f"backup, {size}", full, "s", plain, "shutil.copytree of the data folder", None)
        t0 = time.perf_counter()
        manifest = backup(engine, data, root / "b2", link_dest=root / "b1")
        linked = time.perf_counter() - t0
        emit("backup", "backup linked to the previous one", linked, "s", full, "the full backup", None,
             linked_blobs=manifest["stores"]["files"].get("linked", 0))  # fmt: skip

        quiet = commit_latencies(engine, lib, seconds=max(2.0, full))
        busy = commit_latencies(engine, lib, seconds=0, during=lambda: backup(engine, data, root / "b3"))
        emit("backup", "grasp commit p99 during a backup", float(np.percentile(busy, 99)), "ms",
             float(np.percentile(quiet, 99)), "the same writer, no backup running", None,
             commits=int(busy.size), p50_ms=round(float(np.percentile(busy, 50)), 3))  # fmt: skip
        engine.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
