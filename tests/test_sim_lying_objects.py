"""Scripted grasps and live sessions on real objects that are not upright bottles: the YCB hammer lying on the table
(grasped from above, around its handle), the YCB knife standing on its tip with a gap between its convex parts at
the grasp height, and an object with no section to grasp at all (a live session on it still starts).

The hammer and the knife are the real scans in ``../shared/data/objects/ycb_knife_hammer`` with the convex parts
that come with them, imported through ``server.objects`` as an admin would.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_shared

from server.cli import main

DIR = ("objects", "ycb_knife_hammer")
HANDS = ["inspire", "hnu", "shadow", "inspire_left"]
#: The first generic candidate of ``candidate_grasps`` (the knuckles on the axis, a firm squeeze, the thumb opposed):
#: what the tabled bottle grasps of the Inspire and HNU hands use too.
FIRM = {"gap": -0.006, "thumb_abduction": -1.3}


def _import(name: str, folder: str) -> str:
    from server.objects import import_object

    src = require_shared(*DIR, folder)
    import_object(src / "nontextured.stl", "other", name=name, collision=src / "decomp.obj")
    return name


@pytest.fixture
def hammer(ufg_env) -> str:
    return _import("ycb_hammer", "048_hammer")


@pytest.fixture
def knife(ufg_env) -> str:
    return _import("ycb_knife", "032_knife")


@pytest.mark.parametrize("hand", HANDS)
def test_every_hand_holds_the_lying_hammer_from_above(hammer, hand):
    from server.sim import build_scene
    from server.sim.grasps import WRAP_RADIUS_M, execute_grasp, grasp_target, judge, power_grasp

    scene = build_scene(hand, hammer)
    lo, hi = scene.object_bounds
    assert hi[2] - lo[2] < 0.05 and hi[1] - lo[1] > 0.3  # YCB scanned it lying: ~3-5 cm high, 34 cm long along y
    upright = grasp_target(scene, overhead=False)
    assert upright.radius > WRAP_RADIUS_M  # seen from the side it is the whole hammer: nothing a hand wraps
    target = grasp_target(scene)
    assert target.overhead and np.allclose(target.approach, [0.0, 0.0, -1.0])
    assert target.axis[2] == 0.0 and abs(target.axis[1]) > 0.95  # along the handle
    assert 0.01 < target.radius < 0.03  # the handle's section, not the head's
    assert lo[2] < target.center[2] < hi[2]
    grasp = power_grasp(scene, **FIRM)
    assert grasp.params["overhead"] == 1.0
    assert grasp.palm_R[:, 2] @ [0.0, 0.0, 1.0] > 0.99  # the back of the hand up: the palm faces the handle below
    run = execute_grasp(scene, grasp)
    quality, lift = judge(scene, run)
    assert len(set(run.fingers) - {"palm"}) >= 3, run.fingers
    assert quality.force_closure and quality.epsilon > 0
    assert lift.passed, lift.reason
    assert lift.lifted_m > 0.05


def test_the_knife_is_grasped_where_its_parts_meet_and_a_session_on_it_starts(knife, shared_data, capsys):
    """The knife's convex parts leave a gap at half its height: the section comes from just above it (before, the
    scripted grasp, `ufg sim replay` and a live session on the knife all failed with "no cross-section")."""
    from server.sim import build_scene
    from server.sim.grasps import CATEGORY_GRASPS, execute_grasp, grasp_target, judge, power_grasp
    from server.studio.sessions import build_pipeline

    scene = build_scene("hnu", knife)
    lo, hi = scene.object_bounds
    target = grasp_target(scene)
    assert not target.overhead  # it stands: 20 cm high, 3 cm across
    wanted = lo[2] + CATEGORY_GRASPS["other"]["height"] * (hi[2] - lo[2])
    assert 0 < abs(target.center[2] - wanted) <= 0.1 * (hi[2] - lo[2]) + 1e-9
    assert target.radius < 0.015  # the blade
    run = execute_grasp(scene, power_grasp(scene))
    quality, lift = judge(scene, run)
    assert quality.force_closure and lift.passed, lift.reason

    recording = shared_data / "human" / "recorded_keypoints" / "human_joint_right.npy"
    code = main(["sim", "replay", str(recording), "--hand", "inspire", "--object", knife, "--no-progress"])
    assert code == 0 and "621 frames (621 valid) of inspire on ycb_knife" in capsys.readouterr().out
    pipeline = build_pipeline("inspire", knife)  # what POST /api/sessions builds
    frame = pipeline.process(np.load(recording)[0])
    assert frame.ok, frame.error


def test_an_object_with_nothing_to_grasp_still_gets_a_session(ufg_env, shared_data):
    """Two balls 12 cm apart, one above the other: no section at or near the grasp height, and it does not lie
    down. The scripted grasp says so; the live session's first palm goes above the object, facing down."""
    import trimesh

    from server.objects import import_object
    from server.sim import build_scene
    from server.sim.grasps import (
        APPROACH_CLEARANCE,
        GraspScriptError,
        approach_pose,
        grasp_target,
        hand_geometry,
    )
    from server.studio.sessions import build_pipeline

    balls = trimesh.util.concatenate(
        [trimesh.creation.icosphere(radius=0.02).apply_translation([0, 0, z]) for z in (0.02, 0.18)]
    )
    path = ufg_env / "balls.stl"
    balls.export(path)
    import_object(path, "other", name="two_balls", mass=0.1)
    scene = build_scene("inspire", "two_balls")
    with pytest.raises(GraspScriptError, match="no cross-section"):
        grasp_target(scene)
    R, T = approach_pose(scene)
    lo, hi = scene.object_bounds
    assert np.allclose(R, np.eye(3))
    assert np.isclose(T[2], hi[2] + hand_geometry(scene).palm_thickness + APPROACH_CLEARANCE)
    assert np.allclose(T[:2], 0.5 * (lo[:2] + hi[:2]))
    pipeline = build_pipeline("inspire", "two_balls")
    recording = np.load(shared_data / "human" / "recorded_keypoints" / "human_joint_right.npy")
    results = [pipeline.process(k) for k in recording[:20]]
    assert all(r.ok for r in results)


def test_the_cli_forces_a_grasp_from_above(ufg_env, capsys):
    """``--pose overhead=1`` on an upright bottle: closed around its long horizontal axis from above (the bottle
    seen from above is round: the axis is one of its sides), and a bad value is refused."""
    import json

    code = main(["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--pose", "overhead=1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and out["pose"]["overhead"] == 1.0
    assert main(["sim", "grasp", "--hand", "inspire", "--object", "bottle_small", "--pose", "overhead=yes"]) == 2
    assert "--pose overhead must be a number" in capsys.readouterr().err


def test_a_gap_at_the_grasp_height_is_stepped_over(ufg_env):
    """Two 4 cm cylinders stacked with a 1 cm gap at half height (where an "other" object is grasped): the section
    comes from the nearest height with one, 5 % above (2 % is still in the gap); the knife's case without real data.
    The STL collision file's two parts are found (before, its unshared triangle corners made "no collision part")."""
    import trimesh

    from server.objects import import_object
    from server.sim import build_scene
    from server.sim.grasps import grasp_target

    parts = [trimesh.creation.cylinder(radius=0.02, segment=[[0, 0, z0], [0, 0, z1]]) for z0, z1 in
             ((0.0, 0.095), (0.105, 0.2))]  # fmt: skip
    path = ufg_env / "stack.stl"
    trimesh.util.concatenate(parts).export(path)
    # its two convex parts, the gap kept (an STL repeats each triangle's corners: they are merged to find the parts)
    desc = import_object(path, "other", name="stack", mass=0.1, collision=path).description
    assert len(desc.collision_parts) == 2
    scene = build_scene("inspire", "stack")
    lo, hi = scene.object_bounds
    target = grasp_target(scene)
    assert not target.overhead
    assert np.isclose(target.center[2], lo[2] + 0.55 * (hi[2] - lo[2]))
    assert abs(target.radius - 0.02) < 0.002
