"""A physical sanity check of an object: compile it, drop it onto a plane, see it come to rest.

The object (free joint, its own mass and inertia, convex collision parts) starts ``drop_height`` above a ground plane
with its frame upright and falls under gravity for ``duration`` seconds of simulated time. It is *at rest* when the
final linear speed is under ``max_speed`` m/s, the angular speed under ``max_angular_speed`` rad/s, and its lowest
collision point has neither sunk into the plane (more than ``max_penetration`` m) nor left the scene.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from server.objects.description import ObjectDescription
from server.objects.mjcf import compile_object


@dataclass(frozen=True)
class SettleResult:
    """Outcome of :func:`settle_on_plane` (metres, m/s, rad/s, seconds)."""

    at_rest: bool
    linear_speed: float
    angular_speed: float
    lowest_point: float
    com_height: float
    tilt_rad: float
    sim_time: float
    contacts: int

    def to_dict(self) -> dict:
        return asdict(self)


def lowest_collision_point(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Lowest world z over the vertices of the object's collision meshes (group 3), metres."""
    lowest = np.inf
    for g in range(model.ngeom):
        if model.geom_group[g] != 3 or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = model.geom_dataid[g]
        start, count = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        local = model.mesh_vert[start:start + count].astype(float)
        world = local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        lowest = min(lowest, float(world[:, 2].min()))
    return lowest


def settle_on_plane(
    obj: ObjectDescription,
    drop_height: float = 0.01,
    duration: float = 1.5,
    max_speed: float = 5e-3,
    max_angular_speed: float = 5e-2,
    max_penetration: float = 5e-3,
) -> SettleResult:
    """Drop ``obj`` onto a plane and report whether it comes to rest (see the module docstring)."""
    model = compile_object(obj, free=True, floor=True, height=drop_height, visual=False)
    data = mujoco.MjData(model)
    steps = round(duration / model.opt.timestep)
    mujoco.mj_forward(model, data)
    for _ in range(steps):
        mujoco.mj_step(model, data)
    body = model.body("object").id
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
    lowest = lowest_collision_point(model, data)
    z_axis = data.xmat[body].reshape(3, 3)[:, 2]
    tilt = float(np.arccos(np.clip(z_axis[2], -1.0, 1.0)))
    lin, ang = float(np.linalg.norm(vel[3:])), float(np.linalg.norm(vel[:3]))
    finite = bool(np.all(np.isfinite(data.qpos)))
    at_rest = finite and lin < max_speed and ang < max_angular_speed and -max_penetration < lowest < 0.05
    return SettleResult(
        at_rest=at_rest, linear_speed=lin, angular_speed=ang, lowest_point=lowest,
        com_height=float(data.xipos[body][2]), tilt_rad=tilt, sim_time=float(data.time), contacts=data.ncon,
    )
