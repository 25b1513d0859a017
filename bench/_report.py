"""What every benchmark prints: one JSON line per case (DESIGN.md "Benchmarks"), and the timing helper they share.

``ratio`` is ``baseline / value`` for times (``rate=False``: higher is better) and ``value / baseline`` for rates;
null when there is no baseline. Scripts in ``bench/`` import this as ``_report`` (their folder is on ``sys.path``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None else round(float(x), digits)


def emit(
    bench: str,
    case: str,
    value: float,
    unit: str,
    baseline: float | None = None,
    baseline_name: str | None = None,
    target: str | None = None,
    *,
    rate: bool = False,
    ratio: float | None = None,
    digits: int = 4,
    ratio_digits: int = 2,
    **extra: Any,
) -> dict[str, Any]:
    """Print (and return) one benchmark line. ``ratio`` given explicitly wins over the computed one."""
    if ratio is None and baseline and value:  # a zero baseline (a rate of 0 %) has no ratio
        ratio = value / baseline if rate else baseline / value
    row = {
        "bench": bench,
        "case": case,
        "value": _round(value, digits),
        "unit": unit,
        "baseline": _round(baseline, digits),
        "baseline_name": baseline_name if baseline is not None else None,
        "ratio": _round(ratio, ratio_digits),
        "target": target,
        **extra,
    }
    print(json.dumps(row), flush=True)
    return row


def best_of(fn: Callable[[], Any], repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``fn``, in seconds."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
