"""Mesh repair before an object is stored: what can be fixed is fixed and counted, a hopeless mesh is refused.

Steps, in order: merge coincident vertices, drop duplicate faces (the same three vertices in any order: the UniFucGrasp
``bottle.obj`` has each face twice), drop degenerate (zero-area) faces, drop unused vertices, make the winding
consistent and the normals point outwards, fill small holes. A mesh is *refused* (``unrepairable``) when nothing is
left, when it is flat (its convex hull has no volume), when more than ``max_nonmanifold_fraction`` of its edges are
shared by three or more faces, or when most of its faces are loose fragments (a triangle soup). A mesh that is merely
not watertight (a scan with open holes) is kept: mass properties then come from its convex hull (see ``massprops``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from scipy.spatial import QhullError

from server.objects.errors import ObjectError


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_mesh` changed and what it found (counts of faces/vertices/edges)."""

    faces_in: int
    faces_out: int
    duplicate_faces: int
    degenerate_faces: int
    merged_vertices: int
    unused_vertices: int
    holes_filled: bool
    winding_fixed: bool
    boundary_edges: int
    nonmanifold_edges: int
    components: int
    watertight: bool

    def summary(self) -> str:
        """One line for the CLI: what was repaired and what is left."""
        fixes = []
        if self.duplicate_faces:
            fixes.append(f"{self.duplicate_faces} duplicate faces removed")
        if self.degenerate_faces:
            fixes.append(f"{self.degenerate_faces} degenerate faces removed")
        if self.merged_vertices:
            fixes.append(f"{self.merged_vertices} coincident vertices merged")
        if self.winding_fixed:
            fixes.append("winding made consistent")
        if self.holes_filled:
            fixes.append("holes filled")
        state = "watertight" if self.watertight else (
            f"not watertight ({self.boundary_edges} open edges, {self.nonmanifold_edges} non-manifold edges)"
        )
        return (", ".join(fixes) or "nothing to repair") + f"; {self.faces_out} faces, {state}"

    def to_dict(self) -> dict:
        return asdict(self)


def edge_use_counts(mesh: trimesh.Trimesh) -> np.ndarray:
    """How many faces use each unique undirected edge, ``(n_edges,)`` ints."""
    if len(mesh.faces) == 0:
        return np.zeros(0, dtype=int)
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return counts


def repair_mesh(
    mesh: trimesh.Trimesh,
    *,
    max_nonmanifold_fraction: float = 0.05,
    max_fragment_fraction: float = 0.25,
    what: str = "mesh",
) -> tuple[trimesh.Trimesh, RepairReport]:
    """Repair a copy of ``mesh`` (units unchanged) and report; raises ``empty_mesh``/``unrepairable``."""
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ObjectError(f"{what}: the mesh has no triangles", code="empty_mesh")
    m = trimesh.Trimesh(vertices=np.array(mesh.vertices, float), faces=np.array(mesh.faces), process=False)
    faces_in = len(m.faces)
    bad_index = (m.faces < 0) | (m.faces >= len(m.vertices))
    if bad_index.any():
        raise ObjectError(f"{what}: faces refer to vertices that do not exist", code="unrepairable")

    n_vert = len(m.vertices)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    merged = n_vert - len(m.vertices)

    unique = m.unique_faces()
    duplicates = int((~unique).sum())
    m.update_faces(unique)
    nondegenerate = m.nondegenerate_faces(height=1e-12)
    degenerate = int((~nondegenerate).sum())
    m.update_faces(nondegenerate)
    n_vert = len(m.vertices)
    m.remove_unreferenced_vertices()
    unused = n_vert - len(m.vertices)
    if len(m.faces) == 0:
        raise ObjectError(
            f"{what}: no usable triangle is left after removing {duplicates} duplicate and {degenerate} degenerate "
            "faces (the mesh is empty or all its triangles have zero area)",
            code="empty_mesh",
        )

    extent = float(np.max(m.extents))
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # a flat hull divides by its zero volume
            hull_volume = float(m.convex_hull.volume)
    except (QhullError, ValueError):  # qhull refuses flat/collinear input
        hull_volume = 0.0
    if not np.isfinite(hull_volume) or hull_volume <= 1e-9 * max(extent, 1e-12) ** 3:
        raise ObjectError(
            f"{what}: the mesh is flat or a line (its convex hull has no volume); an object needs a solid shape",
            code="unrepairable",
        )

    counts = edge_use_counts(m)
    nonmanifold = int((counts > 2).sum())
    if counts.size and nonmanifold > max_nonmanifold_fraction * counts.size:
        raise ObjectError(
            f"{what}: {nonmanifold} of {counts.size} edges ({100 * nonmanifold / counts.size:.0f}%) are shared by "
            "three or more faces: this non-manifold mesh cannot be repaired; clean it up in a mesh editor "
            "(e.g. Blender 'Merge by distance' + '3D Print toolbox') and import again",
            code="unrepairable",
        )
    components = trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(m.faces)))
    fragment_faces = sum(len(c) for c in components if len(c) < 4)
    if fragment_faces > max_fragment_fraction * len(m.faces):
        raise ObjectError(
            f"{what}: {fragment_faces} of {len(m.faces)} faces are loose fragments of fewer than 4 connected "
            "triangles (a triangle soup, not a surface); this cannot be repaired",
            code="unrepairable",
        )

    winding_before = bool(m.is_winding_consistent)
    trimesh.repair.fix_normals(m, multibody=True)
    winding_fixed = not winding_before and bool(m.is_winding_consistent)
    holes_filled = False
    if not m.is_watertight:
        before = len(m.faces)
        trimesh.repair.fill_holes(m)
        holes_filled = len(m.faces) > before
        if holes_filled:
            trimesh.repair.fix_normals(m, multibody=True)
    if m.is_watertight and m.volume < 0:
        m.invert()

    counts = edge_use_counts(m)
    report = RepairReport(
        faces_in=faces_in,
        faces_out=len(m.faces),
        duplicate_faces=duplicates,
        degenerate_faces=degenerate,
        merged_vertices=merged,
        unused_vertices=unused,
        holes_filled=holes_filled,
        winding_fixed=winding_fixed,
        boundary_edges=int((counts == 1).sum()),
        nonmanifold_edges=int((counts > 2).sum()),
        components=len(components),
        watertight=bool(m.is_watertight),
    )
    return m, report
