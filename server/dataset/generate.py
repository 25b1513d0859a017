"""``ufg dataset generate``: candidates of every template for every (hand, object), judged by an engine, the passing
ones stored as ``source = "generated"`` grasps (status ``pending``).

Resumable and idempotent. Candidate ``k`` of ``hand`` on ``object`` with seed ``s`` is a pure function of those
(:func:`server.dataset.judge.candidate_rng`), template ``k mod len(templates)`` of the object's category; a stored
grasp's ``source_ref`` is ``gen:<hand>:<object>:s<seed>:k<k>`` (unique per source in the grasp table). A run first
reads what earlier runs of the same seed stored for each pair, then continues after the last stored candidate,
until ``per_object`` grasps are stored or ``per_object * TRY_FACTOR`` candidates were tried. Each round's grasps are
written in one transaction, so a killed run loses at most the round in flight and never stores a candidate twice.
Near-duplicates (the same pair, palm within :data:`DUP_POS_M` and :data:`DUP_ROT_DEG`, every joint within
:data:`DUP_JOINT_RAD` of a kept grasp) are dropped.

Public: :func:`plan`, :func:`generate`, :class:`Summary`, :data:`MAX_PER_OBJECT`.
"""

from __future__ import annotations

import fnmatch
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from annotation_db.arrays import decode_array
from server.core.config import ASSETS_DIR
from server.dataset.engine import LocalEngine
from server.dataset.judge import JudgeParams
from server.dataset.templates import GraspTemplate, check_hand_fingers, templates_for
from server.errors import UserError

MAX_PER_OBJECT = 10_000
TRY_FACTOR = 20
DUP_POS_M = 0.004
DUP_ROT_DEG = 4.0
DUP_JOINT_RAD = 0.05


class DatasetError(UserError):
    code = "dataset"


@dataclass
class Pair:
    hand: str
    object: str
    category: str
    templates: tuple[GraspTemplate, ...]


@dataclass
class Summary:
    """Counts of one run: tried / validated (stored) / duplicates, per (category, hand), per template."""

    tried: int = 0
    executed: int = 0
    validated: int = 0
    duplicates: int = 0
    already: int = 0
    seconds: float = 0.0
    by_group: dict[str, dict[str, int]] = field(default_factory=dict)
    by_template: dict[str, dict[str, int]] = field(default_factory=dict)

    def add(self, pair: Pair, template: str, ok: bool, dup: bool) -> None:
        self.tried += 1
        for table, key in ((self.by_group, f"{pair.category}/{pair.hand}"), (self.by_template, template)):
            row = table.setdefault(key, {"tried": 0, "validated": 0})
            row["tried"] += 1
            row["validated"] += int(ok and not dup)
        if ok and dup:
            self.duplicates += 1
        elif ok:
            self.validated += 1

    def to_dict(self) -> dict[str, Any]:
        return {"tried": self.tried, "executed": self.executed, "validated": self.validated, "duplicates": self.duplicates,
                "already_stored": self.already, "seconds": round(self.seconds, 2),
                "per_category_hand": self.by_group, "per_template": self.by_template}  # fmt: skip


def _check_int(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise DatasetError(f"{name} must be an integer in {lo}..{hi}, got {value!r}", code=f"bad_{name.strip('-')}")
    return int(value)


def per_hand(per_object: int | dict[str, int], hand: str) -> int:
    """The grasps to keep per object for ``hand``: ``per_object`` itself, or its entry for the hand (a preset's
    ``{"inspire": 70, "shadow": 30, ...}``)."""
    if isinstance(per_object, dict):
        if hand not in per_object:
            raise DatasetError(f"no per-object count for hand {hand!r} (given for {', '.join(per_object)})",
                               code="bad_per-object")  # fmt: skip
        return per_object[hand]
    return per_object


def plan(hands: list[str], patterns: list[str], per_object: int | dict[str, int], seed: int,
         templates: list[str] | None = None) -> list[Pair]:  # fmt: skip
    """Check every input before any work: the hands load, the patterns match objects whose category has templates,
    the templates' fingers exist on every hand, the counts are sane. The (hand, object) pairs in order."""
    from server.objects import list_objects, load_object
    from server.robots import load_hand

    for count in [per_hand(per_object, h) for h in hands] if isinstance(per_object, dict) else [per_object]:
        _check_int(count, "--per-object", 1, MAX_PER_OBJECT)
    _check_int(seed, "--seed", 0, 2**31 - 1)
    if not hands:
        raise DatasetError("give at least one hand (--hands inspire,shadow,hnu)", code="no_hands")
    descs = {h: load_hand(h) for h in hands}
    names = list_objects()
    chosen: list[str] = []
    for pat in patterns:
        hit = [n for n in names if fnmatch.fnmatchcase(n, pat)]
        if not hit:
            raise DatasetError(f"no object matches {pat!r} (generate some: ufg objects generate --category ...)",
                               code="no_objects")  # fmt: skip
        chosen += [n for n in hit if n not in chosen]
    pairs: list[Pair] = []
    skipped = []
    by_cat: dict[str, tuple[GraspTemplate, ...]] = {}
    for name in chosen:
        cat = load_object(name).category
        if cat not in by_cat:
            try:
                found = templates_for(cat)
            except UserError:
                skipped.append(name)
                continue
            if templates:
                found = tuple(t for t in found if t.name in templates)
            by_cat[cat] = found
        if not by_cat[cat]:
            skipped.append(name)
            continue
        for hand in hands:
            for t in by_cat[cat]:
                check_hand_fingers(t, set(descs[hand].fingers), hand)
            pairs.append(Pair(hand, name, cat, by_cat[cat]))
    if not pairs:
        raise DatasetError(
            f"none of the objects {', '.join(chosen)} has grasp templates for its category"
            + (f" (or the templates {templates})" if templates else ""), code="no_templates",
        )
    pairs.sort(key=lambda p: (p.object, p.hand))
    return pairs


def source_prefix(hand: str, obj: str, seed: int) -> str:
    return f"gen:{hand}:{obj}:s{seed}:k"


def _stored(engine: Any, pair: Pair, seed: int) -> tuple[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """The last stored candidate index (-1: none) and the (position, quaternion, joints) of the pair's stored
    grasps of this seed."""
    import sqlalchemy as sa

    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp

    prefix = source_prefix(pair.hand, pair.object, seed)
    with session_scope(engine, readonly=True) as s:
        rows = s.execute(
            sa.select(Grasp.source_ref, Grasp.base_pos, Grasp.base_quat_wxyz, Grasp.joint_values)
            .where(Grasp.source == "generated", Grasp.source_ref.like(prefix + "%"))
        ).all()
    last = max((int(cast(str, r[0])[len(prefix):]) for r in rows), default=-1)  # LIKE: source_ref is set
    return last, [(decode_array(r[1]), decode_array(r[2]), decode_array(r[3])) for r in rows]


def is_duplicate(rec: dict[str, Any], kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> bool:
    p, q, j = (np.asarray(rec[k], dtype=float) for k in ("base_pos", "base_quat_wxyz", "joint_values"))
    for kp, kq, kj in kept:
        if np.linalg.norm(p - kp) > DUP_POS_M or kj.shape != j.shape:
            continue
        angle = 2 * np.degrees(np.arccos(min(1.0, abs(float(np.dot(q, kq))))))
        if angle <= DUP_ROT_DEG and float(np.max(np.abs(j - kj), initial=0.0)) <= DUP_JOINT_RAD:
            return True
    return False


def _ensure_rows(s: Any, hands: set[str], objects: set[str]) -> None:
    """Register the hands and objects the database does not know yet (as the studio does at start-up,
    ``server.studio.core.ensure_hand`` / ``ensure_object``, without their mesh files)."""
    import sqlalchemy as sa

    from annotation_db import queries
    from annotation_db.models import GraspObject, Hand
    from server.objects import load_object
    from server.robots import load_hand

    known = set(s.scalars(sa.select(Hand.name).where(Hand.name.in_(sorted(hands)))))
    for name in sorted(hands - known):
        folder = ASSETS_DIR / "hands" / name
        if (folder / "hand.toml").is_file():
            queries.register_hand_folder(s, folder)
            continue
        d = load_hand(name)
        queries.register_hand(s, d.name, joint_names=d.joint_names, actuator_names=d.actuator_names,
                              version=int(d.version), handedness=d.handedness, description=d.to_dict())  # fmt: skip
    known = set(s.scalars(sa.select(GraspObject.name).where(GraspObject.name.in_(sorted(objects)))))
    for name in sorted(objects - known):
        o = load_object(name)
        queries.register_object(s, o.name, o.category, scale=float(o.scale),
                                meta={"mass": float(o.mass), "radius": float(o.radius)})  # fmt: skip


def _store(engine: Any, records: list[dict[str, Any]]) -> None:
    from annotation_db import queries
    from annotation_db.engine import session_scope

    if not records:
        return
    with session_scope(engine) as s:
        _ensure_rows(s, {r["hand"] for r in records}, {r["object_name"] for r in records})
        queries.add_grasps(s, records)


def generate(
    db: Any,
    hands: list[str],
    patterns: list[str],
    per_object: int | dict[str, int],
    seed: int = 0,
    engine: Any = None,
    judge: JudgeParams | None = None,
    templates: list[str] | None = None,
    round_size: int = 16,
    progress: Callable[[Summary], None] | None = None,
    max_rounds: int | None = None,
) -> Summary:
    """Generate into the database ``db`` (an SQLAlchemy engine). See the module docstring. ``engine``: a
    :mod:`server.dataset.engine` engine (default local, 2 workers). ``max_rounds``: stop after so many rounds (a
    test's way of stopping half way). ``per_object``: one count for every hand, or a count per hand."""

    pairs = plan(hands, patterns, per_object, seed, templates)
    engine = engine or LocalEngine(2)
    judge = judge or JudgeParams()
    summary = Summary()
    t0 = time.perf_counter()
    rounds = 0
    for pair in pairs:
        per = per_hand(per_object, pair.hand)
        max_tries = per * TRY_FACTOR
        last, kept = _stored(db, pair, seed)
        summary.already += len(kept)
        k = last + 1
        pair_tried = pair_ok = 0
        while len(kept) < per and k < max_tries:
            if max_rounds is not None and rounds >= max_rounds:
                summary.seconds = time.perf_counter() - t0
                return summary
            # about as many candidates as the pair still needs at the pass rate seen so far (the pair's, else its
            # category and hand's in this run), at least one per worker; with no rate yet, one per worker to
            # measure it. Candidates validated past --per-object are dropped: a pair that nearly always passes
            # must not run a round of 12 for 3 grasps (the stored grasps are the same whatever the round sizes:
            # the first --per-object validated in candidate order)
            workers = int(getattr(engine, "workers", 1))
            group = summary.by_group.get(f"{pair.category}/{pair.hand}")
            if pair_tried:
                est: float | None = max(0.1, pair_ok / pair_tried)
            elif group and group["tried"] >= 4:
                est = max(0.1, group["validated"] / group["tried"])
            else:
                est = None
            want = workers if est is None else max(workers, math.ceil(1.2 * (per - len(kept)) / est))
            ks = range(k, min(k + min(round_size, want), max_tries))
            tasks = [{"hand": pair.hand, "object": pair.object, "seed": seed, "index": i,
                      "template": pair.templates[i % len(pair.templates)].name, "judge": judge.to_dict()}
                     for i in ks]  # fmt: skip
            results = engine.map(tasks)
            summary.executed += len(results)
            pair_tried += len(results)
            pair_ok += sum(bool(r["ok"]) for r in results)
            new = []
            for r in sorted(results, key=lambda r: r["index"]):
                if len(kept) >= per:
                    break
                rec = r["record"]
                dup = bool(r["ok"]) and is_duplicate(rec, kept)
                summary.add(pair, r["template"], bool(r["ok"]), dup)
                if r["ok"] and not dup:
                    rec = {**rec, "status": "pending", "source": "generated",
                           "source_ref": source_prefix(pair.hand, pair.object, seed) + str(r["index"])}
                    rec.pop("id", None)
                    new.append(rec)
                    kept.append(cast(tuple[np.ndarray, np.ndarray, np.ndarray],
                                     tuple(np.asarray(rec[x], dtype=float)
                                           for x in ("base_pos", "base_quat_wxyz", "joint_values"))))  # fmt: skip
            _store(db, new)
            rounds += 1
            k = ks[-1] + 1
            summary.seconds = time.perf_counter() - t0
            if progress:
                progress(summary)
    summary.seconds = time.perf_counter() - t0
    return summary
