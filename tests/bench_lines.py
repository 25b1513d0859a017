"""Run a ``bench/`` script and check what it prints against the benchmark format (DESIGN.md "Benchmarks"): one JSON
object per line, ``bench`` / ``case`` / ``value`` / ``unit`` / ``baseline`` / ``baseline_name`` / ``ratio`` /
``target``, ``ratio`` = ``value / baseline`` (rates) or ``baseline / value`` (times). Shared by the benchmark smoke
tests; no figure is judged (speed is the benchmarks' business, not the tests')."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

from conftest import REPO_ROOT, shared_data_dir

KEYS = ("bench", "case", "value", "unit", "baseline", "baseline_name", "ratio", "target")


def run_bench(script: str, *args: str, env: dict[str, str] | None = None, timeout: float = 600) -> list[dict]:
    """``bench/<script>.py args`` in a subprocess with the repo's interpreter; its stdout lines, checked."""
    proc = subprocess.run(  # noqa: PLW1510 - the return code is asserted
        [sys.executable, str(REPO_ROOT / "bench" / f"{script}.py"), *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "UFG_SHARED_DATA": str(shared_data_dir()), **(env or {})},
    )
    assert proc.returncode == 0, f"bench/{script}.py {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert lines, f"bench/{script}.py printed nothing:\n{proc.stderr[-2000:]}"
    rows = [json.loads(line) for line in lines]
    for row in rows:
        check_row(row, script)
    assert any(row["baseline"] is not None for row in rows), f"bench/{script}.py compares nothing with a baseline"
    return rows


def check_row(row: dict, script: str) -> None:
    """One line of the benchmark format, internally consistent."""
    assert isinstance(row, dict) and all(k in row for k in KEYS), f"{script}: line without {KEYS}: {row}"
    assert row["bench"] == script, row
    assert isinstance(row["case"], str) and row["case"] and isinstance(row["unit"], str) and row["unit"], row
    value, baseline, ratio = row["value"], row["baseline"], row["ratio"]
    assert isinstance(value, (int, float)) and math.isfinite(value) and value >= 0, row
    if baseline is None:
        assert ratio is None, f"a ratio without a baseline: {row}"
        return
    assert isinstance(baseline, (int, float)) and math.isfinite(baseline) and baseline > 0, row
    assert isinstance(row["baseline_name"], str) and row["baseline_name"], f"a baseline without a name: {row}"
    if ratio is not None and value > 0:
        # rounded to 2-4 digits when printed: either direction, as the line's kind says
        candidates = (value / baseline, baseline / value)
        assert any(math.isclose(ratio, c, rel_tol=0.02, abs_tol=0.011) for c in candidates), row
