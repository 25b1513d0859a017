"""Object categories as data: each category's functional parts, density and the size ranges its families draw from.

A category (the paper's functional-grasp categories: bottle, mug, drill, spray bottle, flashlight, plus the everyday
tools knife, hammer, spatula) is a row of :data:`CATEGORY_TABLE`, not a member of a closed enum: the object
descriptions, the procedural families (:mod:`server.objects.families`) and the functional grasp templates
(:mod:`server.dataset.templates`) all read it. ``other`` stays the category of anything else.

Each :class:`SizeRange` says where its numbers come from: the real YCB objects in ``../shared/data/objects``
(measured bounding boxes of their meshes, metres), the bundled objects (``server/objects/procedural.py``) and, where
the YCB set has a single instance, the spread of common retail sizes of that kind of object. The density is an
*effective* one (kg/m^3 of the solid the generator emits: a part-filled bottle, a hollow mug, a drill's plastic
shell around a motor), chosen so the bundled instances keep their masses (mass over solid volume of the bundled
objects: bottles 580-620, mugs 2460 (ceramic), drills 1110-1250, spray bottles 470, flashlights 1040-1610) and the
tools weigh what the YCB ones do (hammer 665 g with a steel head: 2600 over the whole solid; knife 31 g; spatula
52 g).

Public: :class:`SizeRange`, :class:`CategorySpec`, :data:`CATEGORY_TABLE`, :func:`category_spec`,
:func:`family_categories`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from server.objects.errors import ObjectError


@dataclass(frozen=True)
class SizeRange:
    """A shape parameter drawn uniformly from ``[lo, hi]`` (metres unless ``unit`` says otherwise); ``source``: where
    the range comes from."""

    lo: float
    hi: float
    source: str
    unit: str = "m"


@dataclass(frozen=True)
class CategorySpec:
    """One category: its functional ``parts`` (the regions its objects name), the ``density`` (kg/m^3, effective)
    that gives a generated instance its mass, the ``sizes`` its family draws from (parameter -> :class:`SizeRange`)
    and a one-line ``description``. ``lying``: its objects rest on their side (a knife, a hammer), grasped from
    above."""

    name: str
    parts: tuple[str, ...]
    density: float
    sizes: dict[str, SizeRange] = field(default_factory=dict)
    description: str = ""
    lying: bool = False


_YCB = "YCB {} (../shared/data/objects), measured bounding box"

#: Every category with a procedural family, in the paper's order, then the everyday tools.
CATEGORY_TABLE: dict[str, CategorySpec] = {
    "bottle": CategorySpec(
        "bottle", ("cap",), density=600.0, description="drinks bottle: body, shoulder, neck, screw cap",
        sizes={
            "radius": SizeRange(0.028, 0.042, "0.33-1.5 l PET drinks bottles 5.6-8.4 cm across; the UniFucGrasp "
                                "bottle mesh is 6.8 x 8.5 cm; the bundled bottles 6.4 and 8 cm"),
            "height": SizeRange(0.17, 0.28, "the same bottles 17-28 cm tall; UniFucGrasp bottle 27 cm, YCB "
                                "006_mustard_bottle 19 cm"),
        },
    ),
    "mug": CategorySpec(
        "mug", ("handle",), density=2450.0, description="open mug with a D-shaped handle at +x",
        sizes={
            "radius": SizeRange(0.036, 0.048, _YCB.format("025_mug") + " 9.3 cm across the cup (radius 4.1-4.7 cm "
                                "with the bundled mugs); espresso to large coffee mugs 7.2-9.6 cm"),
            "height": SizeRange(0.075, 0.115, _YCB.format("025_mug") + " 8.1 cm tall; bundled 9.5 and 11 cm"),
            "wall": SizeRange(0.003, 0.006, "ceramic mug walls 3-6 mm"),
        },
    ),
    "drill": CategorySpec(
        "drill", ("trigger", "handle"), density=1180.0,
        description="cordless drill: motor body, chuck at +x, pistol grip, battery, trigger",
        sizes={"size": SizeRange(0.85, 1.25, _YCB.format("035_power_drill") + " 18.4 x 18.7 cm (scale 0.82-1.0 of "
                                 "the bundled drill_small's 22.5 x 19.4 cm); compact to hammer drills up to 1.25",
                                 unit="scale")},
    ),
    "spray_bottle": CategorySpec(
        "spray_bottle", ("trigger", "nozzle"), density=470.0,
        description="trigger spray bottle: round body, neck, sprayer head, nozzle and trigger at +x",
        sizes={"size": SizeRange(0.9, 1.25, _YCB.format("021_bleach_cleanser") + " 25 cm tall (scale 1.13 of the "
                                 "bundled spray_bottle_small's 22.2 cm); 0.5-1 l sprayers 20-28 cm", unit="scale")},
    ),
    "flashlight": CategorySpec(
        "flashlight", ("button", "head"), density=1300.0,
        description="flashlight standing on its tail: grip tube, flared head, side button at +x",
        sizes={
            "radius": SizeRange(0.012, 0.02, "AA to 2xD torches: grip 2.4-4 cm across; bundled 2.6 and 3.8 cm"),
            "length": SizeRange(0.13, 0.26, "the same torches 13-26 cm long; bundled 15 and 25 cm"),
            "head_ratio": SizeRange(1.2, 1.6, "head radius over grip radius; bundled 1.3 and 1.6", unit="ratio"),
        },
    ),
    "knife": CategorySpec(
        "knife", ("handle", "blade"), density=1400.0, lying=True,
        description="kitchen knife lying flat: handle at -x, blade along +x",
        sizes={
            "handle_length": SizeRange(0.095, 0.13, _YCB.format("032_knife") + " 20 cm long in all (handle ~10 cm); "
                                       "chef's knives' handles up to 13 cm"),
            "handle_width": SizeRange(0.018, 0.026, _YCB.format("032_knife") + " 2.5 x 2.9 cm cross-section"),
            "blade_length": SizeRange(0.09, 0.2, "paring to chef's knife blades 9-20 cm; YCB knife ~10 cm"),
            "blade_width": SizeRange(0.018, 0.045, "blade depth at the heel 1.8-4.5 cm"),
        },
    ),
    "hammer": CategorySpec(
        "hammer", ("handle", "head"), density=2600.0, lying=True,
        description="claw hammer lying on its side: handle along x, head across it at +x",
        sizes={
            "handle_length": SizeRange(0.24, 0.33, _YCB.format("048_hammer") + " 33.6 cm long; stubby to 16 oz "
                                       "claw hammers 24-33 cm"),
            "handle_radius": SizeRange(0.011, 0.016, _YCB.format("048_hammer") + " 2.6 cm thick; grips 2.2-3.2 cm"),
            "head_length": SizeRange(0.09, 0.135, _YCB.format("048_hammer") + " head 13.1 cm across"),
            "head_size": SizeRange(0.02, 0.03, "head cross-section 2-3 cm (YCB hammer 2.6 cm)"),
        },
    ),
    "spatula": CategorySpec(
        "spatula", ("handle", "blade"), density=800.0, lying=True,
        description="kitchen spatula lying flat: round handle at -x, flat blade at +x",
        sizes={
            "handle_length": SizeRange(0.15, 0.22, "kitchen turners 26-35 cm long, of it handle 15-22 cm (YCB "
                                       "033_spatula 35 cm)"),
            "handle_radius": SizeRange(0.008, 0.013, "turner handles 1.6-2.6 cm thick"),
            "blade_length": SizeRange(0.08, 0.12, "blades 8-12 cm long"),
            "blade_width": SizeRange(0.055, 0.085, "blades 5.5-8.5 cm wide"),
        },
    ),
}


def category_spec(name: str) -> CategorySpec:
    """The :class:`CategorySpec` of ``name``; ``unknown_category`` (with the known ones) otherwise."""
    spec = CATEGORY_TABLE.get(name)
    if spec is None:
        raise ObjectError(
            f"unknown category {name!r}: the families are {', '.join(CATEGORY_TABLE)}", code="unknown_category"
        )
    return spec


def family_categories() -> tuple[str, ...]:
    """The categories with a procedural family, in table order."""
    return tuple(CATEGORY_TABLE)
