"""``ufg hands ...``: list, show, check, import and remove robot hands.

- ``ufg hands list [--json]``
- ``ufg hands show NAME [--json]``: joints with limits, actuators with ranges, fingers, fingertips, DoF, J
- ``ufg hands check NAME``: compiles, validates, FK sanity, coupling rank; exit 1 with the reasons when it fails
- ``ufg hands import PATH [--name NAME] [--finger thumb=j1,j2,...] [--tip thumb=site_or_body] [--handedness left]
  [--model REL] [--force]``
- ``ufg hands remove NAME``
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from server.robots.description import HAND_TOML
from server.robots.errors import (
    HandFormatError,
    HandModelError,
    HandValidationError,
    ImportRejectedError,
    MeshNotFoundError,
)
from server.robots.loader import hand_toml_path, list_hands, load_hand
from server.robots.model import compile_hand
from server.robots.validate import Report, check_hand

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).


def register(subparsers: argparse._SubParsersAction) -> None:
    hands = subparsers.add_parser("hands", help="robot hands: list, show, check, import, remove")
    sub = hands.add_subparsers(dest="hands_command", metavar="ACTION")
    hands.set_defaults(func=lambda args: (hands.print_help(), 2)[1])

    p = sub.add_parser("list", help="bundled and imported hands")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("show", help="a hand's joints, limits, actuators, fingers, fingertips, DoF")
    p.add_argument("name", help="hand name (NAME_left for the mirrored variant) or a path to a hand folder")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("check", help="compile, validate, FK sanity and coupling rank; exit 1 when it fails")
    p.add_argument("name")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("import", help="import an MJCF .xml, a .urdf, a folder or a .zip (model + meshes)")
    p.add_argument("path")
    p.add_argument("--name", help="hand name in the store (default: from the model)")
    p.add_argument("--finger", action="append", default=[], metavar="FINGER=J1,J2,...",
                   help="override a detected finger's joints (proximal -> distal); repeatable")  # fmt: skip
    p.add_argument("--tip", action="append", default=[], metavar="FINGER=NAME",
                   help="override a fingertip (a site or body name); repeatable")  # fmt: skip
    p.add_argument("--handedness", choices=["right", "left"], help="override the detected handedness")
    p.add_argument("--model", help="the model file inside a zip/folder when there are several")
    p.add_argument("--force", action="store_true", help="replace an imported hand of the same name")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("remove", help="delete an imported hand (refused while the database's grasps use it)")
    p.add_argument("name")
    p.add_argument("--force", action="store_true", help="remove it even though grasps or sessions use it")
    p.set_defaults(func=cmd_remove)


def cmd_list(args: argparse.Namespace) -> int:
    from server.robots.store import is_bundled

    rows = []
    for name in list_hands():
        rows.append(
            {
                "name": name,
                "source": "bundled" if is_bundled(name) else "imported",
                "path": str(hand_toml_path(name).parent),
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:24s} {r['source']:9s} {r['path']}")
        if not rows:
            print("no hands (bundled hands live in assets/hands, `ufg hands import PATH` adds one)")
    return 0


def describe_json(name: str) -> dict:
    """The ``hands show --json`` document of a hand."""
    desc = load_hand(name)
    return {
        "name": desc.name,
        "version": desc.version,
        "handedness": desc.handedness,
        "mirrored_from": desc.mirrored_from,
        "model": str(desc.model_path),
        "format": desc.model_format,
        "dof": desc.dof,
        "joints": [
            {"name": j, "limits": [float(lo), float(hi)]}
            for j, (lo, hi) in zip(desc.joint_names, desc.limits, strict=True)
        ],
        "actuators": [
            {"name": a, "range": [float(lo), float(hi)]}
            for a, (lo, hi) in zip(desc.actuator_names, desc.actuator_ranges, strict=True)
        ],
        "fingers": {
            f: {"joints": s.joints, "tip": s.tip, "tip_kind": s.tip_kind} for f, s in desc.fingers.items()
        },
        "fingertips": {f: s.tip for f, s in desc.fingers.items()},
        "palm": {
            "body": desc.palm.body,
            "pos": desc.palm.pos.tolist(),
            "quat_wxyz": desc.palm.quat_wxyz.tolist(),
        },
        "coupling": desc.coupling.tolist(),
        "coupling_source": desc.coupling_source,
        "mapping": sorted(desc.mapping),
        "calibration_version": desc.calibration_version,
        "description": desc.description,
    }


def cmd_show(args: argparse.Namespace) -> int:
    doc = describe_json(args.name)
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(f"{doc['name']} ({doc['handedness']}, {doc['format']}, version {doc['version']}): {doc['dof']} DoF, "
          f"{len(doc['actuators'])} actuators")  # fmt: skip
    print(f"  model  {doc['model']}")
    print(f"  palm   {doc['palm']['body']} pos {np.round(doc['palm']['pos'], 4).tolist()}")
    for f, s in doc["fingers"].items():
        print(f"  {f:7s} tip {s['tip']} ({s['tip_kind']}): {', '.join(s['joints'])}")
    print("  joints")
    for j in doc["joints"]:
        print(f"    {j['name']:28s} [{j['limits'][0]:+.3f}, {j['limits'][1]:+.3f}]")
    print("  actuators")
    for a in doc["actuators"]:
        print(f"    {a['name']:28s} [{a['range'][0]:+.3f}, {a['range'][1]:+.3f}]")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    if not args.name.endswith(("_left", "_right")):
        hand_toml_path(args.name)  # an unknown name is bad input (exit 2), not a failed check
    try:
        desc = load_hand(args.name, validate=False)
        report = check_hand(desc, compile_hand(desc))
    except HandValidationError as exc:
        report = Report(errors=exc.problems or [str(exc)])
    except (HandFormatError, HandModelError, MeshNotFoundError) as exc:
        report = Report(errors=[str(exc)])
    if getattr(args, "json", False):
        print(
            json.dumps(
                {"ok": report.ok, "errors": report.errors, "warnings": report.warnings, "info": report.info},
                indent=2,
            )
        )
    else:
        status = "ok" if report.ok else "FAILED"
        info = report.info
        print(f"{args.name}: {status} (DoF {info.get('dof')}, actuators {info.get('actuators')}, "
              f"coupling rank {info.get('coupling_rank')})")  # fmt: skip
        for e in report.errors:
            print(f"  error: {e}")
        for w in report.warnings:
            print(f"  warning: {w}")
    return 0 if report.ok else 1


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items:
        if "=" not in item:
            raise ImportRejectedError(f"--{what} {item!r}: expected FINGER=VALUE", code="bad_option")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def cmd_import(args: argparse.Namespace) -> int:
    from server.robots.importer import import_hand

    fingers = {
        f: [j.strip() for j in v.split(",") if j.strip()] for f, v in _pairs(args.finger, "finger").items()
    }
    tips = _pairs(args.tip, "tip")
    result = import_hand(
        args.path,
        args.name,
        fingers=fingers,
        tips=tips,
        handedness=args.handedness,
        force=args.force,
        model=args.model,
    )
    d = result.desc
    if args.json:
        print(json.dumps({"name": d.name, "path": str(result.path), "dof": d.dof, "handedness": d.handedness,
                          "fingers": {f: s.tip for f, s in d.fingers.items()}, "notes": result.notes,
                          "repairs": result.repairs, "warnings": result.warnings}, indent=2))  # fmt: skip
        return 0
    print(f"imported {d.name} -> {result.path}")
    print(f"  {d.dof} DoF, {d.n_actuators} actuators, {d.handedness} hand, palm {d.palm.body}")
    for f, s in d.fingers.items():
        print(f"  {f:7s} tip {s.tip}: {', '.join(s.joints)}")
    for n in result.notes:
        print(f"  detected: {n}")
    for r in result.repairs:
        print(f"  repaired: {r}")
    for w in result.warnings:
        print(f"  warning: {w}", file=sys.stderr)
    return 0


def cmd_remove(args: argparse.Namespace) -> int:
    from server.cli.usage import check_removable
    from server.robots.store import remove_hand, store_dir

    usage = None
    if (store_dir() / args.name / HAND_TOML).is_file():  # else remove_hand says what is wrong
        usage = check_removable("hand", args.name, force=args.force)
    remove_hand(args.name)
    print(f"removed {args.name}" + (f"; it was used by {usage.text()}" if usage and usage.needs_model else ""))
    return 0
