"""Import a real object (OBJ/STL/PLY/GLB mesh, MJCF or URDF model) into ``settings.object_store/<name>/``.

Steps: size cap (before reading), format, category and name checks; read the mesh (or, for MJCF, compile the model
and take the object body's geoms: geoms with ``contype = conaffinity = 0`` are visual, the rest collision); turn it
Z-up when the file's up axis is another (``up_axis``, :mod:`orientation`); unit check (:mod:`units`); repair
(:mod:`repair`); collision parts: the convex parts the file brings (MJCF collision geoms, or a
``collision=`` file with one convex piece per OBJ object / connected component) or else a CoACD decomposition
(:mod:`decompose`, cached by mesh hash); mass properties from the mesh (watertight) or its convex hull (not watertight:
noted); a MuJoCo compile check; then the folder is written to a temporary directory in the store and renamed into
place, so an error leaves nothing behind and a reader never sees half an object.

The stored meshes stay in the file's units; ``scale`` in ``object.toml`` converts them to metres. The object frame is
the file's frame (for MJCF: the object body's frame), turned by ``up_axis`` (``source.up_axis`` in ``object.toml``).
"""

from __future__ import annotations

import hashlib
import os
import secrets
import shutil
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import QhullError

from server.core.config import get_settings
from server.objects import _toml
from server.objects.decompose import DecompositionParams, convex_decomposition
from server.objects.description import (
    BUNDLED_DIR,
    OBJECT_TOML,
    FunctionalRegion,
    ObjectDescription,
    check_parts_touch,
    functional_table,
    load_object,
    name_from_filename,
    normalize_category,
    object_toml_text,
    parse_object_toml,
    validate_name,
)
from server.objects.errors import ObjectError, ObjectNameTakenError, ObjectNotFoundError
from server.objects.massprops import DEFAULT_DENSITY, mass_properties
from server.objects.meshfiles import check_file, file_kind, load_mesh, load_parts, write_obj
from server.objects.orientation import lying_hint, parse_up_axis, up_transform
from server.objects.repair import RepairReport, repair_mesh
from server.objects.sources import SourceGeometry, read_mjcf, read_urdf
from server.objects.units import check_units

#: A provided collision part whose volume is below this fraction of its convex hull's is reported as not convex.
CONVEX_TOLERANCE = 0.9


@dataclass(frozen=True)
class ImportResult:
    """What :func:`import_object` stored and what it did on the way (``notes`` are for the user)."""

    description: ObjectDescription
    repair: RepairReport
    collision_source: str  # "coacd", "coacd-cache", "file", "mjcf"
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------- helpers


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _convex_parts(parts: list[trimesh.Trimesh], notes: list[str]) -> list[trimesh.Trimesh]:
    """Convex hull of every provided part (what MuJoCo collides anyway); non-convex ones are noted."""
    hulls, not_convex, flat = [], 0, 0
    for part in parts:
        try:
            hull = part.convex_hull
        except (QhullError, ValueError):  # a flat or degenerate piece
            flat += 1
            continue
        if hull.volume <= 0:
            flat += 1
            continue
        if part.is_watertight and part.volume < CONVEX_TOLERANCE * hull.volume:
            not_convex += 1
        hulls.append(hull)
    if not hulls:
        raise ObjectError("none of the provided collision parts encloses a volume", code="unrepairable")
    if flat:
        notes.append(f"{flat} provided collision parts enclose no volume and were dropped")
    if not_convex:
        notes.append(f"{not_convex} provided collision parts were not convex: their convex hulls are used")
    return hulls


def _check_name(name: str, force: bool) -> Path:
    store = get_settings().object_store
    if (BUNDLED_DIR / name / OBJECT_TOML).is_file():
        raise ObjectNameTakenError(f"object name {name!r} is a bundled object; choose another --name")
    target = store / name
    if target.exists() and not force:
        raise ObjectNameTakenError(f"object {name!r} already exists in {store}; pass --force to replace it "
                                   "or choose another --name")
    return target


def _install(tmp: Path, target: Path, force: bool) -> None:
    """Rename ``tmp`` to ``target``; with ``force`` an existing folder is swapped out by a rename, never half-written.

    A concurrent import that got there first makes this a ``name_taken`` error (the rename cannot overwrite).
    """
    old = None
    if target.exists():
        if not force:
            raise ObjectNameTakenError(f"object {target.name!r} was stored meanwhile by another import")
        old = target.with_name(f".old-{target.name}-{secrets.token_hex(4)}")
        os.rename(target, old)
    try:
        os.rename(tmp, target)
    except OSError:
        if old is not None:
            os.rename(old, target)
        raise ObjectNameTakenError(f"object {target.name!r} was stored meanwhile by another import") from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------- import


def import_object(
    path: str | Path,
    category: str,
    name: str | None = None,
    scale: float = 1.0,
    *,
    mass: float | None = None,
    density: float = DEFAULT_DENSITY,
    collision: str | Path | None = None,
    force: bool = False,
    decomposition: DecompositionParams | None = None,
    description: str = "",
    progress: Callable[[str], None] | None = None,
    functional: dict[str, FunctionalRegion] | None = None,
    up_axis: str = "z",
    confine: str | Path | None = None,
) -> ImportResult:
    """Import the mesh or MJCF file ``path`` as object ``name`` (default from the file name) of ``category``.

    ``scale``: metres per file unit. ``mass`` kg (default: the MJCF body's mass, else ``density`` kg/m^3 times the
    volume). ``collision``: a mesh file whose objects/components are the convex collision parts (skips CoACD).
    ``force``: replace an imported object of the same name. ``functional``: its functional parts (boxes in the object
    frame, metres, :func:`~server.objects.description.parse_part_spec`; each must touch the object's bounds).
    ``up_axis``: the file's axis that points up (``x, y, z, -x, -y, -z``, :mod:`orientation`): the meshes are
    turned so that it is the object frame's +z (the functional parts are boxes in that turned frame).
    ``confine``: the folder of an upload: a URDF/MJCF may then reference only files inside it (absolute paths,
    ``file://``, ``..`` and links out are an ``outside_upload`` error, :mod:`server.core.references`).
    ``progress``: called with one line per stage (the CLI
    prints them: a first CoACD decomposition takes seconds to minutes). Raises an :class:`ObjectError` subclass,
    storing nothing.
    """
    say = progress or (lambda _message: None)
    src = check_file(Path(path))
    kind = file_kind(src)
    category = normalize_category(category)
    name = validate_name(name if name is not None else name_from_filename(src))
    target = _check_name(name, force)
    scale = float(scale)
    up_axis = parse_up_axis(up_axis)
    if mass is not None and (not np.isfinite(mass) or mass <= 0):
        raise ObjectError(f"--mass must be > 0 kg, got {mass}", code="bad_mass")

    say(f"reading {src.name} ({src.stat().st_size / 1e6:.1f} MB)")
    if kind == "mesh":
        loaded = SourceGeometry(load_mesh(src, root=Path(confine) if confine is not None else None), None, None,
                                "mesh", [])
    elif kind == "urdf":
        loaded = read_urdf(src, root=Path(confine) if confine is not None else None)
    else:
        loaded = read_mjcf(src, root=Path(confine) if confine is not None else None)
    notes = list(loaded.notes)
    turn = up_transform(up_axis)
    if up_axis != "z":
        loaded.visual.apply_transform(turn)
        notes.append(f"turned so that the file's {'+' if len(up_axis) == 1 else ''}{up_axis} axis points up "
                     f"(--up-axis {up_axis})")
    elif src.suffix.lower() == ".glb":
        notes.append("glTF (.glb) files are Y-up by their specification and are read with their axes as they are: "
                     "if the object lies on its side, import it again with --up-axis y --force")
    check_units(loaded.visual.extents, scale, what=str(src))
    visual, report = repair_mesh(loaded.visual, what=str(src))

    params = decomposition or DecompositionParams()
    if collision is not None:
        parts = _convex_parts([p.apply_transform(turn) for p in load_parts(Path(collision))], notes)
        collision_source = "file"
    elif loaded.parts is not None:
        parts = _convex_parts([p.apply_transform(turn) for p in loaded.parts], notes)
        collision_source = loaded.kind
    else:
        say(f"convex decomposition with CoACD ({len(visual.faces)} faces, threshold {params.threshold:g}; "
            "a mesh seen before comes from the cache)")
        started = time.perf_counter()
        pieces, cached = convex_decomposition(visual, params)
        say(f"  {len(pieces)} convex parts " + ("from the cache" if cached else
                                                 f"in {time.perf_counter() - started:.1f} s (cached for next time)"))
        parts = pieces
        collision_source = "coacd-cache" if cached else "coacd"
        notes.append(f"convex decomposition (CoACD, threshold {params.threshold:g}): {len(parts)} parts"
                     + (" (from the cache)" if cached else ""))

    scaled = visual.copy()
    scaled.apply_scale(scale)
    bounds = np.vstack([scaled.bounds, *[p.bounds * scale for p in parts]])
    bounds = np.array([bounds[0::2].min(axis=0), bounds[1::2].max(axis=0)])
    check_parts_touch(functional or {}, bounds)
    hint = lying_hint(category, bounds[1] - bounds[0]) if up_axis == "z" else None
    if hint:
        notes.append(hint)
    props = mass_properties(scaled, mass=mass if mass is not None else loaded.mass, density=density)
    if props.source == "convex_hull":
        notes.append("the mesh is not watertight: centre of mass and inertia come from its convex hull")
    if mass is None:
        notes.append(f"mass {props.mass:.3f} kg " + (f"from the {loaded.kind.upper()}" if loaded.mass is not None
                                                       else f"from density {density:g} kg/m^3 x volume"))

    version = 1
    if force and (target / OBJECT_TOML).is_file():
        try:  # a replaced object is a new version of it (stored grasps name the version they were made on)
            version = parse_object_toml(target / OBJECT_TOML).version + 1
        except ObjectError:
            version = 1
    store = target.parent
    store.mkdir(parents=True, exist_ok=True)
    tmp = store / f".tmp-{name}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        write_obj(tmp / "visual.obj", visual, f"{name}: visual mesh imported from {src.name} (file units)")
        files = []
        for i, part in enumerate(parts):
            fname = f"collision_{i:02d}.obj"
            write_obj(tmp / fname, part, f"{name}: convex collision part {i} ({collision_source})")
            files.append(fname)
        source = {"file": str(src.resolve()), "sha256": _sha256(src), "format": kind,
                  "collision": collision_source, "repair": report.summary(), "up_axis": up_axis}
        if collision is not None:
            source["collision_file"] = str(Path(collision).resolve())
        text = object_toml_text(
            name=name, category=category, visual="visual.obj", collision=files, mass=props.mass, com=props.com,
            inertia=props.inertia, radius=props.radius, bounds=bounds, scale=scale, version=version,
            description=description or f"imported from {src.name}", mass_source=props.source, notes=notes,
            source=source, functional=functional or None,
        )
        (tmp / OBJECT_TOML).write_text(text, encoding="utf-8")
        desc = parse_object_toml(tmp / OBJECT_TOML)
        from server.objects.mjcf import compile_object

        compile_object(desc, visual=True)
        _install(tmp, target, force)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return ImportResult(parse_object_toml(target / OBJECT_TOML), report, collision_source, notes)


def _imported(name: str, what: str) -> ObjectDescription:
    """The imported object ``name``; a bundled one is refused (``what``: the change asked for)."""
    obj = load_object(name)
    if obj.bundled:
        raise ObjectError(
            f"{name} is a bundled object (generated by server/objects/procedural.py): import a copy of it to give it "
            f"{what}",
            code="bundled_object",
        )
    return obj


def _rewrite_toml(obj: ObjectDescription, change: Any) -> ObjectDescription:
    """``change(data)`` applied to the parsed ``object.toml`` of ``obj``, written to a temporary file that must read
    back and then renamed over the old one (a crash leaves the old one); the object read again."""
    path = obj.root / OBJECT_TOML
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    change(data)
    tmp = path.with_name(f".{OBJECT_TOML}.{secrets.token_hex(4)}")
    tmp.write_text(_toml.dumps(data), encoding="utf-8")
    try:
        parse_object_toml(tmp)  # the file we are about to install reads back
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return parse_object_toml(path)


def set_parts(
    name: str, add: dict[str, FunctionalRegion] | None = None, remove: list[str] | None = None
) -> ObjectDescription:
    """Add (or replace) and remove functional parts of the imported object ``name``, in its ``object.toml``
    (written to a temporary file and renamed: a crash leaves the old one). Parts do not change the physics, so the
    object's version stays; bundled objects are generated (``ufg objects build-bundled``) and refused here."""
    obj = _imported(name, "other parts")
    missing = sorted(set(remove or []) - set(obj.functional_parts))
    if missing:
        raise ObjectError(
            f"{name} has no functional part {', '.join(map(repr, missing))} (it has: "
            f"{', '.join(sorted(obj.functional_parts)) or 'none'})",
            code="bad_part",
        )
    parts = {k: v for k, v in obj.functional_parts.items() if k not in set(remove or [])}
    parts.update(add or {})
    check_parts_touch(add or {}, obj.bounds)

    def change(data: dict[str, Any]) -> None:
        data.pop("functional", None)
        if parts:
            data["functional"] = functional_table(parts)

    return _rewrite_toml(obj, change)


def set_scripted_grasp(name: str, hand: str, pose: dict[str, float]) -> ObjectDescription:
    """Keep a scripted power-grasp pose of ``hand`` (its right-hand name) for the imported object ``name``, in its
    ``object.toml`` (``[scripted_grasp.<hand>]``), replacing one kept before; like parts, it leaves the physics and
    the object's version alone. Bundled objects keep theirs in ``server.sim.grasps.GRASP_TABLE``."""
    obj = _imported(name, "a scripted grasp of its own")
    table = {str(k): float(v) for k, v in pose.items()}

    def change(data: dict[str, Any]) -> None:
        data.setdefault("scripted_grasp", {})[hand] = table

    return _rewrite_toml(obj, change)


def remove_object(name: str) -> Path:
    """Delete an imported object's folder (bundled objects cannot be removed); returns the removed path."""
    validate_name(name)
    if (BUNDLED_DIR / name / OBJECT_TOML).is_file():
        raise ObjectError(f"{name!r} is a bundled object and cannot be removed", code="bundled")
    target = get_settings().object_store / name
    if not (target / OBJECT_TOML).is_file():
        raise ObjectNotFoundError(f"no imported object {name!r}")
    trash = target.with_name(f".old-{name}-{secrets.token_hex(4)}")
    os.rename(target, trash)
    shutil.rmtree(trash, ignore_errors=True)
    return target
