"""How an object becomes a MuJoCo body: one body, a visual mesh geom, one geom per convex collision part.

:func:`add_object_to_spec` is what the scene builder calls. The body carries the object's own mass properties
(explicit inertial: ``mass``, ``ipos = com``, full inertia about the centre of mass), so the geoms' densities never
matter. Mesh vertices go into the spec as data (``uservert``/``userface``, already multiplied by ``scale``): no file
paths, so the host spec's ``meshdir`` and asset dictionary are untouched.

Names, for ``body_name = "object"``: body ``object``, free joint ``object_free`` (when ``free``), meshes
``object_visual_mesh`` / ``object_collision_mesh_<i>``, geoms ``object_visual`` (group 2, no contacts) and
``object_collision_<i>`` (group 3, ``contype = conaffinity = 1``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import cast

import mujoco
import numpy as np
import trimesh

from server.objects.description import ObjectDescription
from server.objects.errors import ObjectError

VISUAL_GROUP = 2
COLLISION_GROUP = 3


@dataclass(frozen=True)
class ObjectElements:
    """The elements :func:`add_object_to_spec` created (MjSpec handles and their names)."""

    body: mujoco.MjsBody
    body_name: str
    joint_name: str | None
    visual_geom: str
    collision_geoms: tuple[str, ...]


@lru_cache(maxsize=256)
def _mesh_arrays_cached(path: str, mtime_ns: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = cast(trimesh.Trimesh, trimesh.load(path, process=False, force="mesh"))  # force="mesh": a Trimesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int32)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def mesh_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n,3) file units, faces (m,3) int32)`` of a stored mesh file, cached by path + mtime."""
    st = os.stat(path)
    return _mesh_arrays_cached(str(path), st.st_mtime_ns, st.st_size)


def _add_mesh(spec: mujoco.MjSpec, name: str, path: Path, scale: float, shell: bool) -> None:
    vertices, faces = mesh_arrays(path)
    mesh = spec.add_mesh(name=name)
    mesh.uservert = (vertices * scale).ravel()
    mesh.userface = faces.ravel()
    if shell:
        # visual scans are rarely closed: their inertia (used only to place the mesh frame) is taken as a shell
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL


def add_object_to_spec(
    spec: mujoco.MjSpec,
    obj: ObjectDescription,
    body_name: str = "object",
    free: bool = True,
    pos: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    quat_wxyz: np.ndarray | tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    parent: mujoco.MjsBody | None = None,
    visual: bool = True,
    friction: tuple[float, float, float] | None = None,
    condim: int | None = None,
) -> ObjectElements:
    """Add ``obj`` as body ``body_name`` under ``parent`` (default the world body) at ``pos``/``quat_wxyz``.

    ``free=True`` adds a free joint (``<body_name>_free``: qpos = position (3) + quaternion wxyz (4) of the object
    frame in the world). ``visual=False`` leaves out the visual geom (headless scenes). ``friction``/``condim``
    override MuJoCo's defaults on the collision geoms.
    """
    parent = spec.worldbody if parent is None else parent
    body = parent.add_body(name=body_name)
    body.pos = np.asarray(pos, dtype=float)
    body.quat = np.asarray(quat_wxyz, dtype=float)
    body.explicitinertial = True
    body.mass = float(obj.mass)
    body.ipos = np.asarray(obj.com, dtype=float)
    inertia = np.asarray(obj.inertia, dtype=float)
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    joint_name = None
    if free:
        joint_name = f"{body_name}_free"
        body.add_freejoint(name=joint_name)

    visual_geom = f"{body_name}_visual"
    if visual:
        mesh_name = f"{body_name}_visual_mesh"
        _add_mesh(spec, mesh_name, obj.visual_mesh, obj.scale, shell=True)
        body.add_geom(
            name=visual_geom, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, contype=0, conaffinity=0,
            group=VISUAL_GROUP, density=0.0, rgba=[0.85, 0.65, 0.45, 1.0],
        )
    collision: list[str] = []
    for i, part in enumerate(obj.collision_parts):
        mesh_name = f"{body_name}_collision_mesh_{i}"
        geom_name = f"{body_name}_collision_{i}"
        _add_mesh(spec, mesh_name, part, obj.scale, shell=False)
        geom = body.add_geom(
            name=geom_name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, contype=1, conaffinity=1,
            group=COLLISION_GROUP, density=0.0, rgba=[0.3, 0.5, 0.9, 0.5],
        )
        if friction is not None:
            geom.friction = np.asarray(friction, dtype=float)
        if condim is not None:
            geom.condim = int(condim)
        collision.append(geom_name)
    return ObjectElements(
        body=body, body_name=body_name, joint_name=joint_name, visual_geom=visual_geom if visual else "",
        collision_geoms=tuple(collision),
    )


def object_spec(
    obj: ObjectDescription, free: bool = True, floor: bool = True, height: float = 0.0, visual: bool = True
) -> mujoco.MjSpec:
    """A standalone spec: the object (body ``object``) ``height`` m above a ground plane (``floor`` geom at z = 0).

    The object frame's origin is placed so the object's lowest point is ``height`` above the plane.
    """
    spec = mujoco.MjSpec()
    spec.modelname = f"object_{obj.name}"
    spec.compiler.degree = False
    spec.option.timestep = 0.002
    if floor:
        spec.worldbody.add_geom(
            name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.05], rgba=[0.8, 0.8, 0.8, 1.0]
        )
    z = float(height) - float(obj.bounds[0, 2])
    add_object_to_spec(spec, obj, body_name="object", free=free, pos=(0.0, 0.0, z), visual=visual)
    return spec


def compile_object(obj: ObjectDescription, **kwargs) -> mujoco.MjModel:
    """Compile :func:`object_spec`; a MuJoCo compile error becomes an :class:`ObjectError` naming the object."""
    spec = object_spec(obj, **kwargs)
    try:
        return spec.compile()
    except ValueError as exc:
        raise ObjectError(f"object {obj.name!r} does not compile in MuJoCo: {exc}", code="bad_mjcf") from None
