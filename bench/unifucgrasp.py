"""Benchmark: how well the UniFucGrasp export puts our grasps on their URDFs, and what the conversion costs.

Per bundled hand (shadow, inspire, hnu), on ``--n`` postures of our hand as its drives make them
(``HandBridge.sample_postures(n, seed=1, at_rest=0.3)``: not the postures the Inspire calibration was fitted on):

- ``<hand> fingertip residual``: mean over postures of the largest fingertip distance (mm) between our MuJoCo model
  and their URDF with the converted row (root-link pose + their joints); ``max`` alongside. Baseline: what the
  export wrote before (our palm pose taken as their root pose, joint values copied by paired name), same postures.
  ``ratio`` = baseline / value (higher is better).
- ``<hand> convert``: milliseconds per grasp for the joint conversion (by name for Shadow/HNU, per-finger bounded
  least squares for Inspire). No baseline.

Run: ``.venv/bin/python bench/unifucgrasp.py [--n 40] [--hands shadow,inspire,hnu]``; one JSON line per case.
Needs their URDFs in ``UFG_SHARED_DATA/hands`` (default ``../shared/data``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from _report import emit

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("UFG_SHARED_DATA", str(REPO.parent / "shared" / "data"))

from server.robots.unifucgrasp import bridge_for


def old_export_residual(bridge, q_ours: np.ndarray) -> float:
    """The largest fingertip distance (mm) when our palm pose is read as their root pose and joints are copied by
    their paired names (what the export did before its conversion)."""
    idx = {n: i for i, n in enumerate(bridge.chain.joint_names)}
    q = np.zeros(len(idx))
    for ours, theirs in bridge.pairs.items():
        q[idx[theirs]] = q_ours[bridge.our_joints.index(ours)]
    mine = bridge.our_tips(q_ours)
    worst = 0.0
    for f in bridge.fingers:
        T = bridge.chain.link_pose(q, bridge.tip_links[f])
        tip = T[:3, :3] @ bridge.tip_points[f] + T[:3, 3]
        worst = max(worst, 1000 * float(np.linalg.norm(tip - mine[f])))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="postures per hand")
    ap.add_argument("--hands", default="shadow,inspire,hnu")
    args = ap.parse_args()
    for hand in args.hands.split(","):
        bridge = bridge_for(hand)
        postures = bridge.sample_postures(args.n, seed=1, at_rest=0.3)
        t0 = time.perf_counter()
        residuals = [bridge.to_theirs(q).max_residual_mm for q in postures]
        per_grasp_ms = 1000 * (time.perf_counter() - t0) / len(postures)
        old = [old_export_residual(bridge, q) for q in postures]
        emit(
            "unifucgrasp",
            f"{hand} fingertip residual",
            float(np.mean(residuals)),
            "mm",
            float(np.mean(old)),
            "palm pose as their root, joints by paired name",
            "<= 3 mm on captured grasps",
            max_mm=round(float(np.max(residuals)), 3),
            baseline_max_mm=round(float(np.max(old)), 3),
            postures=len(postures),
        )
        emit(
            "unifucgrasp",
            f"{hand} convert",
            per_grasp_ms,
            "ms/grasp",
            target=None,
            conversion="by_name" if bridge.their.by_name else "fingertip_fit",
        )


if __name__ == "__main__":
    main()
