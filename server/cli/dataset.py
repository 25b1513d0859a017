"""``ufg dataset ...``: seed the database with generated functional grasps.

``ufg dataset generate --hands inspire,shadow,hnu --objects 'mug_*' --per-object 70 [--seed S] [--engine local|ray]
[--workers N] [--ray-address ADDR] [--template NAME ...] [--preset seed] [--db URL] [--json]``
``ufg dataset stats [--plot PNG] [--json]`` / ``ufg dataset templates [--category CAT]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from server.errors import UserError

#: ``--preset seed``: the default seed set: every family's instances 0..39 (320 objects in 8 categories, generated
#: first when missing: the same bytes for everyone), the three bundled hands, 70 grasps kept per object.
PRESETS: dict[str, dict[str, Any]] = {
    # the seed set: 70 validated grasps per object for Inspire, 30 for Shadow and HNU (estimated at 1.2-1.4 h
    # on 2 cores from the measured pass rates and candidate costs; 70 for every hand: ~2.6 h)
    "seed": {"hands": "inspire,shadow,hnu", "objects": "*_s00[0-3][0-9]",
             "per_object": {"inspire": 70, "shadow": 30, "hnu": 30}, "seed": 0, "family_count": 40},
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("dataset", help="seed dataset: generated functional grasps for every hand")
    sub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])

    g = sub.add_parser("generate", help="generate, judge and store functional grasps (source=generated, pending)")
    g.add_argument("--hands", help="comma-separated hand names (e.g. inspire,shadow,hnu)")
    g.add_argument("--objects", action="append", default=None, metavar="PATTERN",
                   help="object name or glob, repeatable (e.g. 'mug_*')")
    g.add_argument("--per-object", type=int, default=None, help="validated grasps to keep per (hand, object)")
    g.add_argument("--seed", type=int, default=None, help="seed (same seed, same grasps; default 0)")
    g.add_argument("--template", action="append", default=None, metavar="NAME", help="only these templates")
    g.add_argument("--preset", choices=sorted(PRESETS), help="a named set: seed = every family, the bundled hands")
    g.add_argument("--engine", default=None, help="local (default; UFG_ENGINE) or ray")
    g.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    g.add_argument("--ray-address", default=None, help="Ray cluster (default UFG_RAY_ADDRESS or auto)")
    g.add_argument("--min-epsilon", type=float, default=0.0, help="least epsilon of a kept grasp (default 0)")
    g.add_argument("--max-penetration", type=float, default=0.005, help="metres (default 0.005)")
    g.add_argument("--disturbance", type=float, default=None, metavar="K",
                   help="also run the disturbance test: pushes of K x the object's weight from six directions")
    g.add_argument("--db", metavar="URL", help="database URL (default: UFG_DATABASE_URL or the data dir's SQLite)")
    g.add_argument("--json", action="store_true", help="print the summary as JSON")
    g.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    g.set_defaults(func=cmd_generate)

    st = sub.add_parser("stats", help="grasps per category/hand/source/status, template pass rates, diversity")
    st.add_argument("--plot", metavar="PNG", help="also draw grasps per category and hand and per-joint entropy")
    st.add_argument("--db", metavar="URL", help="database URL (default: UFG_DATABASE_URL or the data dir's SQLite)")
    st.add_argument("--json", action="store_true", help="print the statistics as JSON")
    st.set_defaults(func=cmd_stats)

    t = sub.add_parser("templates", help="list the functional grasp templates")
    t.add_argument("--category", help="only this category")
    t.set_defaults(func=cmd_templates)


def _options(args: argparse.Namespace) -> dict:
    preset = PRESETS.get(args.preset or "", {})
    hands = args.hands or preset.get("hands")
    objects = args.objects or ([preset["objects"]] if preset else None)
    per = args.per_object if args.per_object is not None else preset.get("per_object")
    if isinstance(per, dict) and args.hands:  # a preset's counts per hand; another hand gets the largest
        per = {h.strip(): per.get(h.strip(), max(per.values())) for h in args.hands.split(",") if h.strip()}
    if not hands or not objects or per is None:
        raise UserError("give --hands, --objects and --per-object (or --preset seed)", code="missing_option")
    return {"hands": [h.strip() for h in hands.split(",") if h.strip()], "patterns": objects, "per_object": per,
            "seed": args.seed if args.seed is not None else preset.get("seed", 0)}


def cmd_generate(args: argparse.Namespace) -> int:
    from annotation_db.engine import check_migrated, make_engine
    from server.dataset.engine import make_engine as make_batch_engine
    from server.dataset.generate import generate, plan
    from server.dataset.judge import JudgeParams

    opts = _options(args)
    if not (0.0 <= args.max_penetration <= 0.05) or args.min_epsilon < 0:
        raise UserError("--max-penetration must be in 0..0.05 m and --min-epsilon >= 0", code="bad_judge")
    if args.disturbance is not None:
        from server.sim.disturb import DisturbParams

        DisturbParams(force_x_weight=args.disturbance).validate()  # before any work
    if args.preset and PRESETS[args.preset].get("family_count"):
        from server.objects.categories import family_categories
        from server.objects.families import generate_family

        cats = list(family_categories())
        count = PRESETS[args.preset]["family_count"]
        with tqdm(total=len(cats) * count, unit="object", file=sys.stderr, desc="objects", mininterval=0.5,
                  disable=args.no_progress) as bar:  # fmt: skip
            generate_family(cats, count, 0, progress=lambda name: bar.update(1))
    plan(opts["hands"], opts["patterns"], opts["per_object"], opts["seed"], args.template)  # errors before any work
    db = make_engine(args.db)
    check_migrated(db)
    batch = make_batch_engine(args.engine, workers=args.workers, address=args.ray_address)
    disturbance = None
    if args.disturbance is not None:
        from server.sim.disturb import DisturbParams

        DisturbParams(force_x_weight=args.disturbance).validate()
        disturbance = {"force_x_weight": args.disturbance}
    judge = JudgeParams(min_epsilon=args.min_epsilon, max_penetration_m=args.max_penetration, disturbance=disturbance)
    bar = tqdm(unit="try", file=sys.stderr, desc="generate", mininterval=0.5, disable=args.no_progress)

    def progress(s) -> None:
        bar.update(s.tried - bar.n)
        rate = s.validated / s.seconds * 3600 if s.seconds else 0.0
        bar.set_postfix_str(f"tried {s.tried} validated {s.validated} ({rate:.0f}/h)")

    try:
        summary = generate(db, judge=judge, engine=batch, templates=args.template, progress=progress, **opts)
    finally:
        bar.close()
        batch.close()
    out = {"engine": batch.name, "workers": batch.workers, **summary.to_dict()}
    from server.dataset.stats import log_run

    log_run(summary.to_dict(), hands=opts["hands"], patterns=opts["patterns"], seed=opts["seed"], engine=batch.name)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"tried {summary.tried}, validated {summary.validated} (stored, pending review), duplicates dropped "
          f"{summary.duplicates}, already stored {summary.already}, {summary.seconds:.1f} s on {batch.name}")
    print(f"{'category/hand':<28} {'tried':>7} {'validated':>9} {'rate':>6}")
    for key, row in sorted(summary.by_group.items()):
        rate = row["validated"] / row["tried"] if row["tried"] else 0.0
        print(f"{key:<28} {row['tried']:>7} {row['validated']:>9} {rate:>6.0%}")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from annotation_db.engine import check_migrated, make_engine
    from server.dataset.stats import collect, plot

    db = make_engine(args.db)
    check_migrated(db)
    stats = collect(db)
    if args.plot:
        stats["plot"] = str(plot(stats, Path(args.plot)))
    if args.json:
        print(json.dumps(stats, indent=2))
        return 0
    print(f"{stats['grasps']} grasps; functional-part hit rate "
          f"{'-' if stats['functional_hit_rate'] is None else format(stats['functional_hit_rate'], '.0%')}")
    for key in ("category", "hand", "source", "status"):
        print(f"  by {key:<9} " + ", ".join(f"{k} {v}" for k, v in stats["by"][key].items()))
    for name, row in stats["pass_rate_per_template"].items():
        rate = "-" if row["rate"] is None else f"{row['rate']:.0%}"
        print(f"  template {name:<20} tried {row['tried']:>6}  validated {row['validated']:>6}  pass {rate}")
    for hand, row in stats["disturbance_by_hand"].items():
        print(f"  disturbance {hand:<8} passed {row['passed']}, failed {row['failed']}, not run {row['not_run']}")
    for hand, d in stats["diversity"].items():
        print(f"  diversity {hand:<10} {d['grasps']} grasps, mean joint entropy {d['mean_entropy_bits']:.2f} bits, "
              f"PCA std {', '.join(f'{v:.3f}' for v in d['pca_std_rad'])} rad")
    if args.plot:
        print(f"  plot: {stats['plot']}")
    return 0


def cmd_templates(args: argparse.Namespace) -> int:
    from server.dataset.templates import TEMPLATES, templates_for

    groups = templates_for(args.category) if args.category else [t for g in TEMPLATES.values() for t in g]
    for t in groups:
        need = f"{'/'.join(t.fingers)} on {t.part}" if t.part else "no part"
        avoid = f", clear of {', '.join(t.avoid)}" if t.avoid else ""
        print(f"{t.name:<20} {t.category:<13} {need}{avoid}: {t.description}")
    return 0
