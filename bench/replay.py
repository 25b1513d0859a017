"""Benchmark: the per-frame pipeline (K2J -> JAM -> RTJ -> MuJoCo step (8 x 2 ms) -> contacts -> force closure +
epsilon) on the 621 real recorded frames, each bundled hand holding ``bottle_small`` in front of the first frame's
palm (the pipeline's default placement). Per hand: p50 and p99 of the whole frame (ms), and the p99 of each stage.
The replay is deterministic, so it runs ``--passes`` times on fresh pipelines and each frame keeps its fastest
pass (as the other benchmarks keep the best of 3): on a shared 2-core machine that filters out the other
processes' time slices, not the pipeline's own cost. The baseline of the frame and quality cases is the same
replay without the warm start (``FramePipeline(warm_start=False)``: no separating direction carried from frame to
frame), measured in the same process, passes interleaved with the warm ones. Each line carries the 1-minute load
average (``load_avg``).

    .venv/bin/python bench/replay.py [--keypoints PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _report import emit

from server.pipeline import FramePipeline
from server.robots import list_hands
from server.sim import build_scene

TARGET = "p99 <= 3 ms per frame"


BASELINE = "same replay, warm_start=False"


def line(
    case: str, value: float, unit: str = "ms", target: str | None = TARGET, baseline: float | None = None
) -> None:
    emit("replay", case, value, unit, baseline, BASELINE, target, load_avg=os.getloadavg()[0])


def main() -> None:
    default = Path(os.environ.get("UFG_SHARED_DATA", ROOT.parent / "shared" / "data"))
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--keypoints", type=Path, default=default / "human/recorded_keypoints/human_joint_right.npy"
    )
    ap.add_argument("--passes", type=int, default=3, help="runs of the replay; each frame keeps its fastest")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    frames = np.load(args.keypoints)
    for hand in [h for h in list_hands() if not h.endswith("_left")]:
        scene = build_scene(hand, "bottle_small")
        pipe = FramePipeline(scene)
        for kp in frames[:20]:  # warm-up (first-call costs), then a fresh pipeline
            pipe.process(kp)
        stages = ("total", "retarget", "sim", "contacts", "quality")
        best = {w: {k: np.full(len(frames), np.inf) for k in stages} for w in (True, False)}
        for _ in range(max(1, args.passes)):
            for warm in (True, False):
                pipe = FramePipeline(scene, warm_start=warm)
                results = [pipe.process(kp) for kp in frames]
                for k in stages:
                    t = np.array([r.timings_ms[k] if r.ok else np.inf for r in results])
                    best[warm][k] = np.minimum(best[warm][k], t)

        def p(warm: bool, stage: str, q: float, best: dict = best) -> float:
            t = best[warm][stage]
            return float(np.percentile(t[np.isfinite(t)], q))

        line(f"{hand} frame p50", p(True, "total", 50), baseline=p(False, "total", 50))
        line(f"{hand} frame p99", p(True, "total", 99), baseline=p(False, "total", 99))
        for stage in stages[1:]:
            base = p(False, stage, 99) if stage == "quality" else None
            line(f"{hand} {stage} p99", p(True, stage, 99), target=None, baseline=base)
        fc = sum(r.force_closure for r in results)
        line(f"{hand} frames in force closure", float(fc), unit=f"of {len(results)} frames", target=None)


if __name__ == "__main__":
    main()
