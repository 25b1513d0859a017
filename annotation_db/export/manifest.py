"""``manifest.json``: what an export holds and how to read it.

Keys: ``format``, ``code_version``, ``query`` (hand, category, statuses, train ratio, seed), ``counts`` (grasps per
split, and per category objects + grasps per split), ``splits`` (object names per split), ``schema`` (columns with
dtype, shape, unit, description), ``hands`` (version, joint and actuator names in array order), ``frames``
(conventions), ``pose_frames`` (how many grasps per base-pose frame), ``lift_tests`` (how many grasps were never
lift-tested, and how many were judged by each set of lift parameters), ``files`` (path, split, rows, bytes,
sha256), ``skipped`` (grasps left out, with the reason) and format extras. No timestamps: the same database and
parameters give the same manifest.
"""

from __future__ import annotations

import functools
import json
import subprocess
from collections import Counter
from pathlib import Path

from annotation_db.export.base import WrittenFile
from annotation_db.export.schema import schema_json
from annotation_db.export.source import ExportPlan
from annotation_db.filestore import sha256_file
from server import __version__
from server.core.config import REPO_ROOT

MANIFEST_NAME = "manifest.json"
CONVENTIONS = {
    "units": "metres, radians, seconds, newtons",
    "quaternion": "w, x, y, z",
    "palm_frame": "origin palm centre; x distal (towards the middle-finger MCP); z out of the back of the hand; "
    "y = z x x",
    "contact_normal": "unit, pointing into the object",
}


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``ufg-studio <version>`` plus the git commit when run from a checkout (fixed for the process)."""

    version = f"ufg-studio {__version__}"
    if (REPO_ROOT / ".git").exists():
        try:
            proc = subprocess.run(
                ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
                check=False,
                capture_output=True,
                text=True,
                timeout=10,
            )
            if proc.returncode == 0:
                version += f" (git {proc.stdout.strip()})"
        except (OSError, subprocess.TimeoutExpired):
            pass
    return version


def lift_test_key(lift_passed: bool | None, lift_params: dict | None) -> str:
    """How one grasp's lift verdict was reached, for counting in ``lift_tests``: its parameters as canonical JSON,
    "" when it was never judged."""
    return "" if lift_passed is None else json.dumps(dict(lift_params or {}), sort_keys=True)


def build_manifest(
    out_dir: Path,
    plan: ExportPlan,
    files: list[WrittenFile],
    pose_frames: Counter,
    extra: dict | None = None,
    lift_tests: Counter | None = None,
) -> dict:
    """The manifest of an export written to ``out_dir``; ``lift_tests`` counts the grasps by
    :func:`lift_test_key` (a training set filtered on ``lift_passed`` says by which criteria it was judged)."""
    lift_tests = lift_tests or Counter()
    counts: dict = {"grasps": {"train": 0, "test": 0}, "objects": {"train": 0, "test": 0}, "per_category": {}}
    splits: dict[str, list[str]] = {"train": [], "test": []}
    for obj in plan.objects.values():
        splits[obj.split].append(obj.name)
        counts["objects"][obj.split] += 1
        cat = counts["per_category"].setdefault(
            obj.category, {"train": {"objects": 0, "grasps": 0}, "test": {"objects": 0, "grasps": 0}}
        )
        cat[obj.split]["objects"] += 1
        cat[obj.split]["grasps"] += obj.grasps
        counts["grasps"][obj.split] += obj.grasps
    skipped_ids = {s["grasp_id"] for s in plan.skipped}
    if skipped_ids:
        counts["skipped"] = len(skipped_ids)
        for side in ("train", "test"):
            counts["grasps"][side] = sum(f.rows for f in files if f.split == side)
    entries = []
    for f in sorted(files, key=lambda f: f.path):
        path = out_dir / f.path
        entries.append(
            {
                "path": f.path,
                "split": f.split,
                "rows": f.rows,
                "bytes": path.stat().st_size,
                "sha256": sha256_file(path),
            }
        )
    manifest = {
        "format": plan.query.fmt,
        "code_version": code_version(),
        "query": plan.query.as_dict(),
        "counts": counts,
        "splits": {k: sorted(v) for k, v in splits.items()},
        "schema": schema_json(),
        "hands": {
            plan.query.hand: {
                "version": plan.hand_version,
                "joint_names": plan.joint_names,
                "actuator_names": plan.actuator_names,
            }
        },
        "frames": CONVENTIONS,
        "pose_frames": dict(sorted(pose_frames.items())),
        "lift_tests": {
            "not_judged": lift_tests.get("", 0),
            "judged_by": [{"params": json.loads(k), "grasps": n} for k, n in sorted(lift_tests.items()) if k],
        },
        "objects": {
            o.name: {
                "category": o.category,
                "split": o.split,
                "scale": o.scale,
                "grasps": o.grasps,
                "mesh_name": o.mesh_name,
                "mesh_sha256": o.mesh_sha256,
            }
            for o in plan.objects.values()
        },
        "files": entries,
        "skipped": sorted(plan.skipped, key=lambda s: s["grasp_id"]),
    }
    manifest.update(extra or {})
    return manifest


def write_manifest(out_dir: Path, manifest: dict) -> Path:
    path = out_dir / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
    return path


def read_manifest(out_dir: Path) -> dict:
    return json.loads((Path(out_dir) / MANIFEST_NAME).read_text(encoding="utf-8"))


def verify_export(out_dir: Path) -> list[str]:
    """Paths whose size or SHA-256 no longer match the manifest (empty = the export is intact)."""
    out_dir = Path(out_dir)
    bad = []
    for entry in read_manifest(out_dir)["files"]:
        path = out_dir / entry["path"]
        if (
            not path.is_file()
            or path.stat().st_size != entry["bytes"]
            or sha256_file(path) != entry["sha256"]
        ):
            bad.append(entry["path"])
    return bad
