"""Import of DexFuncGrasp (AAAI 2024) functional grasps: GraspIt! world XML files for the Shadow Hand.

A DexFuncGrasp grasp file is a GraspIt world::

    <world>
      <graspableBody><filename>/hjl_data/<category>/<object>.xml</filename>
                     <transform><fullTransform>(qw qx qy qz)[tx ty tz]</fullTransform></transform></graspableBody>
      <robot><filename>.../ShadowHand_gai/our_hand.xml</filename>
             <dofValues>22 values, radians</dofValues>
             <transform><fullTransform>(qw qx qy qz)[tx ty tz]</fullTransform></transform></robot>
    </world>

Translations are millimetres. The 22 DoF values are in GraspIt's Shadow Hand order, which is the order UniFucGrasp
uses too (``DFG_JOINT_ORDER``: little J5..J1, ring J4..J1, middle J4..J1, index ("first finger") J4..J1, thumb
J5..J1); they are mapped by name onto our Shadow hand's ``rh_*`` joints (joints the file does not set, the wrist
``rh_WRJ2``/``rh_WRJ1``, are 0). The stored base pose is the GraspIt hand base frame expressed in the object's frame
(``pose_frame = "graspit_shadowhand_base"``), in metres. Grasps get status ``imported``, ``source = "dexfuncgrasp"``
and a ``source_ref`` (relative path + SHA-256 of the file) so the same file is never imported twice. A sibling
``.pkl`` (numpy-only pickle; read with a restricted unpickler) adds the 28 robot hand keypoints (converted to m) to
the grasp's ``meta``.
"""

from __future__ import annotations

import io
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import sqlalchemy as sa
from lxml import etree
from sqlalchemy.orm import Session

from annotation_db import queries
from annotation_db.filestore import sha256_bytes
from annotation_db.models import Grasp, GraspObject, User
from server.errors import NotFoundError, UserError

SOURCE = "dexfuncgrasp"
POSE_FRAME = "graspit_shadowhand_base"
DFG_JOINT_ORDER = (
    ["rh_LFJ5", "rh_LFJ4", "rh_LFJ3", "rh_LFJ2", "rh_LFJ1"]
    + [f"rh_{finger}J{i}" for finger in ("RF", "MF", "FF") for i in (4, 3, 2, 1)]
    + ["rh_THJ5", "rh_THJ4", "rh_THJ3", "rh_THJ2", "rh_THJ1"]
)
_TRANSFORM_RE = re.compile(r"^\s*\(([^)]*)\)\s*\[([^\]]*)\]\s*$")


class DexFuncGraspError(UserError):
    """A DexFuncGrasp file cannot be read."""

    code = "dexfuncgrasp"


@dataclass(frozen=True)
class GraspItGrasp:
    """One parsed GraspIt world: object name/category, 22 DoF values (rad), poses (quat wxyz, translation m)."""

    path: Path
    object_name: str
    category: str
    dof_values: np.ndarray
    robot_file: str
    hand_quat_wxyz: np.ndarray
    hand_pos_m: np.ndarray
    object_quat_wxyz: np.ndarray
    object_pos_m: np.ndarray


@dataclass
class ImportResult:
    imported: list[int] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    objects_created: list[str] = field(default_factory=list)


def _parse_transform(text: str | None, where: str) -> tuple[np.ndarray, np.ndarray]:
    match = _TRANSFORM_RE.match(text or "")
    if not match:
        raise DexFuncGraspError(
            f"{where}: fullTransform must look like '(qw qx qy qz)[tx ty tz]', got {text!r}"
        )
    try:
        quat = np.array([float(v) for v in match.group(1).split()])
        trans = np.array([float(v) for v in match.group(2).split()])
    except ValueError:
        raise DexFuncGraspError(f"{where}: fullTransform has a non-number: {text!r}") from None
    if (
        quat.shape != (4,)
        or trans.shape != (3,)
        or not np.all(np.isfinite(quat))
        or not np.all(np.isfinite(trans))
    ):
        raise DexFuncGraspError(f"{where}: fullTransform needs 4 + 3 finite numbers, got {text!r}")
    norm = np.linalg.norm(quat)
    if norm < 1e-9:
        raise DexFuncGraspError(f"{where}: zero quaternion in fullTransform")
    return quat / norm, trans / 1000.0


def _text(node, path: str, where: str) -> str:
    found = node.find(path)
    if found is None or found.text is None:
        raise DexFuncGraspError(f"{where}: missing <{path}>")
    return found.text.strip()


def parse_graspit_xml(path: str | Path) -> GraspItGrasp | None:
    """Parse one GraspIt world file; ``None`` if the XML is not a GraspIt world (e.g. another XML in the folder)."""
    path = Path(path)
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False)
    try:
        root = etree.parse(str(path), parser).getroot()
    except etree.XMLSyntaxError as exc:
        raise DexFuncGraspError(f"{path}: not valid XML: {exc}") from None
    if root.tag != "world" or root.find("robot") is None or root.find("graspableBody") is None:
        return None
    where = str(path)
    dofs_text = _text(root, "robot/dofValues", where)
    try:
        dofs = np.array([float(v) for v in dofs_text.split()])
    except ValueError:
        raise DexFuncGraspError(f"{where}: <dofValues> has a non-number") from None
    if dofs.shape != (len(DFG_JOINT_ORDER),) or not np.all(np.isfinite(dofs)):
        raise DexFuncGraspError(
            f"{where}: expected {len(DFG_JOINT_ORDER)} finite Shadow Hand DoF values, got {dofs.size}"
        )
    hand_q, hand_t = _parse_transform(_text(root, "robot/transform/fullTransform", where), where)
    obj_q, obj_t = _parse_transform(_text(root, "graspableBody/transform/fullTransform", where), where)
    body_file = _text(root, "graspableBody/filename", where)
    body = Path(body_file)
    object_name = re.sub(r"(\.obj)?(\.smoothed)?$", "", body.stem)
    category = body.parent.name or "unknown"
    return GraspItGrasp(
        path=path,
        object_name=object_name,
        category=category,
        dof_values=dofs,
        robot_file=_text(root, "robot/filename", where),
        hand_quat_wxyz=hand_q,
        hand_pos_m=hand_t,
        object_quat_wxyz=obj_q,
        object_pos_m=obj_t,
    )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _quat_mul(_quat_mul(q, np.array([0.0, *v])), _quat_conj(q))[1:]


def hand_pose_in_object(g: GraspItGrasp) -> tuple[np.ndarray, np.ndarray]:
    """The hand base pose in the object frame: ``T_object^-1 T_hand`` -> (position m (3,), quat wxyz (4,))."""
    inv = _quat_conj(g.object_quat_wxyz)
    pos = _rotate(inv, g.hand_pos_m - g.object_pos_m)
    quat = _quat_mul(inv, g.hand_quat_wxyz)
    quat = quat / np.linalg.norm(quat)
    if quat[0] < 0:
        quat = -quat
    return pos, quat


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain Python values only; any other global is refused."""

    ALLOWED: ClassVar[set[tuple[str, str]]] = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a DexFuncGrasp pickle")
        return super().find_class(module, name)


def read_sidecar_pickle(path: Path) -> dict[str, Any] | None:
    """The sibling ``.pkl``'s object name and 28 robot hand keypoints (mm -> m), if it exists and reads."""
    if not path.is_file():
        return None
    try:
        data = _NumpyOnlyUnpickler(io.BytesIO(path.read_bytes())).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise DexFuncGraspError(f"{path}: cannot read the DexFuncGrasp pickle: {exc}") from None
    if not isinstance(data, tuple) or len(data) < 4:
        return None
    keypoints = np.asarray(data[3], dtype=np.float64)
    out: dict[str, Any] = {"object_name": str(data[2])}
    if keypoints.ndim == 2 and keypoints.shape[1] == 3 and np.all(np.isfinite(keypoints)):
        out["hand_keypoints_m"] = (keypoints / 1000.0).tolist()
    return out


def grasp_record(
    g: GraspItGrasp, hand_joint_names: list[str], rel_path: str, file_sha: str
) -> dict[str, Any]:
    """The grasp record (see :mod:`annotation_db.queries`) for one parsed file."""
    missing = [n for n in DFG_JOINT_ORDER if n not in hand_joint_names]
    if missing:
        raise UserError(
            f"the hand has no joints {missing[:4]}...: DexFuncGrasp grasps need the Shadow hand (rh_*)"
        )
    values = dict(zip(DFG_JOINT_ORDER, g.dof_values.tolist()))
    pos, quat = hand_pose_in_object(g)
    meta: dict[str, Any] = {
        "dexfuncgrasp": {
            "file": rel_path,
            "robot_file": g.robot_file,
            "dof_order": DFG_JOINT_ORDER,
            "dof_values": g.dof_values.tolist(),
            "hand_transform_world": {"quat_wxyz": g.hand_quat_wxyz.tolist(), "pos_m": g.hand_pos_m.tolist()},
            "object_transform_world": {
                "quat_wxyz": g.object_quat_wxyz.tolist(),
                "pos_m": g.object_pos_m.tolist(),
            },
        }
    }
    side = read_sidecar_pickle(g.path.with_suffix(".pkl"))
    if side:
        meta["dexfuncgrasp"]["pickle"] = side
    return {
        "object": g.object_name,
        "base_pos": pos,
        "base_quat_wxyz": quat,
        "pose_frame": POSE_FRAME,
        "joint_names": list(hand_joint_names),
        "joint_values": np.array([values.get(n, 0.0) for n in hand_joint_names]),
        "actuator_names": [],
        "actuator_values": np.zeros(0),
        "status": "imported",
        "source": SOURCE,
        "source_ref": f"{rel_path}@{file_sha}",
        "meta": meta,
    }


def import_dexfuncgrasp(
    session: Session, folder: str | Path, hand: str = "shadow", actor: User | None = None
) -> ImportResult:
    """Import every DexFuncGrasp GraspIt XML under ``folder`` for ``hand`` (in the caller's one transaction).

    Objects that are not in the database yet are registered (category from the GraspIt object path, no mesh).
    Files already imported (same path and checksum) are skipped, as are XML files that are not GraspIt worlds.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise NotFoundError(f"not a folder: {folder}")
    hand_row = queries.get_hand(session, hand)
    files = sorted(p for p in folder.rglob("*.xml") if p.is_file())
    if not files:
        raise DexFuncGraspError(f"no .xml files under {folder}")
    result = ImportResult()
    for path in files:
        rel = path.relative_to(folder).as_posix()
        parsed = parse_graspit_xml(path)
        if parsed is None:
            result.skipped.append((rel, "not a GraspIt world file"))
            continue
        sha = sha256_bytes(path.read_bytes())
        record = grasp_record(parsed, list(hand_row.joint_names), rel, sha)
        exists = session.scalar(
            sa.select(Grasp.id).where(Grasp.source == SOURCE, Grasp.source_ref == record["source_ref"])
        )
        if exists is not None:
            result.skipped.append((rel, f"already imported as grasp {exists}"))
            continue
        if session.scalar(sa.select(GraspObject.id).where(GraspObject.name == parsed.object_name)) is None:
            queries.register_object(
                session,
                parsed.object_name,
                parsed.category,
                meta={"source": SOURCE, "graspit_file": rel},
                actor=actor,
            )
            result.objects_created.append(parsed.object_name)
        record["hand"] = hand
        grasp = queries.add_grasp(session, record, annotator=actor)
        result.imported.append(grasp.id)
    queries.audit(
        session,
        actor,
        "import.dexfuncgrasp",
        "hand",
        hand_row.id,
        {"folder": str(folder), "imported": len(result.imported), "skipped": len(result.skipped)},
    )
    return result
