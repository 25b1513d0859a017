"""The UniFucGrasp code release's ``.npy`` layout (``data_utils/HandDataset.py`` in cxcAxxy/UniFucGrasp).

One file per object and split: ``<split>/<hand_name>_<split>/<obj_class>/<obj_name>.npy``, a 2-element object
array (``numpy.save`` with ``allow_pickle``)::

    [{"obj_class": category, "obj_name": object, "hand_name": hand_name, "rtj_length": L},
     {"rtj": float64 array (N, L)}]

``HandDataset`` walks a folder for ``*.npy``, reads ``data[0]`` / ``data[1]["rtj"]`` and loads the mesh
``<mesh_root>/<obj_class>/<obj_name>.obj``: objects whose stored mesh is an OBJ are copied to
``Obj_Data/<obj_class>/<obj_name>.obj`` (use it as ``mesh_root``); the others are listed in the manifest
(``unifucgrasp.meshes_missing``). Row layouts per hand (``hand_name``):

- ``shadowhand_motor`` (our ``shadow``), L = 29: ``[quat wxyz (4), position in millimetres (3), 22 joints in the
  order rh_LFJ5 rh_LFJ4 rh_LFJ3 rh_LFJ2 rh_LFJ1 rh_RFJ4..1 rh_MFJ4..1 rh_FFJ4..1 rh_THJ5..1 (rad)]``. The wrist
  joints rh_WRJ2/rh_WRJ1 are not in this layout and are left out (the manifest counts grasps where they were not 0).
- ``inspire`` (our ``inspire``), L = 19: ``[position m (3), quat wxyz (4), 12 joints (rad)]``, joints in the
  order thumb yaw, thumb pitch, thumb intermediate, thumb distal, then proximal/intermediate of index, middle, ring,
  little (their URDF's ``right_thumb_1_joint .. right_little_2_joint``).
- ``hnu_hand`` (our ``hnu``), L = 27: ``[position m (3), quat wxyz (4), 20 joints (rad)]`` in the hand's URDF order
  (th, in, mi, ri, li x ankle, pro, mid, dis).

The base pose is the stored base pose (see the manifest's ``pose_frame`` counts: captured grasps use our palm
frame; grasps imported from DexFuncGrasp keep GraspIt's hand base frame, which is what the UniFucGrasp data uses).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.source import ExportPlan, ExportRow
from server.errors import UserError

SHADOW_JOINTS = (
    "rh_LFJ5",
    "rh_LFJ4",
    "rh_LFJ3",
    "rh_LFJ2",
    "rh_LFJ1",
    "rh_RFJ4",
    "rh_RFJ3",
    "rh_RFJ2",
    "rh_RFJ1",
    "rh_MFJ4",
    "rh_MFJ3",
    "rh_MFJ2",
    "rh_MFJ1",
    "rh_FFJ4",
    "rh_FFJ3",
    "rh_FFJ2",
    "rh_FFJ1",
    "rh_THJ5",
    "rh_THJ4",
    "rh_THJ3",
    "rh_THJ2",
    "rh_THJ1",
)
INSPIRE_JOINTS = (
    "thumb_yaw",
    "thumb_pitch",
    "thumb_intermediate",
    "thumb_distal",
    "index_proximal",
    "index_intermediate",
    "middle_proximal",
    "middle_intermediate",
    "ring_proximal",
    "ring_intermediate",
    "little_proximal",
    "little_intermediate",
)
INSPIRE_THEIR_NAMES = tuple(
    f"right_{finger}_{i}_joint"
    for finger, n in (("thumb", 4), ("index", 2), ("middle", 2), ("ring", 2), ("little", 2))
    for i in range(1, n + 1)
)
MESH_ROOT = "Obj_Data"
HNU_JOINTS = tuple(
    f"{f}_{p}_joint" for f in ("th", "in", "mi", "ri", "li") for p in ("ankle", "pro", "mid", "dis")
)


@dataclass(frozen=True)
class HandLayout:
    """How one of our hands maps onto a UniFucGrasp hand: name, row layout and joint order (our joint names)."""

    hand_name: str
    quat_first_mm: bool  # shadowhand_motor: [quat, pos mm, joints]; others: [pos m, quat, joints]
    joints: tuple[str, ...]
    their_joint_names: tuple[str, ...]

    @property
    def rtj_length(self) -> int:
        return 7 + len(self.joints)


LAYOUTS = {
    "shadow": HandLayout("shadowhand_motor", True, SHADOW_JOINTS, SHADOW_JOINTS),
    "inspire": HandLayout("inspire", False, INSPIRE_JOINTS, INSPIRE_THEIR_NAMES),
    "hnu": HandLayout("hnu_hand", False, HNU_JOINTS, HNU_JOINTS),
}


def _suffix(name: str) -> str:
    return name.rsplit("_", 1)[-1] if name.startswith(("rh_", "lh_")) else name


def joint_index(layout: HandLayout, hand_joints: list[str]) -> list[int]:
    """Indices into the hand's joint vector, in the layout's order. Shadow joints match by their ``FFJ4``-style
    suffix (as UniFucGrasp's own ``modify_hand_pose`` does); a hand whose names differ but whose joint count
    matches is taken in its own order."""
    by_name = {n: i for i, n in enumerate(hand_joints)}
    by_suffix = {_suffix(n): i for i, n in enumerate(hand_joints)}
    index = []
    for name in layout.joints:
        i = by_name.get(name, by_suffix.get(_suffix(name)))
        if i is None:
            break
        index.append(i)
    else:
        return index
    if len(hand_joints) == len(layout.joints):
        return list(range(len(hand_joints)))
    missing = [n for n in layout.joints if n not in by_name and _suffix(n) not in by_suffix]
    raise UserError(
        f"hand joints do not match UniFucGrasp's {layout.hand_name}: missing {missing[:5]}", code="bad_export"
    )


def layout_for(hand: str) -> HandLayout:
    layout = LAYOUTS.get(hand)
    if layout is None:
        raise UserError(
            f"the UniFucGrasp layout only knows the hands {', '.join(sorted(LAYOUTS))} "
            f"(shadowhand_motor, inspire, hnu_hand); got {hand!r}",
            code="bad_export",
        )
    return layout


def rtj_rows(rows: list[ExportRow], layout: HandLayout, index: list[int]) -> np.ndarray:
    pos = np.stack([r.base_pos for r in rows])
    quat = np.stack([r.base_quat_wxyz for r in rows])
    joints = np.stack([r.joint_values for r in rows])[:, index]
    if layout.quat_first_mm:
        return np.concatenate([quat, pos * 1000.0, joints], axis=1)
    return np.concatenate([pos, quat, joints], axis=1)


class UniFucGraspWriter(Writer):
    def __init__(self, out_dir: Path, plan: ExportPlan) -> None:
        super().__init__(out_dir, plan)
        self.layout = layout_for(plan.query.hand)
        self.index = joint_index(self.layout, plan.joint_names)
        dropped = sorted(set(range(len(plan.joint_names))) - set(self.index))
        self.dropped_joints = [plan.joint_names[i] for i in dropped]
        self.dropped_nonzero = 0
        self._current: tuple[str, str] | None = None
        self._rows: list[ExportRow] = []
        self._files: list[WrittenFile] = []
        self.store = None  # a FileStore: copy object meshes next to the grasps
        self.meshes_missing: list[str] = []

    def _flush(self) -> None:
        if not self._rows:
            return
        first = self._rows[0]
        split = first.split
        rel = Path(split) / f"{self.layout.hand_name}_{split}" / first.category / f"{first.object}.npy"
        path = self.out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {
            "obj_class": first.category,
            "obj_name": first.object,
            "hand_name": self.layout.hand_name,
            "rtj_length": self.layout.rtj_length,
        }
        data = np.empty(2, dtype=object)
        data[0] = header
        data[1] = {"rtj": rtj_rows(self._rows, self.layout, self.index)}
        with open(path, "wb") as fh:
            np.save(fh, data, allow_pickle=True)
        self._files.append(WrittenFile(rel.as_posix(), split, len(self._rows)))
        self._rows = []

    def write(self, rows: list[ExportRow]) -> None:
        drop = [i for i in range(len(self.plan.joint_names)) if i not in set(self.index)]
        for row in rows:
            key = (row.category, row.object)
            if key != self._current:
                self._flush()
                self._current = key
            if drop and np.any(row.joint_values[drop] != 0.0):
                self.dropped_nonzero += 1
            self._rows.append(row)

    def close(self) -> list[WrittenFile]:
        self._flush()
        self._copy_meshes()
        return list(self._files)

    def _copy_meshes(self) -> None:
        """Objects whose stored mesh is an OBJ go to ``Obj_Data/<obj_class>/<obj_name>.obj`` (their ``mesh_root``)."""
        self.meshes_missing: list[str] = []
        for obj in self.plan.objects.values():
            name = (obj.mesh_name or "").lower()
            if self.store is None or obj.mesh_sha256 is None or not name.endswith(".obj"):
                self.meshes_missing.append(obj.name)
                continue
            rel = Path(MESH_ROOT) / obj.category / f"{obj.name}.obj"
            (self.out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            (self.out_dir / rel).write_bytes(self.store.read(obj.mesh_sha256))
            self._files.append(WrittenFile(rel.as_posix(), None, 0))

    def manifest_extra(self) -> dict:
        return {
            "unifucgrasp": {
                "hand_name": self.layout.hand_name,
                "rtj_length": self.layout.rtj_length,
                "row_layout": ["quat_wxyz(4)", "position_mm(3)", "joints"]
                if self.layout.quat_first_mm
                else ["position_m(3)", "quat_wxyz(4)", "joints"],
                "joint_names": [self.plan.joint_names[i] for i in self.index],
                "their_joint_names": list(self.layout.their_joint_names),
                "dropped_joints": self.dropped_joints,
                "grasps_with_nonzero_dropped_joints": self.dropped_nonzero,
                "mesh_paths": sorted({f"{o.category}/{o.name}.obj" for o in self.plan.objects.values()}),
                "mesh_root": MESH_ROOT,
                "meshes_missing": sorted(self.meshes_missing),
            }
        }
