"""Object library timings (JSON lines): CoACD decomposition cold vs cached, MJCF import, object body compile.

    .venv/bin/python bench/objects.py

Runs in a throw-away UFG_DATA_DIR. Cases that need ../shared/data are left out when it is missing.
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
os.environ["UFG_DATA_DIR"] = tempfile.mkdtemp(prefix="ufg-bench-objects-")

import trimesh
from _report import emit

from server.core.config import get_settings

get_settings(fresh=True)
from server.objects import import_object, load_object, object_spec
from server.objects.decompose import DecompositionParams, convex_decomposition
from server.objects.repair import repair_mesh

SHARED = Path(os.environ.get("UFG_SHARED_DATA", REPO.parent / "shared" / "data"))


def emit_case(case: str, value: float, unit: str, baseline=None, baseline_name=None, target=None) -> None:
    emit("objects", case, value, unit, baseline, baseline_name, target, digits=3)


def median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def main() -> None:
    hammer = SHARED / "objects" / "ycb_knife_hammer" / "048_hammer" / "nontextured.stl"
    if hammer.is_file():
        mesh, _ = repair_mesh(trimesh.load(hammer, process=False, force="mesh"))
        params = DecompositionParams()
        t0 = time.perf_counter()
        convex_decomposition(mesh, params)
        cold = (time.perf_counter() - t0) * 1000
        cached = median_ms(lambda: convex_decomposition(mesh, params), 5)
        emit_case(
            "CoACD 048_hammer (20k faces), cached",
            cached,
            "ms",
            cold,
            "CoACD cold run, same mesh and parameters",
            "cached << cold; cold a few seconds",
        )
    mug_xml = SHARED / "objects" / "ycb_object_sim" / "objects" / "ycb" / "025_mug.xml"
    if mug_xml.is_file():
        t0 = time.perf_counter()
        import_object(mug_xml, "mug", name="bench_mug")
        emit_case(
            "import 025_mug MJCF (16 convex parts)", (time.perf_counter() - t0) * 1000, "ms", target="< 2 s"
        )
    for name in ("mug_small", "drill_small", "bottle_small"):
        obj = load_object(name)
        ms = median_ms(lambda obj=obj: object_spec(obj, visual=False).compile(), 10)
        emit_case(
            f"spec + compile {name} ({len(obj.collision_parts)} parts, no visual)", ms, "ms", target="< 20 ms"
        )


if __name__ == "__main__":
    main()
