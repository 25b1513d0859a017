"""NPZ: one ``<hand>_<split>.npz`` per split (an uncompressed zip of ``.npy`` arrays, like ``numpy.savez``).

Arrays (N grasps, C contacts in all; units: m, rad, N):

- ``grasp_id`` (N,) int64; ``object_index`` (N,) int32 into ``objects`` (K,) str; ``category_index`` (N,) int32
  into ``categories`` str; ``object_scale`` (N,).
- ``base_pos`` (N, 3) m, ``base_quat_wxyz`` (N, 4); ``pose_frame_index`` (N,) into ``pose_frames`` str.
- ``joint_values`` (N, n) rad with ``joint_names`` (n,); ``actuator_values`` (N, m) with ``actuator_names`` (m,).
- ``human_keypoints`` (N, 21, 3) m and ``human_angles`` (N, 20) rad, NaN where ``has_human`` (N,) is false.
- ``contacts`` (C, 10) ``[pos 3, normal 3, normal_force, tangent_force 2, penetration]``; the contacts of grasp i
  are rows ``contact_offsets[i]:contact_offsets[i+1]``; ``contact_body_index`` / ``contact_finger_index`` /
  ``contact_part_index`` (C,) into ``contact_body_names`` / ``contact_finger_names`` / ``contact_part_names`` (the
  object's functional part each contact lies on; ``""`` none).
- ``force_closure``, ``lift_passed`` and ``disturbance_passed`` (N,) int8: 1 true, 0 false, -1 unknown; ``epsilon``,
  ``torque_length``, ``mu``, ``penetration``, ``lift_translation_m``, ``lift_rotation_deg``,
  ``disturbance_translation_m``, ``disturbance_rotation_deg`` (N,) float64, NaN unknown; ``rays`` (N,)
  int64 (-1 unknown); ``status`` (N,) str.

Columns are streamed to temporary files while rows arrive, then packed; zip entries carry a fixed date
(1980-01-01) so the same rows give the same bytes. ``numpy.load`` reads the file as usual.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.source import ExportPlan, ExportRow

ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class _Vocabulary:
    """Strings -> stable indices in order of first appearance."""

    def __init__(self) -> None:
        self.index: dict[str, int] = {}

    def __call__(self, value: str) -> int:
        if value not in self.index:
            self.index[value] = len(self.index)
        return self.index[value]

    def array(self) -> np.ndarray:
        return np.array(list(self.index), dtype=str) if self.index else np.zeros(0, dtype="<U1")


class _Column:
    """An append-only column on disk: rows of a fixed shape and dtype."""

    def __init__(self, folder: Path, name: str, dtype: str, row_shape: tuple[int, ...]) -> None:
        self.name, self.dtype, self.row_shape = name, np.dtype(dtype), row_shape
        self.path = folder / f"{name}.bin"
        self.fh = open(self.path, "wb")  # noqa: SIM115 (kept open across batches)
        self.rows = 0

    def append(self, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, dtype=self.dtype)
        self.fh.write(values.tobytes())
        self.rows += values.shape[0] if values.ndim else 1

    def finish(self) -> None:
        self.fh.close()


def _write_npy_entry(
    zf: zipfile.ZipFile, name: str, header: dict, source: Path | None, array: np.ndarray | None
) -> None:
    info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    with zf.open(info, "w", force_zip64=True) as out:
        if array is not None:
            np.lib.format.write_array(out, np.ascontiguousarray(array), allow_pickle=False)
            return
        np.lib.format.write_array_header_1_0(out, header)
        if source is None:
            raise RuntimeError(f"npz entry {name!r}: neither an array nor a spooled file")
        with open(source, "rb") as fh:
            shutil.copyfileobj(fh, out, 1 << 20)


class _SplitFile:
    def __init__(self, folder: Path, n: int, m: int) -> None:
        self.folder = folder
        spec = {
            "grasp_id": ("<i8", ()),
            "object_index": ("<i4", ()),
            "category_index": ("<i4", ()),
            "object_scale": ("<f8", ()),
            "pose_frame_index": ("<i4", ()),
            "base_pos": ("<f8", (3,)),
            "base_quat_wxyz": ("<f8", (4,)),
            "joint_values": ("<f8", (n,)),
            "actuator_values": ("<f8", (m,)),
            "human_keypoints": ("<f8", (21, 3)),
            "human_angles": ("<f8", (20,)),
            "has_human": ("|b1", ()),
            "contacts": ("<f8", (10,)),
            "contact_offsets": ("<i8", ()),
            "contact_body_index": ("<i4", ()),
            "contact_finger_index": ("<i4", ()),
            "contact_part_index": ("<i4", ()),
            "force_closure": ("|i1", ()),
            "lift_passed": ("|i1", ()),
            "epsilon": ("<f8", ()),
            "torque_length": ("<f8", ()),
            "mu": ("<f8", ()),
            "rays": ("<i8", ()),
            "penetration": ("<f8", ()),
            "lift_translation_m": ("<f8", ()),
            "lift_rotation_deg": ("<f8", ()),
            "disturbance_passed": ("|i1", ()),
            "disturbance_translation_m": ("<f8", ()),
            "disturbance_rotation_deg": ("<f8", ()),
            "status": ("<U8", ()),
        }
        self.columns = {name: _Column(folder, name, dt, shape) for name, (dt, shape) in spec.items()}
        self.columns["contact_offsets"].append(np.zeros(1, dtype=np.int64))
        self.contact_total = 0
        self.rows = 0


def _tri(value: bool | None) -> int:
    return -1 if value is None else int(bool(value))


def _num(value) -> float:
    return np.nan if value is None else float(value)


class NpzWriter(Writer):
    def __init__(self, out_dir: Path, plan: ExportPlan) -> None:
        super().__init__(out_dir, plan)
        self._tmp = Path(tempfile.mkdtemp(prefix=".npz-", dir=out_dir))
        n, m = len(plan.joint_names), len(plan.actuator_names)
        self._splits = {}
        for split in ("train", "test"):
            folder = self._tmp / split
            folder.mkdir()
            self._splits[split] = _SplitFile(folder, n, m)
        # Object/category indices are per file, in order of appearance in that file.
        self._vocab = {s: tuple(_Vocabulary() for _ in range(6)) for s in self._splits}

    def write(self, rows: list[ExportRow]) -> None:
        groups: dict[str, list[ExportRow]] = {"train": [], "test": []}
        for r in rows:
            groups[r.split].append(r)
        for split, group in groups.items():
            if group:
                self._append(split, group)

    def _append(self, split: str, rows: list[ExportRow]) -> None:
        f = self._splits[split]
        objects, categories, frames, bodies, fingers, parts = self._vocab[split]
        c = f.columns
        count = len(rows)
        c["grasp_id"].append(np.array([r.grasp_id for r in rows]))
        c["object_index"].append(np.array([objects(r.object) for r in rows]))
        c["category_index"].append(np.array([categories(r.category) for r in rows]))
        c["object_scale"].append(np.array([r.object_scale for r in rows]))
        c["pose_frame_index"].append(np.array([frames(r.pose_frame) for r in rows]))
        c["base_pos"].append(np.stack([r.base_pos for r in rows]))
        c["base_quat_wxyz"].append(np.stack([r.base_quat_wxyz for r in rows]))
        c["joint_values"].append(np.stack([r.joint_values for r in rows]).reshape(count, -1))
        c["actuator_values"].append(np.stack([r.actuator_values for r in rows]).reshape(count, -1))
        nan_kp, nan_ang = np.full((21, 3), np.nan), np.full(20, np.nan)
        c["human_keypoints"].append(
            np.stack([nan_kp if r.human_keypoints is None else r.human_keypoints for r in rows])
        )
        c["human_angles"].append(
            np.stack([nan_ang if r.human_angles is None else r.human_angles for r in rows])
        )
        c["has_human"].append(np.array([r.human_keypoints is not None for r in rows]))
        counts = np.array([len(r.contacts) for r in rows], dtype=np.int64)
        c["contacts"].append(np.concatenate([r.contacts.reshape(-1, 10) for r in rows]))
        c["contact_offsets"].append(f.contact_total + np.cumsum(counts))
        f.contact_total += int(counts.sum())
        c["contact_body_index"].append(
            np.array([bodies(b) for r in rows for b in r.contact_bodies], dtype=np.int32)
        )
        c["contact_finger_index"].append(
            np.array([fingers(x) for r in rows for x in r.contact_fingers], dtype=np.int32)
        )
        c["contact_part_index"].append(
            np.array([parts(x) for r in rows for x in r.contact_parts], dtype=np.int32)
        )
        c["force_closure"].append(np.array([_tri(r.force_closure) for r in rows]))
        c["lift_passed"].append(np.array([_tri(r.lift_passed) for r in rows]))
        c["disturbance_passed"].append(np.array([_tri(r.disturbance_passed) for r in rows]))
        for name in (
            "epsilon",
            "torque_length",
            "mu",
            "penetration",
            "lift_translation_m",
            "lift_rotation_deg",
            "disturbance_translation_m",
            "disturbance_rotation_deg",
        ):
            c[name].append(np.array([_num(getattr(r, name)) for r in rows]))
        c["rays"].append(np.array([-1 if r.rays is None else int(r.rays) for r in rows]))
        c["status"].append(np.array([r.status for r in rows], dtype="<U8"))
        f.rows += count

    def close(self) -> list[WrittenFile]:
        out = []
        try:
            for split, f in self._splits.items():
                objects, categories, frames, bodies, fingers, parts = self._vocab[split]
                name = f"{self.file_stem(split)}.npz"
                small = {
                    "objects": objects.array(),
                    "categories": categories.array(),
                    "pose_frames": frames.array(),
                    "contact_body_names": bodies.array(),
                    "contact_finger_names": fingers.array(),
                    "contact_part_names": parts.array(),
                    "joint_names": np.array(self.plan.joint_names, dtype=str),
                    "actuator_names": np.array(self.plan.actuator_names, dtype=str),
                }
                with zipfile.ZipFile(
                    self.out_dir / name, "w", compression=zipfile.ZIP_STORED, allowZip64=True
                ) as zf:
                    for col in f.columns.values():
                        col.finish()
                        header = {
                            "descr": np.lib.format.dtype_to_descr(col.dtype),
                            "fortran_order": False,
                            "shape": (col.rows, *col.row_shape),
                        }
                        _write_npy_entry(zf, col.name, header, col.path, None)
                    for key in sorted(small):
                        _write_npy_entry(zf, key, {}, None, small[key])
                out.append(WrittenFile(name, split, f.rows))
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        return out
