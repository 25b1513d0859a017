"""Functional grasp templates: a grasp written once as a *human* hand posture and a placement relative to the
object's functional part, given to every robot hand through its own JAM + RTJ.

A :class:`GraspTemplate` of a category holds

- the human posture it closes to (K2J angles by ``HUMAN_JOINT_NAMES``, radians; names left out are 0; the thumb's
  CMC abduction drawn from ``thumb_abduction``), retargeted per hand by ``server.sim.grasps.scene_retargeter`` (the
  hand's active calibration, as the live path and the scripted power grasps use);
- the palm placement, as ranges of the scripted power grasp's pose (:func:`server.sim.grasps.power_grasp`):
  where along the graspable part the palm closes (``height``: a fraction of the part's height, or of the length of
  an object lying down), the approach's azimuth relative to the functional part (``azimuth``, degrees: 0 = the
  palm opposite the part, as ``grasp_target`` faces it), the axis's distance along the fingers (``axis_x``, in
  part radii from the knuckles) and the gap in front of the palm; ``at_part``: the part whose centre fixes the
  height instead (a knife's handle). Where the hand has a tuned scripted power grasp for the category
  (``server.sim.grasps.GRASP_TABLE``, found by ``ufg sim grasp --search``), the axis, gap and thumb opposition are
  drawn close to it instead (a quarter radius, 3 mm, 0.2 rad, and its height within 0.08 when it has one): the
  templates build on those grasps;
- the **functional criterion**: one of ``fingers`` must touch ``part`` (the index on a spray bottle's trigger, the
  thumb on a flashlight's button), no contact may lie on an ``avoid`` part (a knife's blade, a bottle's cap), and at
  least ``min_fingers`` fingers touch the object.

:func:`sample_pose` draws one candidate from a template with a NumPy generator (palm pose, approach, posture jitter);
the generator (``server.dataset.generate``) seeds it per candidate, so a seed gives the same candidates on any
machine and any engine.

Public: :class:`GraspTemplate`, :data:`TEMPLATES`, :func:`templates_for`, :func:`get_template`,
:func:`sample_pose`, :func:`human_posture`.
"""

from __future__ import annotations

import dataclasses
import fnmatch
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.errors import UserError
from server.human.k2j import HUMAN_JOINT_NAMES

FINGERS = ("thumb", "index", "middle", "ring", "little")


class TemplateError(UserError):
    code = "template"


#: The flat hand every template opens from (a hair of thumb flexion, as the scripted power grasps).
HUMAN_OPEN: dict[str, float] = {"thumb_cmc_flex": 0.15}


def _flex(mcp: float, pip: float, dip: float, fingers: tuple[str, ...] = FINGERS[1:]) -> dict[str, float]:
    return {f"{f}_{j}": v for f in fingers for j, v in (("mcp_flex", mcp), ("pip_flex", pip), ("dip_flex", dip))}


#: A cylindrical power grasp (the scripted power grasps' closed posture).
POWER: dict[str, float] = {"thumb_cmc_flex": 0.5, "thumb_mcp_flex": 0.5, "thumb_ip_flex": 0.8, **_flex(1.3, 1.6, 1.0)}
#: The index hooked less deep than the others: a finger on a trigger while the others wrap the grip.
TRIGGER: dict[str, float] = {**POWER, **_flex(0.9, 1.2, 0.7, ("index",))}
#: The thumb kept straighter along the part: pressing a button while the fingers wrap the grip.
THUMB_PRESS: dict[str, float] = {**POWER, "thumb_mcp_flex": 0.25, "thumb_ip_flex": 0.35}


@dataclass(frozen=True)
class GraspTemplate:
    """One functional grasp of a category (see the module docstring). Ranges are ``(lo, hi)``, drawn uniformly."""

    name: str
    category: str
    description: str
    posture: dict[str, float]
    part: str | None = None
    fingers: tuple[str, ...] = ()
    avoid: tuple[str, ...] = ()
    min_fingers: int = 2
    height: tuple[float, float] = (0.3, 0.7)
    azimuth: tuple[float, float] = (-30.0, 30.0)
    axis_x: tuple[float, float] = (-0.5, 1.0)
    gap: tuple[float, float] = (-0.012, 0.002)
    thumb_abduction: tuple[float, float] = (-1.3, -0.6)
    posture_jitter: float = 0.05
    at_part: str | None = None
    overhead: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    squeeze: float = 0.6
    hint: bool = True
    thumb_up: bool = True
    open_posture: dict[str, float] = field(default_factory=lambda: dict(HUMAN_OPEN))
    tuned_for: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The template as stored with every grasp it made (provenance)."""
        return {
            "name": self.name, "category": self.category, "part": self.part, "fingers": list(self.fingers),
            "avoid": list(self.avoid), "min_fingers": self.min_fingers, "height": list(self.height),
            "azimuth": list(self.azimuth), "axis_x": list(self.axis_x), "gap": list(self.gap),
            "thumb_abduction": list(self.thumb_abduction), "posture_jitter": self.posture_jitter,
            "at_part": self.at_part, "posture": dict(self.posture), "squeeze": self.squeeze, "hint": self.hint, "thumb_up": self.thumb_up,
            "open_posture": dict(self.open_posture),
            "tuned_for": self.tuned_for,
        }


def _t(name: str, category: str, description: str, posture: dict[str, float], **kw: Any) -> GraspTemplate:
    return GraspTemplate(name=name, category=category, description=description, posture=posture, **kw)


_ALL = FINGERS
_NOT_THUMB = FINGERS[1:]

#: The templates of every category with a family (:data:`server.objects.categories.CATEGORY_TABLE`).
TEMPLATES: dict[str, tuple[GraspTemplate, ...]] = {
    "bottle": (
        _t("bottle_wrap", "bottle", "power wrap round the body below the cap, fingers off the cap", POWER,
           avoid=("cap",), min_fingers=3, height=(0.25, 0.6), azimuth=(-180.0, 180.0)),
    ),
    "mug": (
        _t("mug_handle", "mug", "hand round the body, a finger or the thumb on the handle", POWER,
           part="handle", fingers=_ALL, height=(0.3, 0.85), azimuth=(-110.0, 20.0)),
    ),
    "drill": (
        _t("drill_trigger", "drill", "index (or middle) on the trigger, the others round the pistol grip", TRIGGER,
           part="trigger", fingers=("index", "middle"), height=(0.35, 0.75), azimuth=(-45.0, 45.0),
           axis_x=(-0.5, 1.0)),
        _t("drill_grip", "drill", "power grip on the pistol grip (middle, ring, little on it)", POWER,
           part="handle", fingers=("middle", "ring", "little"), height=(0.4, 0.7), azimuth=(-30.0, 30.0)),
    ),
    "spray_bottle": (
        _t("spray_trigger", "spray_bottle", "index or middle on the trigger, the hand below the head", TRIGGER,
           part="trigger", fingers=("index", "middle"), avoid=("nozzle",), height=(0.45, 0.75),
           azimuth=(60.0, 150.0)),
    ),
    "flashlight": (
        _t("flashlight_button", "flashlight", "thumb (or a finger) on the button, the hand round the grip",
           THUMB_PRESS, part="button", fingers=_ALL, avoid=("head",), height=(0.4, 0.6),
           azimuth=(-60.0, 60.0)),
    ),
    "knife": (
        _t("knife_handle", "knife", "power grip on the handle from above, fingers off the blade", POWER,
           part="handle", fingers=_NOT_THUMB, avoid=("blade",), at_part="handle", height=(-0.2, 0.2),
           azimuth=(0.0, 0.0), overhead=True),
    ),
    "hammer": (
        _t("hammer_handle", "hammer", "power grip on the handle from above, away from the head", POWER,
           part="handle", fingers=_NOT_THUMB, avoid=("head",), at_part="handle", height=(-0.3, 0.1),
           azimuth=(0.0, 0.0), overhead=True),
    ),
    "spatula": (
        _t("spatula_handle", "spatula", "power grip on the handle from above, fingers off the blade", POWER,
           part="handle", fingers=_NOT_THUMB, avoid=("blade",), at_part="handle", height=(-0.2, 0.2),
           azimuth=(0.0, 0.0), overhead=True),
    ),
}


#: Per-hand data of a template (template name -> hand -> values), the way a lab adding a hand tunes it: the template
#: stays one human posture and one functional criterion; a hand may carry its own placement ranges (any of
#: ``height``, ``azimuth``, ``axis_x``, ``gap``, ``thumb_abduction``, as the template's fields), ``squeeze`` (the
#: closing's push past contact, a fraction of each drive's force limit, :func:`server.sim.grasps.execute_grasp`),
#: ``hint`` (False: ignore the hand's tuned scripted grasp of the category) and ``posture`` (small deltas, radians,
#: added to the template's K2J angles). An entry named ``<hand>@<object glob>`` applies on top of the hand's own to
#: the objects it matches (a real mesh whose proportions the family's ranges miss). Read by :func:`for_hand`; every
#: value says what it was measured to fix (docs/dataset.md, "Tuning a template for a hand").
HAND_TUNING: dict[str, dict[str, dict[str, Any]]] = {
    "bottle_wrap": {
        # Shadow (seed 0, 4 bottles x 12 candidates, load ~10): the template's own placement 0/48 (its wraps
        # close on the fingertips against the thumb's base and slip out; placed higher the long thumb lands on
        # the cap); the thumb pointing down the body (a pouring grip), the body's upper half, the axis 0.8-1.5
        # radii beyond the knuckles and pressed 1-2 cm into the palm: 8/48
        "shadow": {"hint": False, "thumb_up": False, "height": (0.5, 0.72), "axis_x": (0.8, 1.5),
                   "gap": (-0.02, -0.01), "thumb_abduction": (-1.4, -0.8)},
    },
    # Shadow (seed 0, 4 drills x 20 candidates, load ~25): the grip 0.5-1.5 part radii beyond the knuckles instead
    # of -0.5-1.0 (its knuckles sit at the palm frame, so the template's range puts the grip over the palm's edge):
    # 12/80 instead of 3/80; on the real YCB drill 3/16 instead of 1/16
    "drill_trigger": {"shadow": {"axis_x": (0.5, 1.5)}},
    "drill_grip": {"shadow": {"axis_x": (0.5, 1.5)}},
    # HNU on the real YCB mug (seed 0, 24 candidates, load ~20): the template's ranges 0/40 (the hand round the body
    # closes beside the handle, 19 of 24 without a finger on it); the palm 100-115 deg round from the handle's
    # opposite, at half height, the axis 0.1-0.6 radii beyond the knuckles, thumb abducted -0.9..-0.7: the thumb
    # (or the palm's edge) lands on the handle's root, 5/24. The same ranges on the generated mugs: 4/48 against
    # the template's own 15/48, hence for this object only
    "mug_handle": {"hnu@ycb_025_mug": {"hint": False, "azimuth": (-115.0, -100.0), "height": (0.45, 0.55),
                                        "axis_x": (0.1, 0.6), "gap": (-0.008, -0.004),
                                        "thumb_abduction": (-0.9, -0.7)}},
}

_TUNABLE = ("height", "azimuth", "axis_x", "gap", "thumb_abduction", "squeeze", "hint", "thumb_up", "posture", "open")


def for_hand(template: GraspTemplate, hand: str, obj: str | None = None) -> GraspTemplate:
    """``template`` with ``hand``'s data from :data:`HAND_TUNING` applied (a left twin reads its right hand's), then
    the ``<hand>@<glob>`` entries whose glob matches ``obj``; ``template`` itself when none applies."""

    base = hand.removesuffix("_left")
    entries = HAND_TUNING.get(template.name, {})
    out = template
    names = [base] + sorted(k for k in entries if obj is not None and k.startswith(base + "@")
                            and fnmatch.fnmatchcase(obj, k.split("@", 1)[1]))  # fmt: skip
    for name in names:
        tuning = entries.get(name)
        if tuning:
            out = _tuned(out, template, name, tuning, base)
    return out


def _tuned(out: GraspTemplate, template: GraspTemplate, name: str, tuning: dict[str, Any],
           base: str) -> GraspTemplate:  # fmt: skip
    unknown = sorted(set(tuning) - set(_TUNABLE))
    if unknown:
        raise TemplateError(f"HAND_TUNING[{template.name!r}][{name!r}]: unknown keys {unknown} (use "
                            f"{', '.join(_TUNABLE)})", code="bad_tuning")  # fmt: skip
    kw: dict[str, Any] = {k: tuple(v) for k, v in tuning.items() if k in _TUNABLE[:5]}
    if "squeeze" in tuning:
        kw["squeeze"] = float(tuning["squeeze"])
    for key in ("hint", "thumb_up"):
        if key in tuning:
            kw[key] = bool(tuning[key])
    if "posture" in tuning:
        kw["posture"] = {**out.posture,
                         **{k: out.posture.get(k, 0.0) + float(v) for k, v in tuning["posture"].items()}}
    if "open" in tuning:
        kw["open_posture"] = {**out.open_posture, **{k: out.open_posture.get(k, 0.0) + float(v)
                                                     for k, v in tuning["open"].items()}}  # fmt: skip
    return dataclasses.replace(out, tuned_for=base, **kw)


def templates_for(category: str) -> tuple[GraspTemplate, ...]:
    """The templates of ``category``; ``unknown_category`` for a category without any."""
    found = TEMPLATES.get(category)
    if not found:
        raise TemplateError(
            f"no grasp templates for category {category!r} (templates exist for {', '.join(TEMPLATES)})",
            code="unknown_category",
        )
    return found


def get_template(name: str) -> GraspTemplate:
    for group in TEMPLATES.values():
        for t in group:
            if t.name == name:
                return t
    names = [t.name for group in TEMPLATES.values() for t in group]
    raise TemplateError(f"no grasp template {name!r} (known: {', '.join(names)})", code="unknown_template")


def check_hand_fingers(template: GraspTemplate, hand_fingers: set[str] | list[str], hand: str) -> None:
    """A template whose functional fingers are all missing on the hand (a three-fingered gripper and a template that
    needs the little finger) cannot be judged on it: a clear error, not a silent zero pass rate."""
    if template.fingers and not set(template.fingers) & set(hand_fingers):
        raise TemplateError(
            f"template {template.name!r} needs the {' or '.join(template.fingers)} finger on {template.part!r}, "
            f"hand {hand!r} has {', '.join(sorted(hand_fingers)) or 'no fingers'}",
            code="template_finger",
        )


def human_posture(posture: dict[str, float], thumb_abduction: float, jitter: np.ndarray | None = None) -> np.ndarray:
    """The K2J angle vector (20,) of ``posture`` with the thumb's CMC abduction set, plus ``jitter`` (20,) on the
    named flexions."""

    names = list(HUMAN_JOINT_NAMES)
    out = np.array([posture.get(n, 0.0) for n in names], dtype=float)
    if jitter is not None:
        out = out + np.where([n in posture for n in names], jitter, 0.0)
    out[names.index("thumb_cmc_abd")] = thumb_abduction
    return out


def sample_pose(template: GraspTemplate, rng: np.random.Generator) -> dict[str, Any]:
    """One candidate of ``template``: the drawn pose numbers (``height``, ``azimuth``, ``axis_x``, ``gap``,
    ``thumb_abduction``) and the posture jitter (20,), in a fixed draw order (same generator state, same
    candidate)."""
    u = lambda r: float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])
    out: dict[str, Any] = {
        "height": u(template.height),
        "azimuth": u(template.azimuth),
        "axis_x": u(template.axis_x),
        "gap": u(template.gap),
        "thumb_abduction": u(template.thumb_abduction),
    }
    out["jitter"] = rng.normal(0.0, template.posture_jitter, 20) if template.posture_jitter > 0 else np.zeros(20)
    # around a tuned scripted pose of the hand, when it has one for the category (GRASP_TABLE): small offsets
    out["table_axis_x"] = float(rng.uniform(-0.25, 0.25))
    out["table_gap"] = float(rng.uniform(-0.003, 0.003))
    out["table_thumb"] = float(rng.uniform(-0.2, 0.2))
    out["table_height"] = float(rng.uniform(-0.08, 0.08))
    return out
