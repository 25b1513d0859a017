"""The grasp synthesis CVAE (server.learn): lift success on unseen test objects against nearest-neighbour retrieval
in the same run, training time of the preset, time to sample 64 grasps.

A fresh data dir: scripted grasps of each hand on the bundled objects (turned about each object's axis), judged in
MuJoCo, stored in a real SQLite database and exported (NPZ) with the studio's exporter; one multi-hand model trained
on all exports (``--minutes`` caps the training wall time: the line says how many of the preset's steps ran); then
every test object (unseen in training) gets ``-n`` grasps per seed from the model and from the retrieval baseline,
each executed and lift-tested. JSON lines: one per hand and category (``value`` the model's lift success %,
``baseline`` retrieval's), one per hand overall, the training line and the sampling line.

    python bench/learn.py                       # inspire, shadow, hnu and the imported Allegro; cpu preset
    python bench/learn.py --hands inspire --preset tiny --minutes 0.2 --seeds 41 -n 1 --objects bottle_small bottle_large

``--data seed --data-dir DIR``: the seed set instead: ``DIR`` is a studio data dir where ``ufg dataset generate`` stored
generated grasps on family instances (its object store and SQLite database); each hand's generated grasps (pending
or accepted) are exported from it with the studio's exporter, split by object (held-out family instances are the
unseen test objects; ``--test-objects`` pins more, e.g. imported YCB objects, to the test side). ``--diagnose`` adds
the model on its own training objects (memorisation) and with z at the prior's mean (``z_scale`` 0).

    python bench/learn.py --data seed --data-dir /tmp/seed/data --hands inspire --minutes 30 --diagnose
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import emit

BENCH = "learn"
#: stored test grasps the ceiling line re-executes (spread evenly over the test split)
CEILING_GRASPS = 200
ALLEGRO = Path(os.environ.get("UFG_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def seed_exports(hands: list[str], work: Path, test_objects: list[str]) -> list[Path]:
    """Each hand's generated grasps (pending or accepted) in the current data dir's database, exported (NPZ) with
    the studio's exporter into ``work/export_<hand>``; objects matching ``test_objects`` pinned to the test side."""
    import fnmatch

    import sqlalchemy as sa

    from annotation_db.engine import make_engine, session_scope
    from annotation_db.export import ExportQuery, export_dataset
    from annotation_db.models import GraspObject

    engine = make_engine(None)
    if test_objects:
        with session_scope(engine) as s:
            for obj in s.scalars(sa.select(GraspObject)):
                if any(fnmatch.fnmatch(obj.name, p) for p in test_objects):
                    obj.split = "test"
    out = []
    for h in hands:
        query = ExportQuery(hand=h, fmt="npz", statuses=("pending", "accepted"), source="generated")
        export_dataset(engine, work / f"export_{h}", query, overwrite=True)
        out.append(work / f"export_{h}")
    engine.dispose()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", choices=("scripted", "seed"), default="scripted")
    ap.add_argument("--data-dir", type=Path, help="--data seed: the data dir holding the generated grasps")
    ap.add_argument(
        "--test-objects", nargs="*", default=[], metavar="PATTERN", help="--data seed: pin to test"
    )
    ap.add_argument("--hands", nargs="+", default=None, help="default: inspire shadow hnu allegro (scripted)")
    ap.add_argument("--objects", nargs="*", help="bundled objects (default: all)")
    ap.add_argument("--azimuths", nargs="*", type=float)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=JSON", help="preset overrides (e.g. w_kl=0.1)"
    )
    ap.add_argument("--minutes", type=float, default=6.0, help="training wall-time budget")
    ap.add_argument("--max-steps", type=int, default=None, help="steps instead of the preset's epochs")
    ap.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    ap.add_argument("-n", type=int, default=4, help="grasps per test object, seed and method")
    ap.add_argument("--eval-objects", nargs="*", help="only these test objects")
    ap.add_argument(
        "--diagnose", action="store_true", help="also: training objects, and z at the prior's mean"
    )
    ap.add_argument(
        "--rank",
        type=int,
        default=4,
        metavar="K",
        help="also rank K draws per grasp by the pre-check, for the model and retrieval alike (0: off)",
    )
    ap.add_argument(
        "--priors",
        nargs="*",
        default=["normal"],
        help="also judge the model's raw samples with these priors beside the config's (normal, aggregate)",
    )
    ap.add_argument("--prior", help="the prior the main figures sample from (default: the model's config)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument(
        "--eval-only",
        action="store_true",
        help="judge the stored --model-name again (its training line from model.json) instead of training one",
    )
    ap.add_argument("--model-name", help="the stored model's name (default bench-PRESET; replaced each run)")
    ap.add_argument("--workdir", type=Path, help="keep the data dir here (default: a temporary one)")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="ufg-bench-learn-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.data == "seed":
        if args.data_dir is None or not (args.data_dir / "ufg.sqlite3").is_file():
            ap.error("--data seed needs --data-dir DIR, a data dir holding `ufg dataset generate`'s grasps")
        os.environ["UFG_DATA_DIR"] = str(args.data_dir.resolve())
    else:
        os.environ["UFG_DATA_DIR"] = str(work / "data")
    from server.core.config import get_settings

    get_settings(fresh=True)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    from server.learn.data import read_export
    from server.learn.presets import preset
    from server.learn.train import models_dir, train
    from server.robots import load_hand

    hands = args.hands or (["inspire"] if args.data == "seed" else ["inspire", "shadow", "hnu", "allegro"])
    tables = []
    t0 = time.perf_counter()
    if args.data == "seed":
        for folder in seed_exports(hands, work, args.test_objects):
            t = read_export(folder, list(load_hand(folder.name.removeprefix("export_")).joint_names))
            tables.append(t)
            _data_note(t)
    else:
        from server.cli.learn import seed_export

        db = f"sqlite:///{work / 'grasps.sqlite3'}"
        for h in hands:
            if h == "allegro":
                from server.robots import import_hand

                import_hand(ALLEGRO / "hands" / "allegro_hand_menagerie" / "right_hand.xml", "allegro")
            s = seed_export(h, work / f"export_{h}", args.objects, args.azimuths, db=db, progress=False)
            print(
                json.dumps({"bench": BENCH, "note": "data", **{k: s[k] for k in ("hand", "tried", "held")}}),
                file=sys.stderr,  # the data behind the figures, not a figure: stdout holds only benchmark lines
                flush=True,
            )
            if s["held"]:
                tables.append(read_export(work / f"export_{h}", list(load_hand(h).joint_names)))
    data_s = time.perf_counter() - t0
    overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    cfg = preset(args.preset, **overrides)
    name = args.model_name or f"bench-{args.preset}"
    if args.eval_only:
        from server.learn.train import read_info

        info = read_info(name)
        cfg = dict(info["config"])
    else:
        shutil.rmtree(models_dir() / name, ignore_errors=True)  # a fresh model: never resume an earlier run's
        info = train(
            tables, cfg, name, progress=False, max_seconds=args.minutes * 60, max_steps=args.max_steps
        ).info
    per_step = info["train_time_s"] / max(1, info["steps"])
    per_epoch = sum(
        -(-int(((t.splits == "train") & (t.objects == o)).sum()) // int(cfg["batch"]))
        for t in tables
        for o in set(t.objects[t.splits == "train"].tolist())
    )
    full = per_epoch * int(cfg["epochs"]) if args.max_steps is None else args.max_steps
    emit(
        BENCH,
        f"train {args.preset} preset",
        info["train_time_s"] / 60,
        "min",
        target="<= 30 min on the seed set",
        data=args.data,
        overrides=overrides or None,
        steps=info["steps"],
        preset_steps=full,
        s_per_step=round(per_step, 3),
        projected_full_min=round(full * per_step / 60, 1),
        params=info["params"],
        first_loss=round(info["metrics"].get("first_loss", 0), 3),
        last_loss=round(info["metrics"]["loss"], 3),
        grasps=int(sum((t.splits == "train").sum() for t in tables)),
        train_objects=int(sum(len(set(t.objects[t.splits == "train"].tolist())) for t in tables)),
        data_s=round(data_s, 1),
        threads=torch.get_num_threads(),
        load=round(os.getloadavg()[0], 1),
        stored=info["created"] if args.eval_only else None,
    )
    evaluate_and_emit(args, name, tables)


def _data_note(t) -> None:
    print(
        json.dumps(
            {
                "bench": BENCH,
                "note": "data",
                "hand": t.hand,
                **{
                    f"{side}_{what}": int(v)
                    for side in ("train", "test")
                    for what, v in (
                        ("objects", len(set(t.objects[t.splits == side].tolist()))),
                        ("grasps", (t.splits == side).sum()),
                    )
                },
            }
        ),
        file=sys.stderr,
        flush=True,
    )


def _emit_table(args, report, label: str = "", extra: dict | None = None) -> None:
    from server.learn.evaluate import NN, RANKED

    table = {(t["hand"], t["category"], t["method"]): t for t in report["table"]}
    for (hand, cat, method), t in sorted(table.items()):
        if method.startswith(NN):
            continue
        ranked = method.endswith(RANKED)
        base = table.get((hand, cat, NN + RANKED if ranked else NN))
        emit(
            BENCH,
            f"lift success {hand} {cat}{label}" + (f" ranked (best of {args.rank})" if ranked else ""),
            100 * t["lift_success_mean"],
            "%",
            baseline=None if base is None else 100 * base["lift_success_mean"],
            baseline_name="nearest-neighbour retrieval (same objects, seeds"
            + (f", the same best-of-{args.rank} pre-check)" if ranked else ")"),
            rate=True,
            ratio=None
            if not base or not base["lift_success_mean"]
            else t["lift_success_mean"] / base["lift_success_mean"],
            target=">= 80 % for inspire (paper 69.55 %), above retrieval",
            std=round(100 * t["lift_success_std"], 1),
            baseline_std=None if base is None else round(100 * base["lift_success_std"], 1),
            force_closure=round(100 * t["force_closure"], 1),
            objects=len(
                {r["object"] for r in report["rows"] if r["hand"] == hand and cat in ("all", r["category"])}
            ),
            grasps=t["grasps"],
            seeds=args.seeds,
            prior=report.get("prior"),
            sample_s=round(t["time_s"], 3),
            load=round(os.getloadavg()[0], 1),
            digits=1,
            **(extra or {}),
        )


def evaluate_and_emit(args, name: str, tables) -> None:
    from server.learn.evaluate import evaluate, held, write_report
    from server.learn.sample import grasp_scene, sample_grasps, validate
    from server.learn.train import HandAssets, load_model
    from server.robots.description import quat_to_matrix

    work = args.workdir
    loaded = load_model(name)
    if args.prior:
        loaded.model.cfg["prior"] = args.prior
    prior = str(loaded.model.cfg.get("prior", "normal"))
    t0 = time.perf_counter()
    report = evaluate(
        loaded, seeds=args.seeds, n=args.n, objects=args.eval_objects, progress=False, rank_k=args.rank
    )
    report["prior"] = prior
    eval_s = time.perf_counter() - t0
    if work is not None:
        write_report(report, work / "eval")
    _emit_table(args, report, extra={"steps": loaded.info["steps"]})
    for other in args.priors:
        if other == prior:
            continue
        # the same model, z drawn from another prior (raw samples only): what the prior alone changes
        loaded.model.cfg["prior"] = other
        rep = evaluate(loaded, seeds=args.seeds, n=args.n, objects=args.eval_objects, progress=False)
        rep["prior"] = other
        _emit_table(args, rep, f" (prior {other})", extra={"steps": loaded.info["steps"]})
        loaded.model.cfg["prior"] = prior
    if args.diagnose:
        # memorisation: the same model on (a few of) its own training objects; and z at the prior's mean
        train_objs = sorted({o for d in loaded.info["data"] for o, s in d["splits"].items() if s == "train"})
        pick = train_objs[:: max(1, len(train_objs) // 10)]
        _emit_table(args, evaluate(loaded, split="train", seeds=args.seeds[:1], n=args.n, objects=pick,
                                   progress=False), " (training objects)")  # fmt: skip
        loaded.model.cfg["z_scale"] = 0.0
        _emit_table(args, evaluate(loaded, seeds=args.seeds[:1], n=args.n, objects=args.eval_objects,
                                   progress=False), " (z = 0)")  # fmt: skip
        loaded = load_model(name)
    # the judge's ceiling: the exports' own test-split grasps re-executed from their palm pose and joints on their
    # own objects (a model that reproduced them exactly would lift this often)
    scenes: dict = {}
    for t in tables:
        ha = HandAssets.build(t.hand, 64, 16)
        test_rows = np.flatnonzero(t.splits == "test")
        rows = test_rows[np.linspace(0, len(test_rows) - 1, min(CEILING_GRASPS, len(test_rows))).astype(int)]
        ok = [
            held(
                validate(
                    grasp_scene(t.hand, t.objects[i], scenes),
                    ha,
                    t.pos[i],
                    quat_to_matrix(t.quat[i : i + 1])[0],
                    t.theta[i],
                ).to_dict()
            )
            for i in rows
        ]
        per_cat = {
            c: round(
                100 * float(np.mean([k for k, i in zip(ok, rows, strict=True) if t.categories[i] == c])), 1
            )
            for c in sorted({str(t.categories[i]) for i in rows})
        }
        emit(
            BENCH,
            f"ceiling {t.hand}",
            100 * sum(ok) / max(1, len(ok)),
            "%",
            target=">= 95 %",
            grasps=len(ok),
            per_category=per_cat,
            load=round(os.getloadavg()[0], 1),
            digits=1,
            note="stored test grasps (all held when captured) re-executed from pose + joints: the judge's ceiling",
        )
    a = loaded.info["data"][0]
    tests = [o for o, s in a["splits"].items() if s == "test"]
    cache: dict = {}
    sample_grasps(loaded, a["hand"], tests[-1], 64, 0, {})  # warm-up: the first torch calls
    cold = sample_grasps(loaded, a["hand"], tests[0], 64, 0, cache).time_s  # encoders + 64 decodes
    warm = statistics.median(
        sample_grasps(loaded, a["hand"], tests[0], 64, s, cache).time_s for s in range(1, 6)
    )
    emit(
        BENCH,
        "sample 64 grasps",
        1000 * cold,
        "ms",
        target="<= 200 ms on CPU before validation",
        hand=a["hand"],
        object=tests[0],
        warm_ms=round(1000 * warm, 2),
        eval_s=round(eval_s, 1),
        note="value: a new object (hand and object encoded, 64 latent draws decoded); warm_ms: the same object again "
        "(its features kept, decoding only)",
    )


if __name__ == "__main__":
    main()
