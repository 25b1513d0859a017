"""Point clouds that condition the CVAE: the object's (its mesh, object frame, metres) and the hand's (its own
MJCF at rest, each point fixed in the body it lies on, so the torch FK poses it at any grasp).

Sampling is area-weighted over triangles with a seeded numpy generator: the same mesh and seed give the same points.
Nothing here needs torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import mujoco
import numpy as np

from server.errors import UserError
from server.robots.description import quat_to_matrix

__all__ = ["HandCloud", "hand_cloud", "object_cloud", "sample_triangles"]


def sample_triangles(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniformly on the surface of a triangle mesh (area-weighted), (n, 3)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        return np.repeat(vertices.mean(axis=0, keepdims=True), n, axis=0)
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def object_cloud(odesc, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points on an object's surface in its object frame (the frame grasp records use), metres.

    The visual mesh (scaled by the description's ``scale``) when it loads, else the collision parts together."""
    import trimesh

    rng = np.random.default_rng(seed)
    scale = float(getattr(odesc, "scale", 1.0) or 1.0)
    meshes: list[trimesh.Trimesh] = []
    paths = [odesc.visual_mesh] if getattr(odesc, "visual_mesh", None) else []
    paths += list(odesc.collision_parts)
    for path in paths:
        try:
            mesh = cast(trimesh.Trimesh, trimesh.load(str(path), force="mesh", process=False))  # force="mesh"
        except Exception:  # noqa: BLE001, S112 (a broken visual mesh: fall back to the collision parts)
            continue
        if len(getattr(mesh, "faces", [])):
            meshes.append(mesh)
            if path == paths[0] and getattr(odesc, "visual_mesh", None):
                break
    if not meshes:
        raise UserError(f"object {odesc.name!r}: no mesh to sample points from", code="object_mesh")
    mesh = cast(trimesh.Trimesh, trimesh.util.concatenate(meshes)) if len(meshes) > 1 else meshes[0]
    return sample_triangles(np.asarray(mesh.vertices, float) * scale, np.asarray(mesh.faces), n, rng)


@dataclass(frozen=True)
class HandCloud:
    """Points on a hand's collision surface: ``body`` (P,) body ids of the hand-alone model, ``local`` (P, 3) in
    those bodies' frames, ``rest`` (P, 3) at the rest pose in the palm frame (x distal, z dorsal), metres."""

    body: np.ndarray
    local: np.ndarray
    rest: np.ndarray


def _geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A geom's surface as (vertices, faces) in the geom's own frame."""
    import trimesh

    t = int(model.geom_type[g])
    size = model.geom_size[g]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_MESH:
        mid = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        return model.mesh_vert[va : va + vn].astype(float), model.mesh_face[fa : fa + fn].astype(int)
    if t == G.mjGEOM_BOX:
        m = trimesh.creation.box(extents=2 * size)
    elif t == G.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif t == G.mjGEOM_CAPSULE:
        m = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[12, 12])
    elif t == G.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=16)
    elif t == G.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.vertices = m.vertices * size
    else:
        return None
    return np.asarray(m.vertices, float), np.asarray(m.faces, int)


def hand_cloud(
    model: mujoco.MjModel, palm_body: str, palm_pos, palm_quat, n: int, seed: int = 0
) -> HandCloud:
    """``n`` points on a hand-alone model's collision geoms (every geom when none collides), area-weighted across
    geoms, each kept in its body's frame; ``rest`` is the cloud at ``qpos0`` in the palm frame."""

    rng = np.random.default_rng(seed)
    colliding = [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] > 0 and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]
    geoms = colliding or [g for g in range(model.ngeom) if model.geom_bodyid[g] > 0]
    verts, faces, owner = [], [], []
    offset = 0
    for g in geoms:
        vf = _geom_mesh(model, g)
        if vf is None:
            continue
        v, f = vf
        R = quat_to_matrix(model.geom_quat[g])
        verts.append(v @ R.T + model.geom_pos[g])
        faces.append(f + offset)
        owner.append(np.full(len(f), int(model.geom_bodyid[g])))
        offset += len(v)
    V, F, O = np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    local = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    body = O[idx]
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    world = np.einsum("pij,pj->pi", data.xmat[body].reshape(-1, 3, 3), local) + data.xpos[body]
    pb = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, palm_body)
    Rb = data.xmat[pb].reshape(3, 3)
    Rp = Rb @ quat_to_matrix(palm_quat)
    tp = data.xpos[pb] + Rb @ np.asarray(palm_pos, float)
    rest = (world - tp) @ Rp
    return HandCloud(body=body.astype(np.int64), local=local, rest=rest)
