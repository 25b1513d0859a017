"""Robot hand timings (JSON lines): load/compile, six-joint base targets, mounting, mirroring, import.

    .venv/bin/python bench/robots.py

Runs in a throw-away UFG_DATA_DIR. The import cases need ../shared/data (left out when it is missing).
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ["UFG_DATA_DIR"] = tempfile.mkdtemp(prefix="ufg-bench-robots-")

import mujoco
import numpy as np
from _report import emit
from scipy.spatial.transform import Rotation

from server.core.config import get_settings

get_settings(fresh=True)
from server.robots import compile_hand, import_hand, list_hands, load_hand, mirror_hand, mount_on_base
from server.robots import model as robot_model
from server.robots.base_pose import pose_to_base_joints

SHARED = Path(os.environ.get("UFG_SHARED_DATA", REPO.parent / "shared" / "data"))


def emit_case(case, value, unit, baseline=None, baseline_name=None, target=None) -> None:
    emit("robots", case, value, unit, baseline, baseline_name, target)


def timed(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_hand(name: str) -> None:
    desc = load_hand(name)

    def cold() -> None:
        robot_model._MODEL_CACHE.clear()
        compile_hand(desc)

    raw = timed(lambda: mujoco.MjModel.from_xml_path(str(desc.model_path)))
    emit_case(
        f"{name}: compile_hand cold",
        timed(cold, 3) * 1e3,
        "ms",
        raw * 1e3,
        "MjModel.from_xml_path of the same file",
    )
    emit_case(
        f"{name}: load_hand warm (cached model)",
        timed(lambda: load_hand(name), 10) * 1e3,
        "ms",
        target="<= 50 ms",
    )
    emit_case(f"{name}: mount_on_base + compile", timed(lambda: mount_on_base(desc).compile(), 3) * 1e3, "ms")
    left = mirror_hand(desc)

    def mirrored() -> None:
        robot_model._MODEL_CACHE.clear()
        compile_hand(left)

    emit_case(
        f"{name}: mirrored left hand compile cold",
        timed(mirrored, 3) * 1e3,
        "ms",
        timed(cold, 3) * 1e3,
        "right hand compile cold",
    )


def main() -> None:
    for name in list_hands():
        bench_hand(name)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2000, 4))
    Rs = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix()
    Ts = rng.normal(size=(2000, 3))
    t = time.perf_counter()
    prev = None
    for R, T in zip(Rs, Ts, strict=True):
        prev = pose_to_base_joints(R, T, prev)
    ours = (time.perf_counter() - t) / len(Rs)
    t = time.perf_counter()
    for R in Rs:
        Rotation.from_matrix(R).as_euler("XYZ")
    theirs = (time.perf_counter() - t) / len(Rs)
    emit_case("pose_to_base_joints per frame (continuous solution)", ours * 1e6, "us", theirs * 1e6,
         "scipy Rotation.from_matrix().as_euler('XYZ') (no continuity)", "<= 50 us")  # fmt: skip

    hands = SHARED / "hands"
    for folder, model, name in [
        ("hnu_hand_unifucgrasp", "hunan_hand.urdf", "hnu_import"),
        ("shadow_hand_menagerie", "right_hand.xml", "shadow_import"),
        ("allegro_hand_menagerie", "right_hand.xml", "allegro_import"),
        ("inspire_hand_robosuite", "inspire_right_hand.xml", "inspire_import"),
    ]:
        path = hands / folder / model
        if not path.exists():
            continue
        robot_model._MODEL_CACHE.clear()
        t = time.perf_counter()
        import_hand(path, name)
        emit_case(f"import {folder}/{model}", time.perf_counter() - t, "s", target="<= 5 s")


if __name__ == "__main__":
    main()
