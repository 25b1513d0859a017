"""Bad input to the object importer: each case raises a specific UserError (CLI exit code 2) and stores nothing."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import trimesh

from server.cli import main
from server.errors import UserError
from server.objects import import_object, list_objects, load_object
from server.objects.description import parse_object_toml
from server.objects.errors import ObjectError, ObjectNameTakenError, ObjectNotFoundError
from server.objects.repair import repair_mesh


def _write(path, mesh: trimesh.Trimesh):
    mesh.export(path)
    return path


def _box_obj(tmp_path, name="box.obj", extents=(0.06, 0.05, 0.1)):
    return _write(tmp_path / name, trimesh.creation.box(extents=extents))


def _nothing_stored(ufg_env) -> bool:
    store = ufg_env / "objects"
    return not store.exists() or not any(store.iterdir())


def _code(exc_info) -> str:
    return exc_info.value.code


def test_a_good_small_mesh_imports(ufg_env, tmp_path):
    obj = import_object(_box_obj(tmp_path), "other", mass=0.2).description
    assert obj.name == "box" and obj.mass_source == "mesh" and len(obj.collision_parts) >= 1
    assert np.allclose(obj.com, 0.0, atol=1e-9)
    # a solid box's inertia: m/12 (b^2 + c^2)
    assert obj.inertia[0, 0] == pytest.approx(0.2 / 12 * (0.05**2 + 0.1**2), rel=1e-6)


def test_empty_file(ufg_env, tmp_path):
    path = tmp_path / "empty.obj"
    path.write_bytes(b"")
    with pytest.raises(ObjectError) as err:
        import_object(path, "mug")
    assert _code(err) == "empty_mesh" and _nothing_stored(ufg_env)


def test_mesh_without_triangles(ufg_env, tmp_path):
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\n")
    with pytest.raises(ObjectError) as err:
        import_object(path, "mug")
    assert _code(err) == "empty_mesh" and "triangle" in str(err.value) and _nothing_stored(ufg_env)


def test_mesh_of_only_degenerate_faces(ufg_env, tmp_path):
    path = tmp_path / "degenerate.obj"
    path.write_text("v 0 0 0\nv 0.1 0 0\nv 0.2 0 0\nv 0.05 0.1 0\nf 1 2 3\nf 1 1 4\nf 2 2 2\n")
    with pytest.raises(ObjectError) as err:
        import_object(path, "other")
    assert _code(err) == "empty_mesh" and "zero area" in str(err.value) and _nothing_stored(ufg_env)


def test_triangle_soup_is_unrepairable(ufg_env, tmp_path):
    rng = np.random.default_rng(0)
    centres = rng.uniform(-0.05, 0.05, size=(300, 1, 3))
    tris = centres + rng.normal(scale=0.004, size=(300, 3, 3))
    soup = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(900).reshape(-1, 3), process=False)
    path = _write(tmp_path / "soup.stl", soup)
    with pytest.raises(ObjectError) as err:
        import_object(path, "other")
    assert _code(err) == "unrepairable" and "triangle soup" in str(err.value) and _nothing_stored(ufg_env)


def test_non_manifold_fan_is_unrepairable(ufg_env, tmp_path):
    # three fins hinged on one polyline: every hinge edge is shared by three faces (a "book" of surfaces)
    n, apexes = 20, 3
    line = [[0.1 * i / n, 0.0, 0.0] for i in range(n + 1)]
    tips = [[0.05, 0.05 * np.cos(a), 0.05 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, apexes, endpoint=False)]
    faces = [[i, i + 1, n + 1 + k] for i in range(n) for k in range(apexes)]
    mesh = trimesh.Trimesh(np.array(line + tips, float), np.array(faces), process=False)
    path = tmp_path / "fan.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces))
    with pytest.raises(ObjectError) as err:
        import_object(path, "other")
    assert _code(err) == "unrepairable" and "non-manifold" in str(err.value) and _nothing_stored(ufg_env)


def test_flat_mesh_is_refused(ufg_env, tmp_path):
    plane = trimesh.creation.box(extents=(0.1, 0.1, 0.05))
    plane.vertices[:, 2] = 0.0
    path = _write(tmp_path / "flat.stl", plane)
    with pytest.raises(ObjectError) as err:
        import_object(path, "other")
    assert _code(err) in {"unrepairable", "empty_mesh"} and _nothing_stored(ufg_env)


def test_two_gigabyte_file_is_refused_before_reading(ufg_env, tmp_path):
    path = tmp_path / "huge.stl"
    with open(path, "wb") as fh:
        fh.truncate(2 * 1024**3)  # sparse: claims 2 GB, uses no disk
    t0 = time.perf_counter()
    with pytest.raises(ObjectError) as err:
        import_object(path, "drill")
    assert time.perf_counter() - t0 < 1.0, "the size must be checked before anything is read"
    assert _code(err) == "too_large" and "2147.5 MB" in str(err.value) and _nothing_stored(ufg_env)


def test_size_cap_is_a_setting(ufg_env, tmp_path, monkeypatch):
    from server.core.config import get_settings

    path = _box_obj(tmp_path)
    monkeypatch.setenv("UFG_MAX_UPLOAD_BYTES", str(os.path.getsize(path) - 1))
    get_settings(fresh=True)
    with pytest.raises(ObjectError) as err:
        import_object(path, "other")
    assert _code(err) == "too_large" and "UFG_MAX_UPLOAD_BYTES" in str(err.value)


def test_unknown_extension(ufg_env, tmp_path):
    path = tmp_path / "model.fbx"
    path.write_bytes(b"Kaydara FBX Binary")
    with pytest.raises(ObjectError) as err:
        import_object(path, "mug")
    assert _code(err) == "unknown_format" and ".obj" in str(err.value) and _nothing_stored(ufg_env)


def test_unreadable_mesh(ufg_env, tmp_path):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\nend_header\n\x00\x01")
    with pytest.raises(ObjectError) as err:
        import_object(path, "mug")
    assert _code(err) in {"unreadable", "empty_mesh"} and _nothing_stored(ufg_env)


def test_unknown_category_and_aliases(ufg_env, tmp_path):
    path = _box_obj(tmp_path)
    with pytest.raises(ObjectError) as err:
        import_object(path, "teapot")
    assert _code(err) == "unknown_category" and "spray_bottle" in str(err.value) and _nothing_stored(ufg_env)
    assert import_object(path, "Spray bottle", mass=0.3).description.category == "spray_bottle"


def test_bad_and_taken_names(ufg_env, tmp_path):
    path = _box_obj(tmp_path)
    with pytest.raises(ObjectError) as err:
        import_object(path, "other", name="Bad Name!")
    assert _code(err) == "bad_name"
    with pytest.raises(ObjectNameTakenError) as taken:
        import_object(path, "mug", name="mug_small", force=True)
    assert _code(taken) == "name_taken" and "bundled" in str(taken.value)
    import_object(path, "other", name="crate")
    with pytest.raises(ObjectNameTakenError, match="--force"):
        import_object(path, "other", name="crate")
    assert load_object("mug_small").bundled


def test_bad_mass_and_scale(ufg_env, tmp_path):
    path = _box_obj(tmp_path)
    with pytest.raises(ObjectError) as err:
        import_object(path, "other", mass=-1.0)
    assert _code(err) == "bad_mass"
    with pytest.raises(ObjectError) as err:
        import_object(path, "other", scale=0.0)
    assert _code(err) == "units"
    with pytest.raises(ObjectError) as err:
        import_object(_box_obj(tmp_path, "big.obj", extents=(60.0, 50.0, 100.0)), "other")
    assert _code(err) == "units" and "--scale 0.001" in str(err.value)
    assert _nothing_stored(ufg_env)


def test_bad_mjcf(ufg_env, tmp_path):
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body><geom type='box' size='0.1'</body></mujoco>")
    with pytest.raises(ObjectError) as err:
        import_object(broken, "other")
    assert _code(err) == "bad_mjcf"
    world_only = tmp_path / "world.xml"
    world_only.write_text("<mujoco><worldbody><geom type='box' size='0.05 0.05 0.05'/></worldbody></mujoco>")
    with pytest.raises(ObjectError, match="no body with geoms"):
        import_object(world_only, "other")
    two = tmp_path / "two.xml"
    two.write_text("<mujoco><worldbody><body><geom type='box' size='.03 .03 .03'/></body>"
                   "<body pos='1 0 0'><geom type='sphere' size='.03'/></body></worldbody></mujoco>")
    with pytest.raises(ObjectError, match="2 bodies"):
        import_object(two, "other")
    assert _nothing_stored(ufg_env)


def test_mjcf_with_primitive_geoms_imports(ufg_env, tmp_path):
    path = tmp_path / "can.xml"
    path.write_text("""<mujoco><worldbody><body name="can" pos="0 0 1">
      <geom type="cylinder" size="0.033 0.06" pos="0 0 0.06" mass="0.35"/>
      <geom type="box" size="0.01 0.02 0.005" pos="0 0 0.125" mass="0.01"/>
      <geom type="cylinder" size="0.034 0.061" pos="0 0 0.06" contype="0" conaffinity="0" mass="0"/>
    </body></worldbody></mujoco>""")
    result = import_object(path, "bottle")
    obj = result.description
    assert result.collision_source == "mjcf" and len(obj.collision_parts) == 2
    assert obj.mass == pytest.approx(0.36)
    assert obj.bounds[1, 2] == pytest.approx(0.13, abs=1e-6) and obj.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)


def test_repair_fixes_winding_and_duplicates():
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    faces = box.faces.copy()
    faces[::2] = faces[::2, ::-1]  # flip every other face
    faces = np.vstack([faces, faces[:3]])  # and duplicate three
    broken = trimesh.Trimesh(box.vertices, faces, process=False)
    fixed, report = repair_mesh(broken)
    assert report.duplicate_faces == 3 and report.winding_fixed and report.watertight
    assert fixed.is_winding_consistent and fixed.volume == pytest.approx(0.05**3)


def test_bad_object_toml(tmp_path):
    (tmp_path / "object.toml").write_text("[object]\nname = 'x'\ncategory = 'mug'\n[mesh]\nvisual = 'nope.obj'\n")
    with pytest.raises(ObjectError, match="collision"):
        parse_object_toml(tmp_path / "object.toml")
    (tmp_path / "object.toml").write_text("not = [valid")
    with pytest.raises(ObjectError) as err:
        parse_object_toml(tmp_path / "object.toml")
    assert _code(err) == "bad_description"


def test_unknown_object_name(ufg_env):
    with pytest.raises(ObjectNotFoundError, match="mug_small"):
        load_object("no_such_object")


@pytest.mark.parametrize("case", ["empty", "huge", "category", "missing"])
def test_cli_exit_code_2_and_message(ufg_env, tmp_path, capsys, case):
    if case == "empty":
        (tmp_path / "e.stl").write_bytes(b"")
        argv = ["objects", "import", str(tmp_path / "e.stl"), "--category", "mug"]
    elif case == "huge":
        with open(tmp_path / "h.obj", "wb") as fh:
            fh.truncate(2 * 1024**3)
        argv = ["objects", "import", str(tmp_path / "h.obj"), "--category", "mug"]
    elif case == "category":
        argv = ["objects", "import", str(_box_obj(tmp_path)), "--category", "vase"]
    else:
        argv = ["objects", "show", "nothing_here"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ufg: error: ") and len(err) > 30
    assert _nothing_stored(ufg_env)
    assert isinstance(UserError("x"), ValueError) and "nothing_here" not in list_objects()


def test_urdf_with_package_paths_primitives_and_origins(ufg_env, tmp_path):
    trimesh.creation.cylinder(radius=0.03, height=0.12, sections=24).export(tmp_path / "can_visual.stl")
    path = tmp_path / "can.urdf"
    path.write_text("""<?xml version="1.0"?>
<robot name="can"><link name="world_anchor"/><link name="can">
  <visual><origin xyz="0 0 0.06"/><geometry><mesh filename="package://cans/meshes/can_visual.stl"/></geometry></visual>
  <collision><origin xyz="0 0 0.06"/><geometry><cylinder radius="0.03" length="0.12"/></geometry></collision>
  <collision><origin xyz="0.035 0 0.06" rpy="0 1.5707963 0"/><geometry><box size="0.02 0.01 0.01"/></geometry>
  </collision>
  <inertial><mass value="0.33"/></inertial>
</link></robot>""")
    result = import_object(path, "bottle")
    obj = result.description
    assert result.collision_source == "urdf" and len(obj.collision_parts) == 2
    assert obj.mass == pytest.approx(0.33) and obj.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
    # the rotated box (0.02 long in x, turned about y) is 0.02 tall in z and reaches x = 0.035 + 0.005
    assert obj.bounds[1, 0] == pytest.approx(0.04, abs=1e-6)
    missing = tmp_path / "missing.urdf"
    missing.write_text('<robot name="m"><link name="l"><visual><geometry><mesh filename="/home/x/none.obj"/>'
                       "</geometry></visual></link></robot>")
    with pytest.raises(ObjectError, match="none.obj") as err:
        import_object(missing, "other")
    assert _code(err) == "not_found"
    with pytest.raises(ObjectError) as err:
        (tmp_path / "bad.urdf").write_text("<robot><link")
        import_object(tmp_path / "bad.urdf", "other")
    assert _code(err) == "bad_urdf"


def test_repair_fills_a_hole_and_then_mass_comes_from_the_mesh(ufg_env, tmp_path):
    box = trimesh.creation.box(extents=(0.04, 0.05, 0.06))
    open_box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)  # one triangle missing
    assert not open_box.is_watertight
    fixed, report = repair_mesh(open_box)
    assert report.holes_filled and report.watertight and fixed.volume == pytest.approx(0.04 * 0.05 * 0.06)
    path = tmp_path / "open_box.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in open_box.vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in open_box.faces))
    obj = import_object(path, "other", mass=0.1).description
    assert obj.mass_source == "mesh" and "holes filled" in obj.source["repair"]


def test_list_survives_a_broken_imported_object(ufg_env, tmp_path, capsys):
    import_object(_box_obj(tmp_path), "other", name="good_box", mass=0.1)
    broken = ufg_env / "objects" / "broken_box"
    broken.mkdir(parents=True)
    (broken / "object.toml").write_text("[object]\nname = 'broken_box'\n")
    assert main(["objects", "list"]) == 0
    out = capsys.readouterr().out
    assert "good_box" in out and "broken_box" in out and "cannot be loaded" in out
