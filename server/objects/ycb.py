"""The real YCB objects of ``../shared/data/objects`` as real-mesh members of their categories, parts marked.

:data:`YCB_OBJECTS` names each known YCB object's MJCF (relative to the shared data folder), category, and how its
functional parts are found on its own mesh: a mug's ``handle`` is what sticks out of the round cup
(:func:`find_handle`: the cup's radius from its narrower horizontal extent, the handle the vertices farther than
that from the cup's axis). :func:`import_ycb` imports one with ``import_object`` (the MJCF's own convex parts,
mass and frame) and those parts.

Public: :data:`YCB_OBJECTS`, :func:`find_handle`, :func:`import_ycb`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from server.objects.description import FunctionalRegion, make_part
from server.objects.errors import ObjectError

#: name -> (MJCF path under the shared data folder, category, part finder names).
YCB_OBJECTS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "ycb_025_mug": ("objects/ycb_object_sim/objects/ycb/025_mug.xml", "mug", ("handle",)),
}


def find_handle(vertices: np.ndarray, clearance: float = 0.003, pad: float = 0.002) -> FunctionalRegion:
    """A mug's handle on its mesh ``vertices (n, 3)`` (object frame, metres, z up): the cup is round, so its radius
    is half the narrower horizontal extent and its axis lies that far inside the wider extent's end away from the
    handle (the end whose circle leaves fewer vertices outside); the handle is every vertex more than
    ``clearance`` outside the cup, boxed with ``pad``."""
    v = np.asarray(vertices, dtype=float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    ext = hi - lo
    a = int(np.argmax(ext[:2]))
    b = 1 - a
    radius = ext[b] / 2
    best = None
    for end in (lo[a] + radius, hi[a] - radius):
        centre = np.zeros(2)
        centre[a], centre[b] = end, (lo[b] + hi[b]) / 2
        out = np.linalg.norm(v[:, :2] - centre, axis=1) > radius + clearance
        if best is None or out.sum() < best.sum():
            best = out
    if best is None or best.sum() < 10:
        raise ObjectError("no handle found: nothing sticks out of the round cup", code="no_part")
    h = v[best]
    return make_part("handle", (h.min(axis=0) + h.max(axis=0)) / 2, (h.max(axis=0) - h.min(axis=0)) / 2 + pad,
                     "handle: found on the real mesh (what sticks out of the round cup)")


def import_ycb(name: str, shared: Path, force: bool = False) -> Any:
    """Import YCB object ``name`` (:data:`YCB_OBJECTS`) from the ``shared`` data folder with its parts marked;
    the stored :class:`~server.objects.ObjectDescription`."""
    import trimesh

    from server.objects.importer import import_object, set_parts

    if name not in YCB_OBJECTS:
        raise ObjectError(f"no YCB object {name!r} (known: {', '.join(YCB_OBJECTS)})", code="not_found")
    rel, category, finders = YCB_OBJECTS[name]
    path = Path(shared) / rel
    if not path.is_file():
        raise ObjectError(f"{path} not found (the shared data folder: UFG_SHARED_DATA)", code="not_found")
    desc = import_object(path, category, name=name, force=force).description
    mesh = trimesh.load(desc.visual_mesh, force="mesh")
    vertices = np.asarray(mesh.vertices) * desc.scale
    parts = {}
    for finder in finders:
        if finder == "handle":
            parts["handle"] = find_handle(vertices)
    return set_parts(name, add=parts)
