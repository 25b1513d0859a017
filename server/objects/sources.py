"""Reading the geometry of an object out of a model file: MJCF (compiled by MuJoCo) or URDF (parsed here).

Both give a :class:`SourceGeometry`: the visual mesh, the collision parts the file brings (``None`` when it brings
none and a convex decomposition is needed), the mass the file states, all in the object body's / link's frame.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import mujoco
import numpy as np
import trimesh

from server.core.references import check_mjcf_references, confined_reference
from server.objects.errors import ObjectError
from server.objects.meshfiles import check_file, load_mesh


@dataclass
class SourceGeometry:
    """Geometry read from a file: ``visual`` mesh, ``parts`` (collision, or None), ``mass`` kg (or None)."""

    visual: trimesh.Trimesh
    parts: list[trimesh.Trimesh] | None
    mass: float | None
    kind: str
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------- MJCF


def mjcf_geom_mesh(model: mujoco.MjModel, g: int) -> trimesh.Trimesh | None:
    """Geom ``g`` as a triangle mesh in its body's frame (mesh geoms and the common primitives)."""
    gtype = model.geom_type[g]
    size = model.geom_size[g]
    if gtype == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        mesh = trimesh.Trimesh(model.mesh_vert[v0:v0 + nv].astype(float), model.mesh_face[f0:f0 + nf].astype(np.int64),
                               process=False)
    elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size)
    elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[16, 16])
    elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size)
    else:
        return None
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    transform = np.eye(4)
    transform[:3, :3] = rot.reshape(3, 3)
    transform[:3, 3] = model.geom_pos[g]
    mesh.apply_transform(transform)
    return mesh


def read_mjcf(path: Path, root: Path | None = None) -> SourceGeometry:
    """Compile an MJCF model and take its one object body: visual geoms (no contacts) and collision geoms.
    ``root``: an upload's folder; every file the MJCF names must lie inside it (checked before MuJoCo opens any,
    :func:`server.core.references.check_mjcf_references`)."""
    if root is not None:
        check_mjcf_references(path, root)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ObjectError(f"{path}: not a valid MJCF file ({exc})", code="bad_mjcf") from None
    base = Path(spec.modelfiledir or path.parent)
    meshdir = base / (spec.meshdir or "")
    for m in spec.meshes:
        if m.file:
            check_file(meshdir / m.file if not Path(m.file).is_absolute() else Path(m.file))
    try:
        model = spec.compile()
    except ValueError as exc:
        raise ObjectError(f"{path}: MuJoCo cannot compile it ({exc})", code="bad_mjcf") from None
    bodies = sorted({int(b) for b in model.geom_bodyid if b != 0})
    if not bodies:
        raise ObjectError(f"{path}: no body with geoms (the object must be a body, not world geoms)", code="bad_mjcf")
    if len(bodies) > 1:
        names = ", ".join(model.body(b).name or str(b) for b in bodies)
        raise ObjectError(f"{path}: {len(bodies)} bodies carry geoms ({names}); import one rigid object per file",
                          code="bad_mjcf")
    body = bodies[0]
    visual, parts, skipped = [], [], 0
    for g in np.nonzero(model.geom_bodyid == body)[0]:
        mesh = mjcf_geom_mesh(model, int(g))
        if mesh is None:
            skipped += 1
            continue
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            visual.append(mesh)
        else:
            parts.append(mesh)
    notes = [f"{skipped} geoms of unsupported type were skipped"] if skipped else []
    if not parts:
        raise ObjectError(f"{path}: the object body has no collision geom", code="bad_mjcf")
    if not visual:
        visual = [cast(trimesh.Trimesh, trimesh.util.concatenate(parts))]  # Trimesh parts in, a Trimesh out
        notes.append("the MJCF has no visual geom: the collision parts are the visual mesh")
    mass = float(model.body_mass[body])
    return SourceGeometry(cast(trimesh.Trimesh, trimesh.util.concatenate(visual)), parts, mass if mass > 0 else None, "mjcf", notes)


# ----------------------------------------------------------------------------------------------- URDF


def _floats(text: str | None, n: int, default: float, where: str) -> np.ndarray:
    if text is None:
        return np.full(n, default)
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        raise ObjectError(f"{where}: expected {n} numbers, got {text!r}", code="bad_urdf") from None
    if values.size == 1 and n == 3:
        values = np.repeat(values, 3)
    if values.size != n or not np.all(np.isfinite(values)):
        raise ObjectError(f"{where}: expected {n} numbers, got {text!r}", code="bad_urdf")
    return values


def _origin_matrix(element: ET.Element | None, where: str) -> np.ndarray:
    """URDF ``<origin xyz rpy>`` as a 4x4 transform (rpy: fixed-axis roll about x, pitch y, yaw z)."""
    transform = np.eye(4)
    if element is None:
        return transform
    xyz = _floats(element.get("xyz"), 3, 0.0, where)
    rpy = _floats(element.get("rpy"), 3, 0.0, where)
    transform[:3, :3] = trimesh.transformations.euler_matrix(rpy[0], rpy[1], rpy[2], axes="sxyz")[:3, :3]
    transform[:3, 3] = xyz
    return transform


def resolve_urdf_path(filename: str, urdf_dir: Path, root: Path | None = None) -> Path:
    """A URDF mesh reference as a local file: ``package://pkg/...`` and ``file://`` are stripped, then the path is
    tried relative to the URDF, then by basename next to it (absolute paths from another machine are common).
    ``root``: an upload's folder: absolute, ``file://`` and escaping references are refused (``outside_upload``)."""
    if root is not None:
        target = confined_reference(filename, urdf_dir, root, "URDF mesh")
        if target.is_file():
            return target
        raise ObjectError(f"URDF mesh {filename!r} not found in the upload", code="not_found")
    name = re.sub(r"^(package://[^/]+/|file://)", "", filename.strip())
    candidates = [Path(name)] if Path(name).is_absolute() else []
    candidates += [urdf_dir / name, urdf_dir / Path(name).name]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ObjectError(f"URDF mesh {filename!r} not found (looked in {urdf_dir})", code="not_found")


def _urdf_geometry(
    geometry: ET.Element | None, urdf_dir: Path, where: str, root: Path | None = None
) -> tuple[trimesh.Trimesh, str] | None:
    if geometry is None or len(geometry) == 0:
        return None
    shape = geometry[0]
    if shape.tag == "mesh":
        path = resolve_urdf_path(shape.get("filename", ""), urdf_dir, root)
        mesh = load_mesh(path)
        mesh.apply_scale(_floats(shape.get("scale"), 3, 1.0, where))
        return mesh, f"{path.resolve()}|{shape.get('scale', '1 1 1')}"
    if shape.tag == "box":
        return trimesh.creation.box(extents=_floats(shape.get("size"), 3, 0.0, where)), "box"
    if shape.tag == "cylinder":
        r, h = float(shape.get("radius", 0)), float(shape.get("length", 0))
        return trimesh.creation.cylinder(radius=r, height=h, sections=24), "cylinder"
    if shape.tag == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=float(shape.get("radius", 0))), "sphere"
    return None


def read_urdf(path: Path, root: Path | None = None) -> SourceGeometry:
    """The one link of a URDF that carries geometry: visual meshes and collision geometry in the link frame.
    ``root``: an upload's folder, the only place its meshes may come from (:func:`resolve_urdf_path`).

    A collision element that is the visual mesh itself (same file, scale and origin: the UniFucGrasp ``bottle.urdf``)
    brings no convex parts: the importer decomposes the mesh instead.
    """
    try:
        robot = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ObjectError(f"{path}: not valid URDF XML ({exc})", code="bad_urdf") from None
    if robot.tag != "robot":
        raise ObjectError(f"{path}: the root element is <{robot.tag}>, not <robot>", code="bad_urdf")
    links = [link for link in robot.findall("link") if link.find("visual") is not None or link.find("collision") is not None]
    if not links:
        raise ObjectError(f"{path}: no link with visual or collision geometry", code="bad_urdf")
    if len(links) > 1:
        names = ", ".join(link.get("name", "?") for link in links)
        raise ObjectError(f"{path}: {len(links)} links carry geometry ({names}); import one rigid object per file",
                          code="bad_urdf")
    link, urdf_dir, notes = links[0], path.parent, []
    visual, visual_keys, parts, same_as_visual = [], set(), [], 0
    for element in link.findall("visual"):
        where = f"{path} link {link.get('name')}"
        got = _urdf_geometry(element.find("geometry"), urdf_dir, where, root)
        if got is not None:
            transform = _origin_matrix(element.find("origin"), where)
            got[0].apply_transform(transform)
            visual.append(got[0])
            visual_keys.add((got[1], transform.tobytes()))
    for element in link.findall("collision"):
        where = f"{path} link {link.get('name')}"
        got = _urdf_geometry(element.find("geometry"), urdf_dir, where, root)
        if got is None:
            continue
        transform = _origin_matrix(element.find("origin"), where)
        if (got[1], transform.tobytes()) in visual_keys:
            same_as_visual += 1
            continue
        got[0].apply_transform(transform)
        parts.append(got[0])
    if not visual:
        if not parts:
            raise ObjectError(f"{path}: no readable visual or collision geometry", code="bad_urdf")
        visual = [cast(trimesh.Trimesh, trimesh.util.concatenate(parts))]  # Trimesh parts in, a Trimesh out
        notes.append("the URDF has no visual geometry: the collision geometry is the visual mesh")
    if same_as_visual and not parts:
        notes.append("the URDF collides with its visual mesh itself: convex parts come from a decomposition")
    mass_el = link.find("inertial/mass")
    mass = None
    if mass_el is not None:
        value = float(mass_el.get("value", "nan"))
        mass = value if np.isfinite(value) and value > 0 else None
    return SourceGeometry(cast(trimesh.Trimesh, trimesh.util.concatenate(visual)), parts or None, mass, "urdf", notes)
