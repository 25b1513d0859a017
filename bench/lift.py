"""Benchmark: lift tests per second (the sim's validation of a captured grasp).

A lift test is ~2 s of simulated time (10 cm rise over 1 s, 1 s hold): 1000 MuJoCo steps at the scene's 2 ms
timestep. Cases, per bundled hand on its tabled scripted grasp of ``bottle_small``:

* ``mj_step <hand>``: cost of one step of the grasp scene (µs), for scale;
* ``lift <hand> 1 worker``: lift tests per second, ``lift_tests(..., workers=1)`` (the baseline);
* ``lift <hand> 2 workers``: ``lift_tests(..., workers=2)``, a thread pool with one ``MjData`` per worker
  (``mj_step`` releases the GIL; 2 cores), side by side with the single-thread rate;
* ``lift <hand> ceiling, 2 workers``: the rate two workers would reach if a lift test cost nothing but its MuJoCo
  steps (``mjData.timer``'s step time over a whole lift test, times its 1000 steps) and scaled perfectly: the most
  this physics allows on this machine, beside the measured 2-worker rate (ratio = the headroom left);
* ``lift <hand> per core vs step cost``: one worker's lift tests per second against the rate its MuJoCo steps
  alone allow on one core (``mjData.timer``'s step time x the steps), the two measured alternately so both see
  the same load (ratio = the share of a lift test that is stepping; target >= 0.9);
* ``lift <hand> mixed batch, early stop``: a batch of half holding, half dropped grasps (the same grasp with the
  hand opened) with the default early stop once the object has provably fallen, against the same batch run to full
  length (``stop_when_fallen=False``) as the baseline; 2 workers each;
* ``lift <hand> dt=4ms``: the same at a 4 ms timestep (500 steps), a candidate cheaper setting;
* ``verdicts dt=4ms vs 2ms``: over every tabled grasp of every hand, the fraction whose pass/fail is the same at
  4 ms as at 2 ms, and the largest change of the measured translation: whether the cheaper setting judges the
  same. (Measured: it does not, 36-40 % agreement on MuJoCo 4.0 and 4.2: the stiff contacts, solref 4-5 ms, and
  the base servo need 2 ms, so the lift test keeps the scene's 2 ms timestep. Solver iterations/tolerance and a
  dense Jacobian change neither the verdicts nor, measurably, the time: the cost is collision (the narrow phase
  alone ~40 % of a step) + constraint assembly and solve. Cheaper contact models, measured on MuJoCo 4.2 over the
  28 tabled grasps (all passing) with 2 workers: no joint frictionloss (the hands' 0.002 N m; 12-24 solver rows)
  1.06-1.15x, verdicts 28/28; condim 3 instead of 4 (no torsional friction) 1.03-1.11x, 28/28, translations moved
  up to 0.67 cm; both 1.05-1.16x; multiccd off ~1.1x, 26/28; object geom margins 0.5-1 mm, none. Also measured
  (MuJoCo 4.2, the 28 tabled grasps and each with the hand 30/50/70/100 % opened, 140 tests): a 2.5 ms timestep
  agrees on 135 of 140 (3 of the 28 tabled grasps then fail: Shadow on bottle_small turns 19 deg, not 10);
  libccd instead of the native CCD 2.7x slower; speculative contacts, ccd_iterations 10, ccd_tolerance 1e-4, 4
  solver iterations: within noise; coarser collision hulls (12 or 8 sections instead of 24): no steady gain and
  Shadow's bottle grasp turns up to 14 deg instead of 10. None reaches 50/s for HNU or Shadow, and each changes
  the physics a capture was judged by, so the lift test keeps the scene's. The ceiling lines show why: at 44 us a
  step, 1000 steps a test and a perfect 2.0x, HNU and Shadow top out at ~45 lift tests/s.)

Rates are the best of ``--repeats`` batches (other engineers load this machine); every line carries the 1-minute
load average (``load_avg``) read when it was measured. The machine has 2 cores: with a load above ~2 the second
worker shares a core with other processes and the 2-worker rate says so.

    .venv/bin/python bench/lift.py [--repeats N]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _report import emit

from server.sim import LiftParams, build_scene, lift_test, lift_tests
from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp
from server.sim.lift import _LiftRun

TARGET = ">= 50 lift tests/s on 2 cores"


def line(
    case: str,
    value: float,
    unit: str,
    baseline: float | None,
    baseline_name: str | None,
    target: str | None,
    rate: bool = True,
    **extra: float,
) -> None:
    emit(
        "lift",
        case,
        value,
        unit,
        baseline,
        baseline_name,
        target,
        rate=rate,
        digits=3,
        load_avg=os.getloadavg()[0],
        **extra,
    )


def captured(hand: str, obj: str, params: dict):
    scene = build_scene(hand, obj)
    grasp = power_grasp(scene, **params)
    run = execute_grasp(scene, grasp)
    return scene, run, grasp


def dropped(scene, state, grasp):
    """The captured state with the hand's targets back at the open posture: the object falls out."""
    ctrl = state.ctrl.copy()
    ctrl[scene.hand_actuator_ids] = grasp.u_open
    return dataclasses.replace(state, ctrl=ctrl)


def best_rate(scene, states, params, workers: int, repeats: int) -> float:
    """Lift tests per second: the best of ``repeats`` batches of ``states`` on ``workers`` threads."""
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        lift_tests(scene, states, params, workers=workers)
        best = max(best, len(states) / (time.perf_counter() - t0))
    return best


def step_time(scene, state, params, repeats: int) -> tuple[float, int]:
    """The MuJoCo step time (s, the fastest of ``repeats`` whole lift tests, by ``mjData.timer``) and the steps a
    lift test takes."""
    runner = _LiftRun(scene, params)
    timer = runner.data.timer[mujoco.mjtTimer.mjTIMER_STEP]
    best, steps = float("inf"), 0
    for _ in range(repeats):
        timer.duration, timer.number = 0.0, 0
        runner.run(state)
        best, steps = min(best, timer.duration / timer.number), timer.number
    return best, steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5, help="batches per case; the fastest counts")
    ap.add_argument("--batch", type=int, default=8, help="lift tests per batch")
    ap.add_argument("--no-verdicts", action="store_true", help="skip the dt=4ms verdict comparison")
    ap.add_argument("--hands", default="", help="comma-separated hands (default: every tabled hand)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    fine, coarse, full = LiftParams(), LiftParams(timestep=0.004), LiftParams(stop_when_fallen=False)
    for hand, table in GRASP_TABLE.items():
        if "bottle_small" not in table or (args.hands and hand not in args.hands.split(",")):
            continue
        scene, run, grasp = captured(hand, "bottle_small", table["bottle_small"])
        data = mujoco.MjData(scene.model)
        mujoco.mj_copyData(data, scene.model, run.session.data)
        t0 = time.perf_counter()
        mujoco.mj_step(scene.model, data, nstep=2000)
        step_us = (time.perf_counter() - t0) / 2000 * 1e6
        line(f"mj_step {hand}", step_us, "us", None, None, None, rate=False)
        lift_test(scene, run.state, coarse)  # warm the 4 ms model copy
        held = [run.state] * args.batch
        one = best_rate(scene, held, fine, 1, args.repeats)
        line(f"lift {hand} 1 worker", one, "lift tests/s", one, "lift_tests, 1 worker", TARGET)
        two = best_rate(scene, held, fine, 2, args.repeats)
        line(f"lift {hand} 2 workers", two, "lift tests/s", one, "lift_tests, 1 worker", TARGET)
        step_s, steps = step_time(scene, run.state, fine, args.repeats)
        line(f"lift {hand} ceiling, 2 workers", 2.0 / (steps * step_s), "lift tests/s", two, "measured, 2 workers",
             TARGET, step_us=round(step_s * 1e6, 2), steps=steps)  # fmt: skip
        # per core: one worker's rate against the rate its MuJoCo steps alone allow, measured interleaved (a step
        # batch, a lift batch, ...: both see the same load), the best of each
        per_core, ceiling = 0.0, 0.0
        for _ in range(args.repeats):
            s_s, n_s = step_time(scene, run.state, fine, 1)
            ceiling = max(ceiling, 1.0 / (n_s * s_s))
            per_core = max(per_core, best_rate(scene, held, fine, 1, 1))
        line(f"lift {hand} per core vs step cost", per_core, "lift tests/s", ceiling,
             "MuJoCo's own step cost, 1 core", ">= 0.9 of the ceiling")  # fmt: skip
        drop = dropped(scene, run.state, grasp)
        mixed = [run.state, drop] * (args.batch // 2)
        slow = best_rate(scene, mixed, full, 2, args.repeats)
        fast = best_rate(scene, mixed, fine, 2, args.repeats)
        line(
            f"lift {hand} mixed batch, early stop",
            fast,
            "lift tests/s",
            slow,
            "same batch, full length (stop_when_fallen=False), 2 workers",
            TARGET,
        )
        c = best_rate(scene, held, coarse, 1, args.repeats)
        line(f"lift {hand} dt=4ms", c, "lift tests/s", one, "dt=2ms, 1 worker", "only if verdicts agree")
    if args.no_verdicts:
        return
    same, total, worst = 0, 0, 0.0
    for hand, table in GRASP_TABLE.items():
        for obj, params in table.items():
            scene, run, _ = captured(hand, obj, params)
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
