"""Bundled procedural objects: they load, compile as free MuJoCo bodies with their convex parts, have physical mass
properties and realistic sizes, come to rest on a plane, and regenerate byte for byte."""

from __future__ import annotations

import filecmp
from collections import Counter

import mujoco
import numpy as np
import pytest
import trimesh

from server.objects import (
    CATEGORIES,
    add_object_to_spec,
    compile_object,
    list_objects,
    load_object,
    settle_on_plane,
)
from server.objects.build_assets import build_bundled
from server.objects.description import BUNDLED_DIR, bundled_names
from server.objects.massprops import mass_properties, satisfies_triangle_inequality
from server.objects.procedural import union_mass_properties

BUNDLED = bundled_names()
PAPER_CATEGORIES = ("bottle", "mug", "drill", "spray_bottle", "flashlight")


def test_every_paper_category_has_two_sizes():
    by_cat: dict[str, list] = {}
    for name in BUNDLED:
        obj = load_object(name)
        assert obj.bundled and obj.category in CATEGORIES
        by_cat.setdefault(obj.category, []).append(obj)
    for cat in PAPER_CATEGORIES:
        objs = by_cat.get(cat, [])
        assert len(objs) >= 2, f"{cat}: {len(objs)} bundled objects"
        heights = sorted(round(float(o.size[2]), 4) for o in objs)
        assert len(set(heights)) == len(heights), f"{cat}: instances must differ in size"
    assert set(BUNDLED) <= set(list_objects())


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_object_compiles_as_free_body(name):
    obj = load_object(name)
    model = compile_object(obj)
    body = model.body("object")
    assert model.njnt == 1 and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert model.jnt_bodyid[0] == body.id
    geoms = [model.geom(i) for i in range(model.ngeom) if model.geom_bodyid[i] == body.id]
    collision = [g for g in geoms if g.contype[0] != 0]
    assert len(collision) == len(obj.collision_parts) >= 1
    assert len(geoms) == len(obj.collision_parts) + 1  # + the visual geom
    assert np.isclose(model.body_mass[body.id], obj.mass)
    # MuJoCo's principal inertia equals the eigenvalues of the description's full inertia
    assert np.allclose(np.sort(model.body_inertia[body.id]), np.linalg.eigvalsh(obj.inertia), rtol=1e-6)
    assert np.allclose(model.body_ipos[body.id], obj.com, atol=1e-9)
    # and the full tensor (off-diagonal terms included) is what MuJoCo uses: R diag(I) R^T
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.body_iquat[body.id])
    rot = rot.reshape(3, 3)
    assert np.allclose(rot @ np.diag(model.body_inertia[body.id]) @ rot.T, obj.inertia, atol=1e-9)


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_mass_properties_and_parts_are_physical(name):
    obj = load_object(name)
    lo, hi = obj.bounds
    assert obj.mass > 0 and satisfies_triangle_inequality(obj.inertia)
    assert np.all(obj.com > lo) and np.all(obj.com < hi)
    assert np.allclose(lo[:2], -hi[:2]) and lo[2] == 0.0, "origin is the bottom centre of the bounding box"
    assert 0.5 * np.max(obj.size) <= obj.radius <= np.linalg.norm(obj.size)
    # sensible hand-held sizes: 2.5 cm .. 30 cm on every side, at least 9 cm on the largest
    assert np.all(obj.size >= 0.025) and np.all(obj.size <= 0.30) and np.max(obj.size) >= 0.09
    visual = trimesh.load(obj.visual_mesh, force="mesh")
    assert np.allclose(visual.bounds, obj.bounds, atol=1e-6)
    for path in obj.collision_parts:
        part = trimesh.load(path, force="mesh")
        assert part.is_watertight and np.isclose(part.volume, part.convex_hull.volume, rtol=1e-6), path.name
        assert np.all(part.bounds[0] >= lo - 1e-6) and np.all(part.bounds[1] <= hi + 1e-6)
    for region in obj.functional_parts.values():
        assert np.all(region.half_extents > 0)
        assert np.all(region.center > lo) and np.all(region.center < hi)


def test_realistic_dimensions():
    mug = load_object("mug_small")
    body_diameter = mug.size[1]  # the handle sticks out along +x; y is the cup diameter
    assert 0.07 <= body_diameter <= 0.09 and 0.09 <= mug.size[2] <= 0.10
    bottle = load_object("bottle_small")
    assert 0.06 <= bottle.size[0] <= 0.08 and 0.20 <= bottle.size[2] <= 0.25
    assert load_object("bottle_large").size[2] > bottle.size[2]
    assert load_object("drill_small").size[0] >= 0.18


def test_functional_parts_cover_the_named_feature():
    mug = load_object("mug_small")
    handle = mug.functional_parts["handle"]
    # the handle is on +x, outside the cup wall (cup axis at x = bounds_x_min + radius)
    cup_axis_x = mug.bounds[0, 0] + mug.size[1] / 2
    assert handle.center[0] - handle.half_extents[0] > cup_axis_x + 0.8 * mug.size[1] / 2 - 0.01
    visual = trimesh.load(mug.visual_mesh, force="mesh")
    outside_cup = visual.vertices[np.hypot(visual.vertices[:, 0] - cup_axis_x, visual.vertices[:, 1])
                                  > mug.size[1] / 2 + 1e-4]
    assert len(outside_cup) > 20 and handle.contains(outside_cup).all()
    for name, part in (("drill_small", "trigger"), ("spray_bottle_small", "trigger"), ("flashlight_small", "button")):
        obj = load_object(name)
        region = obj.functional_parts[part]
        assert region.contains(region.center[None])[0]
        assert not region.contains(obj.com[None])[0], f"{name}: the {part} box must be a small local feature"
        assert np.prod(2 * region.half_extents) < 0.05 * np.prod(obj.size)
    drill = load_object("drill_small")
    assert drill.functional_parts["trigger"].center[0] > drill.functional_parts["handle"].center[0]


def test_mass_properties_two_methods_agree():
    """The mug's inertia from its watertight mesh vs integrated over its convex collision parts."""
    mug = load_object("mug_small")
    parts = [trimesh.load(p, force="mesh") for p in mug.collision_parts]
    grid = union_mass_properties(parts, mug.mass, spacing=1.5e-3)
    mesh = mass_properties(trimesh.load(mug.visual_mesh, force="mesh"), mass=mug.mass)
    assert np.allclose(grid.com, mug.com, atol=1.5e-3)
    assert np.allclose(mesh.com, mug.com, atol=1e-7)
    assert np.allclose(np.diag(grid.inertia), np.diag(mug.inertia), rtol=0.06)


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_object_comes_to_rest_on_a_plane(name):
    result = settle_on_plane(load_object(name))
    assert result.at_rest, result
    assert result.contacts >= 3 and result.tilt_rad < 0.05  # stands upright on its base


def test_two_objects_in_a_host_spec_with_its_own_meshdir(tmp_path):
    spec = mujoco.MjSpec()
    spec.meshdir = str(tmp_path / "nowhere")
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    table = spec.worldbody.add_body(name="table", pos=[0, 0, 0.5])
    a = add_object_to_spec(spec, load_object("mug_small"), body_name="mug", free=True, pos=(0, 0, 0.8))
    b = add_object_to_spec(spec, load_object("bottle_small"), body_name="bottle", free=False, parent=table,
                           visual=False, friction=(0.8, 0.01, 0.001), condim=4)
    model = spec.compile()
    assert a.joint_name == "mug_free" and b.joint_name is None
    assert model.njnt == 1 and model.body("bottle").parentid[0] == model.body("table").id
    assert model.geom(b.collision_geoms[0]).condim[0] == 4
    assert np.isclose(model.geom(b.collision_geoms[0]).friction[0], 0.8)
    assert b.visual_geom == "" and len(b.collision_geoms) == len(load_object("bottle_small").collision_parts)


def test_build_bundled_is_deterministic_and_matches_the_committed_assets(tmp_path):
    build_bundled(tmp_path)
    for name in BUNDLED:
        fresh, committed = tmp_path / name, BUNDLED_DIR / name
        cmp = filecmp.dircmp(fresh, committed)
        assert not cmp.left_only and not cmp.right_only, name
        _, mismatch, errors = filecmp.cmpfiles(fresh, committed, cmp.common_files, shallow=False)
        assert not mismatch and not errors, f"{name}: {mismatch} differ: run 'ufg objects build-bundled'"
    total = sum(p.stat().st_size for p in BUNDLED_DIR.rglob("*") if p.is_file())
    assert total < 600_000, f"bundled objects are {total} bytes"
    assert Counter(load_object(n).category for n in BUNDLED)["mug"] >= 2
