"""Training data for the CVAE: the studio's own exports (NPZ or Parquet + ``manifest.json``), read back.

An export holds one hand's grasps, split by object (unseen test objects, :mod:`annotation_db.splits`). Each row's
grasp is the paper's grasp vector: the palm frame's pose in the object frame (``base_pos``, ``base_quat_wxyz``,
``pose_frame = "palm"``) and the joint values theta_RH (radians) in the manifest's ``joint_names`` order. The joint
names must be the hand description's (same names, same order): an export of another model of the hand is refused,
never silently reordered. Nothing here needs torch.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotation_db.filestore import sha256_file
from server.errors import UserError

__all__ = ["GraspTable", "LearnDataError", "read_export"]


class LearnDataError(UserError):
    code = "learn_data"


@dataclass
class GraspTable:
    """One hand's grasps from one export (N rows). ``pos`` (N, 3) m and ``quat`` (N, 4) wxyz: the palm frame in
    the object frame; ``theta`` (N, n) rad in ``joint_names`` order; ``split`` "train" | "test" per row."""

    hand: str
    joint_names: list[str]
    objects: np.ndarray
    categories: np.ndarray
    splits: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    theta: np.ndarray
    lift_passed: np.ndarray
    manifest_sha256: str
    source: str
    object_splits: dict[str, str] = field(default_factory=dict)
    object_categories: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.objects)

    def select(self, mask: np.ndarray) -> GraspTable:
        keep = np.asarray(mask, bool)
        return GraspTable(
            self.hand,
            self.joint_names,
            self.objects[keep],
            self.categories[keep],
            self.splits[keep],
            self.pos[keep],
            self.quat[keep],
            self.theta[keep],
            self.lift_passed[keep],
            self.manifest_sha256,
            self.source,
            self.object_splits,
            self.object_categories,
        )


def _manifest(folder: Path) -> tuple[dict, str]:
    path = folder / "manifest.json"
    if not folder.is_dir():
        raise LearnDataError(
            f"--data {folder}: no such folder (an `ufg export` output folder)", code="no_export"
        )
    if not path.is_file():
        raise LearnDataError(
            f"{folder}: no manifest.json: not a studio export (ufg export --format npz|parquet)",
            code="no_manifest",
        )
    raw = path.read_bytes()
    try:
        return json.loads(raw), hashlib.sha256(raw).hexdigest()
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LearnDataError(f"{path}: not valid JSON ({exc})", code="bad_manifest") from None


def _check_files(folder: Path, manifest: dict) -> None:
    for entry in manifest.get("files", []):
        p = folder / entry["path"]
        if not p.is_file():
            raise LearnDataError(
                f"{folder}: {entry['path']} named in manifest.json is missing", code="export_file"
            )
        if sha256_file(p) != entry.get("sha256"):
            raise LearnDataError(
                f"{p}: its SHA-256 differs from manifest.json's (a changed or corrupt file)",
                code="export_checksum",
            )


def _read_npz(folder: Path, hand: str, split: str) -> dict | None:
    path = folder / f"{hand}_{split}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 (a broken zip: say which file)
        raise LearnDataError(f"{path}: cannot be read as NPZ ({exc})", code="export_file") from None
    n = len(d["grasp_id"])
    return {
        "objects": d["objects"][d["object_index"]] if n else np.zeros(0, str),
        "categories": d["categories"][d["category_index"]] if n else np.zeros(0, str),
        "pos": d["base_pos"].reshape(n, 3),
        "quat": d["base_quat_wxyz"].reshape(n, 4),
        "theta": d["joint_values"].reshape(n, -1),
        "lift_passed": d["lift_passed"].astype(np.int8),
        "frames": d["pose_frames"][d["pose_frame_index"]] if n else np.zeros(0, str),
        "joint_names": [str(x) for x in d["joint_names"]],
    }


def _read_parquet(folder: Path, hand: str, split: str) -> dict | None:
    path = folder / f"{hand}_{split}.parquet"
    if not path.is_file():
        return None
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001
        raise LearnDataError(f"{path}: cannot be read as Parquet ({exc})", code="export_file") from None
    cols = table.to_pydict()
    n = table.num_rows
    lp = cols["lift_passed"]
    return {
        "objects": np.array(cols["object"], dtype=str),
        "categories": np.array(cols["category"], dtype=str),
        "pos": np.array(cols["base_pos"], dtype=float).reshape(n, 3),
        "quat": np.array(cols["base_quat_wxyz"], dtype=float).reshape(n, 4),
        "theta": np.array(cols["joint_values"], dtype=float).reshape(n, -1),
        "lift_passed": np.array([-1 if v is None else int(v) for v in lp], dtype=np.int8),
        "frames": np.array(cols["pose_frame"], dtype=str),
        "joint_names": json.loads(table.schema.metadata[b"ufg.joint_names"]),
    }


def read_export(folder: str | Path, expect_joint_names: list[str] | None = None) -> GraspTable:
    """The grasps of one export folder (NPZ or Parquet). ``expect_joint_names``: the hand description's joint
    order; an export with other names (or another order) is a :class:`LearnDataError` (``code="joint_names"``)."""
    folder = Path(folder).expanduser()
    manifest, sha = _manifest(folder)
    fmt = manifest.get("format")
    if fmt not in ("npz", "parquet"):
        raise LearnDataError(
            f"{folder}: a {fmt!r} export; the model trains on npz or parquet exports "
            "(ufg export --format npz)",
            code="export_format",
        )
    hands = manifest.get("hands") or {}
    if len(hands) != 1:
        raise LearnDataError(
            f"{folder}: manifest.json names {len(hands)} hands, expected one", code="bad_manifest"
        )
    hand, info = next(iter(hands.items()))
    names = [str(x) for x in info.get("joint_names", [])]
    if expect_joint_names is not None and names != list(expect_joint_names):
        missing = [j for j in expect_joint_names if j not in names]
        extra = [j for j in names if j not in expect_joint_names]
        why = (
            f"missing {missing[:6]}, unknown {extra[:6]}"
            if missing or extra
            else "the same names in another order"
        )
        raise LearnDataError(
            f"{folder}: the export's joint names for {hand!r} are not the hand description's ({why}); export it "
            "again from this studio's hand, or train on a hand whose joints match",
            code="joint_names",
        )
    _check_files(folder, manifest)
    reader = _read_npz if fmt == "npz" else _read_parquet
    parts = []
    for split in ("train", "test"):
        d = reader(folder, hand, split)
        if d is None:
            continue
        if d["joint_names"] != names:
            raise LearnDataError(
                f"{folder}: {hand}_{split} has other joint names than manifest.json", code="joint_names"
            )
        bad = sorted(set(d["frames"].tolist()) - {"palm"})
        if bad:
            raise LearnDataError(
                f"{folder}: grasps with pose frame {bad}; the model needs palm poses (pose_frame 'palm')",
                code="pose_frame",
            )
        d["splits"] = np.full(len(d["objects"]), split)
        parts.append(d)
    if not parts or sum(len(p["objects"]) for p in parts) == 0:
        raise LearnDataError(f"{folder}: the export holds no grasps", code="empty_export")
    cat = {
        k: np.concatenate([p[k] for p in parts])
        for k in ("objects", "categories", "splits", "pos", "quat", "theta", "lift_passed")
    }
    objs = manifest.get("objects", {})
    return GraspTable(
        hand=hand,
        joint_names=names,
        **cat,
        manifest_sha256=sha,
        source=str(folder.resolve()),
        object_splits={k: v["split"] for k, v in objs.items()},
        object_categories={k: v["category"] for k, v in objs.items()},
    )
