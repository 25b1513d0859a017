"""Procedural object families: many instances per category, shapes drawn by seed, written into the object store.

A family is a category of :data:`server.objects.categories.CATEGORY_TABLE` plus a generator of
:mod:`server.objects.procedural` (the bundled objects' own: convex collision parts emitted directly, functional parts
placed by the generator). Instance ``seed`` of category ``mug`` is named ``mug_s0007`` (:func:`instance_name`); its
shape parameters are drawn uniformly from the category's size ranges by a NumPy generator seeded with the category
and the seed alone, so the same seed gives the same object, byte for byte, whichever batch it is generated in
(``--count 60 --seed 0`` and ``--count 10 --seed 50`` agree on ``mug_s0055``). Its mass is the category's density
times the solid's volume (the watertight mesh's for bottles and mugs, the convex parts' summed for the others).

:func:`generate_family` writes instances into ``settings.object_store`` (where imported objects live, so
``load_object``, ``ufg objects list`` and the API find them), skipping instances already there with the same bytes:
a run repeated or resumed after a kill writes nothing twice.

Public: :func:`instance_name`, :func:`parse_instance_name`, :func:`family_instance`, :func:`generate_family`,
:class:`FamilyReport`, :data:`MAX_COUNT`.
"""

from __future__ import annotations

import re
import shutil
import tempfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.core.config import get_settings
from server.objects import procedural as proc
from server.objects.build_assets import write_object
from server.objects.categories import category_spec
from server.objects.errors import ObjectError

#: The most instances one ``generate`` call makes (a count beyond it is a typo, not a dataset).
MAX_COUNT = 5000
#: Seeds are 0 .. MAX_SEED (names stay short and readable).
MAX_SEED = 999_999

GENERATOR = "server/objects/families.py"
_NAME_RE = re.compile(r"^(?P<category>[a-z_]+)_s(?P<seed>\d{4,6})$")


def instance_name(category: str, seed: int) -> str:
    """``("mug", 7)`` -> ``"mug_s0007"``."""
    return f"{category}_s{int(seed):04d}"


def parse_instance_name(name: str) -> tuple[str, int] | None:
    """``"mug_s0007"`` -> ``("mug", 7)``; None for a name that is not a family instance's."""
    m = _NAME_RE.match(name)
    return (m["category"], int(m["seed"])) if m else None


def _draw(category: str, seed: int) -> dict[str, float]:
    """The instance's shape parameters: each size range of the category drawn uniformly, in table order."""
    rng = np.random.default_rng([zlib.crc32(category.encode()), int(seed)])
    return {k: round(float(rng.uniform(r.lo, r.hi)), 5) for k, r in category_spec(category).sizes.items()}


def _solid_volume(obj: proc.ProceduralObject) -> float:
    if obj.mass_from == "mesh":
        return float(abs(obj.visual.volume))
    return float(sum(abs(p.volume) for p in obj.parts))


def _build(category: str, name: str, p: dict[str, float]) -> proc.ProceduralObject:
    """The generator of ``category`` at parameters ``p`` (mass 1 kg; :func:`family_instance` sets the real one)."""
    if category == "bottle":
        return proc.bottle(name, radius=p["radius"], height=p["height"], mass=1.0)
    if category == "mug":
        return proc.mug(name, radius=p["radius"], height=p["height"], mass=1.0, wall=p["wall"])
    if category == "drill":
        return proc.drill(name, size=p["size"], mass=1.0)
    if category == "spray_bottle":
        return proc.spray_bottle(name, size=p["size"], mass=1.0)
    if category == "flashlight":
        return proc.flashlight(name, radius=p["radius"], length=p["length"],
                               head_radius=p["radius"] * p["head_ratio"], mass=1.0)  # fmt: skip
    if category == "knife":
        return proc.knife(name, p["handle_length"], p["handle_width"], p["blade_length"], p["blade_width"], 1.0)
    if category == "hammer":
        return proc.hammer(name, p["handle_length"], p["handle_radius"], p["head_length"], p["head_size"], 1.0)
    if category == "spatula":
        return proc.spatula(name, p["handle_length"], p["handle_radius"], p["blade_length"], p["blade_width"], 1.0)
    raise ObjectError(f"category {category!r} has no family generator", code="unknown_category")


def family_instance(category: str, seed: int) -> tuple[proc.ProceduralObject, dict[str, float]]:
    """Instance ``seed`` of ``category``'s family and the shape parameters it was drawn with."""
    spec = category_spec(category)
    _check_seed(seed)
    params = _draw(category, seed)
    obj = _build(category, instance_name(category, seed), params)
    obj.mass = round(spec.density * _solid_volume(obj), 6)
    obj.description = f"{obj.description} (family {category}, seed {seed})"
    return obj, params


def _check_seed(seed: Any) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed <= MAX_SEED:
        raise ObjectError(f"seed must be an integer in 0..{MAX_SEED}, got {seed!r}", code="bad_seed")


def check_count(count: Any, seed: int = 0) -> None:
    """A count of instances is an integer in 1..:data:`MAX_COUNT` whose seeds stay within :data:`MAX_SEED`."""
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or not 1 <= count <= MAX_COUNT:
        raise ObjectError(f"--count must be an integer in 1..{MAX_COUNT}, got {count!r}", code="bad_count")
    _check_seed(seed)
    if seed + count - 1 > MAX_SEED:
        raise ObjectError(f"seeds {seed}..{seed + count - 1} pass {MAX_SEED}", code="bad_seed")


@dataclass
class FamilyReport:
    """What :func:`generate_family` did: instance names written, and those already there with the same bytes."""

    written: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return sorted(self.written + self.unchanged)


def _same_folder(a: Path, b: Path) -> bool:
    files_a = sorted(p.name for p in a.iterdir())
    files_b = sorted(p.name for p in b.iterdir())
    return files_a == files_b and all((a / f).read_bytes() == (b / f).read_bytes() for f in files_a)


def generate_family(
    categories: list[str],
    count: int,
    seed: int = 0,
    out_dir: Path | None = None,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
) -> FamilyReport:
    """Write ``count`` instances (seeds ``seed .. seed + count - 1``) of each of ``categories`` into ``out_dir``
    (default: the object store). An instance folder already there with the same bytes is left alone; one that
    differs (another generator version, an import of the same name) is an error unless ``force``. Each instance is
    built in a temporary folder and moved into place, so a killed run leaves no half-written object.
    ``progress(name)`` is called after each instance."""

    for c in categories:
        category_spec(c)
    check_count(count, seed)
    out = Path(out_dir) if out_dir is not None else get_settings().object_store
    out.mkdir(parents=True, exist_ok=True)
    report = FamilyReport()
    for category in categories:
        for s in range(seed, seed + count):
            obj, params = family_instance(category, s)
            target = out / obj.name
            with tempfile.TemporaryDirectory(prefix=".gen-", dir=out) as tmp:
                folder = write_object(obj, Path(tmp), source={
                    "generator": GENERATOR, "family": category, "seed": int(s), "origin": "bottom_centre",
                    "params": params,
                }, header="UFG Studio generated object {name} ({part}); server/objects/families.py; metres, z up")
                if target.exists():
                    if _same_folder(folder, target):
                        report.unchanged.append(obj.name)
                        if progress:
                            progress(obj.name)
                        continue
                    if not force:
                        raise ObjectError(
                            f"{target} exists with other contents (an import of that name, or an older generator): "
                            "give --force to replace it", code="name_taken",
                        )
                    shutil.rmtree(target)
                folder.rename(target)
            report.written.append(obj.name)
            if progress:
                progress(obj.name)
    return report
