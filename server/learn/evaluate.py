"""``ufg learn eval``: the paper's Table III on our MuJoCo judge.

For every hand the model knows and every object of the chosen split (the unseen test objects by default), each seed
draws ``n`` grasps from the model and ``n`` from the nearest-neighbour baseline, and every grasp is executed and judged
(:func:`server.sim.validate`-style: force closure + epsilon, penetration, functional-part contacts, lift test). The
baseline (retrieval): the training object of the same category closest in size (bounding-box extents), its training
grasps moved onto the test object (palm positions about the clouds' centroids;
rotations and joints kept: the height scaled by the heights' ratio, the
sideways offset shortened by the change of radius so the palm keeps its distance to the surface). Models given with ``compare`` (e.g. the no-condition and one-hot ablations) are judged on
the same objects and seeds. ``rank_k`` > 1 adds sampling-time selection beside the raw samples: every method
(retrieval included, with the same budget) draws ``k`` grasps per requested one, ranks them by the cheap pre-check
(:func:`server.learn.sample.precheck`: close and squeeze, force closure + epsilon, no lift) and keeps the best; those
rows are the method's name plus :data:`RANKED`. Per category and method: lift success mean and std over the seeds, force-closure rate,
mean epsilon, mean penetration, functional-part hit rate, diversity (the mean per-joint standard deviation of the
proposals, rad) and sampling time.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from server.errors import UserError
from server.learn.data import read_export
from server.learn.sample import grasp_scene, rank_draws, sample_grasps, sample_ranked, validate
from server.learn.train import LoadedModel, ObjectAssets
from server.robots.description import quat_to_matrix

__all__ = ["MAX_START_PENETRATION_M", "NN", "RANKED", "evaluate", "held", "nearest_neighbour", "write_report"]

NN = "nearest-neighbour"
#: the suffix of a method's rows with sampling-time selection (best of ``rank_k`` draws by the pre-check)
RANKED = " ranked"


def nearest_neighbour(table, test_obj: ObjectAssets, train_objs: dict[str, ObjectAssets], n: int, seed: int):
    """``(source object, pos (n,3), R (n,3,3), theta (n,j))``: the retrieval baseline's ``n`` grasps on
    ``test_obj`` (see the module docstring), chosen with ``seed``."""
    cands = [o for o in train_objs.values() if o.category == test_obj.category]
    if not cands:
        return None
    src = min(cands, key=lambda o: float(np.linalg.norm(np.log(o.extent / test_obj.extent))))
    rows = np.flatnonzero((table.objects == src.name) & (table.splits == "train"))
    if len(rows) == 0:
        return None
    pick = np.random.default_rng(seed).choice(rows, size=n, replace=len(rows) < n)
    c_src, c_test = src.points.mean(axis=0), test_obj.points.mean(axis=0)
    d = table.pos[pick] - c_src
    # height scaled by the heights' ratio; sideways, the palm keeps its distance to the surface (radius change)
    dz = d[:, 2] * test_obj.extent[2] / src.extent[2]
    r = np.linalg.norm(d[:, :2], axis=1, keepdims=True)
    shrink = 0.25 * float(np.sum(src.extent[:2] - test_obj.extent[:2]))
    dxy = d[:, :2] * np.maximum(r - shrink, 0.0) / np.maximum(r, 1e-9)
    pos = c_test + np.column_stack([dxy, dz])
    return src.name, pos, quat_to_matrix(table.quat[pick]), table.theta[pick]


#: a grasp that starts deeper inside the object than the generator's penetration limit
#: (``server.dataset.judge.JudgeParams.max_penetration_m``) fails, whatever its lift test says: it is executed from
#: its joints (:func:`server.learn.sample.plan_grasp`), and no validated grasp was ever in such a state
MAX_START_PENETRATION_M = 0.005


def held(verdict: dict) -> bool:
    """A judged grasp's lift success: the lift test passed from a start within the penetration limit."""
    return (
        bool(verdict["lift_passed"])
        and float(verdict.get("start_penetration_m", 0.0)) <= MAX_START_PENETRATION_M
    )


def _judge_all(scene, ha, pos, R, theta) -> list[dict]:
    return [validate(scene, ha, pos[i], R[i], theta[i]).to_dict() for i in range(len(pos))]


def evaluate(
    loaded: LoadedModel,
    split: str = "test",
    seeds=(41, 42, 43),
    n: int = 8,
    objects=None,
    hands=None,
    progress: bool = True,
    compare: list[LoadedModel] | None = None,
    rank_k: int = 0,
) -> dict:
    """Judge the model, the nearest-neighbour baseline and ``compare`` models (raw, and with ``rank_k`` > 1 also
    ranked: see the module docstring); returns the report dict."""
    info = loaded.info
    methods = {info["name"]: loaded, **{m.info["name"]: m for m in (compare or [])}}
    jobs = []
    for d in info["data"]:
        hand = d["hand"]
        if hands and hand not in hands:
            continue
        chosen = [o for o, s in d["splits"].items() if s == split and (not objects or o in objects)]
        jobs += [(d, hand, o) for o in chosen]
    if not jobs:
        raise UserError(
            f"no {split} objects to evaluate on (hands {hands or 'all'}, objects {objects or 'all'})",
            code="nothing_to_eval",
        )
    ranked = int(rank_k) > 1
    total = len(jobs) * len(seeds) * n * (len(methods) + 1) * (2 if ranked else 1)
    bar = None
    if progress:
        bar = tqdm(total=total, unit="grasp", file=sys.stderr, desc="eval", mininterval=0.5)
    cfg = loaded.model.cfg
    assets: dict = {}
    tables: dict = {}
    rows = []
    for d, hand, obj in jobs:
        if hand not in tables:
            tables[hand] = read_export(d["source"], expect_joint_names=info["hands"][hand]["joint_names"])
        table = tables[hand]
        scene = grasp_scene(hand, obj, assets)
        for seed in seeds:
            for mname, m in methods.items():
                prop = sample_grasps(m, hand, obj, n, seed, assets)
                ha = assets[("hand", hand)]
                verdicts = _judge_all(scene, ha, prop.pos, prop.R, prop.theta)
                rows.append(_row(hand, obj, d, seed, mname, verdicts, prop.theta, prop.time_s))
                if ranked:
                    best = sample_ranked(m, hand, obj, n, seed, int(rank_k), assets)
                    verdicts = _judge_all(scene, ha, best.pos, best.R, best.theta)
                    rows.append(
                        _row(
                            hand,
                            obj,
                            d,
                            seed,
                            mname + RANKED,
                            verdicts,
                            best.theta,
                            best.time_s + best.precheck_s,
                        )
                    )
                if bar is not None:
                    bar.update(n * (2 if ranked else 1))
            test_obj = assets[("object", obj)]
            train_objs = {
                o: assets.get(("object", o)) or ObjectAssets.build(o, cfg["n_obj"], int(cfg["seed"]))
                for o, s in d["splits"].items()
                if s == "train" and d["categories"].get(o) == test_obj.category
            }
            for o, a in train_objs.items():
                assets[("object", o)] = a
            t0 = time.perf_counter()
            nn_ = nearest_neighbour(table, test_obj, train_objs, n, seed)
            if nn_ is not None:
                src, pos, R, theta = nn_
                verdicts = _judge_all(scene, assets[("hand", hand)], pos, R, theta)
                rows.append(
                    _row(hand, obj, d, seed, NN, verdicts, theta, time.perf_counter() - t0, source=src)
                )
            if ranked:
                t0 = time.perf_counter()
                nn_ = nearest_neighbour(table, test_obj, train_objs, n * int(rank_k), seed)
                if nn_ is not None:
                    src, pos, R, theta = nn_
                    ha = assets[("hand", hand)]
                    keep, _ = rank_draws(scene, ha, pos, R, theta, int(rank_k))
                    verdicts = _judge_all(scene, ha, pos[keep], R[keep], theta[keep])
                    rows.append(
                        _row(hand, obj, d, seed, NN + RANKED, verdicts, theta[keep], time.perf_counter() - t0,
                             source=src)
                    )  # fmt: skip
            if bar is not None:
                bar.update(n * (2 if ranked else 1))
    if bar is not None:
        bar.close()
    return _summarise(rows, split, seeds, n, list(methods))


def _row(hand, obj, d, seed, method, verdicts, theta, t, source=None) -> dict:
    eps = [v["epsilon"] for v in verdicts if v["force_closure"]]
    return {
        "hand": hand,
        "object": obj,
        "category": d["categories"].get(obj, ""),
        "seed": seed,
        "method": method,
        "n": len(verdicts),
        "lift_success": float(np.mean([held(v) for v in verdicts])),
        "force_closure": float(np.mean([v["force_closure"] for v in verdicts])),
        "epsilon": float(np.mean(eps)) if eps else 0.0,
        "penetration_m": float(np.mean([v["penetration_m"] for v in verdicts])),
        "part_hit": float(np.mean([bool(v["parts"]) for v in verdicts])),
        "diversity_rad": float(np.mean(np.std(theta, axis=0))) if len(theta) > 1 else 0.0,
        "time_s": float(t),
        "source": source,
        "lift_passed": [held(v) for v in verdicts],
        "start_penetration_m": float(np.mean([v.get("start_penetration_m", 0.0) for v in verdicts])),
    }


def _summarise(rows, split, seeds, n, models) -> dict:
    keys = sorted({(r["hand"], r["category"], r["method"]) for r in rows})
    table = []
    for hand, cat, method in keys + sorted({(r["hand"], "all", r["method"]) for r in rows}):
        sel = [
            r
            for r in rows
            if r["hand"] == hand and r["method"] == method and (cat == "all" or r["category"] == cat)
        ]
        per_seed = [
            np.mean([r["lift_success"] for r in sel if r["seed"] == s])
            for s in seeds
            if any(r["seed"] == s for r in sel)
        ]
        table.append(
            {
                "hand": hand,
                "category": cat,
                "method": method,
                "grasps": int(sum(r["n"] for r in sel)),
                "lift_success_mean": float(np.mean(per_seed)),
                "lift_success_std": float(np.std(per_seed)),
                **{
                    k: float(np.mean([r[k] for r in sel]))
                    for k in (
                        "force_closure",
                        "epsilon",
                        "penetration_m",
                        "part_hit",
                        "diversity_rad",
                        "time_s",
                    )
                },
            }
        )
    lines = [
        f"{t['hand']:10s} {t['category']:14s} {t['method']:20s} lift {100 * t['lift_success_mean']:5.1f} % "
        f"± {100 * t['lift_success_std']:4.1f}  FC {100 * t['force_closure']:5.1f} %  eps {t['epsilon']:.3f}  "
        f"pen {1000 * t['penetration_m']:.1f} mm  n {t['grasps']}"
        for t in table
    ]
    return {
        "split": split,
        "seeds": list(seeds),
        "n": n,
        "models": models,
        "rows": rows,
        "table": table,
        "summary": [t for t in table if t["category"] == "all"],
        "lines": lines,
    }


def write_report(report: dict, out: Path) -> dict[str, Path]:
    """``report.json``, ``report.md`` and ``lift_success.png`` (bars per category and method) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "report.json", "md": out / "report.md", "png": out / "lift_success.png"}
    paths["json"].write_text(json.dumps({k: v for k, v in report.items() if k != "lines"}, indent=1), "utf-8")
    md = [
        f"# Grasp synthesis evaluation ({report['split']} split)",
        "",
        (
            f"Seeds {', '.join(map(str, report['seeds']))}; {report['n']} grasps per object and seed per method; "
            "every grasp executed and judged in MuJoCo (force closure, lift test)."
        ),
        "",
        (
            "| hand | category | method | lift success % (mean ± std over seeds) | force closure % | epsilon | "
            "penetration mm | part hit % | diversity rad | grasps |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in report["table"]:
        md.append(
            f"| {t['hand']} | {t['category']} | {t['method']} | {100 * t['lift_success_mean']:.1f} ± "
            f"{100 * t['lift_success_std']:.1f} | {100 * t['force_closure']:.1f} | {t['epsilon']:.3f} | "
            f"{1000 * t['penetration_m']:.1f} | {100 * t['part_hit']:.0f} | {t['diversity_rad']:.3f} | "
            f"{t['grasps']} |"
        )
    paths["md"].write_text("\n".join(md) + "\n", encoding="utf-8")
    _bars(report, paths["png"])
    return paths


def _bars(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = report["table"]
    hands = sorted({t["hand"] for t in table})
    methods = sorted({t["method"] for t in table})
    fig, axes = plt.subplots(1, len(hands), figsize=(4.5 * len(hands), 3.4), squeeze=False)
    for ax, hand in zip(axes[0], hands, strict=True):
        cats = sorted({t["category"] for t in table if t["hand"] == hand})
        w = 0.8 / max(1, len(methods))
        for k, m in enumerate(methods):
            vals = [
                next(
                    (t for t in table if t["hand"] == hand and t["category"] == c and t["method"] == m), None
                )
                for c in cats
            ]
            ax.bar(
                [i + k * w for i in range(len(cats))],
                [100 * v["lift_success_mean"] if v else 0 for v in vals],
                w,
                yerr=[100 * v["lift_success_std"] if v else 0 for v in vals],
                label=m,
                capsize=2,
            )
        ax.set_xticks([i + 0.4 - w / 2 for i in range(len(cats))], cats, rotation=30, fontsize=7)
        ax.set_ylim(0, 100)
        ax.set_title(hand)
        ax.set_ylabel("lift success %")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
