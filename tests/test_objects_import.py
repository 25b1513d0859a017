"""Import of the real third-party objects in ../shared/data/objects: YCB mug and power drill (MJCF with convex
parts), YCB knife (with its convex-decomposition OBJ), YCB hammer (CoACD, cached), the UniFucGrasp bottle with its
broken/duplicate faces; each stored object compiles in MuJoCo, drops onto a plane and comes to rest."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest
import trimesh
from conftest import require_shared

from server.objects import import_object, list_objects, load_object, settle_on_plane
from server.objects.decompose import DecompositionParams
from server.objects.errors import ObjectError, ObjectNameTakenError
from server.objects.massprops import satisfies_triangle_inequality
from server.objects.mjcf import compile_object
from server.objects.orientation import up_rotation

pytestmark = pytest.mark.shared

#: Coarse CoACD settings that keep each decomposition in the tests under a second or two.
FAST = DecompositionParams(threshold=0.3, max_convex_hull=6, mcts_iterations=20, mcts_nodes=6, resolution=500)


def _ycb(name: str):
    return require_shared("objects", "ycb_object_sim", "objects", "ycb", f"{name}.xml")


def _store_is_clean(ufg_env) -> bool:
    store = ufg_env / "objects"
    return not store.exists() or not [p for p in store.iterdir() if p.name.startswith(".")]


def _assert_stored_and_settles(obj, n_parts: int) -> None:
    assert obj.name in list_objects() and not obj.bundled
    assert len(obj.collision_parts) == n_parts and all(p.is_file() for p in obj.collision_parts)
    assert obj.mass > 0 and satisfies_triangle_inequality(obj.inertia)
    assert np.all(obj.com >= obj.bounds[0]) and np.all(obj.com <= obj.bounds[1])
    model = compile_object(obj)
    body = model.body("object").id
    assert sum(1 for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_contype[g]) == n_parts
    assert np.isclose(model.body_mass[body], obj.mass)
    result = settle_on_plane(obj)
    assert result.at_rest, result
    assert result.contacts >= 1 and result.lowest_point > -0.005


@pytest.mark.parametrize("ycb_name, category", [("025_mug", "mug"), ("035_power_drill", "drill")])
def test_ycb_mjcf_imports_with_its_convex_parts(ufg_env, ycb_name, category):
    path = _ycb(ycb_name)
    spec = mujoco.MjSpec.from_file(str(path))
    reference = spec.compile()
    ref_body = reference.body("object_entity").id
    n_contact = sum(1 for g in range(reference.ngeom) if reference.geom_contype[g] and reference.geom_bodyid[g])
    result = import_object(path, category)
    obj = result.description
    assert obj.name == ycb_name and obj.category == category and result.collision_source == "mjcf"
    assert np.isclose(obj.mass, reference.body_mass[ref_body])  # the MJCF author's mass is kept
    assert 0.05 < np.max(obj.size) < 0.25  # metres, as in the source
    assert obj.mass_source == "convex_hull" and any("convex hull" in n for n in result.notes)
    _assert_stored_and_settles(obj, n_contact)
    # the stored collision parts sit where the MJCF's contact STLs are (the body frame is the mesh files' frame)
    source_parts = [trimesh.load(p, force="mesh") for p in (path.parents[2] / "ycb" / ycb_name).glob("contact*.stl")]
    stored_parts = [trimesh.load(p, force="mesh") for p in obj.collision_parts]
    assert len(source_parts) == n_contact
    for agg in (np.min, np.max):
        k = 0 if agg is np.min else 1
        assert np.allclose(agg([m.bounds[k] for m in stored_parts], axis=0),
                           agg([m.bounds[k] for m in source_parts], axis=0), atol=1e-5)
    assert _store_is_clean(ufg_env)


def test_ycb_knife_with_its_convex_decomposition_obj(ufg_env):
    folder = require_shared("objects", "ycb_knife_hammer", "032_knife")
    decomp = folder / "decomp.obj"
    n_objects = sum(1 for line in decomp.read_text().splitlines() if line.startswith("o "))
    result = import_object(folder / "nontextured.stl", "other", collision=decomp)
    obj = result.description
    assert obj.name == "032_knife", "a generic stem (nontextured) takes the folder's name"
    assert result.collision_source == "file"
    _assert_stored_and_settles(obj, n_objects)


def test_ycb_hammer_via_coacd_is_cached(ufg_env):
    stl = require_shared("objects", "ycb_knife_hammer", "048_hammer", "nontextured.stl")
    params = FAST
    t0 = time.perf_counter()
    said: list[str] = []
    first = import_object(stl, "other", decomposition=params, progress=said.append)
    t_first = time.perf_counter() - t0
    assert first.collision_source == "coacd"
    # each stage is announced (a first decomposition of a big mesh can take minutes)
    assert said[0].startswith("reading nontextured.stl") and any("with CoACD" in m for m in said)
    assert said[-1].strip().startswith(f"{len(first.description.collision_parts)} convex parts in ")
    assert said[-1].endswith("s (cached for next time)")
    obj = first.description
    assert 1 <= len(obj.collision_parts) <= 6
    parts = [trimesh.load(p, force="mesh") for p in obj.collision_parts]
    assert all(np.isclose(p.volume, p.convex_hull.volume, rtol=1e-6) for p in parts)
    # the parts cover the hammer: together they span its bounding box
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    assert np.allclose(lo, obj.bounds[0], atol=0.01) and np.allclose(hi, obj.bounds[1], atol=0.01)
    _assert_stored_and_settles(obj, len(parts))
    said.clear()
    second = import_object(stl, "other", name="hammer_again", decomposition=params, progress=said.append)
    assert second.collision_source == "coacd-cache"
    assert said[-1].strip().endswith("convex parts from the cache")
    assert len(second.description.collision_parts) == len(parts)
    assert list((ufg_env / "cache" / "coacd").glob("*.npz")), "decompositions are cached under settings.cache_dir"
    assert t_first < 30


def test_unifucgrasp_bottle_with_broken_faces_is_repaired(ufg_env):
    path = require_shared("objects", "unifucgrasp_objects", "bottle.obj")
    raw = trimesh.load(path, process=False, force="mesh")
    sorted_faces = np.sort(raw.faces, axis=1)
    n_unique = len(np.unique(sorted_faces, axis=0))
    result = import_object(path, "bottle", mass=0.4, decomposition=FAST)
    report = result.repair
    assert report.faces_in == len(raw.faces)
    assert report.duplicate_faces >= len(raw.faces) - n_unique > 1000
    assert report.faces_out <= n_unique and report.nonmanifold_edges < report.faces_out
    assert not report.watertight and result.description.mass_source == "convex_hull"
    assert "duplicate faces removed" in report.summary()
    obj = result.description
    assert np.isclose(obj.mass, 0.4) and 0.25 < obj.size[2] < 0.3
    stored = trimesh.load(obj.visual_mesh, process=False, force="mesh")
    assert len(stored.faces) == report.faces_out and stored.unique_faces().all()
    _assert_stored_and_settles(obj, len(obj.collision_parts))


def test_units_check_on_a_real_mesh_in_millimetres(ufg_env, tmp_path):
    path = require_shared("objects", "unifucgrasp_objects", "bottle.obj")
    mesh = trimesh.load(path, process=False, force="mesh")
    mm = tmp_path / "bottle_mm.stl"
    trimesh.Trimesh(mesh.vertices * 1000.0, mesh.faces, process=False).export(mm)
    with pytest.raises(ObjectError) as err:
        import_object(mm, "bottle", decomposition=FAST)
    assert err.value.code == "units"
    assert "millimetres" in str(err.value) and "--scale 0.001" in str(err.value)
    assert _store_is_clean(ufg_env) and "bottle_mm" not in list_objects()
    with pytest.raises(ObjectError, match="too small") as small:
        import_object(path, "bottle", scale=0.01)
    assert small.value.code == "units"
    fixed = import_object(mm, "bottle", scale=0.001, decomposition=FAST).description
    assert np.isclose(fixed.scale, 0.001) and np.allclose(fixed.size, mesh.extents, rtol=1e-4)
    assert compile_object(fixed).body("object").mass[0] == pytest.approx(fixed.mass)


def test_a_y_up_file_with_up_axis_y_stands_like_the_z_up_original(ufg_env, tmp_path):
    """The real bottle written Y-up (as glTF and Blender's OBJ export write it) lies on its side when read as Z-up,
    and the import says which --up-axis stands it up; with it, the stored object is the original one."""
    path = require_shared("objects", "unifucgrasp_objects", "bottle.obj")
    mesh = trimesh.load(path, process=False, force="mesh")
    yup = tmp_path / "bottle_yup.obj"
    trimesh.Trimesh(mesh.vertices @ up_rotation("y"), mesh.faces, process=False).export(yup)  # its +z is now +y
    lying = import_object(yup, "bottle", name="bottle_lying", mass=0.4, decomposition=FAST)
    assert np.argmax(lying.description.size) == 1
    assert any("longest side is along y" in n and "--up-axis y" in n for n in lying.notes), lying.notes
    original = import_object(path, "bottle", name="bottle_z", mass=0.4, decomposition=FAST)
    assert not any("longest side" in n for n in original.notes) and original.description.source["up_axis"] == "z"
    upright = import_object(yup, "bottle", name="bottle_up", mass=0.4, up_axis="y", decomposition=FAST)
    assert any("turned so that the file's +y axis points up" in n for n in upright.notes), upright.notes
    assert not any("longest side" in n for n in upright.notes)
    obj = upright.description
    assert obj.source["up_axis"] == "y"
    # quarter turns are exact: the same centre of mass and inertia (from the turned mesh), the same bounds (the
    # collision parts, decomposed afresh from the turned mesh, stay inside the mesh's)
    assert np.allclose(obj.bounds, original.description.bounds, rtol=0, atol=1e-9)
    assert np.array_equal(obj.com, original.description.com)
    assert np.array_equal(obj.inertia, original.description.inertia)
    _assert_stored_and_settles(obj, len(obj.collision_parts))
    with pytest.raises(ObjectError) as bad:
        import_object(yup, "bottle", name="bottle_w", up_axis="w")
    assert bad.value.code == "bad_up_axis" and "z, y, x, -z, -y, -x" in str(bad.value)
    assert "bottle_w" not in list_objects() and _store_is_clean(ufg_env)


def test_name_taken_and_force(ufg_env):
    path = _ycb("025_mug")
    first = import_object(path, "mug", name="mug_ycb")
    with pytest.raises(ObjectNameTakenError):
        import_object(path, "mug", name="mug_ycb")
    with pytest.raises(ObjectNameTakenError, match="bundled"):
        import_object(path, "mug", name="mug_small", force=True)
    replaced = import_object(path, "mug", name="mug_ycb", mass=0.118, force=True).description
    assert replaced.mass == pytest.approx(0.118) and first.description.mass != pytest.approx(0.118)
    assert first.description.version == 1 and replaced.version == 2
    assert load_object("mug_ycb").mass == pytest.approx(0.118)
    assert _store_is_clean(ufg_env)


def test_unifucgrasp_bottle_urdf(ufg_env):
    """The URDF collides with its visual mesh itself: decomposed; the link's inertial mass is kept."""
    path = require_shared("objects", "unifucgrasp_objects", "bottle.urdf")
    result = import_object(path, "bottle", name="bottle_urdf", decomposition=FAST)
    obj = result.description
    assert result.collision_source in {"coacd", "coacd-cache"} and obj.mass == pytest.approx(1.0)
    assert result.repair.duplicate_faces > 1000
    assert any("collides with its visual mesh" in n for n in result.notes)
    _assert_stored_and_settles(obj, len(obj.collision_parts))
