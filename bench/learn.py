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
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import emit

BENCH = "learn"
ALLEGRO = Path(os.environ.get("UFG_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hands", nargs="+", default=["inspire", "shadow", "hnu", "allegro"])
    ap.add_argument("--objects", nargs="*", help="bundled objects (default: all)")
    ap.add_argument("--azimuths", nargs="*", type=float)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--minutes", type=float, default=6.0, help="training wall-time budget")
    ap.add_argument("--seeds", type=int, nargs="+", default=[41, 42, 43])
    ap.add_argument("-n", type=int, default=4, help="grasps per test object, seed and method")
    ap.add_argument("--workdir", type=Path, help="keep the data dir here (default: a temporary one)")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="ufg-bench-learn-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ["UFG_DATA_DIR"] = str(work / "data")
    from server.core.config import get_settings

    get_settings(fresh=True)
    import torch

    from server.cli.learn import seed_export
    from server.learn.data import read_export
    from server.learn.evaluate import NN, evaluate, write_report
    from server.learn.presets import preset
    from server.learn.sample import sample_grasps
    from server.learn.train import load_model, train
    from server.robots import load_hand

    hands = []
    for h in args.hands:
        if h == "allegro":
            from server.robots import import_hand

            import_hand(ALLEGRO / "hands" / "allegro_hand_menagerie" / "right_hand.xml", "allegro")
        hands.append(h)
    db = f"sqlite:///{work / 'grasps.sqlite3'}"
    tables = []
    t0 = time.perf_counter()
    for h in hands:
        s = seed_export(h, work / f"export_{h}", args.objects, args.azimuths, db=db, progress=False)
        print(
            json.dumps({"bench": BENCH, "note": "data", **{k: s[k] for k in ("hand", "tried", "held")}}),
            file=sys.stderr,  # the data behind the figures, not a figure: stdout holds only benchmark lines
            flush=True,
        )
        if s["held"]:
            tables.append(read_export(work / f"export_{h}", list(load_hand(h).joint_names)))
    data_s = time.perf_counter() - t0
    cfg = preset(args.preset)
    trained = train(tables, cfg, "bench", progress=False, max_seconds=args.minutes * 60)
    info = trained.info
    per_step = info["train_time_s"] / max(1, info["steps"])
    per_epoch = sum(
        -(-int(((t.splits == "train") & (t.objects == o)).sum()) // int(cfg["batch"]))
        for t in tables
        for o in set(t.objects[t.splits == "train"].tolist())
    )
    full = per_epoch * int(cfg["epochs"])
    emit(
        BENCH,
        f"train {args.preset} preset",
        info["train_time_s"] / 60,
        "min",
        target="<= 30 min on the seed set",
        steps=info["steps"],
        preset_steps=full,
        s_per_step=round(per_step, 3),
        projected_full_min=round(full * per_step / 60, 1),
        params=info["params"],
        first_loss=round(info["metrics"].get("first_loss", 0), 3),
        last_loss=round(info["metrics"]["loss"], 3),
        grasps=int(sum((t.splits == "train").sum() for t in tables)),
        data_s=round(data_s, 1),
        threads=torch.get_num_threads(),
    )
    loaded = load_model("bench")
    t0 = time.perf_counter()
    report = evaluate(loaded, seeds=args.seeds, n=args.n, progress=False)
    eval_s = time.perf_counter() - t0
    write_report(report, work / "eval")
    table = {(t["hand"], t["category"], t["method"]): t for t in report["table"]}
    for (hand, cat, method), t in sorted(table.items()):
        if method == NN:
            continue
        base = table.get((hand, cat, NN))
        emit(
            BENCH,
            f"lift success {hand} {cat}",
            100 * t["lift_success_mean"],
            "%",
            baseline=None if base is None else 100 * base["lift_success_mean"],
            baseline_name="nearest-neighbour retrieval (same objects, seeds)",
            rate=True,
            ratio=None
            if not base or not base["lift_success_mean"]
            else t["lift_success_mean"] / base["lift_success_mean"],
            target=">= 80 % for inspire (paper 69.55 %), above retrieval",
            std=round(100 * t["lift_success_std"], 1),
            baseline_std=None if base is None else round(100 * base["lift_success_std"], 1),
            force_closure=round(100 * t["force_closure"], 1),
            grasps=t["grasps"],
            seeds=args.seeds,
            digits=1,
        )
    # the judge's ceiling: the exports' own test-split grasps re-executed from their palm pose and joints on their
    # own objects (a model that reproduced them exactly would lift this often)
    from server.learn.sample import grasp_scene, validate
    from server.learn.train import HandAssets
    from server.robots.description import quat_to_matrix

    scenes: dict = {}
    for t in tables:
        ha = HandAssets.build(t.hand, 64, 16)
        rows = [i for i in range(len(t)) if t.splits[i] == "test"][:12]
        ok = [
            validate(
                grasp_scene(t.hand, t.objects[i], scenes),
                ha,
                t.pos[i],
                quat_to_matrix(t.quat[i : i + 1])[0],
                t.theta[i],
            ).lift_passed
            for i in rows
        ]
        emit(
            BENCH,
            f"ceiling {t.hand}",
            100 * sum(ok) / max(1, len(ok)),
            "%",
            grasps=len(ok),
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
