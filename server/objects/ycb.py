"""The real YCB objects of ``../shared/data/objects`` as real-mesh members of their categories, parts marked.

:data:`YCB_OBJECTS` names each known YCB object's MJCF (relative to the shared data folder), category, and how its
functional parts are found on its own mesh: a mug's ``handle`` is what sticks out of the round cup
(:func:`find_handle`: the cup's radius from its narrower horizontal extent, the handle the vertices farther than
that from the cup's axis); a drill's pistol ``handle`` and ``trigger`` (:func:`find_drill_parts`: the grip is the
narrow band of horizontal slices between the motor body and the battery, the trigger what sticks out of the grip's
front, the chuck's side, just below the body). :func:`import_ycb` imports one with ``import_object`` (the MJCF's own
convex parts and frame, turned upright as the families stand: the drill on its battery) and those parts.

Masses are the YCB object set's published ones (Calli et al., "The YCB object and model set", 2015: mug 118 g,
power drill 895 g): the convex hull of a hollow cup at a default density would weigh the mug 479 g.

Public: :data:`YCB_OBJECTS`, :class:`YcbObject`, :func:`find_handle`, :func:`find_drill_parts`,
:func:`import_ycb`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
import trimesh

from server.objects.description import FunctionalRegion, make_part
from server.objects.errors import ObjectError
from server.objects.importer import import_object, set_parts


class YcbObject(NamedTuple):
    """One known YCB object: its MJCF under the shared data folder, category, part finders, mass (kg) and the
    file's axis that points up (:mod:`server.objects.orientation`)."""

    path: str
    category: str
    finders: tuple[str, ...]
    mass: float
    up_axis: str = "z"


#: name -> :class:`YcbObject`.
YCB_OBJECTS: dict[str, YcbObject] = {
    "ycb_025_mug": YcbObject("objects/ycb_object_sim/objects/ycb/025_mug.xml", "mug", ("handle",), 0.118),
    # the file lies on its side, the grip along its +y towards the motor body: stood on its battery
    "ycb_035_power_drill": YcbObject("objects/ycb_object_sim/objects/ycb/035_power_drill.xml", "drill",
                                     ("drill",), 0.895, up_axis="y"),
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


def find_drill_parts(vertices: np.ndarray, slices: int = 25, pad: float = 0.002) -> dict[str, FunctionalRegion]:
    """A pistol drill's ``handle`` and ``trigger`` on its mesh ``vertices (n, 3)`` (object frame, metres, standing on
    its battery, z up). Horizontal slices: the grip is the contiguous band round the narrowest slice whose x extent
    stays within 1.6 times the narrowest (the motor body above and the battery below are twice as long); the
    chuck's side is the one where the body reaches farther past the grip. ``handle``: the band's box;
    ``trigger``: what sticks out of the narrowest slice's front edge, in the band's upper 40 %, boxed with
    ``pad``."""
    v = np.asarray(vertices, dtype=float)
    edges = np.linspace(v[:, 2].min(), v[:, 2].max(), slices + 1)
    idx = np.clip(np.searchsorted(edges, v[:, 2], side="right") - 1, 0, slices - 1)
    width = np.array([np.ptp(v[idx == i, 0]) if np.any(idx == i) else np.inf for i in range(slices)])
    narrow = int(np.argmin(width))
    lo_i = hi_i = narrow
    while lo_i > 0 and width[lo_i - 1] <= 1.6 * width[narrow]:
        lo_i -= 1
    while hi_i < slices - 1 and width[hi_i + 1] <= 1.6 * width[narrow]:
        hi_i += 1
    if narrow in (0, slices - 1) or lo_i == 0 or hi_i == slices - 1:
        raise ObjectError("no pistol grip found: no narrow band between a body and a battery", code="no_part")
    band = v[(idx >= lo_i) & (idx <= hi_i)]
    core = v[idx == narrow, 0]
    above = v[idx > hi_i, 0]
    front = -1.0 if core.min() - above.min() > above.max() - core.max() else 1.0  # the chuck's side
    z_lo, z_hi = edges[lo_i], edges[hi_i + 1]
    edge = core.min() if front < 0 else core.max()
    upper = band[band[:, 2] >= z_hi - 0.4 * (z_hi - z_lo)]
    sticks = upper[(upper[:, 0] - edge) * front > 0.003]
    if len(sticks) < 10:
        raise ObjectError("no trigger found: nothing sticks out of the grip's front", code="no_part")
    h_lo = np.array([band[:, 0].min(), band[:, 1].min(), z_lo])
    h_hi = np.array([band[:, 0].max(), band[:, 1].max(), z_hi])
    t_lo, t_hi = sticks.min(axis=0), sticks.max(axis=0)
    return {
        "handle": make_part("handle", (h_lo + h_hi) / 2, (h_hi - h_lo) / 2 + pad,
                            "pistol grip: found on the real mesh (the narrow band below the motor body)"),
        "trigger": make_part("trigger", (t_lo + t_hi) / 2, (t_hi - t_lo) / 2 + pad,
                             "trigger: found on the real mesh (what sticks out of the grip's front)"),
    }


def import_ycb(name: str, shared: Path, force: bool = False) -> Any:
    """Import YCB object ``name`` (:data:`YCB_OBJECTS`) from the ``shared`` data folder with its parts marked;
    the stored :class:`~server.objects.ObjectDescription`."""


    if name not in YCB_OBJECTS:
        raise ObjectError(f"no YCB object {name!r} (known: {', '.join(YCB_OBJECTS)})", code="not_found")
    known = YCB_OBJECTS[name]
    path = Path(shared) / known.path
    if not path.is_file():
        raise ObjectError(f"{path} not found (the shared data folder: UFG_SHARED_DATA)", code="not_found")
    desc = import_object(path, known.category, name=name, force=force, mass=known.mass,
                         up_axis=known.up_axis).description  # fmt: skip
    mesh = cast(trimesh.Trimesh, trimesh.load(desc.visual_mesh, force="mesh"))  # force="mesh": a Trimesh
    vertices = np.asarray(mesh.vertices) * desc.scale
    parts: dict[str, FunctionalRegion] = {}
    for finder in known.finders:
        if finder == "handle":
            parts["handle"] = find_handle(vertices)
        elif finder == "drill":
            parts.update(find_drill_parts(vertices))
    return set_parts(name, add=parts)
