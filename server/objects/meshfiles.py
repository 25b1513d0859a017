"""Reading and writing mesh files for the object library.

Reading: OBJ, STL, PLY, GLB (trimesh), with the file size checked against ``settings.max_upload_bytes`` *before* any
byte is read, and every failure turned into an :class:`ObjectError`. Writing: a plain, deterministic OBJ (vertices and
triangles only, 7 significant digits) that MuJoCo and viewers read; byte-identical for identical arrays.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import trimesh

from server.core.config import get_settings
from server.core.references import confined_resolver
from server.errors import UserError
from server.objects.errors import ObjectError

MESH_EXTENSIONS: tuple[str, ...] = (".obj", ".stl", ".ply", ".glb")
MJCF_EXTENSIONS: tuple[str, ...] = (".xml", ".mjcf")
URDF_EXTENSIONS: tuple[str, ...] = (".urdf",)


def check_file(path: Path, max_bytes: int | None = None) -> Path:
    """``path`` must be a readable regular file no larger than the cap (default ``settings.max_upload_bytes``)."""
    path = Path(path).expanduser()
    if not path.exists():
        raise ObjectError(f"{path}: no such file", code="not_found")
    if not path.is_file():
        raise ObjectError(f"{path}: not a regular file", code="unreadable")
    cap = get_settings().max_upload_bytes if max_bytes is None else max_bytes
    size = path.stat().st_size
    if size > cap:
        raise ObjectError(
            f"{path}: {size / 1e6:.1f} MB is over the {cap / 1e6:.0f} MB limit for object files "
            "(UFG_MAX_UPLOAD_BYTES); decimate the mesh first",
            code="too_large",
        )
    if size == 0:
        raise ObjectError(f"{path}: the file is empty (0 bytes)", code="empty_mesh")
    return path


def file_kind(path: Path) -> str:
    """``"mesh"``, ``"mjcf"`` or ``"urdf"`` from the extension; anything else is ``unknown_format``."""
    ext = Path(path).suffix.lower()
    if ext in MESH_EXTENSIONS:
        return "mesh"
    if ext in MJCF_EXTENSIONS:
        return "mjcf"
    if ext in URDF_EXTENSIONS:
        return "urdf"
    raise ObjectError(
        f"{path}: unknown file type {ext or '(no extension)'!r}: import a mesh ({', '.join(MESH_EXTENSIONS)}) "
        f"or a model ({', '.join(MJCF_EXTENSIONS + URDF_EXTENSIONS)})",
        code="unknown_format",
    )


def _as_trimesh(loaded: object, path: Path) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise ObjectError(f"{path}: the file holds no triangle mesh", code="empty_mesh")
        loaded = trimesh.util.concatenate(meshes)
    if not isinstance(loaded, trimesh.Trimesh):
        raise ObjectError(f"{path}: the file holds no triangle mesh (got {type(loaded).__name__})", code="empty_mesh")
    return loaded


def load_mesh(path: Path, max_bytes: int | None = None, root: Path | None = None) -> trimesh.Trimesh:
    """One triangle mesh from a mesh file (a multi-mesh GLB/OBJ is concatenated), *unprocessed* (as in the file).
    ``root``: an upload's folder, the only place files the mesh names (glTF buffers, OBJ materials) may come from."""
    path = check_file(path, max_bytes)
    file_kind(path)
    try:
        extra = {}
        if root is not None:
            extra["resolver"] = confined_resolver(path, root)
        loaded = trimesh.load(str(path), process=False, force=None, **extra)
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types on malformed files
        raise ObjectError(f"{path}: cannot read the mesh ({type(exc).__name__}: {exc})", code="unreadable") from None
    mesh = _as_trimesh(loaded, path)
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ObjectError(f"{path}: the mesh has no triangles", code="empty_mesh")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ObjectError(f"{path}: the mesh has NaN or infinite vertex coordinates", code="unreadable")
    return trimesh.Trimesh(vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces), process=False)


def load_parts(path: Path, max_bytes: int | None = None) -> list[trimesh.Trimesh]:
    """Convex parts from one file: each OBJ object/group (``o``/``g``) is a part, else each connected component."""
    path = check_file(path, max_bytes)
    file_kind(path)
    try:
        loaded = trimesh.load(str(path), process=False, split_object=True, group_material=False)
    except Exception as exc:  # noqa: BLE001 - as in load_mesh
        raise ObjectError(f"{path}: cannot read the mesh ({type(exc).__name__}: {exc})", code="unreadable") from None
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    else:
        # connected components need shared vertices: an STL repeats each triangle's corners (and an OBJ may), so
        # coincident ones are merged first, else every triangle would be a "part" of its own
        whole = _as_trimesh(loaded, path)
        whole.merge_vertices()
        parts = whole.split(only_watertight=False)
    parts = [trimesh.Trimesh(vertices=np.asarray(p.vertices, float), faces=np.asarray(p.faces), process=False)
             for p in parts if len(p.faces) >= 4]
    if not parts:
        raise ObjectError(f"{path}: no collision part with at least 4 triangles", code="empty_mesh")
    return parts


def obj_text(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> str:
    """Deterministic OBJ text: ``v x y z`` (7 significant digits) and 1-based ``f a b c`` lines."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    out = io.StringIO()
    if comment:
        for line in comment.splitlines():
            out.write(f"# {line}\n")
    for x, y, z in v:
        out.write(f"v {_num(x)} {_num(y)} {_num(z)}\n")
    for a, b, c in f + 1:
        out.write(f"f {a} {b} {c}\n")
    return out.getvalue()


def _num(x: float) -> str:
    s = f"{x:.7g}"
    return "0" if s in ("-0", "0") else s


def write_obj(path: Path, mesh: trimesh.Trimesh, comment: str = "") -> Path:
    """Write ``mesh`` as a plain OBJ (see :func:`obj_text`)."""
    path = Path(path)
    path.write_text(obj_text(mesh.vertices, mesh.faces, comment), encoding="ascii")
    return path
