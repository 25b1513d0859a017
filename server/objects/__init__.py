"""Object library: bundled procedural objects, mesh/MJCF import, repair, convex decomposition, MuJoCo bodies.

Public API::

    load_object(name_or_path) -> ObjectDescription       # bundled first, then settings.object_store
    list_objects() -> list[str]
    import_object(path, category, name=None, scale=1.0, ..., functional=None) -> ImportResult
    set_parts(name, add={name: FunctionalRegion}, remove=[...]) -> ObjectDescription   # an imported object's parts
    set_scripted_grasp(name, hand, pose) -> ObjectDescription   # keep a scripted grasp pose found for it
    parse_part_spec("trigger=cx,cy,cz,hx,hy,hz") -> FunctionalRegion
    make_part("trigger", center, half_extents, description="") -> FunctionalRegion   # checked box, metres
    add_object_to_spec(spec, obj, body_name="object", free=True, ...) -> ObjectElements
    settle_on_plane(obj) -> SettleResult                   # compile + drop onto a plane

Frames and units are described in :mod:`server.objects.description` and ``docs/objects.md``.
"""

from server.objects.check import SettleResult, settle_on_plane
from server.objects.decompose import DecompositionParams
from server.objects.description import (
    CATEGORIES,
    FunctionalRegion,
    ObjectDescription,
    list_objects,
    load_object,
    make_part,
    normalize_category,
    parse_part_spec,
    parse_part_specs,
)
from server.objects.errors import ObjectError, ObjectNameTakenError, ObjectNotFoundError
from server.objects.importer import ImportResult, import_object, remove_object, set_parts, set_scripted_grasp
from server.objects.mjcf import ObjectElements, add_object_to_spec, compile_object, object_spec

__all__ = [
    "CATEGORIES",
    "DecompositionParams",
    "FunctionalRegion",
    "ImportResult",
    "ObjectDescription",
    "ObjectElements",
    "ObjectError",
    "ObjectNameTakenError",
    "ObjectNotFoundError",
    "SettleResult",
    "add_object_to_spec",
    "compile_object",
    "import_object",
    "list_objects",
    "load_object",
    "make_part",
    "normalize_category",
    "object_spec",
    "parse_part_spec",
    "parse_part_specs",
    "remove_object",
    "set_parts",
    "set_scripted_grasp",
    "settle_on_plane",
]
