"""Contacts name the functional part of the object they lie on (a flashlight's button, a mug's handle, a drill's
trigger): checked on scripted grasps of the bundled hands against the object descriptions' boxes, and the
vectorised contact extraction against MuJoCo's contacts read one by one."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from server.sim import build_scene
from server.sim.contacts import (
    PART_MARGIN_M,
    _parts_of,
    functional_contacts,
    hand_object_contacts,
)
from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp

CASES = [
    ("inspire", "flashlight_small"),
    ("shadow", "flashlight_small"),
    ("hnu", "mug_small"),
    ("inspire", "drill_large"),
    ("inspire", "bottle_small"),
]


def _grasped(hand: str, obj: str):
    scene = build_scene(hand, obj)
    run = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE[hand][obj]))
    return scene, run.session.data


def _expected_part(scene, data, pos: np.ndarray) -> str | None:
    """The smallest part whose box (grown by the margin) holds ``pos``, from FunctionalRegion.contains."""
    R = data.xmat[scene.object_body_id].reshape(3, 3)
    local = R.T @ (pos - data.xpos[scene.object_body_id])
    regions = sorted(scene.object_description.functional_parts.values(), key=lambda r: r.volume)
    return next((r.name for r in regions if r.contains(local, margin=PART_MARGIN_M)[0]), None)


def _contacts_one_by_one(scene, data) -> list[dict]:
    """The reference: every hand-object contact from ``data.contact[i]`` and ``mj_contactForce``."""
    out = []
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        g1, g2 = int(c.geom1), int(c.geom2)
        if scene.hand_geom_mask[g1] and scene.object_geom_mask[g2]:
            hg, sign = g1, 1.0
        elif scene.hand_geom_mask[g2] and scene.object_geom_mask[g1]:
            hg, sign = g2, -1.0
        else:
            continue
        if c.dist > 0:
            continue
        mujoco.mj_contactForce(scene.model, data, i, f6)
        out.append(
            {
                "pos": c.pos.copy(),
                "normal": sign * c.frame[:3],
                "normal_force": f6[0],
                "tangent_force": sign * f6[1:3],
                "body": scene.model.body(int(scene.model.geom_bodyid[hg])).name,
                "finger": scene.geom_finger[hg],
                "penetration": max(0.0, -float(c.dist)),
            }
        )
    return out


@pytest.mark.parametrize(("hand", "obj"), CASES)
def test_contacts_equal_mujoco_read_one_by_one_and_name_their_part(hand, obj):
    scene, data = _grasped(hand, obj)
    contacts = hand_object_contacts(scene, data)
    ref = _contacts_one_by_one(scene, data)
    assert len(contacts) == len(ref) >= 4
    for c, r in zip(contacts, ref, strict=True):
        assert np.array_equal(c.pos, r["pos"]) and np.array_equal(c.normal, r["normal"])
        assert c.normal_force == r["normal_force"] and np.array_equal(c.tangent_force, r["tangent_force"])
        assert (c.hand_body, c.finger, c.penetration) == (r["body"], r["finger"], r["penetration"])
        assert c.part == _expected_part(scene, data, c.pos)
        assert c.to_dict()["part"] == c.part


def test_the_scripted_grasps_touch_the_parts_they_should():
    """What the fingers of the scripted power grasps touch (reviewed once by eye in the viewer, then pinned)."""
    touched = {case: functional_contacts(hand_object_contacts(*_grasped(*case))) for case in CASES}
    assert touched[("inspire", "flashlight_small")] == {"button": ["thumb"]}
    assert set(touched[("shadow", "flashlight_small")]) == {"button"}
    assert "index" in touched[("shadow", "flashlight_small")]["button"]
    assert touched[("hnu", "mug_small")] == {"handle": ["index"]}
    assert set(touched[("inspire", "drill_large")]) == {"handle"}
    assert {"thumb", "index", "palm"} <= set(touched[("inspire", "drill_large")]["handle"])
    assert touched[("inspire", "bottle_small")] == {}  # the body, not the cap


def test_where_parts_overlap_the_smaller_wins_and_far_points_have_none():
    scene, data = _grasped("inspire", "drill_large")
    parts = scene.object_description.functional_parts
    trigger, handle = parts["trigger"], parts["handle"]
    assert trigger.volume < handle.volume
    R = data.xmat[scene.object_body_id].reshape(3, 3)
    o = data.xpos[scene.object_body_id]
    # where the handle's box (grown by the margin) meets the trigger's: the trigger's corner nearest the handle
    toward = np.sign(handle.center - trigger.center)
    corner = trigger.center + toward * trigger.half_extents
    assert handle.contains(corner, margin=PART_MARGIN_M)[0] and trigger.contains(corner)[0]
    beyond_margin = trigger.center + np.array([0.0, 0.0, trigger.half_extents[2] + 2 * PART_MARGIN_M])
    local = np.array(
        [trigger.center, corner, handle.center, beyond_margin, handle.center + 10 * handle.half_extents]
    )
    labels = _parts_of(scene, data, local @ R.T + o)
    assert labels == ["trigger", "trigger", "handle", None, None]


def test_an_object_without_parts_labels_nothing():
    scene, data = _grasped("inspire", "bottle_small")
    assert scene.object_description.functional_parts  # the bottle has its cap; this copy of it does not
    scene.object_description = dataclasses.replace(scene.object_description, functional_parts={})
    scene.__dict__.pop("_part_boxes", None)
    contacts = hand_object_contacts(scene, data)
    assert contacts and all(c.part is None for c in contacts) and functional_contacts(contacts) == {}
