"""Benchmark: force closure + epsilon, ours (cutting-plane hull) vs a plain scipy ConvexHull over all 6n wrenches.

Same contact sets for both, realistic ones (``server.grasp.samples``: contacts on spheres and boxes with inward
normals, pinches, one-sided pushes: a mix of closing and open grasps), 6-ray cones, mu 0.5. Per set the best of 3
runs; the value is the median over sets. Prints one JSON line per case (format in docs/DESIGN.md); the decisions
and epsilons of both are checked to agree on every set.

    .venv/bin/python bench/force_closure.py [--sets N] [--seed S]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _report import emit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.grasp import contact_wrenches, evaluate, hull_closure, plain_hull_closure
from server.grasp.closure import closure_of
from server.grasp.samples import random_contact_set

KINDS = ("sphere", "box", "pinch", "one_side")
BASELINE_NAME = "scipy ConvexHull over all 6n wrenches"


def best_of(fn, arg, repeats: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(arg)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3, out


def line(case: str, value: float, baseline: float | None, target: str | None, unit: str = "ms") -> None:
    emit("force_closure", case, value, unit, baseline, BASELINE_NAME, target)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sets", type=int, default=None, help="contact sets per case (default 120/120/60/24)"
    )
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    targets = {5: "<= 0.5 ms at 5 contacts", 10: ">= 5x faster than the plain hull at 10 contacts"}
    for n, default_sets in ((3, 120), (5, 120), (10, 60), (20, 24)):
        sets = args.sets or default_sets
        contact_sets = [random_contact_set(rng, n, KINDS[i % len(KINDS)]) for i in range(sets)]
        wrench_sets = [contact_wrenches(*c) for c in contact_sets]
        ours, base, closed_ours, closed_base = [], [], [], []
        for W in wrench_sets:
            t_ours, r_ours = best_of(hull_closure, W)
            t_base, r_base = best_of(plain_hull_closure, W)
            if r_ours.force_closure != r_base.force_closure or abs(r_ours.epsilon - r_base.epsilon) > 1e-9:
                print(f"MISMATCH at {n} contacts: {r_ours} vs {r_base}", file=sys.stderr)
                return 1
            ours.append(t_ours)
            base.append(t_base)
            if r_base.force_closure:
                closed_ours.append(t_ours)
                closed_base.append(t_base)
        target = targets.get(n)
        line(f"{n} contacts", float(np.median(ours)), float(np.median(base)), target)
        if closed_ours:
            line(f"{n} contacts, force-closed sets only ({len(closed_ours)}/{sets})",
                 float(np.median(closed_ours)), float(np.median(closed_base)), None)  # fmt: skip
        line(f"{n} contacts, p90", float(np.percentile(ours, 90)), float(np.percentile(base, 90)), None)
        t_eval = [best_of(lambda c: evaluate(*c), c)[0] for c in contact_sets]
        line(f"{n} contacts, evaluate() incl. cones and wrenches", float(np.median(t_eval)), None, None)
        if n in (5, 10):
            # The stream's case: an open set after the previous frame's separating direction failed on it
            # (here: another set's). Ours: the hint's product, then the polar search's proof (the nearest-point
            # proof without the compiled search); baseline: the same call without the hint.
            hinted, loop = [], []
            for i, W in enumerate(wrench_sets):
                hint = closure_of(wrench_sets[i - 1]).weakest_direction
                r = closure_of(W, hint)
                if r.force_closure or r.method in ("hint", "probe"):
                    continue
                hinted.append(best_of(lambda w, h=hint: closure_of(w, h), W)[0])
                loop.append(best_of(closure_of, W)[0])
            if hinted:
                emit("force_closure", f"{n} contacts, open sets after a failed hint ({len(hinted)}/{sets}), p90",
                     float(np.percentile(hinted, 90)), "ms", float(np.percentile(loop, 90)),
                     "cutting-plane loop, no hint", None)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
