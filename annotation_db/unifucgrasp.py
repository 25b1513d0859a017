"""Import of grasps in the UniFucGrasp release's training layout (``ufg import unifucgrasp DIR [--hand H]``).

Reads what :mod:`annotation_db.export.unifucgrasp` writes and what their ``HandDataset`` reads: every ``*.npy``
under ``DIR`` holding ``[{"obj_class", "obj_name", "hand_name", "rtj_length"}, {"rtj": (N, L)}]``, for their hands
``shadowhand_motor`` / ``inspire`` / ``hnu_hand`` (our ``shadow`` / ``inspire`` / ``hnu``). The files are object
arrays (pickles): they are read with a restricted unpickler that builds numpy arrays and plain values only.

Each row becomes a grasp of status ``imported``, ``source = "unifucgrasp"``, ``source_ref`` = relative path, row
index and the file's SHA-256 (the same row is never imported twice), in our conventions: the pose of their URDF's
root link is turned into our palm frame (``pose_frame = "palm"``, object frame, metres) and their joint values into
our hand's (by name for Shadow and HNU; fitted by fingertip position for Inspire, see
:mod:`server.robots.unifucgrasp`), the fingertip residual (mm) and the raw row kept in ``meta["unifucgrasp"]``.
Objects not in the database are registered with their ``obj_class`` as category and, when the folder has
``Obj_Data/<obj_class>/<obj_name>.obj``, that mesh (metres, scale 1).
"""

from __future__ import annotations

import io
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session
from tqdm import tqdm

from annotation_db import queries
from annotation_db.dexfuncgrasp import _NumpyOnlyUnpickler
from annotation_db.export.unifucgrasp import GRASPIT_FRAME, HANDS, MESH_ROOT, _mat, _quat
from annotation_db.filestore import FileStore, sha256_bytes
from annotation_db.models import Grasp, GraspObject, User
from server.errors import NotFoundError, UserError

SOURCE = "unifucgrasp"
OUR_HAND = {theirs: ours for ours, theirs in HANDS.items()}


class UniFucGraspImportError(UserError):
    """A UniFucGrasp file cannot be read."""

    code = "unifucgrasp"


@dataclass
class ImportResult:
    imported: list[int] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file or file#row, reason)
    objects_created: list[str] = field(default_factory=list)
    max_tip_residual_mm: float = 0.0


@dataclass(frozen=True)
class UfgFile:
    """One parsed ``.npy``: header fields and the rows cut to ``rtj_length``."""

    path: Path
    obj_class: str
    obj_name: str
    hand_name: str
    rows: np.ndarray  # (N, rtj_length) float64


def _load_npy(path: Path) -> Any:
    raw = path.read_bytes()
    fh = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(fh)
        read_header = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        _, _, dtype = read_header(fh)
    except ValueError as exc:
        raise UniFucGraspImportError(f"{path}: not a .npy file: {exc}") from None
    if not dtype.hasobject:
        return np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
    try:
        return _NumpyOnlyUnpickler(fh).load()
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is the file's fault
        raise UniFucGraspImportError(f"{path}: cannot read the UniFucGrasp file: {exc}") from None


def read_ufg_file(path: str | Path) -> UfgFile:
    """Parse one of their ``.npy`` files (see the module docstring); a clear error for anything else."""
    from server.robots.unifucgrasp import THEIR_HANDS

    path = Path(path)
    data = _load_npy(path)
    ok = isinstance(data, np.ndarray) and data.dtype == object and data.shape == (2,)
    header = data[0] if ok else None
    body = data[1] if ok else None
    if not (isinstance(header, dict) and isinstance(body, dict) and "rtj" in body):
        raise UniFucGraspImportError(
            f"{path}: expected [{{obj_class, obj_name, hand_name, rtj_length}}, {{'rtj': rows}}] "
            "(the UniFucGrasp HandDataset layout)"
        )
    missing = [k for k in ("obj_class", "obj_name", "hand_name") if k not in header]
    if missing:
        raise UniFucGraspImportError(f"{path}: the header lacks {missing}")
    hand_name = str(header["hand_name"])
    ours = OUR_HAND.get(hand_name)
    if ours is None:
        raise UniFucGraspImportError(
            f"{path}: hand_name {hand_name!r} is not one of UniFucGrasp's {sorted(OUR_HAND)}"
        )
    length = THEIR_HANDS[ours].rtj_length
    rows = np.asarray(body["rtj"], dtype=np.float64)
    if rows.ndim == 1 and rows.size:
        rows = rows[None, :]
    if rows.ndim != 2 or (rows.size and rows.shape[1] < length) or not np.all(np.isfinite(rows)):
        raise UniFucGraspImportError(
            f"{path}: rtj must be finite rows of at least {length} values for {hand_name}, got shape {rows.shape}"
        )
    stated = header.get("rtj_length", length)
    if int(stated) != length:
        raise UniFucGraspImportError(
            f"{path}: rtj_length {stated} for {hand_name} (their layout says {length})"
        )
    return UfgFile(path, str(header["obj_class"]), str(header["obj_name"]), hand_name, rows[:, :length])


def row_to_grasp(ours: str, row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One row (cut to ``rtj_length``) -> our palm pose (pos m, quat wxyz) in the object frame, our joint values
    (``bridge.our_joints`` order) and the fingertip residual (mm) of the joint conversion."""
    from server.robots.unifucgrasp import SHADOW_VIEW, bridge_for

    bridge = bridge_for(ours)
    their = bridge.their
    if their.quat_first_mm:
        R_root, t_root = _mat(row[:4]) @ SHADOW_VIEW, row[4:7] / 1000.0
    else:
        t_root, R_root = row[:3], _mat(row[3:7])
    T = bridge.root_in_palm
    R_palm = R_root @ T[:3, :3].T
    t_palm = t_root - R_palm @ T[:3, 3]
    chain = bridge.chain.joint_names
    q_theirs = np.zeros(len(chain))
    for k, name in enumerate(their.file_joint_order):
        q_theirs[chain.index(name)] = row[7 + k]
    conv = bridge.to_ours(q_theirs)
    return t_palm, _quat(R_palm), conv.values, conv.max_residual_mm


def ufg_files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*.npy") if p.is_file())


def hands_in_folder(folder: str | Path) -> list[str]:
    """Our names of the hands the folder's files hold (for registering them before an import)."""
    found = set()
    for path in ufg_files(Path(folder)):
        try:
            found.add(OUR_HAND[read_ufg_file(path).hand_name])
        except UniFucGraspImportError:
            continue
    return sorted(found)


def import_unifucgrasp(
    session: Session,
    folder: str | Path,
    hand: str | None = None,
    actor: User | None = None,
    store: FileStore | None = None,
    progress_bar: bool = False,
) -> ImportResult:
    """Import every UniFucGrasp ``.npy`` under ``folder`` (only ``hand``'s, ours: shadow/inspire/hnu, when given)
    in the caller's one transaction. Rows already imported (same file checksum and row) are skipped.
    ``progress_bar``: a tqdm bar over the files on stderr (Inspire rows are fitted, ~10-50 ms each)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NotFoundError(f"not a folder: {folder}")
    if hand is not None and hand not in HANDS:
        raise UniFucGraspImportError(
            f"--hand {hand!r}: UniFucGrasp has the hands {', '.join(sorted(HANDS))} (ours; theirs "
            "shadowhand_motor, inspire, hnu_hand)"
        )
    files = ufg_files(folder)
    if not files:
        raise UniFucGraspImportError(f"no .npy files under {folder}")
    result = ImportResult()
    hand_rows: dict[str, Any] = {}
    if progress_bar:
        files = tqdm(files, unit="file", file=sys.stderr, desc="import unifucgrasp")
    for path in files:
        rel = path.relative_to(folder).as_posix()
        parsed = read_ufg_file(path)
        ours = OUR_HAND[parsed.hand_name]
        if hand is not None and ours != hand:
            result.skipped.append((rel, f"hand {parsed.hand_name} (ours {ours}), not {hand}"))
            continue
        if ours not in hand_rows:
            hand_rows[ours] = queries.get_hand(session, ours)
        names = list(hand_rows[ours].joint_names)
        sha = sha256_bytes(path.read_bytes())
        _ensure_object(session, folder, parsed, actor, store, result)
        for i, row in enumerate(parsed.rows):
            ref = f"{rel}#{i}@{sha}"
            exists = session.scalar(
                sa.select(Grasp.id).where(Grasp.source == SOURCE, Grasp.source_ref == ref)
            )
            if exists is not None:
                result.skipped.append((f"{rel}#{i}", f"already imported as grasp {exists}"))
                continue
            pos, quat, q_ours, residual = row_to_grasp(ours, row)
            from server.robots.unifucgrasp import bridge_for

            by_name = dict(zip(bridge_for(ours).our_joints, q_ours.tolist()))
            record = {
                "hand": ours,
                "object": parsed.obj_name,
                "base_pos": pos,
                "base_quat_wxyz": quat,
                "pose_frame": "palm",
                "joint_names": names,
                "joint_values": np.array([by_name.get(n, 0.0) for n in names]),
                "actuator_names": [],
                "actuator_values": np.zeros(0),
                "status": "imported",
                "source": SOURCE,
                "source_ref": ref,
                "meta": {
                    "unifucgrasp": {
                        "file": rel,
                        "row": i,
                        "hand_name": parsed.hand_name,
                        "rtj": row.tolist(),
                        "tip_residual_mm": round(residual, 4),
                    }
                },
            }
            grasp = queries.add_grasp(session, record, annotator=actor)
            result.imported.append(grasp.id)
            result.max_tip_residual_mm = max(result.max_tip_residual_mm, residual)
    queries.audit(
        session,
        actor,
        "import.unifucgrasp",
        "hand",
        "" if hand is None or hand not in hand_rows else hand_rows[hand].id,
        {
            "folder": str(folder),
            "hand": hand,
            "imported": len(result.imported),
            "skipped": len(result.skipped),
        },
    )
    return result


def _ensure_object(session, folder: Path, parsed: UfgFile, actor, store, result: ImportResult) -> None:
    if session.scalar(sa.select(GraspObject.id).where(GraspObject.name == parsed.obj_name)) is not None:
        return
    mesh = None
    for base in (folder, *folder.parents[:2]):
        candidate = base / MESH_ROOT / parsed.obj_class / f"{parsed.obj_name}.obj"
        if candidate.is_file():
            mesh = candidate
            break
    queries.register_object(
        session,
        parsed.obj_name,
        parsed.obj_class,
        mesh=mesh if store is not None else None,
        mesh_name=mesh.name if mesh is not None and store is not None else None,
        store=store if mesh is not None else None,
        meta={"source": SOURCE, "file": parsed.path.relative_to(folder).as_posix()},
        actor=actor,
    )
    result.objects_created.append(parsed.obj_name)


__all__ = [
    "GRASPIT_FRAME",
    "SOURCE",
    "ImportResult",
    "UfgFile",
    "UniFucGraspImportError",
    "hands_in_folder",
    "import_unifucgrasp",
    "read_ufg_file",
    "row_to_grasp",
]
