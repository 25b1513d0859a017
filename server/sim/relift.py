"""Judge stored grasps again with the lift test: after a simulator upgrade, a change of lift parameters, or to audit
a dataset before it is exported.

A stored verdict is only as good as the simulator that gave it: MuJoCo 4.0 -> 4.2 moved four of the 28 tabled
scripted grasps across the lift limits. :func:`rejudge` puts each grasp record back into its scene as ``ufg sim
lift`` does (:func:`server.sim.capture.restore_record`: object pose, palm pose, joints, actuator targets, 0.05 s
with the object's weight cancelled so the contact forces build up) and runs the lift test with the parameters the
grasp was judged with (its ``lift_params``; ``override`` replaces some of them), many at a time on ``workers``
threads (:func:`server.sim.lift.lift_tests`). The rebuilt state judges as the capture did: on MuJoCo 4.2 all 28
tabled scripted grasps, captured, stored as records and rebuilt, keep their verdict (translation within 0.25 cm,
rotation within 2.1 deg of the capture's), so a changed verdict means the physics or the parameters judge the grasp
differently, or it sat on a limit.

Nothing is written here: the result lists, per grasp, the stored verdict and the new one (:class:`Rejudged`);
``ufg sim relift --apply`` stores the new ones that matter (:attr:`Rejudged.to_store`) with
``annotation_db.queries.store_lift_result``.

Public: :class:`Rejudged`, :func:`rejudge`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from server.errors import UserError
from server.grasp import GraspRecord
from server.sim.capture import restore_record
from server.sim.lift import LiftParams, LiftResult, lift_tests
from server.sim.scene import build_scene


@dataclass(frozen=True)
class Rejudged:
    """One stored grasp judged again. ``stored_*``: the verdict and measures stored with it (None: never judged, e.g.
    an imported grasp); ``result``: the new lift test, None when the grasp could not be put back into a scene
    (``error`` says why: its hand or object is gone, or its joints no longer match); ``version``: the stored row's
    version it was read at (a database grasp), for writing the new verdict back compare-and-set; ``stored_params``:
    the lift parameters it was judged with (None: never judged), to tell whether ``override`` judged it by other
    criteria."""

    grasp_id: int | None
    hand: str
    object_name: str
    status: str
    stored_passed: bool | None
    stored_translation_m: float | None
    stored_rotation_deg: float | None
    result: LiftResult | None
    error: str = ""
    version: int | None = None
    stored_params: LiftParams | None = None

    @property
    def changed(self) -> bool:
        """The new verdict differs from a stored one."""
        return self.result is not None and self.stored_passed is not None and self.result.passed != self.stored_passed

    @property
    def params_changed(self) -> bool:
        """Judged by other lift parameters than the stored verdict was (an ``override``, e.g. stricter criteria)."""
        return self.result is not None and self.stored_params is not None and self.result.params != self.stored_params

    @property
    def to_store(self) -> bool:
        """Worth writing back: the verdict changed, the grasp had none (never judged, e.g. imported), or it was judged
        by other parameters (its stored result must say how it was judged, even when the verdict stands)."""
        return self.result is not None and (self.changed or self.stored_passed is None or self.params_changed)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.grasp_id,
            "hand": self.hand,
            "object": self.object_name,
            "status": self.status,
            "stored_passed": self.stored_passed,
            "stored_translation_m": self.stored_translation_m,
            "stored_rotation_deg": self.stored_rotation_deg,
            "passed": None if self.result is None else bool(self.result.passed),
            "changed": self.changed,
            "params_changed": self.params_changed,
            "lift": None if self.result is None else self.result.to_dict(),
            "error": self.error,
            "version": self.version,
        }


def _params(record: Mapping[str, Any], override: Mapping[str, Any], unjudged: LiftParams) -> LiftParams:
    return replace(LiftParams.of_record(record, unjudged), **override)


def _stored_params(record: Mapping[str, Any]) -> LiftParams | None:
    """The parameters a record's stored verdict was judged with (None: no verdict, or none recorded)."""
    if record.get("lift_passed") is None:
        return None
    try:
        return LiftParams.of_record(record)
    except TypeError:
        return None


def _opt(value: Any) -> float | None:
    return None if value is None or not math.isfinite(float(value)) else float(value)


def rejudge(
    records: Sequence[Mapping[str, Any]],
    override: Mapping[str, Any] | None = None,
    workers: int = 2,
    progress: Callable[[int], None] | None = None,
    scenes: dict[tuple[str, str, bool], Any] | None = None,
    unjudged: LiftParams | None = None,
    engine: Any = None,
) -> list[Rejudged]:
    """Lift-test every grasp record again (results in ``records`` order; see the module docstring).

    ``records``: ``GraspRecord`` dicts (``annotation_db.queries.grasp_to_record`` rows, or ``ufg sim grasp --out``
    files; extra keys are ignored). ``override``: :class:`LiftParams` fields to judge with instead of each grasp's
    own (e.g. ``{"height_m": 0.2}``); a bad value is refused before any work. ``progress(n)``: called after each
    batch with the number of grasps it finished. ``scenes``: a cache of built scenes (or the error that building
    one gave) by ``(hand, object, table)``, for a caller that judges a large set window by window. ``unjudged``:
    the parameters for a record that has none (an imported grasp; default :class:`LiftParams`'s), before
    ``override``. ``engine``: a batch engine (:mod:`server.dataset.engine`, local processes or Ray) that runs the
    lift tests instead of this process's ``workers`` threads (:func:`server.dataset.judge.run_lift` per grasp: the
    same rebuild and lift test, so the same verdicts)."""
    # looked up at each call, not at import: tests/test_sim_relift.py counts the scenes built through it

    override = dict(override or {})
    scenes = {} if scenes is None else scenes
    unknown = sorted(set(override) - set(LiftParams.__dataclass_fields__))
    if unknown:
        raise UserError(f"unknown lift parameters {unknown}", code="lift_params")
    LiftParams(**override).validate()
    done = progress or (lambda _n: None)
    out: list[Rejudged | None] = [None] * len(records)

    def verdict(rec: Mapping[str, Any], result: LiftResult | None, error: str = "") -> Rejudged:
        return Rejudged(
            grasp_id=rec.get("id"),
            hand=str(rec.get("hand", "")),
            object_name=str(rec.get("object_name", "")),
            status=str(rec.get("status", "")),
            stored_passed=None if rec.get("lift_passed") is None else bool(rec["lift_passed"]),
            stored_translation_m=_opt(rec.get("lift_translation_m")),
            stored_rotation_deg=_opt(rec.get("lift_rotation_deg")),
            result=result,
            error=error,
            version=None if rec.get("version") is None else int(rec["version"]),
            stored_params=_stored_params(rec),
        )

    if engine is not None:
        return _rejudge_on(engine, records, override, unjudged or LiftParams(), done, verdict, workers)
    # one scene per hand, object and table; one batch per scene and lift parameters
    groups: dict[tuple[str, str, bool], list[int]] = {}
    for i, rec in enumerate(records):
        table = bool((rec.get("meta") or {}).get("table", False))
        groups.setdefault((str(rec.get("hand")), str(rec.get("object_name")), table), []).append(i)
    for (hand, obj, table), members in groups.items():
        if (hand, obj, table) not in scenes:
            try:
                scenes[hand, obj, table] = build_scene(hand, obj, table=table)
            except UserError as exc:
                scenes[hand, obj, table] = f"cannot build the scene of {hand} on {obj}: {exc}"
        scene = scenes[hand, obj, table]
        if isinstance(scene, str):
            for i in members:
                out[i] = verdict(records[i], None, scene)
            done(len(members))
            continue
        batches: dict[LiftParams, list[tuple[int, Any]]] = {}
        for i in members:
            try:
                params = _params(records[i], override, unjudged or LiftParams())
                params.validate()
                record = GraspRecord.from_dict(records[i], strict=False)
                _, state = restore_record(scene, record)
            except (UserError, TypeError, ValueError) as exc:
                out[i] = verdict(records[i], None, f"cannot rebuild the grasp: {exc}")
                done(1)
                continue
            batches.setdefault(params, []).append((i, state))
        for params, items in batches.items():
            step = max(32, 8 * workers)  # a progress report every few dozen lift tests
            for start in range(0, len(items), step):
                chunk = items[start : start + step]
                results = lift_tests(scene, [st for _, st in chunk], params, workers=workers)
                for (i, _), result in zip(chunk, results, strict=True):
                    out[i] = verdict(records[i], result)
                done(len(chunk))
    return [r for r in out if r is not None]


def _rejudge_on(
    engine: Any,
    records: Sequence[Mapping[str, Any]],
    override: Mapping[str, Any],
    unjudged: LiftParams,
    done: Callable[[int], None],
    verdict: Callable[..., Rejudged],
    workers: int,
) -> list[Rejudged]:
    """:func:`rejudge` on a batch engine: one ``lift`` task per grasp (parameters checked here, before any work),
    sent grouped by scene in batches of a few dozen (a progress report each)."""
    out: list[Rejudged | None] = [None] * len(records)
    tasks: list[tuple[int, dict[str, Any]]] = []
    for i, rec in enumerate(records):
        try:
            params = _params(rec, override, unjudged)
            params.validate()
        except (UserError, TypeError, ValueError) as exc:
            out[i] = verdict(rec, None, f"cannot rebuild the grasp: {exc}")
            done(1)
            continue
        table = bool((rec.get("meta") or {}).get("table", False))
        tasks.append((i, {"kind": "lift", "hand": str(rec.get("hand")), "object": str(rec.get("object_name")),
                          "table": table, "record": dict(rec), "params": params.to_dict()}))  # fmt: skip
    tasks.sort(key=lambda it: (it[1]["hand"], it[1]["object"], it[1]["table"], it[0]))
    step = max(32, 8 * int(getattr(engine, "workers", workers)))
    for start in range(0, len(tasks), step):
        chunk = tasks[start : start + step]
        try:
            results = engine.map([t for _, t in chunk])
        except UserError:  # a hand or object gone (its bundle cannot be made): that grasp's error, not the batch's
            results = []
            for _, t in chunk:
                try:
                    results.extend(engine.map([t]))
                except UserError as exc:
                    results.append({"error": f"cannot build the scene of {t['hand']} on {t['object']}: {exc}"})
        for (i, _), res in zip(chunk, results, strict=True):
            out[i] = verdict(records[i], res.get("lift"), res.get("error", ""))
        done(len(chunk))
    return [r for r in out if r is not None]
