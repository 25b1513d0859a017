"""Triangle meshes of a compiled MuJoCo model's geoms, for drawing.

Every geom becomes a ``GeomMesh``: vertices in the geom's own frame (metres) and triangle faces, plus the body it
hangs on and its fixed pose in that body's frame (``model.geom_pos`` / ``model.geom_quat``). Mesh geoms use the
*compiled* ``model.mesh_vert`` / ``model.mesh_face``: MuJoCo recentres a mesh on its centre of mass and principal
axes and moves the geom's pose to compensate, so the file's own vertices would be drawn in the wrong place.
Primitives (sphere, capsule, cylinder, box, ellipsoid) are tessellated from ``model.geom_size``; planes become a
finite square. Posing a body frame with ``data.xpos`` / ``data.xquat`` then places its geoms exactly where the
simulation (and so the contact and force-closure computation) has them.

Public: :class:`GeomMesh`, :func:`geom_meshes`, :func:`body_poses`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

_PLANE_HALF_SIZE = 0.5  # metres, drawn extent of an infinite plane


@dataclass(frozen=True)
class GeomMesh:
    """One geom, ready to draw: ``vertices (v,3)`` metres in the geom frame, ``faces (f,3)`` int32, ``body_id``
    (the MuJoCo body it is fixed to), ``pos (3,)`` / ``quat_wxyz (4,)`` of the geom in that body's frame, ``rgba``
    (4,) in 0..1, ``group`` (MuJoCo visual group: 0-2 visual, 3 collision by the scene's convention)."""

    geom_id: int
    name: str
    body_id: int
    vertices: np.ndarray
    faces: np.ndarray
    pos: np.ndarray
    quat_wxyz: np.ndarray
    rgba: np.ndarray
    group: int


def _primitive(gtype: int, size: np.ndarray) -> trimesh.Trimesh | None:
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=float(size[0]))
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        # MuJoCo: radius size[0], half-length size[1] of the cylinder part, along the geom's z.
        return trimesh.creation.capsule(height=2.0 * float(size[1]), radius=float(size[0]), count=[12, 12])
    if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=float(size[0]), height=2.0 * float(size[1]), sections=24)
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * np.asarray(size[:3], dtype=float))
    if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        sphere.vertices = sphere.vertices * np.asarray(size[:3], dtype=float)
        return sphere
    if gtype == mujoco.mjtGeom.mjGEOM_PLANE:
        hx = float(size[0]) if size[0] > 0 else _PLANE_HALF_SIZE
        hy = float(size[1]) if size[1] > 0 else _PLANE_HALF_SIZE
        box = trimesh.creation.box(extents=[2 * hx, 2 * hy, 1e-3])
        box.apply_translation([0.0, 0.0, -5e-4])
        return box
    return None


def _mesh_arrays(model: mujoco.MjModel, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    vertices = np.asarray(model.mesh_vert[v0 : v0 + nv], dtype=np.float64).copy()
    faces = np.asarray(model.mesh_face[f0 : f0 + nf], dtype=np.int32).copy()
    return vertices, faces


def geom_meshes(model: mujoco.MjModel, geom_ids: np.ndarray | list[int] | None = None) -> list[GeomMesh]:
    """A :class:`GeomMesh` for each geom in ``geom_ids`` (default: every geom) that has a surface
    (height fields, SDFs and flex geoms are skipped)."""
    ids = range(model.ngeom) if geom_ids is None else [int(g) for g in geom_ids]
    out: list[GeomMesh] = []
    for g in ids:
        gtype = int(model.geom_type[g])
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            mesh_id = int(model.geom_dataid[g])
            if mesh_id < 0:
                continue
            vertices, faces = _mesh_arrays(model, mesh_id)
        else:
            tri = _primitive(gtype, np.asarray(model.geom_size[g]))
            if tri is None:
                continue
            vertices = np.asarray(tri.vertices, dtype=np.float64)
            faces = np.asarray(tri.faces, dtype=np.int32)
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        out.append(
            GeomMesh(
                geom_id=g,
                name=name,
                body_id=int(model.geom_bodyid[g]),
                vertices=vertices,
                faces=faces,
                pos=np.asarray(model.geom_pos[g], dtype=np.float64).copy(),
                quat_wxyz=np.asarray(model.geom_quat[g], dtype=np.float64).copy(),
                rgba=np.clip(np.asarray(model.geom_rgba[g], dtype=np.float64), 0.0, 1.0),
                group=int(model.geom_group[g]),
            )
        )
    return out


def body_poses(data: mujoco.MjData, body_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses of ``body_ids``: ``(pos (k,3) metres, quat_wxyz (k,4))`` from the last kinematics pass."""
    ids = np.asarray(body_ids, dtype=int)
    return np.array(data.xpos[ids]), np.array(data.xquat[ids])


def world_vertices(mesh: GeomMesh, body_pos: np.ndarray, body_quat: np.ndarray) -> np.ndarray:
    """``mesh``'s vertices in the world (metres) for its body at ``body_pos`` / ``body_quat`` (wxyz)."""
    Rb: np.ndarray = np.zeros(9)  # filled flat, then seen as 3 x 3
    mujoco.mju_quat2Mat(Rb, np.asarray(body_quat, dtype=np.float64))
    Rg: np.ndarray = np.zeros(9)
    mujoco.mju_quat2Mat(Rg, mesh.quat_wxyz)
    Rb, Rg = Rb.reshape(3, 3), Rg.reshape(3, 3)
    return (mesh.vertices @ Rg.T + mesh.pos) @ Rb.T + np.asarray(body_pos, dtype=np.float64)
