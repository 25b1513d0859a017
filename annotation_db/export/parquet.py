"""Parquet (pyarrow): one row per grasp, ``<hand>_<split>.parquet``.

Array fields are list columns: ``fixed_size_list<double>[3|4|n|m|20]``, ``human_keypoints``
``fixed_size_list<fixed_size_list<double>[3]>[21]`` (null when the grasp has no human data), ``contacts``
``list<fixed_size_list<double>[10]>``. The Arrow schema metadata carries ``ufg.schema`` (columns with units),
``ufg.joint_names``, ``ufg.actuator_names`` and ``ufg.query`` as JSON. Files are written with fixed options (zstd
level 3, one row group per ``batch`` rows of a split, no timestamps) so the same rows give the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.schema import schema_json
from annotation_db.export.source import DEFAULT_BATCH, ExportPlan, ExportRow

WRITER_OPTIONS = {
    "compression": "zstd",
    "compression_level": 3,
    "use_dictionary": True,
    "write_statistics": True,
    "version": "2.6",
    "data_page_version": "1.0",
}


def _f64(values: np.ndarray) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=np.float64).ravel(), type=pa.float64())


def _fixed(matrix: np.ndarray, size: int, mask: np.ndarray | None = None) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(
        _f64(matrix), size, mask=None if mask is None else pa.array(mask)
    )


def arrow_schema(plan: ExportPlan) -> pa.Schema:
    n, m = len(plan.joint_names), len(plan.actuator_names)
    f64 = pa.float64()
    fields = [
        ("grasp_id", pa.int64()),
        ("object", pa.string()),
        ("category", pa.string()),
        ("split", pa.string()),
        ("object_scale", f64),
        ("hand", pa.string()),
        ("hand_version", pa.int64()),
        ("calibration_version", pa.int64()),
        ("pose_frame", pa.string()),
        ("base_pos", pa.list_(f64, 3)),
        ("base_quat_wxyz", pa.list_(f64, 4)),
        ("joint_values", pa.list_(f64, n)),
        ("actuator_values", pa.list_(f64, m)),
        ("human_keypoints", pa.list_(pa.list_(f64, 3), 21)),
        ("human_angles", pa.list_(f64, 20)),
        ("handedness", pa.string()),
        ("contacts", pa.list_(pa.list_(f64, 10))),
        ("contact_bodies", pa.list_(pa.string())),
        ("contact_fingers", pa.list_(pa.string())),
        ("contact_parts", pa.list_(pa.string())),
        ("force_closure", pa.bool_()),
        ("epsilon", f64),
        ("torque_length", f64),
        ("mu", f64),
        ("rays", pa.int64()),
        ("penetration", f64),
        ("lift_passed", pa.bool_()),
        ("lift_translation_m", f64),
        ("lift_rotation_deg", f64),
        ("lift_params", pa.string()),
        ("disturbance_passed", pa.bool_()),
        ("disturbance_translation_m", f64),
        ("disturbance_rotation_deg", f64),
        ("status", pa.string()),
        ("source", pa.string()),
        ("annotator", pa.string()),
        ("reviewer", pa.string()),
        ("created_at", pa.string()),
        ("reviewed_at", pa.string()),
        ("meta", pa.string()),
    ]
    metadata = {
        "ufg.schema": json.dumps(schema_json(), sort_keys=True),
        "ufg.joint_names": json.dumps(plan.joint_names),
        "ufg.actuator_names": json.dumps(plan.actuator_names),
        "ufg.query": json.dumps(plan.query.as_dict(), sort_keys=True),
    }
    return pa.schema([pa.field(k, t) for k, t in fields], metadata=metadata)


def _json(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def rows_to_table(rows: list[ExportRow], schema: pa.Schema) -> pa.Table:
    """Build one Arrow table from decoded rows (vectorised per column)."""
    count = len(rows)
    n = schema.field("joint_values").type.list_size
    m = schema.field("actuator_values").type.list_size
    has_human = np.array([r.human_keypoints is not None for r in rows], dtype=bool)
    keypoints = np.zeros((count, 21, 3))
    angles = np.zeros((count, 20))
    has_angles = np.array([r.human_angles is not None for r in rows], dtype=bool)
    for i, r in enumerate(rows):
        if r.human_keypoints is not None:
            keypoints[i] = r.human_keypoints
        if r.human_angles is not None:
            angles[i] = r.human_angles
    contact_counts = np.array([len(r.contacts) for r in rows], dtype=np.int32)
    offsets = np.zeros(count + 1, dtype=np.int32)
    np.cumsum(contact_counts, out=offsets[1:])
    contacts = np.concatenate([r.contacts.reshape(-1, 10) for r in rows]) if count else np.zeros((0, 10))
    columns = {
        "grasp_id": pa.array([r.grasp_id for r in rows], pa.int64()),
        "object": pa.array([r.object for r in rows], pa.string()),
        "category": pa.array([r.category for r in rows], pa.string()),
        "split": pa.array([r.split for r in rows], pa.string()),
        "object_scale": pa.array([r.object_scale for r in rows], pa.float64()),
        "hand": pa.array([r.hand for r in rows], pa.string()),
        "hand_version": pa.array([r.hand_version for r in rows], pa.int64()),
        "calibration_version": pa.array([r.calibration_version for r in rows], pa.int64()),
        "pose_frame": pa.array([r.pose_frame for r in rows], pa.string()),
        "base_pos": _fixed(np.stack([r.base_pos for r in rows]) if count else np.zeros((0, 3)), 3),
        "base_quat_wxyz": _fixed(
            np.stack([r.base_quat_wxyz for r in rows]) if count else np.zeros((0, 4)), 4
        ),
        "joint_values": _fixed(np.stack([r.joint_values for r in rows]) if count else np.zeros((0, n)), n),
        "actuator_values": _fixed(
            np.stack([r.actuator_values for r in rows]) if count else np.zeros((0, m)), m
        ),
        "human_keypoints": pa.FixedSizeListArray.from_arrays(
            _fixed(keypoints, 3), 21, mask=pa.array(~has_human)
        ),
        "human_angles": _fixed(angles, 20, mask=~has_angles),
        "handedness": pa.array([r.handedness for r in rows], pa.string()),
        "contacts": pa.ListArray.from_arrays(pa.array(offsets), _fixed(contacts, 10)),
        "contact_bodies": pa.array([r.contact_bodies for r in rows], pa.list_(pa.string())),
        "contact_fingers": pa.array([r.contact_fingers for r in rows], pa.list_(pa.string())),
        "contact_parts": pa.array([r.contact_parts for r in rows], pa.list_(pa.string())),
        "force_closure": pa.array([r.force_closure for r in rows], pa.bool_()),
        "epsilon": pa.array([r.epsilon for r in rows], pa.float64()),
        "torque_length": pa.array([r.torque_length for r in rows], pa.float64()),
        "mu": pa.array([r.mu for r in rows], pa.float64()),
        "rays": pa.array([r.rays for r in rows], pa.int64()),
        "penetration": pa.array([r.penetration for r in rows], pa.float64()),
        "lift_passed": pa.array([r.lift_passed for r in rows], pa.bool_()),
        "lift_translation_m": pa.array([r.lift_translation_m for r in rows], pa.float64()),
        "lift_rotation_deg": pa.array([r.lift_rotation_deg for r in rows], pa.float64()),
        "lift_params": pa.array([_json(r.lift_params) for r in rows], pa.string()),
        "disturbance_passed": pa.array([r.disturbance_passed for r in rows], pa.bool_()),
        "disturbance_translation_m": pa.array([r.disturbance_translation_m for r in rows], pa.float64()),
        "disturbance_rotation_deg": pa.array([r.disturbance_rotation_deg for r in rows], pa.float64()),
        "status": pa.array([r.status for r in rows], pa.string()),
        "source": pa.array([r.source for r in rows], pa.string()),
        "annotator": pa.array([r.annotator for r in rows], pa.string()),
        "reviewer": pa.array([r.reviewer for r in rows], pa.string()),
        "created_at": pa.array([r.created_at for r in rows], pa.string()),
        "reviewed_at": pa.array([r.reviewed_at for r in rows], pa.string()),
        "meta": pa.array([_json(r.meta) for r in rows], pa.string()),
    }
    return pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)


class ParquetWriter(Writer):
    def __init__(self, out_dir: Path, plan: ExportPlan, batch: int = DEFAULT_BATCH) -> None:
        super().__init__(out_dir, plan)
        self.schema = arrow_schema(plan)
        self.batch = batch
        self._buffers: dict[str, list[ExportRow]] = {"train": [], "test": []}
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._counts = {"train": 0, "test": 0}

    def _writer(self, split: str) -> pq.ParquetWriter:
        w = self._writers.get(split)
        if w is None:
            path = self.out_dir / f"{self.file_stem(split)}.parquet"
            w = pq.ParquetWriter(str(path), self.schema, **WRITER_OPTIONS)
            self._writers[split] = w
        return w

    def _flush(self, split: str) -> None:
        rows = self._buffers[split]
        if rows:
            self._writer(split).write_table(rows_to_table(rows, self.schema), row_group_size=len(rows))
            self._counts[split] += len(rows)
            self._buffers[split] = []

    def write(self, rows: list[ExportRow]) -> None:
        for row in rows:
            buf = self._buffers[row.split]
            buf.append(row)
            if len(buf) >= self.batch:
                self._flush(row.split)

    def close(self) -> list[WrittenFile]:
        out = []
        for split in ("train", "test"):
            self._flush(split)
            self._writer(split).close()
            out.append(WrittenFile(f"{self.file_stem(split)}.parquet", split, self._counts[split]))
        return out
