"""``ufg objects remove`` / ``ufg hands remove`` refuse while the studio database's grasps use what they would
delete (the reviewer could no longer pose those grasps), say so with the counts, and remove it with ``--force``.
A data folder with no database is not given one by asking."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import sqlalchemy as sa
import trimesh

from annotation_db import queries
from annotation_db.engine import make_engine, session_scope
from annotation_db.synthetic import seed_library, synthetic_records
from server.cli import main
from server.core.config import get_settings
from server.objects import import_object, list_objects
from server.robots.loader import BUNDLED_HANDS_DIR
from server.robots.store import store_dir


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_removing_what_grasps_use_is_refused_until_forced(ufg_env, tmp_path, capsys):
    mesh = tmp_path / "crate.stl"
    trimesh.creation.box(extents=(0.08, 0.06, 0.12)).export(mesh)
    import_object(mesh, "other", name="other_00")
    shutil.copytree(BUNDLED_HANDS_DIR / "hnu", store_dir() / "hnu_used")  # an imported hand folder
    assert main(["db", "upgrade"]) == 0
    engine = make_engine()
    try:
        with session_scope(engine) as s:
            lib = seed_library(s, hand="hnu_used", categories={"other": 1})
            queries.add_grasps(
                s, synthetic_records(np.random.default_rng(0), lib, 1), annotator=lib.annotator
            )
        with session_scope(engine) as s:
            usage = queries.library_usage(s, obj="other_00")
            assert (usage.grasps, usage.sessions) == (1, 0) and usage.needs_model
            assert queries.library_usage(s, hand="hnu_used").needs_model
            assert not queries.library_usage(s, obj="never_registered").needs_model
    finally:
        engine.dispose()
    capsys.readouterr()

    code, _, err = _run(capsys, "objects", "remove", "other_00")
    assert code == 2 and "used by 1 grasp(s) and 0 session(s)" in err and "--force" in err, err
    assert "other_00" in list_objects()
    code, out, _ = _run(capsys, "objects", "remove", "other_00", "--force")
    assert code == 0 and "it was used by 1 grasp(s)" in out and "other_00" not in list_objects()

    code, _, err = _run(capsys, "hands", "remove", "hnu_used")
    assert code == 2 and "hand 'hnu_used' is used by 1 grasp(s)" in err, err
    assert (store_dir() / "hnu_used").is_dir()
    code, out, _ = _run(capsys, "hands", "remove", "hnu_used", "--force")
    assert code == 0 and not (store_dir() / "hnu_used").exists()


def test_without_a_database_removal_asks_nothing_and_creates_nothing(ufg_env, tmp_path, capsys):
    mesh = tmp_path / "crate.stl"
    trimesh.creation.box(extents=(0.08, 0.06, 0.12)).export(mesh)
    import_object(mesh, "other", name="crate")
    db_file = sa.engine.make_url(get_settings().db_url).database
    code, out, _ = _run(capsys, "objects", "remove", "crate")
    assert code == 0 and "removed crate" in out and "used by" not in out
    assert "crate" not in list_objects() and db_file and not Path(db_file).exists()
