"""JSON Lines: one grasp per line, ``<hand>_<split>.jsonl``.

Keys are sorted and floats are written with Python's shortest round-trip repr, so reading a line back gives the
stored float64 values exactly. Arrays are nested lists (``human_keypoints`` 21 x 3, ``contacts`` k x 10); missing
values are ``null``. Column meanings and units: ``manifest.json`` ``schema``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.source import ExportPlan, ExportRow


def row_to_json(row: ExportRow) -> dict:
    return {
        "grasp_id": row.grasp_id,
        "object": row.object,
        "category": row.category,
        "split": row.split,
        "object_scale": row.object_scale,
        "hand": row.hand,
        "hand_version": row.hand_version,
        "calibration_version": row.calibration_version,
        "pose_frame": row.pose_frame,
        "base_pos": row.base_pos.tolist(),
        "base_quat_wxyz": row.base_quat_wxyz.tolist(),
        "joint_values": row.joint_values.tolist(),
        "actuator_values": row.actuator_values.tolist(),
        "human_keypoints": None if row.human_keypoints is None else row.human_keypoints.tolist(),
        "human_angles": None if row.human_angles is None else row.human_angles.tolist(),
        "handedness": row.handedness,
        "contacts": row.contacts.tolist(),
        "contact_bodies": row.contact_bodies,
        "contact_fingers": row.contact_fingers,
        "contact_parts": row.contact_parts,
        "force_closure": row.force_closure,
        "epsilon": row.epsilon,
        "torque_length": row.torque_length,
        "mu": row.mu,
        "rays": row.rays,
        "penetration": row.penetration,
        "lift_passed": row.lift_passed,
        "lift_translation_m": row.lift_translation_m,
        "lift_rotation_deg": row.lift_rotation_deg,
        "lift_params": row.lift_params,
        "disturbance_passed": row.disturbance_passed,
        "disturbance_translation_m": row.disturbance_translation_m,
        "disturbance_rotation_deg": row.disturbance_rotation_deg,
        "status": row.status,
        "source": row.source,
        "annotator": row.annotator,
        "reviewer": row.reviewer,
        "created_at": row.created_at,
        "reviewed_at": row.reviewed_at,
        "meta": row.meta,
    }


class JsonlWriter(Writer):
    def __init__(self, out_dir: Path, plan: ExportPlan) -> None:
        super().__init__(out_dir, plan)
        self._files: dict[str, IO[str]] = {}
        self._counts: dict[str, int] = {}

    def _file(self, split: str) -> IO[str]:
        fh = self._files.get(split)
        if fh is None:
            fh = open(self.out_dir / f"{self.file_stem(split)}.jsonl", "w", encoding="utf-8", newline="\n")  # noqa: SIM115 (kept open across batches)
            self._files[split] = fh
            self._counts[split] = 0
        return fh

    def write(self, rows: list[ExportRow]) -> None:
        for row in rows:
            fh = self._file(row.split)
            fh.write(json.dumps(row_to_json(row), sort_keys=True, separators=(",", ":"), allow_nan=False))
            fh.write("\n")
            self._counts[row.split] += 1

    def close(self) -> list[WrittenFile]:
        for split in ("train", "test"):
            self._file(split)  # an empty split still gets its (empty) file
        out = []
        for split, fh in sorted(self._files.items()):
            fh.close()
            out.append(WrittenFile(f"{self.file_stem(split)}.jsonl", split, self._counts[split]))
        return out
