"""Benchmark: lift tests per second (the sim's validation of a captured grasp).

A lift test is ~2 s of simulated time (10 cm rise over 1 s, 1 s hold): 1000 MuJoCo steps at the scene's 2 ms
timestep. Cases, per bundled hand on its tabled scripted grasp of ``bottle_small``:

* ``mj_step <hand>``: cost of one step of the grasp scene (µs), for scale;
* ``lift <hand> dt=2ms``: lift tests per second, one thread, the default parameters (the baseline);
* ``lift <hand> dt=2ms x2 threads``: two lift tests at once (``mj_step`` releases the GIL; 2 cores);
* ``lift <hand> dt=4ms``: the same at a 4 ms timestep (500 steps), a candidate cheaper setting;
* ``verdicts dt=4ms vs 2ms``: over every tabled grasp of every hand, the fraction whose pass/fail is the same at
  4 ms as at 2 ms, and the largest change of the measured translation: whether the cheaper setting judges the
  same. (Measured: it does not, ~40 % agreement: the stiff contacts, solref 4-5 ms, and the base servo need
  2 ms, so the lift test keeps the scene's 2 ms timestep. Solver iterations/tolerance and a dense Jacobian change
  neither the verdicts nor, measurably, the time: the cost is collision + constraint assembly.)

    .venv/bin/python bench/lift.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.sim import LiftParams, build_scene, lift_test
from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp

TARGET = ">= 50 lift tests/s on 2 cores"


def line(
    case: str,
    value: float,
    unit: str,
    baseline: float | None,
    baseline_name: str | None,
    target: str | None,
    rate: bool = True,
) -> None:
    ratio = None
    if baseline is not None and value:
        ratio = round(value / baseline if rate else baseline / value, 2)
    print(
        json.dumps(
            {
                "bench": "lift",
                "case": case,
                "value": round(value, 3),
                "unit": unit,
                "baseline": None if baseline is None else round(baseline, 3),
                "baseline_name": baseline_name,
                "ratio": ratio,
                "target": target,
            }
        ),
        flush=True,
    )


def captured(hand: str, obj: str, params: dict):
    scene = build_scene(hand, obj)
    run = execute_grasp(scene, power_grasp(scene, **params))
    return scene, run


def rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    fine, coarse = LiftParams(), LiftParams(timestep=0.004)
    for hand, table in GRASP_TABLE.items():
        if "bottle_small" not in table:
            continue
        scene, run = captured(hand, "bottle_small", table["bottle_small"])
        data = mujoco.MjData(scene.model)
        mujoco.mj_copyData(data, scene.model, run.session.data)
        t0 = time.perf_counter()
        mujoco.mj_step(scene.model, data, nstep=2000)
        step_us = (time.perf_counter() - t0) / 2000 * 1e6
        line(f"mj_step {hand}", step_us, "us", None, None, None, rate=False)
        lift_test(scene, run.state, coarse)  # warm the 4 ms model copy
        base = rate(lambda s=scene, r=run: lift_test(s, r.state, fine), args.repeats)
        line(f"lift {hand} dt=2ms", base, "lift tests/s", base, "dt=2ms, one thread", TARGET)
        with ThreadPoolExecutor(2) as pool:
            t0 = time.perf_counter()
            list(pool.map(lambda _, s=scene, r=run: lift_test(s, r.state, fine), range(2 * args.repeats)))
            par = 2 * args.repeats / (time.perf_counter() - t0)
        line(f"lift {hand} dt=2ms x2 threads", par, "lift tests/s", base, "dt=2ms, one thread", TARGET)
        fast = rate(lambda s=scene, r=run: lift_test(s, r.state, coarse), args.repeats)
        line(
            f"lift {hand} dt=4ms", fast, "lift tests/s", base, "dt=2ms, one thread", "only if verdicts agree"
        )
    same, total, worst = 0, 0, 0.0
    for hand, table in GRASP_TABLE.items():
        for obj, params in table.items():
            scene, run = captured(hand, obj, params)
            a, b = lift_test(scene, run.state, fine), lift_test(scene, run.state, coarse)
            same += a.passed == b.passed
            total += 1
            worst = max(
                worst,
                abs(a.translation_m - b.translation_m)
                if np.isfinite(a.translation_m + b.translation_m) and a.passed
                else 0.0,
            )
    line(
        "verdicts dt=4ms vs 2ms",
        same / total,
        f"fraction of {total} grasps",
        None,
        None,
        "1.0 (same verdicts) to use 4 ms",
    )
    line("max translation change dt=4ms vs 2ms (passing grasps)", worst * 100, "cm", None, None, "< 1 cm")


if __name__ == "__main__":
    main()
