"""Object descriptions: ``object.toml`` next to the meshes, parsed into an :class:`ObjectDescription`.

Object frame: metres (after ``scale``), z up. Bundled objects have their origin at the *bottom centre* (x, y at the
centre of the footprint, z = 0 on the supporting surface); imported objects keep the frame of the source file (so
poses match other datasets that use the same mesh), turned Z-up when imported with ``--up-axis`` (``source.up_axis``).
``com`` and ``inertia`` are in that frame; ``inertia`` is about the centre of mass, object-frame axes, kg m^2. ``radius`` is the characteristic length the grasp module normalises torques
by (the paper's wrench ``[w; (p - c) x w / L]``): the largest distance from the centre of mass to the surface, metres.

Bundled objects live in ``assets/objects/<name>/``, imported ones in ``settings.object_store/<name>/``; a name resolves
bundled first, then the store. The schema is documented in ``docs/objects.md``.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.core.config import ASSETS_DIR, get_settings
from server.objects import _toml
from server.objects.categories import CATEGORY_TABLE
from server.objects.errors import ObjectError, ObjectNotFoundError

OBJECT_TOML = "object.toml"
BUNDLED_DIR = ASSETS_DIR / "objects"

#: The categories of :data:`server.objects.categories.CATEGORY_TABLE` (the paper's functional-grasp categories and
#: the everyday tools with a family: knife, hammer, spatula), plus ``other`` for anything else (a camera ...).
CATEGORIES: tuple[str, ...] = (*CATEGORY_TABLE, "other")

#: How mass properties were obtained (``[mass].source``).
MASS_SOURCES: tuple[str, ...] = ("mesh", "convex_hull", "collision_parts")

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_\-]{0,63}$")


def normalize_category(category: str) -> str:
    """``"Spray bottle"`` -> ``"spray_bottle"``; raises ``unknown_category`` for anything not in :data:`CATEGORIES`."""
    key = re.sub(r"[\s\-]+", "_", str(category).strip().lower())
    if key not in CATEGORIES:
        raise ObjectError(
            f"unknown category {category!r}: use one of {', '.join(CATEGORIES)}", code="unknown_category"
        )
    return key


def validate_name(name: str) -> str:
    """Object names are lower-case ``[a-z0-9_-]``, 1-64 characters, starting with a letter or digit."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ObjectError(
            f"bad object name {name!r}: use 1-64 lower-case letters, digits, '_' or '-' (e.g. 'mug_large')",
            code="bad_name",
        )
    return name


#: File stems that say nothing about the object: the folder name is used instead (YCB's ``048_hammer/nontextured``).
_GENERIC_STEMS = {"nontextured", "textured", "model", "mesh", "visual", "collision", "decomp", "object", "scene",
                  "google_16k", "poisson", "tsdf", "untitled"}


def name_from_filename(path: str | Path) -> str:
    """A valid object name from a file path: ``"025_Mug (copy).obj"`` -> ``"025_mug_copy"``; a generic stem
    (``nontextured.stl``, ``textured.obj``, ...) takes its folder's name (``048_hammer``)."""
    path = Path(path)
    stem = path.stem
    if stem.lower() in _GENERIC_STEMS and path.parent.name:
        stem = path.parent.name
    name = re.sub(r"[^a-z0-9_\-]+", "_", stem.lower()).strip("_-")[:64]
    return name or "object"


@dataclass(frozen=True)
class FunctionalRegion:
    """A named functional part (the paper's functional grasp target: a trigger, a handle, a button).

    An axis-aligned box in the object frame: ``center (3,)`` and ``half_extents (3,)``, metres.
    """

    name: str
    center: np.ndarray
    half_extents: np.ndarray
    kind: str = "box"
    description: str = ""

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``points (n,3)`` object frame -> ``(n,)`` bool, True inside the box grown by ``margin`` metres on every
        side (boundary included)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all(np.abs(p - self.center) <= self.half_extents + (margin + 1e-12), axis=1)

    @property
    def volume(self) -> float:
        """Cubic metres (the more specific of two overlapping parts is the smaller one)."""
        return float(np.prod(2.0 * np.asarray(self.half_extents, dtype=float)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "center": [float(v) for v in self.center],
            "half_extents": [float(v) for v in self.half_extents],
            "description": self.description,
        }


@dataclass(frozen=True)
class ObjectDescription:
    """One object: meshes, mass properties and functional parts (fields as in ``docs/contracts.md``).

    ``scale`` is metres per mesh-file unit, applied to ``visual_mesh`` and every ``collision_parts`` file when the
    object is put into MuJoCo; every other length here (``com``, ``inertia``, ``radius``, ``bounds``, functional
    regions) is already in metres. ``collision_parts`` are convex meshes (MuJoCo collides the convex hull of each).
    ``bounds (2,3)`` is the axis-aligned box ``[min, max]`` around the visual mesh and the collision parts (object
    frame, metres): ``-bounds[0, 2]`` lifts the object's lowest point onto z = 0. ``mass_source`` says where the
    inertia came from: ``mesh`` (watertight), ``convex_hull`` (mesh not watertight), ``collision_parts`` (the union
    of the convex parts). ``notes`` are the importer's remarks (repairs, assumptions). ``scripted_grasps``: per hand
    (the right-hand name), a scripted power-grasp pose found for this object (``ufg sim grasp --search --save``;
    ``[scripted_grasp.<hand>]`` in ``object.toml``: numbers by pose key), which ``ufg sim grasp`` and a live
    session's approach use instead of the built-in table.
    """

    name: str
    category: str
    scale: float
    mass: float
    visual_mesh: Path
    collision_parts: list[Path]
    com: np.ndarray
    inertia: np.ndarray
    radius: float
    functional_parts: dict[str, FunctionalRegion] = field(default_factory=dict)
    bounds: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    root: Path = Path(".")
    version: int = 1
    description: str = ""
    mass_source: str = "mesh"
    bundled: bool = False
    notes: tuple[str, ...] = ()
    source: dict[str, Any] = field(default_factory=dict)
    scripted_grasps: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def size(self) -> np.ndarray:
        """Bounding-box extents ``(3,)``, metres."""
        return self.bounds[1] - self.bounds[0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (paths as strings) for ``ufg objects show --json`` and the API."""
        return {
            "name": self.name,
            "category": self.category,
            "version": self.version,
            "description": self.description,
            "bundled": self.bundled,
            "root": str(self.root),
            "scale": self.scale,
            "mass": self.mass,
            "mass_source": self.mass_source,
            "com": self.com.tolist(),
            "inertia": self.inertia.tolist(),
            "radius": self.radius,
            "bounds": self.bounds.tolist(),
            "size": self.size.tolist(),
            "visual_mesh": str(self.visual_mesh),
            "collision_parts": [str(p) for p in self.collision_parts],
            "functional_parts": {k: v.to_dict() for k, v in self.functional_parts.items()},
            "notes": list(self.notes),
            "source": dict(self.source),
            "scripted_grasps": {k: dict(v) for k, v in self.scripted_grasps.items()},
        }


# ----------------------------------------------------------------------------------------------- parse / write


def _vec(table: dict, key: str, shape: tuple[int, ...], where: Path) -> np.ndarray:
    try:
        arr = np.asarray(table[key], dtype=float)
    except KeyError:
        raise ObjectError(f"{where}: missing '{key}'", code="bad_description") from None
    except (TypeError, ValueError):
        raise ObjectError(f"{where}: '{key}' must be numbers", code="bad_description") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ObjectError(f"{where}: '{key}' must be finite numbers of shape {shape}", code="bad_description")
    return arr


def parse_object_toml(path: Path, bundled: bool = False) -> ObjectDescription:
    """Read and check ``object.toml``; mesh paths are resolved relative to its folder and must exist."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ObjectNotFoundError(f"no {OBJECT_TOML} at {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ObjectError(f"{path}: not valid TOML ({exc})", code="bad_description") from None
    root = path.parent
    obj = data.get("object", {})
    mesh = data.get("mesh", {})
    mass_t = data.get("mass", {})
    if "name" not in obj or "category" not in obj:
        raise ObjectError(f"{path}: [object] needs 'name' and 'category'", code="bad_description")
    name = validate_name(obj["name"])
    category = normalize_category(obj["category"])
    scale = float(obj.get("scale", 1.0))
    if not np.isfinite(scale) or scale <= 0:
        raise ObjectError(f"{path}: scale must be > 0, got {scale}", code="bad_description")
    if "visual" not in mesh or not mesh.get("collision"):
        raise ObjectError(f"{path}: [mesh] needs 'visual' and a non-empty 'collision' list", code="bad_description")
    visual = (root / mesh["visual"]).resolve()
    parts = [(root / p).resolve() for p in mesh["collision"]]
    for p in [visual, *parts]:
        if not p.is_file():
            raise ObjectError(f"{path}: mesh file {p} does not exist", code="bad_description")
    mass = float(mass_t.get("mass", float("nan")))
    if not np.isfinite(mass) or mass <= 0:
        raise ObjectError(f"{path}: [mass] mass must be > 0 kg", code="bad_description")
    com = _vec(mass_t, "com", (3,), path)
    inertia = _vec(mass_t, "inertia", (3, 3), path)
    if not np.allclose(inertia, inertia.T, atol=1e-12) or np.any(np.linalg.eigvalsh(inertia) <= 0):
        raise ObjectError(f"{path}: inertia must be symmetric positive definite", code="bad_description")
    radius = float(mass_t.get("radius", float("nan")))
    if not np.isfinite(radius) or radius <= 0:
        raise ObjectError(f"{path}: [mass] radius must be > 0 m", code="bad_description")
    mass_source = str(mass_t.get("source", "mesh"))
    if mass_source not in MASS_SOURCES:
        raise ObjectError(f"{path}: [mass] source must be one of {MASS_SOURCES}", code="bad_description")
    bounds = _vec(obj, "bounds", (2, 3), path) if "bounds" in obj else np.zeros((2, 3))
    regions: dict[str, FunctionalRegion] = {}
    for rname, rt in data.get("functional", {}).items():
        kind = rt.get("kind", "box")
        if kind != "box":
            raise ObjectError(f"{path}: functional part {rname!r}: only kind = 'box' is supported", code="bad_description")
        half = _vec(rt, "half_extents", (3,), path)
        if np.any(half <= 0):
            raise ObjectError(f"{path}: functional part {rname!r}: half_extents must be > 0", code="bad_description")
        regions[rname] = FunctionalRegion(
            name=rname, center=_vec(rt, "center", (3,), path), half_extents=half, kind=kind,
            description=str(rt.get("description", "")),
        )
    return ObjectDescription(
        name=name, category=category, scale=scale, mass=mass, visual_mesh=visual, collision_parts=parts,
        com=com, inertia=inertia, radius=radius, functional_parts=regions, bounds=bounds, root=root,
        version=int(obj.get("version", 1)), description=str(obj.get("description", "")),
        mass_source=mass_source, bundled=bundled, notes=tuple(str(n) for n in data.get("notes", [])),
        source=dict(data.get("source", {})), scripted_grasps=_scripted_grasps(data, path),
    )


def _scripted_grasps(data: dict[str, Any], where: Path) -> dict[str, dict[str, float]]:
    """The ``[scripted_grasp.<hand>]`` tables: finite numbers by pose key (which keys a pose takes is the scripted
    grasp's business, ``server.sim.grasps.power_grasp``)."""
    out: dict[str, dict[str, float]] = {}
    for hand, table in data.get("scripted_grasp", {}).items():
        if not isinstance(table, dict) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) for v in table.values()
        ):
            raise ObjectError(f"{where}: [scripted_grasp.{hand}] must hold finite numbers by pose key",
                              code="bad_description")  # fmt: skip
        out[str(hand)] = {str(k): float(v) for k, v in table.items()}
    return out


PART_SPEC_HELP = "NAME=CX,CY,CZ,HX,HY,HZ: a box in the object frame, centre then half-extents, metres"


def parse_part_spec(text: str, description: str = "") -> FunctionalRegion:
    """``"trigger=-0.045,0,0.152,0.008,0.009,0.016"`` -> a :class:`FunctionalRegion` (a box in the object frame:
    centre, then half-extents, metres: the units ``ufg objects show`` prints bounds in)."""
    name, sep, numbers = str(text).partition("=")
    name = name.strip()
    if not sep or not _NAME_RE.match(name):
        raise ObjectError(
            f"bad functional part {text!r}: use {PART_SPEC_HELP} (NAME: lower-case letters, digits, '_' or '-')",
            code="bad_part",
        )
    try:
        values = np.array([float(v) for v in numbers.split(",")], dtype=float)
    except ValueError:
        values = np.zeros(0)
    if values.shape != (6,) or not np.all(np.isfinite(values)):
        raise ObjectError(f"functional part {name!r}: {numbers!r} is not six finite numbers ({PART_SPEC_HELP})",
                          code="bad_part")
    return make_part(name, values[:3], values[3:], description)


def make_part(name: str, center: Any, half_extents: Any, description: str = "") -> FunctionalRegion:
    """A checked :class:`FunctionalRegion` box: ``center (3,)`` and ``half_extents (3,)`` in the object frame,
    metres (half-extents > 0); :class:`ObjectError` ``bad_part`` names what is wrong."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ObjectError(
            f"bad functional part name {name!r}: lower-case letters, digits, '_' or '-'", code="bad_part"
        )
    try:
        c = np.array(center, dtype=float).reshape(-1)
        h = np.array(half_extents, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        c = h = np.zeros(0)
    if c.shape != (3,) or h.shape != (3,) or not np.all(np.isfinite(np.r_[c, h])):
        raise ObjectError(
            f"functional part {name!r}: centre and half-extents must be three finite numbers each (metres)",
            code="bad_part",
        )
    if np.any(h <= 0):
        raise ObjectError(f"functional part {name!r}: half-extents must be > 0, got {h.tolist()}", code="bad_part")
    if not isinstance(description, str):
        raise ObjectError(f"functional part {name!r}: the description must be text", code="bad_part")
    return FunctionalRegion(name=name, center=c, half_extents=h, description=description)


def parse_part_specs(specs: list[str], description: str = "") -> dict[str, FunctionalRegion]:
    """Several :func:`parse_part_spec` strings (the CLI's repeated ``--part``, the upload's ``part`` fields) by
    name; a name given twice is an error."""
    parts: dict[str, FunctionalRegion] = {}
    for spec in specs:
        part = parse_part_spec(spec, description)
        if part.name in parts:
            raise ObjectError(f"functional part {part.name!r} given twice", code="bad_part")
        parts[part.name] = part
    return parts


def check_parts_touch(parts: dict[str, FunctionalRegion], bounds: np.ndarray, margin: float = 0.01) -> None:
    """Every part's box must overlap the object's bounding box (grown by ``margin`` m): a part elsewhere is a typo
    (millimetres for metres, a sign) that would never label a contact."""
    lo, hi = np.asarray(bounds, dtype=float) + np.array([[-margin], [margin]])
    for part in parts.values():
        p_lo, p_hi = part.center - part.half_extents, part.center + part.half_extents
        if np.any(p_hi < lo) or np.any(p_lo > hi):
            raise ObjectError(
                f"functional part {part.name!r} (centre {np.round(part.center, 4).tolist()} m) lies outside the "
                f"object (bounds {np.round(bounds, 4).tolist()} m, object frame): metres, not millimetres?",
                code="bad_part",
            )


def functional_table(parts: dict[str, FunctionalRegion]) -> dict[str, dict[str, Any]]:
    """The ``[functional.<name>]`` tables of ``object.toml`` for ``parts`` (coordinates rounded to 1e-9 m)."""
    return {
        k: {**v.to_dict(), "center": np.round(v.center, 9).tolist(), "half_extents": np.round(v.half_extents, 9).tolist()}
        for k, v in parts.items()
    }


def object_toml_text(
    *,
    name: str,
    category: str,
    visual: str,
    collision: list[str],
    mass: float,
    com: np.ndarray,
    inertia: np.ndarray,
    radius: float,
    bounds: np.ndarray,
    scale: float = 1.0,
    version: int = 1,
    description: str = "",
    mass_source: str = "mesh",
    functional: dict[str, FunctionalRegion] | None = None,
    notes: list[str] | None = None,
    source: dict[str, Any] | None = None,
) -> str:
    """The ``object.toml`` text for these values (deterministic; mesh paths relative to the object's folder)."""
    data: dict[str, Any] = {
        "object": {
            "name": validate_name(name),
            "category": normalize_category(category),
            "version": int(version),
            "description": description,
            "scale": float(scale),
            "bounds": np.round(np.asarray(bounds, float), 9).tolist(),
        },
        "mesh": {"visual": visual, "collision": list(collision)},
        "mass": {
            "mass": float(mass),
            "com": np.round(np.asarray(com, float), 9).tolist(),
            "inertia": np.asarray(inertia, float).tolist(),
            "radius": round(float(radius), 9),
            "source": mass_source,
        },
    }
    if functional:
        data["functional"] = functional_table(functional)
    if notes:
        data = {"notes": list(notes), **data}
    if source:
        data["source"] = dict(source)
    return _toml.dumps(data)


# ----------------------------------------------------------------------------------------------- lookup


def _store_dir() -> Path:
    return get_settings().object_store


def bundled_names() -> list[str]:
    """Names of the objects shipped in ``assets/objects``."""
    if not BUNDLED_DIR.is_dir():
        return []
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / OBJECT_TOML).is_file())


def imported_names() -> list[str]:
    """Names of the objects imported into ``settings.object_store`` (temporary import folders excluded)."""
    store = _store_dir()
    if not store.is_dir():
        return []
    return sorted(p.name for p in store.iterdir() if not p.name.startswith(".") and (p / OBJECT_TOML).is_file())


def list_objects() -> list[str]:
    """Every object name, bundled first then imported (an imported name never shadows a bundled one)."""
    bundled = bundled_names()
    return bundled + [n for n in imported_names() if n not in set(bundled)]


def load_object(name_or_path: str | Path) -> ObjectDescription:
    """An object by name (bundled first, then ``settings.object_store``) or by a path to its folder/``object.toml``."""
    text = str(name_or_path)
    candidate = Path(text).expanduser()
    if candidate.suffix == ".toml" and candidate.is_file():
        return parse_object_toml(candidate.resolve())
    if (candidate / OBJECT_TOML).is_file() and ("/" in text or candidate.is_absolute() or text.startswith(".")):
        return parse_object_toml((candidate / OBJECT_TOML).resolve())
    if _NAME_RE.match(text):
        bundled = BUNDLED_DIR / text / OBJECT_TOML
        if bundled.is_file():
            return parse_object_toml(bundled, bundled=True)
        stored = _store_dir() / text / OBJECT_TOML
        if stored.is_file():
            return parse_object_toml(stored)
    known = ", ".join(list_objects()) or "none"
    raise ObjectNotFoundError(f"no object {text!r} (known: {known}; import one with 'ufg objects import')")
