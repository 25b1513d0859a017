"""The UniFucGrasp code release's training layout (cxcAxxy/UniFucGrasp ``data_utils/HandDataset.py``), for its
three hands: our ``shadow`` (their ``shadowhand_motor``), ``inspire`` (``inspire``) and ``hnu`` (``hnu_hand``).

The export folder plays their ``Grasps_Dataset/``::

    train/<train_dir>/<obj_class>/<obj_name>.npy   shadowhand_train | inspire_train | hunand_train
    test/<test_dir>/<obj_class>/<obj_name>.npy     shadowhand_test  | inspire_test  | hnuhand_test
    Obj_Data/<obj_class>/<obj_name>.obj            their mesh_root: our mesh, our scale applied, metres
    hand_assert.json                               their hand table, paths relative to their repository root

Each ``.npy`` is a 2-element object array (``numpy.save``, ``allow_pickle``):
``[{"obj_class", "obj_name", "hand_name", "rtj_length"}, {"rtj": float64 (N, 30)}]``. Rows are zero-padded to 30
values, the length their network pads its predictions to (``pad_to_30``) and their loss compares them with, so
batches of different hands stack; ``rtj_length`` is the meaningful part:

- ``shadowhand_motor``, 29: ``[quat wxyz (4), position mm (3), 22 joints]``, joints in ``SHADOW_JOINTS`` order
  (LF J5..J1, RF, MF, FF J4..J1, TH J5..J1; their loader reorders them by name suffix and appends a 0). The
  quaternion is GraspIt's Shadow base frame: their hand model turns the URDF root ``rh_palm`` by ``R(quat) @ V``.
  The wrist joints (not in their URDF) are left out; the palm pose already carries them.
- ``inspire``, 19: ``[position m (3), quat wxyz (4), 12 joints]`` in their URDF's order (right_thumb_1..4, then
  right_<finger>_1..2); root link ``world`` (= ``base_link``).
- ``hnu_hand``, 27: ``[position m (3), quat wxyz (4), 20 joints]`` (th, in, mi, ri, li x ankle, pro, mid, dis);
  root link ``plam_link``.

Every row holds the pose of **their URDF's root link** in the object frame, converted from the stored pose
(:mod:`server.robots.unifucgrasp` gives the root's pose in our palm frame; grasps imported from DexFuncGrasp keep
GraspIt's Shadow base, which is the Shadow row's own frame). A grasp whose ``pose_frame`` cannot be converted for
the hand is refused, never written in another frame. Joint values go to their URDF's joints: copied by name for
Shadow and HNU (values outside their URDF limits are counted, not changed), fitted for Inspire (each finger's joints,
within their limits, so that its fingertip lands where ours is). Every written grasp's fingertip residual (mm, the
largest over the five fingers, measured through both models' forward kinematics) is in the manifest; grasps whose
residual exceeds ``MAX_TIP_RESIDUAL_MM`` are refused and listed under ``skipped``.

Their URDFs are read from ``UFG_SHARED_DATA/hands`` (see :func:`server.robots.unifucgrasp.their_hands_dir`).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import cast

import numpy as np

from annotation_db.export.base import Writer, WrittenFile
from annotation_db.export.source import ExportPlan, ExportRow
from server.errors import UserError

ROW_LENGTH = 30
MAX_TIP_RESIDUAL_MM = 5.0
MESH_ROOT = "Obj_Data"
HAND_ASSERT = "hand_assert.json"
GRASPIT_FRAME = "graspit_shadowhand_base"

SHADOW_JOINTS = (
    ("rh_LFJ5", "rh_LFJ4", "rh_LFJ3", "rh_LFJ2", "rh_LFJ1")
    + tuple(f"rh_{finger}J{i}" for finger in ("RF", "MF", "FF") for i in (4, 3, 2, 1))
    + ("rh_THJ5", "rh_THJ4", "rh_THJ3", "rh_THJ2", "rh_THJ1")
)
INSPIRE_JOINTS = (
    "thumb_yaw", "thumb_pitch", "thumb_intermediate", "thumb_distal",
    "index_proximal", "index_intermediate", "middle_proximal", "middle_intermediate",
    "ring_proximal", "ring_intermediate", "little_proximal", "little_intermediate",
)  # fmt: skip
INSPIRE_THEIR_NAMES = tuple(
    f"right_{finger}_{i}_joint"
    for finger, n in (("thumb", 4), ("index", 2), ("middle", 2), ("ring", 2), ("little", 2))
    for i in range(1, n + 1)
)
HNU_JOINTS = tuple(
    f"{f}_{p}_joint" for f in ("th", "in", "mi", "ri", "li") for p in ("ankle", "pro", "mid", "dis")
)
HANDS = {"shadow": "shadowhand_motor", "inspire": "inspire", "hnu": "hnu_hand"}


def _their(hand: str):
    from server.robots.unifucgrasp import THEIR_HANDS

    their = THEIR_HANDS.get(hand)
    if their is None:
        raise UserError(
            f"the UniFucGrasp layout only knows the hands {', '.join(sorted(THEIR_HANDS))} "
            f"(their shadowhand_motor, inspire, hnu_hand); got {hand!r}",
            code="bad_export",
        )
    return their


def hand_assert() -> dict:
    """Their ``hand_assert.json`` for the three hands, with paths relative to their repository root (their
    ``create_hand`` opens them from the folder ``train.py`` runs in)."""
    from server.robots.unifucgrasp import THEIR_HANDS

    hands = sorted(
        THEIR_HANDS.values(), key=lambda t: ("shadowhand_motor", "inspire", "hnu_hand").index(t.hand_name)
    )
    return {
        "urdf_path": {t.hand_name: t.assert_urdf for t in hands},
        "meshes_path": {t.hand_name: t.assert_meshes for t in hands},
        "hand_points_path": {t.hand_name: t.assert_points for t in hands},
        "remove_links": {t.hand_name: list(t.remove_links) for t in hands},
    }


def _mat(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(quat, dtype=float) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _quat(R: np.ndarray) -> np.ndarray:
    from server.robots.unifucgrasp import matrix_to_quat

    return matrix_to_quat(R)


class UniFucGraspWriter(Writer):
    def __init__(self, out_dir: Path, plan: ExportPlan) -> None:
        super().__init__(out_dir, plan)
        from server.robots.unifucgrasp import SHADOW_VIEW, bridge_for

        self.their = _their(plan.query.hand)
        self.bridge = bridge_for(plan.query.hand)
        self.view = SHADOW_VIEW
        names = list(plan.joint_names)
        missing = [o for o in self.bridge.pairs if o not in names]
        if missing:
            raise UserError(
                f"hand {plan.query.hand!r}'s joints do not match our {self.bridge.desc.name} model that the "
                f"UniFucGrasp conversion uses: missing {missing[:5]}",
                code="bad_export",
            )
        self._ours = [names.index(n) if n in names else -1 for n in self.bridge.our_joints]
        self.dropped_joints = [n for n in names if n not in self.bridge.pairs]
        chain = self.bridge.chain.joint_names
        self._file_index = [chain.index(n) for n in self.their.file_joint_order]
        self._drop_index = [names.index(n) for n in self.dropped_joints]
        self.dropped_nonzero = 0
        self.outside_limits = 0
        self.residuals: dict[str, float] = {}
        self.frames_in: dict[str, int] = {}
        self._current: tuple[str, str, str] | None = None
        self._rows: list[np.ndarray] = []
        self._files: list[WrittenFile] = []
        self.meshes_missing: list[str] = []
        self.mesh_errors: dict[str, str] = {}

    # -- conversion --------------------------------------------------------------------------------------------
    def row(self, r: ExportRow) -> tuple[np.ndarray | None, float, str | None]:
        """One grasp's padded row, its fingertip residual (mm) and, when it is refused, why."""
        q_ours = np.array([r.joint_values[i] if i >= 0 else 0.0 for i in self._ours])
        R_s, t_s = _mat(r.base_quat_wxyz), np.asarray(r.base_pos, dtype=float)
        if r.pose_frame == "palm":
            T = self.bridge.root_in_palm
            R_root, t_root = R_s @ T[:3, :3], R_s @ T[:3, 3] + t_s
        elif r.pose_frame == GRASPIT_FRAME and self.their.quat_first_mm:
            R_root, t_root = R_s @ self.view, t_s
        else:
            return (
                None,
                float("nan"),
                (f"pose_frame {r.pose_frame!r} cannot be converted to {self.their.hand_name}'s root link"),
            )
        conv = self.bridge.to_theirs(q_ours)
        residual = conv.max_residual_mm
        if not residual <= MAX_TIP_RESIDUAL_MM:
            return (
                None,
                residual,
                (
                    f"fingertip residual {residual:.1f} mm on their {self.their.hand_name} URDF exceeds "
                    f"{MAX_TIP_RESIDUAL_MM} mm (joint values beyond their limits?)"
                ),
            )
        lim = self.bridge.chain.limits
        if np.any(conv.values < lim[:, 0] - 1e-9) or np.any(conv.values > lim[:, 1] + 1e-9):
            self.outside_limits += 1
        joints = conv.values[self._file_index]
        out = np.zeros(ROW_LENGTH)
        if self.their.quat_first_mm:
            out[:4], out[4:7] = _quat(R_root @ self.view.T), t_root * 1000.0
        else:
            out[:3], out[3:7] = t_root, _quat(R_root)
        out[7 : 7 + len(joints)] = joints
        return out, residual, None

    # -- writer ------------------------------------------------------------------------------------------------
    def _flush(self) -> None:
        if self._current is None or not self._rows:
            self._rows = []
            return
        split, category, obj = self._current
        rel = Path(split) / self.their.dataset_dir(split) / category / f"{obj}.npy"
        path = self.out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        data = np.empty(2, dtype=object)
        data[0] = {
            "obj_class": category,
            "obj_name": obj,
            "hand_name": self.their.hand_name,
            "rtj_length": self.their.rtj_length,
        }
        data[1] = {"rtj": np.stack(self._rows)}
        with open(path, "wb") as fh:
            np.save(fh, data, allow_pickle=True)
        self._files.append(WrittenFile(rel.as_posix(), split, len(self._rows)))
        self._rows = []

    def write(self, rows: list[ExportRow]) -> None:
        for r in rows:
            key = (r.split, r.category, r.object)
            if key != self._current:
                self._flush()
                self._current = key
            self.frames_in[r.pose_frame] = self.frames_in.get(r.pose_frame, 0) + 1
            row, residual, refused = self.row(r)
            if refused is not None:
                self.plan.skipped.append({"grasp_id": r.grasp_id, "reason": refused})
                continue
            if self._drop_index and np.any(r.joint_values[self._drop_index] != 0.0):
                self.dropped_nonzero += 1
            self.residuals[str(r.grasp_id)] = round(residual, 4)
            self._rows.append(cast(np.ndarray, row))  # not refused: row() gave an array

    def close(self) -> list[WrittenFile]:
        self._flush()
        self._write_meshes()
        (self.out_dir / HAND_ASSERT).write_text(json.dumps(hand_assert(), indent=4) + "\n", encoding="utf-8")
        self._files.append(WrittenFile(HAND_ASSERT, None, 0))
        return list(self._files)

    def _write_meshes(self) -> None:
        """Each object's stored mesh, scaled to metres (``scale`` is metres per file unit), as
        ``Obj_Data/<obj_class>/<obj_name>.obj`` in the object frame the grasps are expressed in."""
        self.meshes_missing = []
        for obj in sorted(self.plan.objects.values(), key=lambda o: o.name):
            if self.store is None or obj.mesh_sha256 is None:
                self.meshes_missing.append(obj.name)
                continue
            import trimesh

            suffix = Path(obj.mesh_name or "mesh.obj").suffix.lstrip(".").lower() or "obj"
            try:
                mesh = trimesh.load(
                    io.BytesIO(self.store.read(obj.mesh_sha256)),
                    file_type=suffix,
                    force="mesh",
                    process=False,
                )
            except Exception as exc:  # noqa: BLE001 - a mesh trimesh cannot read is reported, not fatal
                self.meshes_missing.append(obj.name)
                self.mesh_errors[obj.name] = f"{type(exc).__name__}: {exc}"
                continue
            mesh.apply_scale(float(obj.scale))
            rel = Path(MESH_ROOT) / obj.category / f"{obj.name}.obj"
            (self.out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            text = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False)
            (self.out_dir / rel).write_text(text, encoding="utf-8")
            self._files.append(WrittenFile(rel.as_posix(), None, 0))

    def manifest_extra(self) -> dict:
        values = np.array(list(self.residuals.values())) if self.residuals else np.zeros(0)
        root = self.bridge.chain.root
        return {
            "unifucgrasp": {
                "hand_name": self.their.hand_name,
                "rtj_length": self.their.rtj_length,
                "row_length": ROW_LENGTH,
                "row_layout": ["quat_wxyz(4)", "position_mm(3)", "joints", "zeros"]
                if self.their.quat_first_mm
                else ["position_m(3)", "quat_wxyz(4)", "joints", "zeros"],
                "row_pose_frame": f"{GRASPIT_FRAME} (their {root} = R(quat) @ V)"
                if self.their.quat_first_mm
                else f"their URDF root link {root}",
                "urdf": f"{self.their.folder}/{self.their.urdf}",
                "their_joint_names": list(self.their.file_joint_order),
                "joint_conversion": "by_name" if self.their.by_name else "fingertip_fit",
                "joint_pairs": dict(self.bridge.pairs),
                "dropped_joints": self.dropped_joints,
                "grasps_with_nonzero_dropped_joints": self.dropped_nonzero,
                "grasps_outside_their_limits": self.outside_limits,
                "pose_frames_in": dict(sorted(self.frames_in.items())),
                "max_tip_residual_mm": MAX_TIP_RESIDUAL_MM,
                "tip_residual_mm": self.residuals,
                "tip_residual_summary_mm": {
                    "mean": round(float(values.mean()), 4) if values.size else None,
                    "max": round(float(values.max()), 4) if values.size else None,
                },
                "dataset_dirs": {"train": self.their.train_dir, "test": self.their.test_dir},
                "mesh_paths": sorted({f"{o.category}/{o.name}.obj" for o in self.plan.objects.values()}),
                "mesh_root": MESH_ROOT,
                "meshes_missing": sorted(self.meshes_missing),
                "mesh_errors": dict(sorted(self.mesh_errors.items())),
                "hand_assert": HAND_ASSERT,
            }
        }
