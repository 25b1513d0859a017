"""Contacts name the functional part of the object they lie on (a flashlight's button, a mug's handle, a drill's
trigger): checked on scripted grasps of the bundled hands against the object descriptions' boxes, and the
vectorised contact extraction against MuJoCo's contacts read one by one, a contact MuJoCo reports twice counted
once with the forces of both."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from server.sim import build_scene
from server.sim.contacts import (
    PART_MARGIN_M,
    REPEAT_FRAME_TOL,
    REPEAT_POINT_TOL_M,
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
                "geoms": (hg, g1 + g2 - hg),
                "frame": c.frame.copy(),
            }
        )
    return out


def _merge_repeats(raw: list[dict]) -> list[dict]:
    """The reference merge: a contact of the same geom pair at the same point with the same frame as an earlier one
    is that contact reported again; its forces go to the earlier one."""
    kept: list[dict] = []
    for r in raw:
        same = next(
            (
                k
                for k in kept
                if k["geoms"] == r["geoms"]
                and np.abs(k["pos"] - r["pos"]).max() <= REPEAT_POINT_TOL_M
                and np.abs(k["frame"] - r["frame"]).max() <= REPEAT_FRAME_TOL
            ),
            None,
        )
        if same is None:
            kept.append(dict(r))
        else:
            same["normal_force"] = same["normal_force"] + r["normal_force"]
            same["tangent_force"] = same["tangent_force"] + r["tangent_force"]
    return kept


@pytest.mark.parametrize(("hand", "obj"), CASES)
def test_contacts_equal_mujoco_read_one_by_one_and_name_their_part(hand, obj):
    scene, data = _grasped(hand, obj)
    contacts = hand_object_contacts(scene, data)
    ref = _merge_repeats(_contacts_one_by_one(scene, data))
    assert len(contacts) == len(ref) >= 4
    for c, r in zip(contacts, ref, strict=True):
        assert np.array_equal(c.pos, r["pos"]) and np.array_equal(c.normal, r["normal"])
        assert np.isclose(c.normal_force, r["normal_force"], rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(c.tangent_force, r["tangent_force"], rtol=1e-12, atol=1e-15)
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


@pytest.mark.shared
@pytest.mark.parametrize("hand", ["inspire", "hnu", "shadow"])
def test_contacts_on_the_real_recording_are_mujocos_counted_once_with_their_total_force(hand):
    """On the 621 real frames the contacts are MuJoCo's raw hand-object contacts, a contact reported twice counted
    once (MuJoCo 4.0 did so for 10-21 % of them; 4.2 reports none twice here: the merge is exercised below), with
    the same total normal force; where repeats were merged, force closure and epsilon are those of the raw ones."""
    from api_harness import recorded_frames

    from server.pipeline import FramePipeline, evaluate_contacts
    from server.sim.contacts import Contact

    pipe = FramePipeline(build_scene(hand, "bottle_small"))
    touching = 0
    for kp in recorded_frames():
        result = pipe.process(kp)
        data = pipe.session.data
        raw = _contacts_one_by_one(pipe.scene, data)
        ours = result.contacts
        assert len(ours) == len(_merge_repeats(raw)) <= len(raw)
        touching += len(ours) > 0
        assert np.isclose(sum(c.normal_force for c in ours), sum(r["normal_force"] for r in raw), rtol=1e-12)
        if len(raw) > len(ours) >= 2:
            fields = ("pos", "normal", "normal_force", "tangent_force", "body", "finger", "penetration")
            as_reported = [Contact(*(r[f] for f in fields)) for r in raw]
            unmerged = evaluate_contacts(pipe.scene, pipe.session, as_reported)
            assert unmerged.force_closure == result.force_closure
            assert abs(unmerged.epsilon - result.epsilon) <= 1e-12  # the warm start moves it by round-off only
    assert touching > 100, "the recording should bring the hand onto the bottle"


def test_a_contact_reported_twice_counts_once_with_the_forces_of_both():
    """MuJoCo's own way of repeating a contact (4.0's multiccd): the same geom pair, the point again to ~1e-15 m, the
    frame to ~1e-12, the force split between the two; built on the arrays of a real grasp's contacts."""
    from server.sim.contacts import _first_of_same, _fold_repeats

    scene, data = _grasped("inspire", "bottle_small")
    n = int(data.ncon)
    g, pos, frame = data.contact.geom[:n].copy(), data.contact.pos[:n].copy(), data.contact.frame[:n].copy()
    assert n >= 4 and _first_of_same(g[:, 0], g[:, 1], pos, frame) is None  # no repeats of its own
    forces = np.zeros((n, 6))
    for i in range(n):
        mujoco.mj_contactForce(scene.model, data, i, forces[i])
    # contact 0 again (twice: a chain), contact 1 a nanometre off (a second point), contact 2 on another geom pair
    extra = [0, 0, 1, 2]
    g2 = np.concatenate([g, g[extra]])
    g2[-1, 0] = g2[-1, 0] + 1
    pos2 = np.concatenate([pos, pos[extra]])
    pos2[n] += 1e-15
    pos2[n + 2] += 1e-9
    frame2 = np.concatenate([frame, frame[extra]])
    frame2[n + 1] += 1e-12
    split = np.concatenate([forces, forces[extra]])
    split[[0, n, n + 1]] = forces[0] / 3  # the force shared between the three reports
    first = _first_of_same(g2[:, 0], g2[:, 1], pos2, frame2)
    assert first is not None and first.tolist() == [*range(n), 0, 0, n + 2, n + 3]
    kept = _fold_repeats(first, split)
    assert kept == [*range(n), n + 2, n + 3]
    np.testing.assert_allclose(split[0], forces[0], rtol=1e-12)  # the total force at that point
    assert np.array_equal(split[1:n], forces[1:n])
    assert _fold_repeats(None, forces.copy()) == list(range(n))
