"""K2J speed on the 621 real frames of shared/data/human/recorded_keypoints (JSON lines, one per case).

Cases: the single-frame path (``k2j`` on one ``(21, 3)`` frame, the live per-frame call) against the numpy batch
path called on one frame at a time; the batch path on all 621 frames (and on 100 copies of them) against a per-frame
loop over the numpy batch path; FK (the biomimetic model) batched. Times are the best of several repeats (this
machine is shared), so they measure the code rather than the neighbours.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from _report import best_of, emit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.human import forward_kinematics, k2j
from server.human.k2j import _k2j_batch
from server.human.keypoints import validate_keypoints


def _data() -> np.ndarray:
    import os

    root = Path(os.environ.get("UFG_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    path = root / "human" / "recorded_keypoints" / "human_joint_right.npy"
    if not path.exists():
        sys.exit(f"bench/k2j.py: real data not found at {path} (set UFG_SHARED_DATA)")
    return np.load(path)


def _best(fn, repeats: int = 7) -> float:
    return best_of(fn, repeats)


def _numpy_path_one_frame(frame: np.ndarray):
    return _k2j_batch(validate_keypoints(frame))


def _emit(case, value, unit, baseline=None, baseline_name=None, ratio=None, target=None) -> None:
    emit("k2j", case, value, unit, baseline, baseline_name, target, ratio=ratio, digits=3)


def main() -> None:
    kp = _data()
    frames = list(kp)
    n = len(frames)

    def single():
        for f in frames:
            k2j(f)

    def numpy_single():
        for f in frames:
            _numpy_path_one_frame(f)

    single()  # warm up
    t_single = _best(single) / n * 1e6
    t_base = _best(numpy_single, repeats=3) / n * 1e6
    _emit("single frame (621 real frames, one call each)", t_single, "us/frame", t_base,
          "numpy batch path called per frame (validate + vectorised K2J on (1, 21, 3))", t_base / t_single,
          "<= 30 us")  # fmt: skip

    t_batch = _best(lambda: k2j(kp), repeats=15)
    rate = n / t_batch
    base_rate = n / (t_base * 1e-6 * n)
    _emit("batched, 621 real frames", rate, "frames/s", base_rate, "per-frame loop over the numpy batch path",
          rate / base_rate, ">= 200000 frames/s")  # fmt: skip

    big = np.concatenate([kp] * 100)
    t_big = _best(lambda: k2j(big), repeats=3)
    fast_loop_rate = 1e6 / t_single
    _emit("batched, 62100 frames (621 real x 100)", len(big) / t_big, "frames/s", fast_loop_rate,
          "per-frame loop over the single-frame path", len(big) / t_big / fast_loop_rate, ">= 200000 frames/s")  # fmt: skip

    res = k2j(kp)
    t_fk = _best(lambda: forward_kinematics(res.angles, res.palm_R, res.palm_T, res.palm_size), repeats=15)
    _emit("FK (biomimetic model), 621 poses", n / t_fk, "frames/s")


if __name__ == "__main__":
    main()
