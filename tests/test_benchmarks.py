"""Every benchmark in ``bench/`` still runs and prints the benchmark format, on small inputs: a refactor that
breaks one (its import, a renamed function, a case's arithmetic) fails here rather than in the next closing note.
The figures are not judged. ``bench/capture.py`` needs the capture venv: it runs in ``test_capture_legacy.py``.
``bench/export.py`` runs both halves, SQLite and PostgreSQL (its own throwaway server from ``tests/pg.py``; in CI a
missing PostgreSQL half fails, elsewhere it skips with the reason). About 95 s in all."""

from __future__ import annotations

import pytest
from bench_lines import run_bench
from conftest import REPO_ROOT, in_ci, require_shared

pytestmark = [pytest.mark.shared, pytest.mark.slow]

RECORDING = ("human", "recorded_keypoints", "human_joint_right.npy")

SMALL = {
    "force_closure": ("--sets", "4"),
    "k2j": (),
    "retarget": (),
    "fidelity": ("--hands", "inspire", "--imported", "", "--frames", "120", "--refine-frames", "5"),
    "robots": (),
    "objects": (),
    "replay": ("--passes", "1"),
    "lift": ("--repeats", "1", "--batch", "2", "--no-verdicts"),
    "relift": ("--grasps", "4", "--hands", "inspire", "--repeats", "1"),
    "generate": ("--hands", "inspire", "--categories", "bottle", "--per-object", "1", "--tasks", "4", "--no-ray"),
    "export": ("--n", "100", "--backends", "sqlite,postgresql"),
    "backup": ("--grasps", "100", "--store-mb", "1"),
    "stream": ("--cases", "single_max,single_60", "--runs", "1", "--workers", "1", "--frames", "90"),
    "unifucgrasp": ("--n", "3"),
    "proposals": ("-n", "2", "--steps", "2", "--repeats", "1", "--stream-modes", "worker", "--stream-n", "2",
                  "--stream-frames", "30",
                  "--stream-rounds", "1"),
    "team_load": ("--annotators", "2", "--captures-every", "1", "--reviewers", "1", "--frames", "90",
                  "--warmup-frames", "45", "--rounds", "1", "--gil-frames", "30", "--backends", "sqlite"),
    "learn": ("--hands", "inspire", "--preset", "tiny", "--minutes", "0.1", "--seeds", "41", "-n", "1",
              "--objects", "bottle_small", "bottle_large", "--azimuths", "0", "180"),
}
"""Each script's smallest honest run (what ``make bench`` runs at full size)."""


def test_every_benchmark_is_covered():
    scripts = {p.stem for p in (REPO_ROOT / "bench").glob("*.py") if not p.stem.startswith("_")}
    assert scripts == set(SMALL) | {"capture"}, "a bench/ script without a smoke test (or one that is gone)"


@pytest.mark.parametrize("script", sorted(SMALL))
def test_benchmark_runs_and_prints_its_lines(script):
    require_shared(*RECORDING)  # the replay, stream and K2J benchmarks read the real recording
    rows = run_bench(script, *SMALL[script])
    cases = [row["case"] for row in rows]
    assert len(cases) == len(set(cases)), f"bench/{script}.py printed a case twice: {cases}"
    if script == "force_closure":
        assert {"3 contacts", "5 contacts", "10 contacts", "20 contacts"} <= set(cases)
    if script == "export":
        per_backend = {"insert 100 grasps", "export parquet 100 grasps", "export npz 100 grasps"}
        assert {f"sqlite {case}" for case in per_backend} <= set(cases), cases
        if not any(case.startswith("postgresql ") for case in cases) and not in_ci():
            pytest.skip("bench/export.py's PostgreSQL half did not run: no PostgreSQL server here (`make test`)")
        assert {f"postgresql {case}" for case in per_backend} <= set(cases), cases
    if script == "lift":  # each hand's ceiling says from what it was computed (its step time and step count)
        ceilings = [row for row in rows if row["case"].endswith("ceiling, 2 workers")]
        assert {row["case"].split()[1] for row in ceilings} == {"inspire", "hnu", "shadow"}, cases
        for row in ceilings:
            assert row["steps"] == 1000 and row["step_us"] > 0, row
            assert row["value"] == pytest.approx(2e6 / (row["steps"] * row["step_us"]), rel=1e-3), row
    if script == "team_load":  # both lift modes side by side; nothing acknowledged is missing from the database
        for mode in ("worker", "inline"):
            verdict = next(r for r in rows if r["case"].startswith(f"sqlite lift {mode} 2 annotators, a capture")
                           and r["case"].endswith("capture-to-verdict p99"))  # fmt: skip
            assert verdict["captures_acknowledged"] == verdict["captures_stored"] > 0, verdict
            assert verdict["lost"] == 0 and verdict["verdict_errors"] == 0, verdict
    if script == "proposals":  # the stream beside proposals judged in the lift worker: they came, none failed
        beside = next(r for r in rows if r["case"].startswith("stream p99 at 60 Hz while proposals are judged"))
        assert beside["lift_workers"] == 1 and "lift worker" in beside["case"], beside
        assert beside["proposal_requests"] >= 1 and beside["proposal_errors"] == [], beside
        assert beside["frames"] == 30 and beside["value"] > 0 and beside["baseline"] > 0, beside
    if script == "stream":
        assert {"single session, full speed", "single session, 60 Hz, p99"} <= set(cases)
        full = next(row for row in rows if row["case"] == "single session, full speed")
        assert full["rounds"] == 1 and len(full["rounds_fps"]) == 1 and len(full["baseline_rounds_fps"]) == 1
        workers = next(row for row in rows if row["case"] == "single session, 60 Hz, p99, session workers")
        assert workers["workers"] == 1 and workers["frames"] > 0  # the worker mode beside it, same run
