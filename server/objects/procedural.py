"""Procedural meshes for the bundled objects: the paper's categories bottle, mug, drill, spray bottle, flashlight.

Each generator returns a :class:`ProceduralObject`: a visual mesh, its convex collision parts (emitted directly: the
body cylinder, the wall sectors, the handle segments, ... so no convex decomposition is needed), the mass and the
functional parts (the paper's functional grasp regions: a mug's handle, a drill's trigger, a flashlight's button) as
axis-aligned boxes. Everything in metres, z up. Conventions shared by all objects (see ``docs/objects.md``): the
origin is the *bottom centre* (centre of the bounding box's bottom face, z = 0 on the table), the functional side
faces +x (the mug's handle, the drill's chuck, the sprayer's nozzle and trigger, the flashlight's button).

Geometry is plain trimesh (revolutions, cylinders, boxes, swept tubes); no booleans. Where parts overlap (drill,
spray bottle, flashlight) mass properties are integrated over the *union* of the convex parts on a grid
(:func:`union_mass_properties`), so overlaps are not counted twice.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from server.objects.description import FunctionalRegion
from server.objects.massprops import MassProperties, mass_properties

SECTIONS = 24  # segments around revolved shapes (visual and collision use the same, so they coincide)


@dataclass
class ProceduralObject:
    """A generated object before it is written to ``assets/objects/<name>/``."""

    name: str
    category: str
    description: str
    visual: trimesh.Trimesh
    parts: list[trimesh.Trimesh]
    mass: float
    functional: dict[str, FunctionalRegion] = field(default_factory=dict)
    mass_from: str = "mesh"  # "mesh": the watertight visual; "collision_parts": the union of the convex parts

    def mass_properties(self) -> MassProperties:
        """Centre of mass, inertia (about it) and radius for :attr:`mass` (kg), metres."""
        if self.mass_from == "mesh":
            return mass_properties(self.visual, mass=self.mass)
        return union_mass_properties(self.parts, self.mass, surface_points=self.visual.vertices)


# ----------------------------------------------------------------------------------------------- primitives


def _circle(radius: float, z: float, n: int = SECTIONS) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)])


def revolved(profile: list[tuple[float, float]], sections: int = SECTIONS) -> trimesh.Trimesh:
    """Closed solid of revolution about z from a ``(r, z)`` profile that starts and ends on the axis."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=float), sections=sections)
    mesh.merge_vertices()
    return mesh


def revolved_hull(profile: list[tuple[float, float]], sections: int = SECTIONS) -> trimesh.Trimesh:
    """Convex part: the hull of a revolved ``(r, z)`` profile slice (rings at each profile point)."""
    pts = [np.zeros((1, 3)) + [0, 0, z] if r == 0 else _circle(r, z, sections) for r, z in profile]
    return trimesh.convex.convex_hull(np.vstack(pts))


def box(center: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    """Axis-aligned box with full side lengths ``extents`` at ``center``."""
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def cylinder_x(x0: float, x1: float, radius: float, y: float, z: float, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Cylinder along +x from ``x0`` to ``x1`` at height ``z``."""
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.column_stack([np.zeros(sections), y + radius * np.cos(a), z + radius * np.sin(a)])
    return trimesh.convex.convex_hull(np.vstack([ring + [x0, 0, 0], ring + [x1, 0, 0]]))


def cylinder_z(z0: float, z1: float, radius: float, x: float = 0.0, y: float = 0.0,
               sections: int = SECTIONS) -> trimesh.Trimesh:
    """Cylinder along +z from ``z0`` to ``z1`` centred on ``(x, y)``."""
    return trimesh.convex.convex_hull(np.vstack([_circle(radius, z0, sections), _circle(radius, z1, sections)])
                                      + [x, y, 0.0])


def _tube_rings(path: np.ndarray, radius: float, sides: int) -> np.ndarray:
    """Cross-section circles ``(n, sides, 3)`` of a tube of ``radius`` swept along the planar ``path (n,3)``."""
    path = np.asarray(path, dtype=float)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = np.array([0.0, 1.0, 0.0])
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    rings = []
    for p, t in zip(path, tangents):
        u = np.cross(t, ref)
        u /= np.linalg.norm(u)
        w = np.cross(t, u)
        rings.append(p + radius * (np.outer(np.cos(a), u) + np.outer(np.sin(a), w)))
    return np.asarray(rings)


def tube(path: np.ndarray, radius: float, sides: int = 12) -> trimesh.Trimesh:
    """Closed tube of circular cross-section swept along ``path (n,3)`` (planar, no sharp turns), capped ends."""
    path = np.asarray(path, dtype=float)
    n = len(path)
    rings = _tube_rings(path, radius, sides)
    verts = np.vstack([rings.reshape(-1, 3), path[0], path[-1]])
    faces = []
    for i in range(n - 1):
        for j in range(sides):
            a0, a1 = i * sides + j, i * sides + (j + 1) % sides
            b0, b1 = a0 + sides, a1 + sides
            faces += [[a0, a1, b1], [a0, b1, b0]]
    c0, c1 = n * sides, n * sides + 1
    last = (n - 1) * sides
    for j in range(sides):
        faces.append([c0, (j + 1) % sides, j])
        faces.append([c1, last + j, last + (j + 1) % sides])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=False)
    trimesh.repair.fix_normals(mesh)
    return mesh


def tube_segments(path: np.ndarray, radius: float, segments: int, sides: int = 12) -> list[trimesh.Trimesh]:
    """Convex parts of a swept tube: the hull of each run of consecutive cross-section rings."""
    rings = _tube_rings(path, radius, sides)
    bounds = np.linspace(0, len(rings) - 1, segments + 1).round().astype(int)
    return [trimesh.convex.convex_hull(rings[i0:i1 + 1].reshape(-1, 3)) for i0, i1 in itertools.pairwise(bounds)]


def annular_sector(r_in: float, r_out: float, a0: float, a1: float, z0: float, z1: float,
                   arc_points: int = 3) -> trimesh.Trimesh:
    """Convex part of a cylindrical wall: the hull of the sector ``r in [r_in, r_out], angle in [a0, a1]``."""
    a = np.linspace(a0, a1, arc_points)
    pts = []
    for r in (r_in, r_out):
        for z in (z0, z1):
            pts.append(np.column_stack([r * np.cos(a), r * np.sin(a), np.full(arc_points, z)]))
    return trimesh.convex.convex_hull(np.vstack(pts))


def region(name: str, lo: ArrayLike, hi: ArrayLike, description: str) -> FunctionalRegion:
    """A functional box from its corners ``lo``/``hi`` (object frame, metres)."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    return FunctionalRegion(name=name, center=(lo_a + hi_a) / 2, half_extents=(hi_a - lo_a) / 2,
                            description=description)


def region_around(name: str, mesh: trimesh.Trimesh, description: str, pad: float = 0.002) -> FunctionalRegion:
    """A functional box around ``mesh``'s bounding box, ``pad`` m larger on every side."""
    return region(name, mesh.bounds[0] - pad, mesh.bounds[1] + pad, description)


def union_mass_properties(parts: list[trimesh.Trimesh], mass: float, spacing: float = 1.5e-3,
                          surface_points: np.ndarray | None = None) -> MassProperties:
    """Mass properties of the union of convex ``parts`` (uniform density) integrated on a ``spacing`` grid.

    Each grid cell centre inside any part (half-space test on the part's faces) carries ``mass / n_inside``; cell
    self-inertia (``h^2 / 6`` per axis) is added. Overlaps count once.
    """
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    axes = [np.arange(lo[i] + spacing / 2, hi[i], spacing) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.zeros(len(grid), dtype=bool)
    for part in parts:
        in_box = np.all((grid >= part.bounds[0]) & (grid <= part.bounds[1]), axis=1) & ~inside
        idx = np.nonzero(in_box)[0]
        if idx.size == 0:
            continue
        normals = part.face_normals
        offsets = np.einsum("ij,ij->i", normals, part.triangles[:, 0])
        ok = np.all(grid[idx] @ normals.T <= offsets + 1e-12, axis=1)
        inside[idx[ok]] = True
    pts = grid[inside]
    n = len(pts)
    com = pts.mean(axis=0)
    r = pts - com
    cell = mass / n
    inertia = cell * (np.eye(3) * np.sum(r * r) - r.T @ r) + np.eye(3) * mass * spacing**2 / 6.0
    volume = n * spacing**3
    surf = pts if surface_points is None else np.asarray(surface_points, float)
    radius = float(np.max(np.linalg.norm(surf - com, axis=1)))
    return MassProperties(mass=float(mass), com=com, inertia=0.5 * (inertia + inertia.T), volume=volume,
                          radius=radius, source="collision_parts")


def _concat(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return cast(trimesh.Trimesh, trimesh.util.concatenate(meshes))  # Trimesh in, Trimesh out


# ----------------------------------------------------------------------------------------------- categories


def bottle(name: str, radius: float, height: float, mass: float) -> ProceduralObject:
    """A drinks bottle: body, shoulder, neck and a screw cap (functional part ``cap``)."""
    r, h = radius, height
    rn = max(0.011, 0.4 * r)  # neck
    rc = rn + 0.0015  # cap
    z_body, z_neck, z_cap = 0.62 * h, 0.82 * h, 0.91 * h
    bevel = 0.004
    profile = [(0.0, 0.0), (r - bevel, 0.0), (r, bevel), (r, z_body), (0.85 * r, z_body + 0.35 * (z_neck - z_body)),
               (0.6 * r, z_body + 0.7 * (z_neck - z_body)), (rn, z_neck), (rn, z_cap), (rc, z_cap), (rc, h), (0.0, h)]
    visual = revolved(profile)
    parts = [
        revolved_hull(profile[0:4]),
        revolved_hull(profile[3:7]),
        revolved_hull([(rn, z_neck), (rn, z_cap)]),
        revolved_hull([(rc, z_cap), (rc, h)]),
    ]
    functional = {"cap": region("cap", [-rc, -rc, z_cap], [rc, rc, h], "screw cap: twist/pinch grasp")}
    return ProceduralObject(name, "bottle", f"drinks bottle, {2 * r * 100:.1f} cm x {h * 100:.0f} cm", visual,
                            parts, mass, functional)


def mug(name: str, radius: float, height: float, mass: float, wall: float = 0.004) -> ProceduralObject:
    """A mug: open cylindrical cup (wall ``wall`` m, bottom 6 mm) with a D-shaped handle at +x (``handle``)."""
    R, H, t, tb = radius, height, wall, 0.006
    cup = revolved([(0.0, 0.0), (R, 0.0), (R, H), (R - t, H), (R - t, tb), (0.0, tb)])
    rt = 0.0055  # handle tube radius
    ax, az, zc = 0.026 + 0.1 * R, 0.3 * H, 0.55 * H
    theta = np.linspace(-np.pi / 2, np.pi / 2, 13)
    path = np.column_stack([R - 0.0025 + ax * np.cos(theta), np.zeros_like(theta), zc + az * np.sin(theta)])
    handle = tube(path, rt)
    visual = _concat([cup, handle])
    n_wall = 16
    angles = np.linspace(0.0, 2 * np.pi, n_wall + 1)
    parts = [revolved_hull([(0.0, 0.0), (R, 0.0), (R, tb), (0.0, tb)])]
    parts += [annular_sector(R - t, R, a0, a1, tb, H) for a0, a1 in itertools.pairwise(angles)]
    parts += tube_segments(path, rt, segments=6)
    functional = {"handle": region_around("handle", handle, "handle: hook or pinch grasp through the loop")}
    return ProceduralObject(name, "mug", f"mug with handle, {2 * R * 100:.1f} cm x {H * 100:.1f} cm", visual,
                            parts, mass, functional)


def drill(name: str, size: float, mass: float) -> ProceduralObject:
    """A cordless drill: motor body and chuck along +x, pistol handle, battery base, trigger (``trigger``)."""
    s = size
    rb, hb = 0.028 * s, 0.042 * s  # body radius, battery height
    x_back, x_front = -0.075 * s, 0.095 * s
    handle_x = (-0.045 * s, -0.005 * s)
    hy = 0.034 * s
    z_handle_top = hb + 0.11 * s
    zb = z_handle_top + 0.5 * rb
    battery = box((-0.03 * s, 0.0, hb / 2), (0.09 * s, 0.072 * s, hb))
    handle = box(((handle_x[0] + handle_x[1]) / 2, 0.0, (hb + z_handle_top) / 2),
                 (handle_x[1] - handle_x[0], hy, z_handle_top - hb + 0.004))
    body = cylinder_x(x_back, x_front, rb, 0.0, zb)
    collar = cylinder_x(x_front, x_front + 0.02 * s, 0.6 * rb, 0.0, zb)
    chuck = cylinder_x(x_front + 0.02 * s, x_front + 0.055 * s, 0.45 * rb, 0.0, zb)
    tw, th = 0.012 * s, 0.026 * s
    z_trig_top = zb - 0.85 * rb
    trigger = box((handle_x[1] + tw / 2 - 0.002, 0.0, z_trig_top - th / 2), (tw, 0.014 * s, th))
    parts = [battery, handle, body, collar, chuck, trigger]
    functional = {
        "trigger": region_around("trigger", trigger, "trigger: index-finger press while the hand holds the handle",
                                 pad=0.001),
        "handle": region_around("handle", handle, "pistol grip: power grasp", pad=0.001),
    }
    return ProceduralObject(name, "drill", f"cordless drill, {100 * (x_front + 0.055 * s - x_back):.0f} cm long",
                            _concat(parts), parts, mass, functional, mass_from="collision_parts")


def spray_bottle(name: str, size: float, mass: float) -> ProceduralObject:
    """A trigger spray bottle: round body, neck, sprayer head with nozzle at +x and a trigger below it."""
    s = size
    r, h_body = 0.036 * s, 0.15 * s
    rn = 0.014 * s
    z_neck0, z_neck1 = h_body + 0.012 * s, h_body + 0.03 * s
    body_profile = [(0.0, 0.0), (r - 0.004, 0.0), (r, 0.004), (r, h_body), (0.7 * r, h_body + 0.008 * s),
                    (rn, z_neck0)]
    visual_body = revolved([*body_profile, (rn, z_neck1), (0.0, z_neck1)])
    head_x = (-0.022 * s, 0.05 * s)
    head_z = (z_neck1, z_neck1 + 0.042 * s)
    head = box(((head_x[0] + head_x[1]) / 2, 0.0, sum(head_z) / 2), (head_x[1] - head_x[0], 0.03 * s,
                                                                     head_z[1] - head_z[0]))
    nozzle = cylinder_x(head_x[1], head_x[1] + 0.012 * s, 0.006 * s, 0.0, head_z[1] - 0.012 * s, sections=12)
    tx = head_x[1] - 0.012 * s
    trigger = box((tx, 0.0, head_z[0] - 0.02 * s), (0.01 * s, 0.018 * s, 0.04 * s))
    parts = [revolved_hull(body_profile[0:4]), revolved_hull(body_profile[3:6]),
             revolved_hull([(rn, z_neck0 - 0.002), (rn, z_neck1)]), head, nozzle, trigger]
    functional = {
        "trigger": region_around("trigger", trigger, "spray trigger: index (and middle) finger pull", pad=0.001),
        "nozzle": region_around("nozzle", nozzle, "nozzle: points the spray; keep fingers off", pad=0.001),
    }
    return ProceduralObject(name, "spray_bottle", f"trigger spray bottle, {100 * head_z[1]:.0f} cm tall",
                            _concat([visual_body, head, nozzle, trigger]), parts, mass, functional,
                            mass_from="collision_parts")


def flashlight(name: str, radius: float, length: float, head_radius: float, mass: float) -> ProceduralObject:
    """A flashlight standing on its tail: grip tube, flared head with lens at the top, side button at +x."""
    rb, L, rh = radius, length, head_radius
    z_grip, z_head = 0.68 * L, 0.82 * L
    profile = [(0.0, 0.0), (rb - 0.002, 0.0), (rb, 0.002), (rb, z_grip), (rh, z_head), (rh, L), (0.0, L)]
    body = revolved(profile)
    bz = 0.55 * L
    button = box((rb + 0.0015, 0.0, bz), (0.006, 0.01, 0.014))
    parts = [revolved_hull(profile[0:4]), revolved_hull(profile[3:5]), revolved_hull(profile[4:7]), button]
    functional = {
        "button": region_around("button", button, "power button: thumb press while the hand holds the grip", pad=0.001),
        "head": region("head", [-rh, -rh, z_head], [rh, rh, L], "lens end: keep fingers off the beam"),
    }
    return ProceduralObject(name, "flashlight", f"flashlight, {100 * L:.0f} cm long", _concat([body, button]),
                            parts, mass, functional, mass_from="collision_parts")


def _ellipse_prism_x(x0: float, x1: float, ry: float, rz: float, z: float, sections: int = 16) -> trimesh.Trimesh:
    """Convex part: a prism along +x from ``x0`` to ``x1`` with an elliptical cross-section (half-axes ``ry``,
    ``rz``) centred at height ``z``."""
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.column_stack([np.zeros(sections), ry * np.cos(a), z + rz * np.sin(a)])
    return trimesh.convex.convex_hull(np.vstack([ring + [x0, 0, 0], ring + [x1, 0, 0]]))


def knife(name: str, handle_length: float, handle_width: float, blade_length: float, blade_width: float,
          mass: float, blade_thickness: float = 0.002) -> ProceduralObject:
    """A kitchen knife lying flat: an elliptical handle along x ending at x = 0 (``handle``), a flat blade along +x
    (``blade``) with a straight spine at +y and the edge curving up to the tip."""
    hl, hw = handle_length, handle_width
    hz = 0.8 * hw / 2  # handle half-height: flatter than wide
    zc = hz
    handle = _ellipse_prism_x(-hl, 0.0, hw / 2, hz, zc)
    t = np.linspace(0.0, 1.0, 7)
    spine_y = hw / 2 - 0.002
    edge = np.column_stack([blade_length * t, spine_y - blade_width * (1.0 - t**2)])
    outline = np.vstack([edge, [[0.0, spine_y]], [[blade_length, spine_y]]])
    pts = [np.column_stack([outline, np.full(len(outline), zc + s * blade_thickness / 2)]) for s in (-1, 1)]
    blade = trimesh.convex.convex_hull(np.vstack(pts))
    parts = [handle, blade]
    functional = {
        "handle": region_around("handle", handle, "handle: power grasp, the blade pointing away", pad=0.001),
        "blade": region_around("blade", blade, "blade: keep fingers off the edge", pad=0.001),
    }
    return ProceduralObject(name, "knife", f"kitchen knife, {100 * (hl + blade_length):.0f} cm long",
                            _concat(parts), parts, mass, functional, mass_from="collision_parts")


def hammer(name: str, handle_length: float, handle_radius: float, head_length: float, head_size: float,
           mass: float) -> ProceduralObject:
    """A hammer lying on its side: a round handle along +x (``handle``) and a square head across it (along y) at
    the +x end (``head``)."""
    r, hs = handle_radius, head_size
    zc = max(r, hs / 2)
    handle = cylinder_x(0.0, handle_length - 0.5 * hs, r, 0.0, zc, sections=16)
    head = box((handle_length - hs / 2, 0.0, zc), (hs, head_length, hs))
    parts = [handle, head]
    functional = {
        "handle": region_around("handle", handle, "handle: power grasp near its end", pad=0.001),
        "head": region_around("head", head, "head: strikes; keep fingers off", pad=0.001),
    }
    return ProceduralObject(name, "hammer", f"hammer, {100 * handle_length:.0f} cm long", _concat(parts), parts,
                            mass, functional, mass_from="collision_parts")


def spatula(name: str, handle_length: float, handle_radius: float, blade_length: float, blade_width: float,
            mass: float, blade_thickness: float = 0.003) -> ProceduralObject:
    """A kitchen spatula (turner) lying flat: a round handle along x ending at x = 0 (``handle``), a flat blade at +x
    (``blade``) at the handle's height."""
    r = handle_radius
    zc = r
    handle = cylinder_x(-handle_length, 0.0, r, 0.0, zc, sections=16)
    neck = box((0.01, 0.0, zc), (0.02, 0.012, blade_thickness))
    blade = box((0.02 + blade_length / 2, 0.0, zc), (blade_length, blade_width, blade_thickness))
    parts = [handle, neck, blade]
    functional = {
        "handle": region_around("handle", handle, "handle: power grasp, the blade pointing away", pad=0.001),
        "blade": region_around("blade", blade, "blade: turns food; keep fingers off", pad=0.001),
    }
    return ProceduralObject(name, "spatula", f"spatula, {100 * (handle_length + 0.02 + blade_length):.0f} cm long",
                            _concat(parts), parts, mass, functional, mass_from="collision_parts")


def bundled_catalog() -> list[ProceduralObject]:
    """Every bundled object: two or more sizes per category (sizes from real objects)."""
    return [
        bottle("bottle_small", radius=0.032, height=0.20, mass=0.30),
        bottle("bottle_large", radius=0.040, height=0.25, mass=0.55),
        mug("mug_small", radius=0.040, height=0.095, mass=0.30),
        mug("mug_large", radius=0.046, height=0.110, mass=0.40),
        drill("drill_small", size=1.0, mass=1.1),
        drill("drill_large", size=1.18, mass=1.6),
        spray_bottle("spray_bottle_small", size=1.0, mass=0.35),
        spray_bottle("spray_bottle_large", size=1.2, mass=0.60),
        flashlight("flashlight_small", radius=0.013, length=0.15, head_radius=0.017, mass=0.15),
        flashlight("flashlight_large", radius=0.019, length=0.25, head_radius=0.030, mass=0.40),
    ]
