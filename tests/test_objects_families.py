"""Procedural object families (server/objects/families.py): categories as data, byte-identical instances by seed,
every category's instance loads and comes to rest in MuJoCo, ``ufg objects generate`` / ``list --category``."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.cli import main
from server.objects import load_object
from server.objects.categories import CATEGORY_TABLE, family_categories
from server.objects.check import settle_on_plane
from server.objects.description import CATEGORIES, parse_object_toml
from server.objects.families import generate_family, instance_name, parse_instance_name


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_categories_are_data_with_sourced_ranges():
    assert len(family_categories()) >= 8
    assert set(family_categories()) < set(CATEGORIES) and "other" in CATEGORIES
    for name, spec in CATEGORY_TABLE.items():
        assert spec.parts and spec.density > 0 and spec.sizes, name
        for param, r in spec.sizes.items():
            assert 0 < r.lo < r.hi and len(r.source) > 10, (name, param)


def test_a_family_is_byte_identical_for_a_seed_whatever_the_batch(tmp_path):
    a = generate_family(list(family_categories()), 1, seed=3, out_dir=tmp_path / "a")
    generate_family(["mug", "drill"], 2, seed=2, out_dir=tmp_path / "b")
    assert a.names == sorted(instance_name(c, 3) for c in family_categories())
    for name in ("mug_s0003", "drill_s0003"):
        assert _files(tmp_path / "a" / name) == _files(tmp_path / "b" / name)
    assert _files(tmp_path / "b" / instance_name("mug", 2)) != _files(tmp_path / "b" / instance_name("mug", 3))
    again = generate_family(["mug"], 1, seed=3, out_dir=tmp_path / "a")
    assert again.written == [] and again.unchanged == ["mug_s0003"]
    assert parse_instance_name("spray_bottle_s0012") == ("spray_bottle", 12)


@pytest.mark.parametrize("category", list(CATEGORY_TABLE))
def test_every_family_instance_imports_with_its_parts_and_comes_to_rest(tmp_path, category):
    report = generate_family([category], 1, seed=11, out_dir=tmp_path)
    obj = parse_object_toml(tmp_path / report.names[0] / "object.toml")
    assert obj.category == category and set(obj.functional_parts) == set(CATEGORY_TABLE[category].parts)
    assert obj.source["family"] == category and obj.source["seed"] == 11
    size = obj.size
    for param, r in CATEGORY_TABLE[category].sizes.items():
        assert r.lo <= obj.source["params"][param] <= r.hi
    assert 0.02 < max(size) < 0.45 and 0.01 < obj.mass < 2.5
    assert settle_on_plane(obj).at_rest


def test_cli_generate_list_and_bad_input(ufg_env, capsys):
    assert main(["objects", "generate", "--category", "knife", "--count", "2", "--seed", "5", "--no-progress"]) == 0
    assert "2 written" in capsys.readouterr().out
    assert load_object("knife_s0006").category == "knife"
    assert main(["objects", "list", "--category", "knife"]) == 0
    out = capsys.readouterr().out
    assert "knife_s0005" in out and "knife_s0006" in out and "mug_small" not in out
    store = ufg_env / "objects"
    before = sorted(p.name for p in store.iterdir()) if store.exists() else []
    for argv, message in (
        (["--category", "car"], "unknown category"),
        (["--category", "mug", "--count", "0"], "--count"),
        (["--category", "mug", "--count", str(10**9)], "--count"),
        ([], "--category"),
    ):
        assert main(["objects", "generate", *argv, "--no-progress"]) == 2
        assert message in capsys.readouterr().err
    after = sorted(p.name for p in store.iterdir()) if store.exists() else []
    assert after == before


def test_the_real_ycb_mug_imports_with_its_handle_found_on_its_mesh(ufg_env, capsys):
    from conftest import require_shared

    shared = require_shared("objects", "ycb_object_sim", "objects", "ycb", "025_mug.xml").parents[4]
    assert main(["objects", "import-ycb", "ycb_025_mug", "--shared", str(shared)]) == 0
    assert "ycb_025_mug (mug): parts handle" in capsys.readouterr().out
    obj = load_object("ycb_025_mug")
    handle = obj.functional_parts["handle"]
    lo, hi = obj.bounds
    # the YCB mug's handle points along +x: the box spans the far +x end, not the cup's axis
    assert abs(handle.center[0] + handle.half_extents[0] - hi[0]) < 0.004
    assert handle.center[0] - handle.half_extents[0] > 0.03 and not handle.contains([[0.0, 0.0, 0.0]]).any()
    assert 0.01 < 2 * handle.half_extents[2] < hi[2] - lo[2]
