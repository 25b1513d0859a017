"""``ufg learn``: the grasp synthesis CVAE from the command line (needs torch: ``pip install 'ufg-studio[learn]'``).

ufg learn seed --hand H --out EXPORT_DIR                 a small real training set: scripted grasps, stored + exported
ufg learn train --data EXPORT_DIR [...] --preset cpu --out NAME   train (resumable), store the model
ufg learn list | ufg learn show NAME                     the stored models (no torch needed)
ufg learn activate NAME                                  the model POST /api/proposals samples from
ufg learn sample --model NAME --hand H --object O -n 64 [--validate] [--out FILE.jsonl|.npz]
ufg learn eval --model NAME --split test --seeds 41 42 43 [--out DIR]   lift success vs nearest-neighbour retrieval
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from server.errors import UserError

TORCH_COMMANDS = ("train", "sample", "eval")
STUDIO_SOURCES = ("human", "generated", "model")


class LearnCliError(UserError):
    code = "learn_cli"


def _need_torch(command: str) -> None:
    if importlib.util.find_spec("torch") is None:
        raise LearnCliError(
            f"`ufg learn {command}` needs torch, which is not installed: pip install 'ufg-studio[learn]' (the "
            f"commands that need it: {', '.join('ufg learn ' + c for c in TORCH_COMMANDS)}; the rest of the "
            "studio runs without it)",
            code="torch_missing",
        )


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "learn", help="grasp synthesis CVAE: train on exports, sample, evaluate (needs torch)"
    )
    sub = p.add_subparsers(dest="learn_command", metavar="LEARN_COMMAND")

    s = sub.add_parser(
        "seed",
        help="a small real training set: scripted grasps on the bundled objects, judged in "
        "MuJoCo, stored in the database and exported (npz)",
    )
    s.add_argument("--hand", required=True, help="hand name (ufg hands list)")
    s.add_argument("--objects", nargs="*", help="object names (default: every bundled object)")
    s.add_argument(
        "--azimuths", nargs="*", type=float, help="azimuths (deg) to turn each grasp about the object"
    )
    s.add_argument("--out", type=Path, required=True, help="export folder to write")
    s.add_argument("--format", default="npz", choices=("npz", "parquet"))
    s.add_argument(
        "--db", metavar="URL", help="database URL (default: UFG_DATABASE_URL or the data dir's SQLite)"
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_seed)

    t = sub.add_parser(
        "train", help="train the CVAE on one or more exports (one per hand) or the studio's grasps; resumable"
    )
    src = t.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, nargs="+", help="export folders (ufg export --format npz)")
    src.add_argument(
        "--from-studio",
        action="store_true",
        help="export the studio's accepted grasps of --sources for --hands first (into the model's folder, "
        "data/<hand>) and train on them",
    )
    t.add_argument(
        "--hands", nargs="+", help="with --from-studio: these hands (default: every hand with such grasps)"
    )
    t.add_argument(
        "--sources",
        nargs="+",
        default=list(STUDIO_SOURCES),
        choices=("human", "generated", "imported", "model"),
        help="with --from-studio: the grasps' sources (default: human generated model)",
    )
    t.add_argument("--db", metavar="URL", help="with --from-studio: database URL (default: the studio's)")
    t.add_argument("--preset", default="cpu", help="tiny, cpu (default) or paper")
    t.add_argument("--out", required=True, help="model name (stored under the data dir's models/)")
    t.add_argument("--epochs", type=int, help="override the preset's epochs")
    t.add_argument("--max-steps", type=int, help="stop after this many steps in all")
    t.add_argument("--seed", type=int, help="override the preset's seed")
    t.add_argument("--lr", type=float, help="override the preset's learning rate (Adam)")
    t.add_argument(
        "--no-augment",
        action="store_true",
        help="no random turn of object and grasps about the vertical per batch (the preset turns them)",
    )
    t.add_argument("--conditioning", choices=("pointcloud", "none", "onehot"), help="the paper's ablations")
    t.add_argument("--json", action="store_true")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_train)

    ls = sub.add_parser("list", help="the stored models")
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=cmd_list)
    sh = sub.add_parser("show", help="one stored model: config, data, metrics")
    sh.add_argument("name")
    sh.set_defaults(func=cmd_show)
    ac = sub.add_parser(
        "activate", help="make a stored model the active one: the studio's proposals sample from it"
    )
    ac.add_argument("name")
    ac.add_argument(
        "--db", metavar="URL", help="database URL for the audit log (default: UFG_DATABASE_URL or the data dir's)"
    )
    ac.add_argument("--by", default="", help="who activates it (recorded beside it)")
    ac.set_defaults(func=cmd_activate)

    sa = sub.add_parser("sample", help="propose grasps for a hand on an object")
    sa.add_argument("--model", required=True)
    sa.add_argument("--hand", required=True)
    sa.add_argument("--object", required=True, dest="obj")
    sa.add_argument("-n", type=int, default=64, help="how many grasps (default 64)")
    sa.add_argument("--seed", type=int, default=0)
    sa.add_argument(
        "--validate",
        action="store_true",
        help="execute and judge each in MuJoCo (force closure, epsilon, penetration, parts, lift test)",
    )
    sa.add_argument("--out", type=Path, help=".jsonl (default: stdout) or .npz")
    sa.add_argument(
        "--records",
        type=Path,
        help="with --validate: write each judged grasp's record here "
        "(<folder>/grasp_<i>.json, for ufg sim lift)",
    )
    sa.set_defaults(func=cmd_sample)

    ev = sub.add_parser(
        "eval", help="lift success on the unseen test objects, with the nearest-neighbour baseline"
    )
    ev.add_argument("--model", required=True)
    ev.add_argument("--split", default="test", choices=("test", "train"))
    ev.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    ev.add_argument("-n", type=int, default=8, help="grasps per object and seed (default 8)")
    ev.add_argument("--objects", nargs="*", help="only these objects")
    ev.add_argument("--hands", nargs="*", help="only these hands")
    ev.add_argument(
        "--compare",
        nargs="*",
        default=[],
        help="other models judged on the same objects and seeds (e.g. trained with --conditioning none / onehot; "
        "@active: the active model)",
    )
    ev.add_argument("--out", type=Path, help="report folder (default: the model's folder/eval)")
    ev.add_argument("--no-progress", action="store_true")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


# --------------------------------------------------------------------------------------------------------- seed


def seed_export(
    hand: str,
    out: Path,
    objects=None,
    azimuths=None,
    db: str | None = None,
    fmt: str = "npz",
    progress: bool = True,
) -> dict:
    """Scripted grasps of ``hand`` on ``objects`` judged in MuJoCo, stored in the database (held: accepted, else
    rejected; source ``scripted``) and exported with the studio's exporter. Returns a summary."""
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.export import ExportQuery, export_dataset
    from annotation_db.migrate import upgrade
    from server.learn.scripted import DEFAULT_AZIMUTHS, scripted_records
    from server.objects import list_objects, load_object
    from server.robots import load_hand

    desc = load_hand(hand)
    objects = list(objects or list_objects())
    engine = make_engine(db)
    upgrade(engine)
    with session_scope(engine) as s:
        try:
            queries.get_hand(s, hand)
        except UserError:
            queries.register_hand(
                s, hand, joint_names=list(desc.joint_names), actuator_names=list(desc.actuator_names)
            )
        for o in objects:
            try:
                queries.get_object(s, o)
            except UserError:
                queries.register_object(s, o, load_object(o).category)
    bar = None
    if progress:
        bar = tqdm(unit="grasp", file=sys.stderr, desc=f"scripted {hand}", mininterval=0.5)
    held = tried = 0
    recs = []
    for rec, ok in scripted_records(
        hand, objects, azimuths or DEFAULT_AZIMUTHS, progress=(lambda n: bar.update(1)) if bar else None
    ):
        recs.append(dataclasses.replace(rec, status="accepted" if ok else "rejected"))
        held += ok
        tried += 1
    if bar is not None:
        bar.close()
    with session_scope(engine) as s:
        queries.add_grasps(s, recs)
    result = export_dataset(engine, out, ExportQuery(hand=hand, fmt=fmt), overwrite=True)
    engine.dispose()
    return {
        "hand": hand,
        "tried": tried,
        "held": held,
        "out": str(out),
        "exported": result.rows,
        "splits": result.manifest["splits"],
    }


def cmd_seed(args: argparse.Namespace) -> int:
    summary = seed_export(
        args.hand, args.out, args.objects, args.azimuths, args.db, args.format, not args.no_progress
    )
    print(json.dumps(summary))
    return 0


# -------------------------------------------------------------------------------------------------------- train


def cmd_train(args: argparse.Namespace) -> int:
    _need_torch("train")
    from server.learn.data import read_export
    from server.learn.presets import preset
    from server.learn.train import train
    from server.robots import load_hand

    _check_name(args.out)
    cfg = preset(
        args.preset,
        epochs=args.epochs,
        seed=args.seed,
        conditioning=args.conditioning,
        lr=args.lr,
        augment_z=False if args.no_augment else None,
    )
    if args.from_studio:
        args.data = studio_exports(args.out, args.hands, args.sources, args.db)
    elif args.hands or args.db:
        raise LearnCliError("--hands and --db go with --from-studio; --data names the exports to train on")
    tables = []
    for folder in args.data:
        manifest_hand = _export_hand(folder)
        desc = load_hand(manifest_hand)
        tables.append(read_export(folder, expect_joint_names=list(desc.joint_names)))
    hands = [t.hand for t in tables]
    if len(set(hands)) != len(hands):
        raise LearnCliError(f"--data: two exports of one hand ({hands}); give one export per hand")
    trained = train(tables, cfg, args.out, progress=not args.no_progress, max_steps=args.max_steps)
    info = trained.info
    if args.json:
        print(json.dumps(info))
    else:
        m = info["metrics"]
        print(
            f"model {args.out}: {info['params']} parameters, hands {', '.join(info['hands'])}, {info['steps']} "
            f"steps in {info['train_time_s']:.1f} s; loss {m.get('first_loss', float('nan')):.3f} -> "
            f"{m.get('loss', float('nan')):.3f} (translation {m.get('trans_m', 0) * 100:.2f} cm, joints "
            f"{m.get('joint_rad', 0):.3f} rad); stored in {trained.folder} (loss curve: loss.png)"
        )
    return 0


def studio_exports(name: str, hands, sources, db: str | None = None) -> list[Path]:
    """Export the accepted grasps of ``sources`` (:data:`annotation_db.queries.SOURCE_GROUPS` names) of each hand
    (default: every hand with such grasps) with the studio's exporter (NPZ) into ``models/<name>/data/<hand>``;
    the folders. A model's folder that holds an export already keeps it when the studio's grasps are the same
    (same manifest: a resumed run trains on what it started on) and refuses to mix in a new one."""

    import sqlalchemy as sa

    from annotation_db.engine import make_engine, session_scope
    from annotation_db.export import ExportQuery, export_dataset
    from annotation_db.export.source import EmptyExportError
    from annotation_db.migrate import upgrade
    from annotation_db.models import Grasp, Hand
    from annotation_db.queries import SOURCE_GROUPS, source_groups
    from server.learn.store import models_dir

    _check_name(name)
    groups = source_groups(list(sources or STUDIO_SOURCES))
    values = [v for g in groups for v in SOURCE_GROUPS[g]]
    engine = make_engine(db)
    try:
        upgrade(engine)
        with session_scope(engine, readonly=True) as s:
            have = set(
                s.scalars(
                    sa.select(Hand.name).join(Grasp, Grasp.hand_id == Hand.id)
                    .where(Grasp.status == "accepted", Grasp.source.in_(values)).distinct()
                )
            )  # fmt: skip
        chosen = list(hands) if hands else sorted(have)
        if not chosen or not set(chosen) & have:
            raise LearnCliError(
                f"the studio has no accepted grasps from {', '.join(groups)}"
                + (f" of {', '.join(chosen)}" if chosen else "")
                + ": review some (or ufg learn seed / ufg dataset generate), or choose other --sources",
                code="empty_export",
            )
        missing = [h for h in chosen if h not in have]
        if missing:
            raise LearnCliError(
                f"no accepted grasps of {', '.join(missing)} from {', '.join(groups)} (hands with some: "
                f"{', '.join(sorted(have)) or 'none'})",
                code="empty_export",
            )
        folders = []
        root = models_dir() / name / "data"
        for hand in chosen:
            out = root / hand
            query = ExportQuery(hand=hand, fmt="npz", source=",".join(groups))
            if not (out / "manifest.json").is_file():
                export_dataset(engine, out, query)
            else:
                fresh = root / f".fresh-{hand}"
                try:
                    export_dataset(engine, fresh, query, overwrite=True)
                    same = (fresh / "manifest.json").read_bytes() == (out / "manifest.json").read_bytes()
                finally:
                    shutil.rmtree(fresh, ignore_errors=True)
                if not same:
                    raise LearnCliError(
                        f"model {name!r} was started on the studio's grasps of {hand} as they were ({out}); "
                        "they have changed since: train a new model (--out ANOTHER_NAME)",
                        code="checkpoint_mismatch",
                    )
            folders.append(out)
    except EmptyExportError as exc:
        raise LearnCliError(str(exc), code="empty_export") from None
    finally:
        engine.dispose()
    return folders


def _check_name(name: str) -> None:
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", name or ""):
        raise LearnCliError(
            f"--out {name!r}: a model name is letters, digits, '_', '-', '.' (at most 64)", code="bad_name"
        )


def _export_hand(folder: Path) -> str:
    from server.learn.data import _manifest

    manifest, _ = _manifest(Path(folder))
    hands = list(manifest.get("hands") or {})
    if len(hands) != 1:
        raise LearnCliError(
            f"{folder}: manifest.json names {len(hands)} hands, expected one", code="bad_manifest"
        )
    return hands[0]


# --------------------------------------------------------------------------------------------------- list / show


def cmd_list(args: argparse.Namespace) -> int:
    from server.learn.store import active_model, list_models, model_summary

    active = active_model()
    rows = []
    for name in list_models():
        m = model_summary(name, active)
        rows.append(
            {
                "name": name,
                "active": m["active"],
                "preset": m["preset"],
                "hands": m["hands"],
                "params": m["params"],
                "steps": m["steps"],
                "loss": m["metrics"].get("loss"),
                "created": m["created"],
            }
        )
    if args.json:
        print(json.dumps(rows))
    elif not rows:
        print("no models yet: ufg learn train --data EXPORT_DIR --out NAME")
    else:
        for r in rows:
            loss = "-" if r["loss"] is None else f"{r['loss']:.3f}"
            print(
                f"{'*' if r['active'] else ' '} {r['name']:24s} {r['preset'] or '':6s} {','.join(r['hands']):24s} "
                f"{r['params'] or 0:>9d} params {r['steps'] or 0:>6d} steps  loss {loss}  {r['created']}"
            )
        if active:
            print(f"(* active: {active})")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from server.learn.store import active_model, model_summary

    print(json.dumps(model_summary(args.name, active_model(), full=True), indent=1))
    return 0


def cmd_activate(args: argparse.Namespace) -> int:
    """Record the model as active (``models/active.json``) and the act in the database's audit log."""
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade
    from server.learn.store import activate_model

    record = activate_model(args.name, by=args.by)
    engine = make_engine(args.db)
    try:
        upgrade(engine)
        with session_scope(engine) as s:
            queries.audit(s, None, "model.activate", "model", args.name, record)
    finally:
        engine.dispose()
    print(f"active model: {args.name} (weights {record['weights_sha256'][:12]}...); POST /api/proposals samples from it")
    return 0


# ------------------------------------------------------------------------------------------------------- sample


def cmd_sample(args: argparse.Namespace) -> int:
    _need_torch("sample")

    from server.learn.sample import grasp_scene, sample_grasps, validate
    from server.learn.train import load_model

    if args.n < 1:
        raise LearnCliError(f"-n must be >= 1, got {args.n}")
    loaded = load_model(args.model)
    assets: dict = {}
    prop = sample_grasps(loaded, args.hand, args.obj, args.n, args.seed, assets)
    rows = prop.rows()
    if args.validate:
        scene = grasp_scene(args.hand, args.obj)
        ha = assets[("hand", args.hand)]
        if args.records:
            args.records.mkdir(parents=True, exist_ok=True)
        for i, row in enumerate(rows):
            v = validate(scene, ha, prop.pos[i], prop.R[i], prop.theta[i])
            row.update(v.to_dict())
            if args.records:
                path = args.records / f"grasp_{i:03d}.json"
                path.write_text(json.dumps(v.record.to_dict()), encoding="utf-8")
                row["record"] = str(path)
    if args.out and args.out.suffix == ".npz":
        np.savez(
            args.out,
            base_pos=prop.pos,
            rotation=prop.R,
            joint_values=prop.theta,
            joint_names=np.array(prop.joint_names),
            **({"lift_passed": np.array([r["lift_passed"] for r in rows])} if args.validate else {}),  # type: ignore[arg-type]  # numpy stubs
        )
    else:
        text = "".join(json.dumps(r) + "\n" for r in rows)
        if args.out:
            args.out.write_text(text, encoding="utf-8")
        else:
            sys.stdout.write(text)
    msg = f"{len(rows)} grasps of {args.hand} on {args.obj} sampled in {prop.time_s * 1000:.1f} ms"
    if args.validate:
        msg += f"; lift test passed {sum(r['lift_passed'] for r in rows)}/{len(rows)}"
    print(msg, file=sys.stderr)
    return 0


# --------------------------------------------------------------------------------------------------------- eval


def cmd_eval(args: argparse.Namespace) -> int:
    _need_torch("eval")
    from server.learn.evaluate import evaluate, write_report
    from server.learn.store import active_model
    from server.learn.train import load_model, models_dir

    names = [active_model(required=True) if c == "@active" else c for c in args.compare]
    loaded = load_model(args.model)
    compare = [load_model(name) for name in names if name != args.model]
    t0 = time.perf_counter()
    report = evaluate(
        loaded,
        split=args.split,
        seeds=args.seeds,
        n=args.n,
        objects=args.objects,
        hands=args.hands,
        progress=not args.no_progress,
        compare=compare,
    )
    out = args.out or (models_dir() / args.model / "eval")
    paths = write_report(report, out)
    if args.json:
        print(json.dumps(report["summary"]))
    else:
        for line in report["lines"]:
            print(line)
        print(f"report: {paths['md']} ({time.perf_counter() - t0:.0f} s)")
    return 0
