"""Benchmark: K2J + JAM + RTJ per frame, per hand, on the 621 real recorded frames.

Cases per hand: ``<hand> single`` (one ``(21, 3)`` frame per call, microseconds per frame; target <= 50 us) and
``<hand> batched`` (all 621 frames in one call, frames per second; target >= 100k frames/s). Baseline, measured in the
same process on the same frames: a straightforward per-frame implementation, i.e. the batched K2J called on one
``(1, 21, 3)`` frame, JAM applied finger block by finger block, then ``clip(J+ theta)`` and the residual.

Hands: every bundled hand (``server.robots.list_hands()``) and the real hands in ``../shared/data/hands`` imported
into a temporary store. Run: ``.venv/bin/python bench/retarget.py``; prints one JSON line per case.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np
from _report import best_of, emit

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from server.human.k2j import HUMAN_JOINT_NAMES, k2j
from server.retarget import Retargeter

SHARED = Path(os.environ.get("UFG_SHARED_DATA", REPO.parent / "shared" / "data"))
FRAMES = SHARED / "human" / "recorded_keypoints" / "human_joint_right.npy"
REAL_HANDS = {
    "shadow_hand_menagerie": "right_hand.xml",
    "inspire_hand_robosuite": "inspire_right_hand.xml",
    "hnu_hand_unifucgrasp": "hunan_hand.urdf",
    "allegro_hand_menagerie": "right_hand.xml",
}


def naive_frame(kp1: np.ndarray, blocks, index, limits, J, J_pinv, ranges):
    """The baseline: batched K2J on one frame, JAM block by block, RTJ."""
    angles = k2j(kp1[None]).angles[0]
    theta = np.zeros(len(index))
    for block in blocks.values():
        rows = [index[r] for r in block.robot]
        cols = [HUMAN_JOINT_NAMES.index(h) for h in block.human]
        theta[rows] = block.W @ angles[cols] + block.b
    theta = np.clip(theta, limits[:, 0], limits[:, 1])
    u = np.clip(J_pinv @ theta, ranges[:, 0], ranges[:, 1])
    return theta, u, float(np.linalg.norm(J @ u - theta))


NAIVE = "per-frame batched K2J + JAM per finger block + RTJ (naive)"


def emit_case(case: str, value: float, unit: str, baseline: float | None, target: str, rate: bool) -> None:
    emit("retarget", case, value, unit, baseline, NAIVE, target, rate=rate, digits=3)


def bench_hand(desc, kp: np.ndarray) -> None:
    roles = None
    if not desc.mapping:  # an imported hand: the default mapping with the roles measured on its model
        from server.sim.fk import joint_roles

        roles = joint_roles(desc)
    r = Retargeter(desc, roles=roles)
    T = kp.shape[0]
    frames = [np.ascontiguousarray(kp[t]) for t in range(T)]
    index = {n: i for i, n in enumerate(desc.joint_names)}
    blocks = r.mapping.blocks
    limits, J, Jp, ranges = r.mapping.limits, r.actuation.J, r.actuation.J_pinv, r.actuation.actuator_ranges
    # the fast path and the baseline agree
    res = r(kp)
    for t in (0, T // 2, T - 1):
        theta, u, _ = naive_frame(kp[t], blocks, index, limits, J, Jp, ranges)
        assert np.allclose(theta, res.theta[t], atol=1e-9) and np.allclose(u, res.u[t], atol=1e-9)

    def single():
        for f in frames:
            r(f)

    def naive():
        for f in frames:
            naive_frame(f, blocks, index, limits, J, Jp, ranges)

    t_single = best_of(single, 5) / T * 1e6
    t_naive = best_of(naive, 3) / T * 1e6
    emit_case(f"{desc.name} single", t_single, "us/frame", t_naive, "<= 50 us per frame", rate=False)
    t_batch = best_of(lambda: r(kp), 20)
    emit_case(f"{desc.name} batched", T / t_batch, "frames/s", 1e6 / t_naive, ">= 100000 frames/s", rate=True)


def hands():
    from server.robots import list_hands, load_hand

    for name in list_hands():
        yield load_hand(name)
    try:
        from server.robots import import_hand
    except ImportError:
        return
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["UFG_DATA_DIR"] = tmp
        from server.core.config import get_settings

        get_settings(fresh=True)
        for folder, model in REAL_HANDS.items():
            path = SHARED / "hands" / folder / model
            if path.exists():
                try:
                    desc = import_hand(path, name=folder).desc
                except Exception as exc:  # noqa: BLE001 - report and go on with the other hands
                    print(f"# {folder}: import failed: {exc}", file=sys.stderr)
                    continue
                yield desc


def main() -> int:
    if not FRAMES.exists():
        print(f"# no real frames at {FRAMES}", file=sys.stderr)
        return 1
    kp = np.load(FRAMES)
    for desc in hands():
        bench_hand(desc, kp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
