"""One candidate grasp of a template, executed and judged: force closure + epsilon, penetration, the lift test and the
functional criterion.

:func:`run_candidate` is the unit of batch work (what an engine runs): a plain dict in (hand, object, template,
seed, candidate index, judge parameters), a plain dict out (the verdict, and the grasp record when it passed), so a
process pool or a Ray worker runs it unchanged. Each worker process keeps its compiled scenes per (hand, object).

The candidate: the template's pose drawn by :func:`server.dataset.templates.sample_pose` from a generator seeded with
``(seed, hand, object, index)``, placed by the scripted power grasp (:func:`server.sim.grasps.power_grasp`), its
open and closed postures the template's human postures retargeted by the hand's JAM + RTJ, closed with the squeeze of
:func:`server.sim.grasps.execute_grasp`, judged as :func:`server.sim.grasps.judge` judges (force closure, epsilon,
then the lift test for a candidate that meets the other criteria).

The other unit, :func:`run_lift`: a stored grasp record put back into its scene and lift-tested (``ufg sim lift``
and ``ufg sim relift`` on an engine).

Public: :class:`JudgeParams`, :func:`functional_verdict`, :func:`run_candidate`, :func:`run_lift`,
:func:`candidate_rng`.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.dataset.assets import load_hand_bundle, load_object_bundle, resolve
from server.dataset.templates import GraspTemplate, for_hand, get_template, human_posture, sample_pose
from server.errors import UserError
from server.grasp import GraspRecord, evaluate
from server.human.k2j import HUMAN_JOINT_NAMES


@dataclass(frozen=True)
class JudgeParams:
    """How candidates are judged (stored with every generated grasp): ``min_epsilon`` (the Ferrari-Canny epsilon a
    grasp in force closure must reach), ``max_penetration_m`` (deepest hand-object interpenetration allowed),
    ``lift`` (:class:`server.sim.lift.LiftParams` as a dict; empty = the defaults), ``disturbance`` (the optional
    disturbance test, :class:`server.sim.disturb.DisturbParams` as a dict; None = not run)."""

    min_epsilon: float = 0.0
    max_penetration_m: float = 0.005
    lift: dict[str, Any] = dataclasses.field(default_factory=dict)
    disturbance: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"min_epsilon": self.min_epsilon, "max_penetration_m": self.max_penetration_m, "lift": dict(self.lift),
                "disturbance": None if self.disturbance is None else dict(self.disturbance)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JudgeParams:
        dist = d.get("disturbance")
        return cls(float(d.get("min_epsilon", 0.0)), float(d.get("max_penetration_m", 0.005)),
                   dict(d.get("lift") or {}), None if dist is None else dict(dist))


def candidate_rng(seed: int, hand: str, obj: str, index: int) -> np.random.Generator:
    """The generator candidate ``index`` of ``hand`` on ``obj`` is drawn with: the same on every machine."""
    return np.random.default_rng([int(seed), zlib.crc32(hand.encode()), zlib.crc32(obj.encode()), int(index)])


def functional_verdict(template: GraspTemplate, contacts: list[Any]) -> tuple[bool, str]:
    """The functional criterion on a grasp's contacts (each with ``finger`` and ``part``): one of the template's
    ``fingers`` touches its ``part``, nothing touches an ``avoid`` part, at least ``min_fingers`` fingers touch.
    ``(passed, reason)``; the reason says what failed."""
    reasons = []
    fingers = {c.finger for c in contacts if c.finger != "palm"}
    if len(fingers) < template.min_fingers:
        reasons.append(f"{len(fingers)} fingers touch the object (at least {template.min_fingers})")
    if template.part is not None:
        on_part = {c.finger for c in contacts if c.part == template.part}
        if not on_part & set(template.fingers):
            reasons.append(f"no {'/'.join(template.fingers)} on the {template.part}"
                           + (f" (there: {', '.join(sorted(on_part))})" if on_part else ""))  # fmt: skip
    for part in template.avoid:
        bad = sorted({c.finger for c in contacts if c.part == part})
        if bad:
            reasons.append(f"{', '.join(bad)} on the {part} (to keep clear)")
    return not reasons, "; ".join(reasons)


_SCENES: dict[tuple[str, str, str, str, bool], Any] = {}


def _scene(hand: str, obj: str, hand_sha: str | None = None, object_sha: str | None = None,
           table: bool = False) -> Any:  # fmt: skip
    """The compiled scene of ``hand`` on ``obj``, kept per (hand, object, table): by content hash when the task
    carries one (loaded from the unpacked bundle, :mod:`server.dataset.assets`), else by name. The names stay in
    the key: ``<hand>_left`` is its base hand's bundle, mirrored."""
    from server.sim.scene import build_scene

    key = (hand, hand_sha or "", obj, object_sha or "", table)
    if key not in _SCENES:
        if len(_SCENES) > 64:  # a long batch over many objects: keep memory bounded
            _SCENES.clear()
        h = load_hand_bundle(resolve(hand_sha), hand) if hand_sha else hand
        o = load_object_bundle(resolve(object_sha)) if object_sha else obj
        _SCENES[key] = build_scene(h, o, table=table)
    return _SCENES[key]


def _overhead_height(scene: Any, part: str, offset: float) -> float:
    """The along-axis fraction (as ``power_grasp(height=...)`` reads it for a lying object) of ``part``'s centre,
    shifted by ``offset`` half-lengths of the part."""
    import mujoco

    from server.sim.grasps import _object_points, _region_world, grasp_target

    target = grasp_target(scene, overhead=True)
    data = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, data)
    along = _object_points(scene, data) @ target.axis
    region = _region_world(scene, part)
    if region is None:
        return 0.5
    centre, half = region
    c = float(centre @ target.axis) + offset * float(np.abs(half) @ np.abs(target.axis))
    return float(np.clip((c - along.min()) / max(along.max() - along.min(), 1e-6), 0.02, 0.98))


#: (hand, category) pairs whose tuned scripted grasps are no hint for the templates, measured: Shadow's drill entry
#: (tuned on drill_small, its grip 4.9 cm out along the fingers, the thumb barely opposed) validated 1 drill_grip
#: grasp of 80 candidates on four drills (two bundled, two generated), the template's own ranges 6 of the same 80.
NO_HINT: frozenset[tuple[str, str]] = frozenset({("shadow", "drill")})


def table_pose(hand: str, category: str, height: tuple[float, float] | None = None) -> dict[str, Any]:
    """The hand's tuned scripted power grasp for the category (``GRASP_TABLE``: an entry named for the category or
    for one of its bundled objects, the smallest name first, one without a height preferred), or ``{}``.

    ``height``: the template's functional range of heights. The table's entries were tuned to hold the object, not
    for the function: when one of the category's entries was tuned at a height outside the range, the hand's tuned
    grasps of the category hold it elsewhere (Shadow's spray bottle grasps at 0.8 of the body hold the sprayer head,
    above the trigger; its bottle grasps hold the neck, the thumb on the cap) and none is a hint: ``{}``, the
    template's own placement ranges are drawn (measured on Shadow's spray bottles, 4 instances x 40 candidates: 16
    validated from the template's ranges, 7 from the in-range entry). :data:`NO_HINT`: pairs measured to validate
    fewer functional grasps with the hint than without."""
    from server.sim.grasps import GRASP_TABLE

    if (hand, category) in NO_HINT:
        return {}
    table = GRASP_TABLE.get(hand, {})
    keys = sorted(k for k in table if k == category or k.startswith(category + "_"))
    if height is not None and any(not height[0] <= table[k].get("height", height[0]) <= height[1] for k in keys):
        return {}
    keys = [k for k in keys if "height" not in table[k]] or keys
    return dict(table[keys[0]]) if keys else {}


def build_candidate(scene: Any, template: GraspTemplate, rng: np.random.Generator) -> tuple[Any, dict[str, Any]]:
    """The scripted grasp of one candidate and the numbers it was drawn with."""
    from server.sim.grasps import grasp_target, hand_geometry, power_grasp, scene_retargeter

    s = sample_pose(template, rng)
    cache = scene.__dict__.setdefault("_dataset_cache", {})
    if "geo" not in cache:
        cache["geo"] = hand_geometry(scene)
    geo = cache["geo"]
    if template.overhead:
        key = ("overhead", template.at_part)
        if key not in cache:
            cache[key] = grasp_target(scene, overhead=True)
        target = cache[key]
        height = _overhead_height(scene, template.at_part, s["height"]) if template.at_part else s["height"]
        pose: dict[str, Any] = {"overhead": True, "height": height}
    else:
        if "target" not in cache:
            cache["target"] = grasp_target(scene)
        target = cache["target"]
        pose = {"azimuth_deg": target.azimuth_deg + s["azimuth"], "height": s["height"]}
    table = table_pose(scene.hand.name.removesuffix("_left"), template.category,
                       None if template.overhead else template.height) if template.hint else {}
    if table:
        thumb = float(np.clip(table.get("thumb_abduction", -1.0) + s["table_thumb"], -1.4, 0.0))
        pose.update(axis_x=table["axis_x"] + s["table_axis_x"] * target.radius,
                    gap=table.get("gap", -0.006) + s["table_gap"], thumb_abduction=thumb)  # fmt: skip
        if "height" in table and not template.overhead:  # a hint, kept inside the template's functional range
            pose["height"] = float(np.clip(table["height"] + s["table_height"], *template.height))
    else:
        pose.update(axis_x=geo.knuckle_x + s["axis_x"] * target.radius, gap=s["gap"],
                    thumb_abduction=s["thumb_abduction"])  # fmt: skip
    if not template.thumb_up:  # the thumb pointing down the part (a hand's tuning)
        pose["thumb_up"] = False
    grasp = power_grasp(scene, **pose)
    rt = scene_retargeter(scene)
    closed = human_posture(template.posture, pose["thumb_abduction"], s["jitter"])
    _, u, _ = rt.from_angles(np.stack([human_posture(template.open_posture, pose["thumb_abduction"]), closed]))
    rng_u = scene.model.actuator_ctrlrange[scene.hand_actuator_ids]
    limited = scene.model.actuator_ctrllimited[scene.hand_actuator_ids].astype(bool)
    lo = np.where(limited, rng_u[:, 0], -np.inf)
    hi = np.where(limited, rng_u[:, 1], np.inf)
    grasp = dataclasses.replace(grasp, u_open=np.clip(u[0], lo, hi), u_close=np.clip(u[1], lo, hi))
    drawn = {k: float(v) for k, v in s.items() if k != "jitter"}
    return grasp, {"drawn": drawn, "pose": {k: float(v) for k, v in pose.items()}, "human_angles": closed}


def _quality(scene: Any, run: Any) -> Any:
    """Force closure and epsilon of an executed grasp, as :func:`server.sim.grasps.judge` computes them."""
    from server.sim.contacts import contact_arrays

    pts, nrm, _ = contact_arrays(run.contacts)
    data = run.session.data
    return evaluate(pts, nrm, scene.object_com(data), scene.obj.radius, object_rotation=scene.object_rotation(data))


def run_candidate(task: dict[str, Any]) -> dict[str, Any]:
    """Execute and judge candidate ``task["index"]`` of ``task["template"]`` for ``task["hand"]`` on
    ``task["object"]`` (seed ``task["seed"]``, judge ``task["judge"]``). Returns ``{"index", "ok", "reason",
    "force_closure", "epsilon", "penetration", "lift_passed", "functional", "record"}`` (``record``: the grasp
    record as a JSON-safe dict when it passed, else None). The lift test runs only for a candidate that passed
    the other criteria (``lift_passed`` None otherwise): the verdict is the same, at about half the cost."""
    from server.sim.capture import record_from_state
    from server.sim.contacts import max_penetration
    from server.sim.grasps import execute_grasp
    from server.sim.lift import LiftParams, lift_test

    hand, obj, index = task["hand"], task["object"], int(task["index"])
    template = for_hand(get_template(task["template"]), hand, obj)
    params = JudgeParams.from_dict(task.get("judge") or {})
    scene = _scene(hand, obj, task.get("hand_sha"), task.get("object_sha"))
    rng = candidate_rng(task["seed"], hand, obj, index)
    out: dict[str, Any] = {"index": index, "template": template.name, "record": None}
    try:
        grasp, drawn = build_candidate(scene, template, rng)
    except Exception as exc:  # noqa: BLE001 - a pose with no section to grasp is a failed candidate
        return {**out, "ok": False, "reason": f"no pose: {exc}", "force_closure": False, "epsilon": 0.0,
                "penetration": 0.0, "lift_passed": False, "functional": False}  # fmt: skip
    run = execute_grasp(scene, grasp, squeeze=template.squeeze)
    quality = _quality(scene, run)
    penetration = float(max_penetration(run.contacts))
    functional, why = functional_verdict(template, run.contacts)
    reasons = []
    if not quality.force_closure:
        reasons.append("no force closure")
    elif float(quality.epsilon) < params.min_epsilon:
        reasons.append(f"epsilon {float(quality.epsilon):.4f} < {params.min_epsilon}")
    if penetration > params.max_penetration_m:
        reasons.append(f"penetration {penetration * 1000:.1f} mm > {params.max_penetration_m * 1000:.1f} mm")
    if not functional:
        reasons.append(f"functional: {why}")
    lift = None
    if not reasons:  # the lift test (most of a candidate's cost) only for a grasp that can still pass
        lift = lift_test(scene, run.state, LiftParams.from_dict(params.lift) if params.lift else LiftParams())
        if not lift.passed:
            reasons.append(f"lift: {lift.reason}")
    disturbance = None
    if not reasons and params.disturbance is not None:
        from server.sim.disturb import DisturbParams, disturbance_test

        disturbance = disturbance_test(scene, run.state, DisturbParams(**params.disturbance))
        if not disturbance.passed:
            reasons.append(f"disturbance: {disturbance.reason}")
    out["disturbance"] = None if disturbance is None else disturbance.to_dict()
    out.update(ok=not reasons, reason="; ".join(reasons), force_closure=bool(quality.force_closure),
               epsilon=float(quality.epsilon), penetration=penetration,
               lift_passed=None if lift is None else bool(lift.passed), functional=bool(functional))  # fmt: skip
    if out["ok"]:
        rec = record_from_state(
            scene, run.state, run.contacts, quality, lift, source="generated",
            human_angles=np.asarray(drawn["human_angles"]), human_angle_names=list(HUMAN_JOINT_NAMES),
            meta={"generated": {"template": template.name, "seed": int(task["seed"]), "index": index,
                                "drawn": drawn["drawn"], "pose": drawn["pose"], "judge": params.to_dict(),
                                "template_def": template.to_dict(), "functional_part": template.part,
                                "disturbance": out["disturbance"]}},
        )
        out["record"] = rec.to_dict()
    return out


def run_lift(task: dict[str, Any]) -> dict[str, Any]:
    """The lift test of a stored grasp ``task["record"]`` (a ``GraspRecord`` dict) with ``task["params"]`` (a
    :class:`server.sim.lift.LiftParams` dict), put back into its scene as :func:`server.sim.relift.rejudge` does
    (``task["table"]``: the scene has the table). ``{"lift": LiftResult}`` (the result itself, pickled by the
engine: every field, the final object pose included), or ``{"error": why}`` when the
    scene or the grasp cannot be rebuilt."""
    from server.sim.capture import restore_record
    from server.sim.lift import LiftParams, lift_test

    try:
        scene = _scene(task["hand"], task["object"], task.get("hand_sha"), task.get("object_sha"),
                       bool(task.get("table", False)))  # fmt: skip
    except UserError as exc:
        return {"error": f"cannot build the scene of {task['hand']} on {task['object']}: {exc}"}
    try:
        _, state = restore_record(scene, GraspRecord.from_dict(task["record"], strict=False))
    except (UserError, TypeError, ValueError) as exc:
        return {"error": f"cannot rebuild the grasp: {exc}"}
    return {"lift": lift_test(scene, state, LiftParams(**task["params"]))}
