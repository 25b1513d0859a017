"""``ufg objects`` commands end to end (list/show/import/check/remove/build-bundled) and the other mesh formats."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from conftest import require_shared

from server.cli import main
from server.objects import import_object, list_objects, load_object
from server.objects.decompose import DecompositionParams
from server.objects.description import bundled_names
from server.objects.procedural import mug


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_list_and_show(ufg_env, capsys):
    code, out, _ = _run(capsys, "objects", "list")
    assert code == 0
    for name in bundled_names():
        assert name in out
    code, out, _ = _run(capsys, "objects", "list", "--json")
    rows = json.loads(out)
    assert code == 0 and {r["name"] for r in rows} == set(list_objects())
    assert all(r["origin"] == "bundled" for r in rows)
    code, out, _ = _run(capsys, "objects", "show", "drill_small", "--json")
    shown = json.loads(out)
    obj = load_object("drill_small")
    assert code == 0 and shown["mass"] == obj.mass and np.allclose(shown["inertia"], obj.inertia)
    assert set(shown["functional_parts"]) == {"trigger", "handle"}
    code, out, _ = _run(capsys, "objects", "show", "mug_small")
    assert code == 0 and "handle" in out and "kg" in out and "radius" in out


def test_import_check_remove_cycle(ufg_env, tmp_path, capsys):
    path = tmp_path / "crate.stl"
    trimesh.creation.box(extents=(80.0, 60.0, 120.0)).export(path)  # millimetres
    code, _, err = _run(capsys, "objects", "import", str(path), "--category", "other")
    assert code == 2 and "--scale 0.001" in err
    code, out, err = _run(capsys, "objects", "import", str(path), "--category", "other", "--scale", "0.001",
                          "--mass", "0.5", "--json")
    stored = json.loads(out)  # progress goes to stderr: stdout stays one JSON document
    assert "convex decomposition with CoACD" in err and "convex parts" in err
    assert code == 0 and stored["name"] == "crate" and stored["settle"]["at_rest"]
    assert np.allclose(stored["size"], [0.08, 0.06, 0.12]) and stored["mass"] == 0.5
    assert stored["repair"]["watertight"] and stored["mass_source"] == "mesh"
    code, out, _ = _run(capsys, "objects", "check", "crate")
    assert code == 0 and "at rest" in out
    code, out, _ = _run(capsys, "objects", "list", "--json")
    assert "crate" in {r["name"] for r in json.loads(out)}
    code, _, err = _run(capsys, "objects", "import", str(path), "--category", "other", "--scale", "0.001")
    assert code == 2 and "--force" in err
    code, out, _ = _run(capsys, "objects", "import", str(path), "--category", "other", "--scale", "0.001",
                        "--force")
    assert code == 0 and "imported crate" in out and "drop test: comes to rest" in out
    code, _, err = _run(capsys, "objects", "import", str(path), "--category", "other", "--scale", "0.001",
                        "--force", "--up-axis", "sideways")
    assert code == 2 and "--up-axis must be one of z, y, x, -z, -y, -x" in err
    code, out, _ = _run(capsys, "objects", "import", str(path), "--category", "other", "--scale", "0.001",
                        "--force", "--up-axis=-x", "--json")
    turned = json.loads(out)  # the file's -x side (80 mm) is now the height; y stays, z lies along x
    assert code == 0 and np.allclose(turned["size"], [0.12, 0.06, 0.08]) and turned["source"]["up_axis"] == "-x"
    assert turned["settle"]["at_rest"] and turned["version"] == 3
    code, out, _ = _run(capsys, "objects", "remove", "crate")
    assert code == 0 and "crate" not in list_objects()
    code, _, err = _run(capsys, "objects", "remove", "mug_small")
    assert code == 2 and "bundled" in err
    assert not (ufg_env / "objects" / "crate").exists()


def test_build_bundled_command_writes_every_object(tmp_path, capsys):
    code, _, _ = _run(capsys, "objects", "build-bundled", "mug_small", "flashlight_large", "--out", str(tmp_path))
    assert code == 0 and sorted(p.name for p in tmp_path.iterdir()) == ["flashlight_large", "mug_small"]
    assert load_object(str(tmp_path / "mug_small")).mass == load_object("mug_small").mass
    code, _, err = _run(capsys, "objects", "build-bundled", "teapot", "--out", str(tmp_path))
    assert code == 2 and "teapot" in err and "bottle_small" in err


@pytest.mark.parametrize("ext", ["ply", "glb"])
def test_mesh_formats(ufg_env, tmp_path, ext):
    generated = mug("cup", radius=0.04, height=0.09, mass=0.3)
    path = tmp_path / f"cup.{ext}"
    generated.visual.export(path)
    fast = DecompositionParams(threshold=0.3, max_convex_hull=8, mcts_iterations=20, mcts_nodes=6, resolution=500)
    result = import_object(path, "mug", mass=0.3, decomposition=fast)
    obj = result.description
    # glTF is Y-up by its specification (trimesh writes and reads it as it is): the import says what to try
    assert any("Y-up" in n and "--up-axis y" in n for n in result.notes) == (ext == "glb"), result.notes
    visual = trimesh.load(obj.visual_mesh, force="mesh")
    assert np.allclose(visual.bounds, generated.visual.bounds, atol=1e-6)
    assert np.all(obj.bounds[0] <= visual.bounds[0] + 1e-6) and np.all(obj.bounds[1] >= visual.bounds[1] - 1e-6)
    # the generated mug is watertight: exact mass properties, same as the procedural computation
    assert obj.mass_source == "mesh"
    assert np.allclose(obj.com, generated.mass_properties().com, atol=1e-6)
    # CoACD keeps the mug open: several parts, and no part spans the cavity (centre of the cup at mid height)
    assert result.collision_source in {"coacd", "coacd-cache"} and len(obj.collision_parts) >= 4
    cavity = np.array([[0.0, 0.0, 0.05]])
    parts = [trimesh.load(p, force="mesh") for p in obj.collision_parts]
    assert not any(p.contains(cavity)[0] for p in parts)


def test_collision_file_with_a_non_convex_part_is_noted(ufg_env, tmp_path):
    visual = tmp_path / "ring.obj"
    ring = trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.03)
    ring.export(visual)
    result = import_object(visual, "other", collision=visual, mass=0.1)
    assert result.collision_source == "file" and len(result.description.collision_parts) == 1
    assert any("not convex" in n for n in result.notes)


def test_cli_imports_the_real_ycb_drill(ufg_env, capsys):
    path = require_shared("objects", "ycb_object_sim", "objects", "ycb", "035_power_drill.xml")
    code, out, _ = _run(capsys, "objects", "import", str(path), "--category", "drill", "--name", "ycb_drill")
    assert code == 0 and "7 convex parts (mjcf)" in out and "comes to rest" in out
    code, out, _ = _run(capsys, "objects", "show", "ycb_drill", "--json")
    assert json.loads(out)["category"] == "drill" and json.loads(out)["mass_source"] == "convex_hull"


def test_functional_parts_of_an_imported_object_from_the_cli(ufg_env, capsys, tmp_path):
    """An admin gives the real YCB drill its trigger at import (``--part``), then edits its parts in place
    (``ufg objects part``); typos (a bad spec, millimetres for metres, a part it does not have, a bundled object)
    are exit-2 errors that leave object.toml as it was."""
    path = require_shared("objects", "ycb_object_sim", "objects", "ycb", "035_power_drill.xml")
    trigger = "trigger=-0.02,0.01,0.0,0.01,0.008,0.015"
    code, _, err = _run(capsys, "objects", "import", str(path), "--category", "drill", "--name", "ycb_drill",
                        "--part", "trigger=1,2,3")
    assert code == 2 and "six finite numbers" in err and "ycb_drill" not in list_objects()
    code, _, err = _run(capsys, "objects", "import", str(path), "--category", "drill", "--name", "ycb_drill",
                        "--part", "trigger=-20,10,0,10,8,15")
    assert code == 2 and "outside the object" in err and "millimetres" in err
    assert "ycb_drill" not in list_objects()
    code, out, _ = _run(capsys, "objects", "import", str(path), "--category", "drill", "--name", "ycb_drill",
                        "--part", trigger)
    assert code == 0
    part = load_object("ycb_drill").functional_parts["trigger"]
    assert np.allclose(part.center, [-0.02, 0.01, 0.0]) and np.allclose(part.half_extents, [0.01, 0.008, 0.015])
    version = load_object("ycb_drill").version
    code, out, _ = _run(capsys, "objects", "part", "ycb_drill", "--set", "grip=-0.06,0.0,0.0,0.03,0.02,0.02",
                        "--description", "the handle, all four fingers round it")
    assert code == 0 and "functional grip" in out and "functional trigger" in out
    obj = load_object("ycb_drill")
    assert set(obj.functional_parts) == {"trigger", "grip"} and obj.version == version  # parts are not physics
    assert obj.functional_parts["grip"].description == "the handle, all four fingers round it"
    toml_before = (obj.root / "object.toml").read_text()
    for argv, message in (
        (["--remove", "chuck"], "has no functional part 'chuck'"),
        (["--set", "grip=0.5,0,0,0.01,0.01,0.01"], "outside the object"),
        (["--set", "Grip=0,0,0,0.01,0.01,0.01"], "bad functional part"),
        ([], "nothing to do"),
    ):
        code, _, err = _run(capsys, "objects", "part", "ycb_drill", *argv)
        assert code == 2 and message in err, (argv, err)
    assert (obj.root / "object.toml").read_text() == toml_before
    code, _, err = _run(capsys, "objects", "part", "drill_small", "--remove", "trigger")
    assert code == 2 and "bundled" in err
    code, out, _ = _run(capsys, "objects", "part", "ycb_drill", "--remove", "grip", "--remove", "trigger")
    assert code == 0 and "no functional parts" in out and not load_object("ycb_drill").functional_parts
