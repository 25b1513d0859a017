"""Scripted power grasps of every bundled hand on every bundled object, judged by force closure (server.grasp) and
the lift test; a one-sided grasp fails; the real YCB mug (imported through server.objects) held by the Inspire hand.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import require_shared

from server.objects import list_objects
from server.robots import list_hands
from server.sim import build_scene, lift_test
from server.sim.grasps import (
    GRASP_TABLE,
    candidate_grasps,
    execute_grasp,
    find_power_grasp,
    grasp_target,
    judge,
    power_grasp,
)

HANDS = [h for h in list_hands() if not h.endswith("_left")]
OBJECTS = list_objects()
MUST_HOLD = ("bottle", "mug")  # the issue: every hand holds the bottle and the mug body


def test_there_is_something_to_grasp():
    assert {"inspire", "shadow", "hnu"} <= set(HANDS)
    cats = {o.split("_")[0] for o in OBJECTS}
    assert {"bottle", "mug", "drill", "flashlight", "spray"} <= cats


def _outcome(hand: str, obj: str):
    scene = build_scene(hand, obj)
    tabled = obj in GRASP_TABLE.get(hand, {})
    # a tabled pose is tried first (and passes); an untabled pair gets the default pose only (no slow search)
    return scene, tabled, find_power_grasp(scene, candidate_grasps(scene), max_tries=None if tabled else 1)


@pytest.mark.parametrize("obj", OBJECTS)
@pytest.mark.parametrize("hand", HANDS)
def test_scripted_power_grasp(hand, obj):
    _scene, tabled, outcome = _outcome(hand, obj)
    contacts = outcome.run.contacts
    assert max((c.penetration for c in contacts), default=0.0) < 0.005
    for c in contacts:
        assert abs(np.linalg.norm(c.normal) - 1) < 1e-9 and c.normal_force >= 0
    if tabled:  # the scripted grasp in the table holds: force closure and a passing lift test
        assert len(set(outcome.run.fingers)) >= 2, outcome.run.fingers
        assert outcome.quality.force_closure, (hand, obj, outcome.grasp.params)
        assert outcome.quality.epsilon > 0
        assert outcome.lift.passed, (hand, obj, outcome.lift.reason, outcome.grasp.params)
        assert outcome.lift.lifted_m > 0.05  # it went up with the hand
        assert outcome.lift.params.height_m == 0.10


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("category", MUST_HOLD)
def test_every_hand_holds_a_bottle_and_a_mug_body(hand, category):
    held = [o for o in GRASP_TABLE.get(hand, {}) if o.startswith(category)]
    assert held, f"{hand} has no scripted {category} grasp that holds"


def test_grasp_that_touches_only_one_side_fails_the_lift_test():
    scene = build_scene("inspire", "bottle_small")
    grasp = power_grasp(scene, gap=-0.004)
    flat = dataclasses.replace(grasp, u_close=grasp.u_open.copy())  # the hand stays open
    run = execute_grasp(scene, flat, release=False)  # the weld holds the bottle against the pressing palm
    assert run.contacts, "the open palm should press on the bottle"
    target = grasp_target(scene)
    # every contact pushes the object the same way: away from the palm
    assert all(np.dot(c.normal, target.approach) > 0.5 for c in run.contacts)
    quality, lift = judge(scene, run)
    assert not quality.force_closure
    assert not lift.passed and lift.reason


def test_target_leaves_the_mug_handle_out_and_faces_it():
    scene = build_scene("inspire", "mug_small")
    t = grasp_target(scene)
    handle = scene.object_description.functional_parts["handle"]
    # the body's radius, not the body plus handle
    assert t.radius < 0.045
    towards_handle = handle.center[:2] - t.center[:2]
    assert np.dot(t.approach[:2], towards_handle) > 0


def test_real_ycb_mug_inspire_power_grasp(ufg_env):
    """The YCB mug (real scan, convex parts from its MJCF) imported through server.objects, grasped by the Inspire
    hand with a scripted power grasp: force closure and a passing lift test."""
    from server.objects import import_object

    path = require_shared("objects", "ycb_object_sim", "objects", "ycb", "025_mug.xml")
    # 0.118 kg: the YCB mug's measured mass (the MJCF's density-based body mass is four times that)
    desc = import_object(path, "mug", name="ycb_mug", mass=0.118).description
    scene = build_scene("inspire", desc)
    target = grasp_target(scene)
    assert 0.03 < target.radius < 0.05  # the mug body (YCB 025_mug: ~8 cm across), not the handle
    outcome = find_power_grasp(scene)
    assert outcome.quality.force_closure, outcome.grasp.params
    assert outcome.lift.passed, outcome.lift.reason
    again = lift_test(scene, outcome.run.state)
    assert again.passed == outcome.lift.passed  # deterministic
    # an admin marks where the thumb holds the real mug (a 1 cm box, ufg objects part): its contacts say so now
    from server.objects import FunctionalRegion, load_object, set_parts
    from server.sim.contacts import functional_contacts, hand_object_contacts

    data = outcome.run.session.data
    thumb = next(c for c in hand_object_contacts(scene, data) if c.finger == "thumb")
    R, o = data.xmat[scene.object_body_id].reshape(3, 3), data.xpos[scene.object_body_id]
    set_parts(
        "ycb_mug",
        add={"thumb_rest": FunctionalRegion("thumb_rest", R.T @ (thumb.pos - o), np.full(3, 0.005))},
    )
    scene.object_description = load_object("ycb_mug")
    scene.__dict__.pop("_part_boxes", None)
    assert "thumb" in functional_contacts(hand_object_contacts(scene, data))["thumb_rest"]


@pytest.mark.parametrize("hand", ["inspire_left", "hnu_left"])
def test_left_variants_hold_the_bottle_with_the_right_hands_script(hand):
    """A mirrored hand (server.robots.mirror_hand) is scripted like its right twin (same palm convention, its
    tabled pose first); the thumb then points down the axis instead of up."""
    scene = build_scene(hand, "bottle_small")
    assert scene.hand.name == hand
    outcome = find_power_grasp(scene, candidate_grasps(scene), max_tries=8)
    assert outcome.quality.force_closure and outcome.lift.passed, outcome.lift.reason
    assert "thumb" in outcome.run.fingers
