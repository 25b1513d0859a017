"""Dataset statistics (``ufg dataset stats``): what the database holds and how diverse it is.

- counts of grasps per category, hand, source and status;
- functional-part hit rate: the fraction of grasps with at least one contact on a functional part;
- pass rates per template, from the generator's run log (``<data dir>/dataset/runs.jsonl``: one line per
  ``ufg dataset generate`` run with its tried / validated counts per template);
- the optional disturbance test per hand: grasps that passed, failed, or were not pushed;
- diversity as DexGraspNet and DexGraspBench report it, per hand: the entropy (bits) of each joint's values over
  :data:`ENTROPY_BINS` bins spanning the values seen (the mean over joints), and the spread (standard deviation,
  radians) of the joint values along their first principal components.

:func:`plot` draws grasps per category and hand and the per-joint entropy into a PNG (matplotlib, Agg).

Public: :func:`collect`, :func:`plot`, :func:`log_run`, :data:`ENTROPY_BINS`.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from annotation_db.arrays import decode_array
from server.core.config import get_settings

ENTROPY_BINS = 20


def runs_log() -> Path:
    return get_settings().resolved_data_dir / "dataset" / "runs.jsonl"


def log_run(summary: dict[str, Any], **extra: Any) -> None:
    """Append one run's summary to :func:`runs_log`."""
    path = runs_log()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps({**extra, **summary}, sort_keys=True) + "\n")


def joint_entropy(values: np.ndarray, bins: int = ENTROPY_BINS) -> np.ndarray:
    """Per column of ``values (n, j)``: the entropy (bits) of its histogram over ``bins`` bins between its min and
    max (0 for a constant column)."""
    out = np.zeros(values.shape[1])
    for j in range(values.shape[1]):
        col = values[:, j]
        if np.ptp(col) <= 1e-12:
            continue
        hist, _ = np.histogram(col, bins=bins)
        p = hist[hist > 0] / hist.sum()
        out[j] = float(-(p * np.log2(p)).sum())
    return out


def pca_spread(values: np.ndarray, k: int = 3) -> list[float]:
    """Standard deviations (radians) of ``values (n, j)`` along its first ``k`` principal components."""
    if len(values) < 2:
        return []
    centred = values - values.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return [float(v) for v in (s[:k] / np.sqrt(len(values) - 1))]


def _disturbance_verdict(meta: Any) -> str:
    """``passed`` / ``failed`` / ``not_run``: the optional disturbance test stored with a grasp, as the exports'
    ``disturbance_passed`` reads it."""
    from annotation_db.export.source import disturbance_of

    found = disturbance_of(meta)
    return "not_run" if found is None else "passed" if found["passed"] else "failed"


def collect(engine: Any) -> dict[str, Any]:
    """The statistics of the database behind ``engine`` (see the module docstring)."""
    import sqlalchemy as sa

    from annotation_db.engine import session_scope
    from annotation_db.models import Category, Grasp, GraspObject, Hand

    counts: dict[str, Counter] = {k: Counter() for k in ("category", "hand", "source", "status", "category_hand")}
    joints: dict[str, list[np.ndarray]] = defaultdict(list)
    names: dict[str, list[str]] = {}
    hits = total = 0
    disturbance: dict[str, Counter] = defaultdict(Counter)
    with session_scope(engine, readonly=True) as s:
        rows = s.execute(
            sa.select(Category.name, Hand.name, Grasp.source, Grasp.status, Grasp.contact_parts, Grasp.joint_names,
                      Grasp.joint_values, Grasp.meta)
            .join(GraspObject, GraspObject.id == Grasp.object_id)
            .join(Category, Category.id == GraspObject.category_id)
            .join(Hand, Hand.id == Grasp.hand_id)
        )
        for cat, hand, source, status, parts, jnames, jvalues, meta in rows:
            total += 1
            disturbance[hand][_disturbance_verdict(meta)] += 1
            for key, value in (("category", cat), ("hand", hand), ("source", source), ("status", status),
                               ("category_hand", f"{cat}/{hand}")):  # fmt: skip
                counts[key][value] += 1
            hits += int(any(p for p in (parts or [])))
            values = decode_array(jvalues)
            if names.setdefault(hand, list(jnames)) == list(jnames) and values is not None:
                joints[hand].append(np.asarray(values, dtype=float))
    diversity = {}
    for hand, vals in sorted(joints.items()):
        mat = np.vstack(vals)
        ent = joint_entropy(mat)
        diversity[hand] = {"grasps": len(vals), "joints": names[hand], "entropy_bits": [round(float(e), 4) for e in ent],
                           "mean_entropy_bits": round(float(ent.mean()), 4) if ent.size else 0.0,
                           "pca_std_rad": [round(v, 4) for v in pca_spread(mat)]}  # fmt: skip
    templates: dict[str, dict[str, int]] = defaultdict(lambda: {"tried": 0, "validated": 0})
    log = runs_log()
    if log.is_file():
        for line in log.read_text(encoding="utf-8").splitlines():
            for name, row in json.loads(line).get("per_template", {}).items():
                templates[name]["tried"] += int(row["tried"])
                templates[name]["validated"] += int(row["validated"])
    pass_rates = {k: {**v, "rate": round(v["validated"] / v["tried"], 4) if v["tried"] else None}
                  for k, v in sorted(templates.items())}  # fmt: skip
    return {
        "grasps": total,
        "by": {k: dict(sorted(v.items())) for k, v in counts.items()},
        "functional_hit_rate": round(hits / total, 4) if total else None,
        "pass_rate_per_template": pass_rates,
        "disturbance_by_hand": {
            h: {k: int(c[k]) for k in ("passed", "failed", "not_run")} for h, c in sorted(disturbance.items())
        },
        "diversity": diversity,
    }


def plot(stats: dict[str, Any], path: Path) -> Path:
    """A PNG of grasps per category and hand (stacked bars) and each hand's per-joint entropy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    by = stats["by"]["category_hand"]
    cats = sorted({k.split("/")[0] for k in by})
    hands = sorted({k.split("/")[1] for k in by})
    bottom = np.zeros(len(cats))
    for hand in hands:
        vals = np.array([by.get(f"{c}/{hand}", 0) for c in cats], dtype=float)
        ax1.bar(cats, vals, bottom=bottom, label=hand)
        bottom += vals
    ax1.set_title(f"grasps per category and hand ({stats['grasps']} in all)")
    ax1.tick_params(axis="x", rotation=45)
    if hands:
        ax1.legend()
    for hand, d in stats["diversity"].items():
        ax2.plot(range(len(d["entropy_bits"])), d["entropy_bits"], marker="o", label=f"{hand} (mean "
                 f"{d['mean_entropy_bits']:.2f})")  # fmt: skip
    ax2.set_title(f"per-joint entropy ({ENTROPY_BINS} bins), bits")
    ax2.set_xlabel("joint index")
    if stats["diversity"]:
        ax2.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
