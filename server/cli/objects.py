"""``ufg objects ...``: list, show, import, check, remove objects; rebuild the bundled ones.

``ufg objects import MESH_OR_MJCF --category CAT [--name N] [--scale S] [--up-axis AXIS] [--mass KG] [--collision PARTS]
[--force] [--part NAME=CX,CY,CZ,HX,HY,HZ ...]``
``ufg objects list [--json]`` / ``ufg objects show NAME [--json]`` / ``ufg objects check NAME`` /
``ufg objects part NAME [--set SPEC] [--remove PART]`` / ``ufg objects remove NAME`` /
``ufg objects build-bundled [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tqdm import tqdm

from server.core.config import get_settings
from server.errors import UserError
from server.objects.categories import family_categories
from server.objects.check import settle_on_plane
from server.objects.decompose import DecompositionParams
from server.objects.description import (
    BUNDLED_DIR,
    CATEGORIES,
    OBJECT_TOML,
    PART_SPEC_HELP,
    ObjectDescription,
    list_objects,
    load_object,
    normalize_category,
    parse_part_specs,
)
from server.objects.errors import ObjectError
from server.objects.importer import import_object, remove_object, set_parts
from server.objects.massprops import DEFAULT_DENSITY

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("objects", help="object library: list, show, import, check objects")
    sub = p.add_subparsers(dest="objects_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])

    q = sub.add_parser("list", help="list bundled and imported objects")
    q.add_argument("--json", action="store_true", help="one JSON array of object summaries")
    q.add_argument("--category", help="only objects of this category")
    q.set_defaults(func=cmd_list)

    q = sub.add_parser("show", help="show one object's description")
    q.add_argument("name", help="object name or path to its folder / object.toml")
    q.add_argument("--json", action="store_true", help="print the full description as JSON")
    q.set_defaults(func=cmd_show)

    q = sub.add_parser("import", help="import a mesh (OBJ/STL/PLY/GLB) or an MJCF model into the object store")
    q.add_argument("path", help="mesh or MJCF file")
    q.add_argument("--category", required=True, help=f"one of: {', '.join(CATEGORIES)}")
    q.add_argument("--name", help="object name (default: from the file or folder name)")
    q.add_argument("--scale", type=float, default=1.0, help="metres per file unit (0.001 for millimetres)")
    q.add_argument("--up-axis", default="z", metavar="AXIS",
                   help="the file's axis that points up: z (default), y (glTF/GLB, many OBJ exports), x, or a negative "
                   "one written with '=': --up-axis=-y")
    q.add_argument("--mass", type=float, help="mass in kg (default: the MJCF body's, else density x volume)")
    q.add_argument("--density", type=float, default=None, help="kg/m^3 when no mass is known (default 500)")
    q.add_argument("--collision", help="mesh file whose objects/components are the convex collision parts")
    q.add_argument("--coacd-threshold", type=float, default=None, help="CoACD concavity threshold (default 0.2)")
    q.add_argument("--force", action="store_true", help="replace an imported object with the same name")
    q.add_argument("--description", default="", help="free text stored with the object")
    q.add_argument("--part", action="append", default=[], metavar="SPEC",
                   help=f"a functional part (repeat for more): {PART_SPEC_HELP}")
    q.add_argument("--json", action="store_true", help="print the stored description as JSON")
    q.set_defaults(func=cmd_import)

    q = sub.add_parser("part", help="add, replace or remove an imported object's functional parts")
    q.add_argument("name", help="imported object name")
    q.add_argument("--set", action="append", default=[], metavar="SPEC", help=f"add or replace: {PART_SPEC_HELP}")
    q.add_argument("--description", default="", help="what the part is for (with --set)")
    q.add_argument("--remove", action="append", default=[], metavar="NAME", help="remove this part")
    q.set_defaults(func=cmd_part)

    q = sub.add_parser("check", help="compile the object in MuJoCo and drop it onto a plane")
    q.add_argument("name")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_check)

    q = sub.add_parser("remove", help="delete an imported object (refused while the database's grasps use it)")
    q.add_argument("name")
    q.add_argument("--force", action="store_true", help="remove it even though grasps or sessions use it")
    q.set_defaults(func=cmd_remove)

    q = sub.add_parser("generate", help="generate procedural family instances into the object store")
    q.add_argument("--category", action="append", default=[], help="a family's category (repeatable)")
    q.add_argument("--all", action="store_true", help="every family (server/objects/categories.py)")
    q.add_argument("--count", type=int, default=10, help="instances per category (default 10)")
    q.add_argument("--seed", type=int, default=0, help="first instance seed (names <category>_s<seed>)")
    q.add_argument("--out", type=Path, default=None, help="output folder (default: the object store)")
    q.add_argument("--force", action="store_true", help="replace an instance folder with other contents")
    q.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    q.set_defaults(func=cmd_generate)

    q = sub.add_parser("import-ycb", help="import the real YCB objects of the shared data folder, parts marked")
    q.add_argument("names", nargs="*", help="only these (default: all known, server/objects/ycb.py)")
    q.add_argument("--shared", type=Path, default=None, help="shared data folder (default UFG_SHARED_DATA or ../shared/data)")
    q.add_argument("--force", action="store_true", help="replace an earlier import")
    q.set_defaults(func=cmd_import_ycb)

    q = sub.add_parser("build-bundled", help="regenerate the bundled procedural objects (deterministic)")
    q.add_argument("names", nargs="*", help="only these objects (default: all)")
    q.add_argument("--out", type=Path, default=BUNDLED_DIR, help=f"output folder (default {BUNDLED_DIR})")
    q.set_defaults(func=cmd_build_bundled)


def _summary(obj: ObjectDescription) -> dict:
    return {
        "name": obj.name,
        "category": obj.category,
        "origin": "bundled" if obj.bundled else "imported",
        "mass": obj.mass,
        "size": [round(float(v), 4) for v in obj.size],
        "collision_parts": len(obj.collision_parts),
        "functional_parts": sorted(obj.functional_parts),
    }


def cmd_list(args: argparse.Namespace) -> int:
    rows, broken = [], []
    category = normalize_category(args.category) if getattr(args, "category", None) else None
    for name in list_objects():
        try:
            rows.append(_summary(load_object(name)))
        except UserError as exc:  # one bad object.toml must not hide the others
            broken.append({"name": name, "error": str(exc)})
    if category:
        rows, broken = [r for r in rows if r["category"] == category], []
    if args.json:
        print(json.dumps(rows + broken, indent=2))
        return 0
    if not rows and not broken:
        print("no objects")
        return 0
    print(f"{'name':<24} {'category':<13} {'origin':<9} {'mass kg':>8}  {'size cm (x y z)':<20} {'parts':>5}  functional")
    for r in rows:
        size = " ".join(f"{100 * v:.1f}" for v in r["size"])
        print(f"{r['name']:<24} {r['category']:<13} {r['origin']:<9} {r['mass']:>8.3f}  {size:<20} "
              f"{r['collision_parts']:>5}  {', '.join(r['functional_parts']) or '-'}")
    for b in broken:
        print(f"{b['name']:<24} cannot be loaded: {b['error']}")
    return 0


def _print_description(obj: ObjectDescription) -> None:
    d = obj.to_dict()
    print(f"{obj.name}  ({obj.category}, {'bundled' if obj.bundled else 'imported'}, v{obj.version})")
    if obj.description:
        print(f"  {obj.description}")
    print(f"  folder      {obj.root}")
    print(f"  scale       {obj.scale:g} m per file unit")
    print(f"  size        {' x '.join(f'{100 * v:.1f}' for v in obj.size)} cm (x y z)")
    print(f"  mass        {obj.mass:.4g} kg  (inertia from: {obj.mass_source})")
    print(f"  com         {', '.join(f'{v:+.4f}' for v in obj.com)} m")
    print(f"  inertia     diag {', '.join(f'{obj.inertia[i, i]:.3e}' for i in range(3))} kg m^2")
    print(f"  radius      {obj.radius:.4f} m (torque length L)")
    print(f"  visual      {obj.visual_mesh.name}; collision: {len(obj.collision_parts)} convex parts")
    for name, region in obj.functional_parts.items():
        c = ", ".join(f"{v:+.3f}" for v in region.center)
        h = ", ".join(f"{v:.3f}" for v in region.half_extents)
        print(f"  functional  {name}: box centre ({c}) half-size ({h}) m  {region.description}")
    for hand, pose in obj.scripted_grasps.items():
        print(f"  grasp       {hand}: {', '.join(f'{k}={v:g}' for k, v in pose.items())} (ufg sim grasp --save)")
    for note in d["notes"]:
        print(f"  note        {note}")


def cmd_show(args: argparse.Namespace) -> int:
    obj = load_object(args.name)
    if args.json:
        print(json.dumps(obj.to_dict(), indent=2))
    else:
        _print_description(obj)
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    params = DecompositionParams() if args.coacd_threshold is None else DecompositionParams(
        threshold=args.coacd_threshold)
    parts = parse_part_specs(args.part)  # before the import's minutes of work: a typo is refused at once
    result = import_object(
        args.path, args.category, name=args.name, scale=args.scale, up_axis=args.up_axis, mass=args.mass,
        density=DEFAULT_DENSITY if args.density is None else args.density, collision=args.collision,
        force=args.force, decomposition=params, description=args.description,
        progress=lambda message: print(message, file=sys.stderr, flush=True), functional=parts,
    )
    obj = result.description
    settle = settle_on_plane(obj)
    if args.json:
        print(json.dumps({**obj.to_dict(), "repair": result.repair.to_dict(), "settle": settle.to_dict()}, indent=2))
        return 0
    print(f"imported {obj.name} ({obj.category}) into {obj.root}")
    print(f"  repair: {result.repair.summary()}")
    print(f"  collision: {len(obj.collision_parts)} convex parts ({result.collision_source})")
    for note in result.notes:
        print(f"  note: {note}")
    state = "comes to rest" if settle.at_rest else (
        f"did NOT come to rest (speed {settle.linear_speed:.3g} m/s): check the collision parts")
    print(f"  drop test: {state} on a plane after {settle.sim_time:.1f} s")
    return 0


def cmd_part(args: argparse.Namespace) -> int:
    if not args.set and not args.remove:
        raise ObjectError("nothing to do: give --set SPEC and/or --remove NAME", code="bad_part")
    obj = set_parts(args.name, add=parse_part_specs(args.set, args.description), remove=args.remove)
    for name, region in sorted(obj.functional_parts.items()):
        c = ", ".join(f"{v:.4f}" for v in region.center)
        h = ", ".join(f"{v:.4f}" for v in region.half_extents)
        print(f"{obj.name}: functional {name}: box centre ({c}) half-size ({h}) m  {region.description}")
    if not obj.functional_parts:
        print(f"{obj.name}: no functional parts")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    obj = load_object(args.name)
    result = settle_on_plane(obj)
    if args.json:
        print(json.dumps({"name": obj.name, **result.to_dict()}, indent=2))
    else:
        print(f"{obj.name}: compiles; {'at rest' if result.at_rest else 'NOT at rest'} after {result.sim_time:.1f} s "
              f"(speed {result.linear_speed:.2g} m/s, {result.angular_speed:.2g} rad/s, "
              f"lowest point {1000 * result.lowest_point:+.1f} mm, tilt {result.tilt_rad * 57.2958:.1f} deg)")
    return 0 if result.at_rest else 1


def cmd_remove(args: argparse.Namespace) -> int:
    from server.cli.usage import check_removable

    usage = None
    if (get_settings().object_store / args.name / OBJECT_TOML).is_file():  # else remove_object says what is wrong
        usage = check_removable("object", args.name, force=args.force)
    path = remove_object(args.name)
    print(f"removed {args.name} ({path})" + (f"; it was used by {usage.text()}" if usage and usage.needs_model else ""))
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from server.objects.families import check_count, generate_family

    cats = list(family_categories()) if args.all else [normalize_category(c) for c in args.category]
    if not cats:
        raise ObjectError("give --category CAT (repeatable) or --all", code="no_category")
    check_count(args.count, args.seed)
    with tqdm(total=len(cats) * args.count, unit="object", file=sys.stderr, desc="generate", mininterval=0.5,
              disable=args.no_progress) as bar:  # fmt: skip

        def progress(name: str) -> None:
            bar.update(1)
            bar.set_postfix_str(name)

        report = generate_family(cats, args.count, args.seed, out_dir=args.out, force=args.force, progress=progress)
    print(f"{len(report.written)} written, {len(report.unchanged)} already there (same bytes), "
          f"{len(cats)} categories: {', '.join(cats)}")
    return 0


def cmd_import_ycb(args: argparse.Namespace) -> int:
    from server.objects.ycb import YCB_OBJECTS, import_ycb

    shared = args.shared or Path(os.environ.get("UFG_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared"
                                                / "data"))  # fmt: skip
    for name in args.names or list(YCB_OBJECTS):
        obj = import_ycb(name, shared, force=args.force)
        print(f"{obj.name} ({obj.category}): parts {', '.join(sorted(obj.functional_parts))}")
    return 0


def cmd_build_bundled(args: argparse.Namespace) -> int:
    from server.objects.build_assets import build_bundled

    for folder in build_bundled(args.out, names=args.names or None):
        print(folder)
    return 0
