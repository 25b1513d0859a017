"""The seed generator on the real YCB mug and drill (``../shared/data/objects``, imported with their parts found on
their meshes): real candidates judged in real MuJoCo (every hand on the generated families:
``test_dataset_every_hand.py``)."""

from __future__ import annotations

import numpy as np

from server.dataset.judge import run_candidate, table_pose
from server.dataset.templates import get_template, templates_for


def _shared_root():
    from conftest import require_shared

    return require_shared("objects", "ycb_object_sim", "objects", "ycb", "035_power_drill.xml").parents[4]


def _first_valid(hand: str, obj: str, tries: int, template: str | None = None) -> tuple[dict | None, int]:
    """The first validated candidate of ``hand`` on ``obj`` (seed 0, the category's templates in turn) and the
    number tried."""
    from server.objects import load_object

    names = [template] if template else [t.name for t in templates_for(load_object(obj).category)]
    for k in range(tries):
        r = run_candidate({"hand": hand, "object": obj, "seed": 0, "index": k, "template": names[k % len(names)]})
        if r["ok"]:
            return r, k + 1
    return None, tries


def _on_part(found: dict, template) -> bool:
    rec = found["record"]
    return any(p == template.part and f in template.fingers
               for f, p in zip(rec["contact_fingers"], rec["contact_parts"], strict=True))


def test_the_real_ycb_drill_imports_upright_with_its_grip_and_trigger_found_on_its_mesh(ufg_env):
    from server.objects import load_object
    from server.objects.ycb import import_ycb

    obj = import_ycb("ycb_035_power_drill", _shared_root())
    assert obj.category == "drill" and abs(obj.mass - 0.895) < 1e-9
    lo, hi = (np.asarray(b) for b in obj.bounds)
    assert hi[2] - lo[2] > 0.17  # stood on its battery: the grip vertical (the file lies on its side, 6 cm tall)
    grip, trigger = obj.functional_parts["handle"], obj.functional_parts["trigger"]
    # the grip is the middle band, below the motor body and above the battery
    assert lo[2] + 0.02 < grip.center[2] - grip.half_extents[2] and grip.center[2] + grip.half_extents[2] < hi[2] - 0.05
    # the trigger sticks out of the grip's front (the chuck's side, -x in this file) at the top of the grip
    assert trigger.center[0] < grip.center[0] and trigger.center[2] > grip.center[2]
    assert trigger.center[0] - trigger.half_extents[0] > lo[0] + 0.05  # under the body, not at the chuck
    assert load_object("ycb_035_power_drill").functional_parts.keys() == {"handle", "trigger"}


def test_a_mesh_without_a_pistol_grip_is_a_clear_error():
    import pytest

    from server.objects.errors import ObjectError
    from server.objects.ycb import find_drill_parts

    rng = np.random.default_rng(0)
    box = rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.2], (2000, 3))  # every slice as long as the next
    with pytest.raises(ObjectError) as err:
        find_drill_parts(box)
    assert err.value.code == "no_part"


#: The first validated candidate index (seed 0) of each hand on the real YCB objects; the pairs with none yet, with
#: what was measured (docs/dataset.md, "Real objects"). Every bundled hand is in one of them for both objects.
YCB_KNOWN = {("inspire", "ycb_025_mug"): 5, ("inspire", "ycb_035_power_drill"): 7, ("hnu", "ycb_035_power_drill"): 0,
             ("shadow", "ycb_035_power_drill"): 1, ("hnu", "ycb_025_mug"): 7}  # fmt: skip
YCB_GAPS = {("shadow", "ycb_025_mug"): "0/40"}


def test_bundled_hands_validate_functional_grasps_on_the_real_ycb_mug_and_drill(ufg_env):
    from server.objects.ycb import import_ycb

    root = _shared_root()
    mug = import_ycb("ycb_025_mug", root)
    assert abs(mug.mass - 0.118) < 1e-9  # YCB's published mass, not the hollow cup's convex hull at 1000 kg/m^3
    import_ycb("ycb_035_power_drill", root)
    every = {(h, o) for h in ("inspire", "hnu", "shadow") for o in ("ycb_025_mug", "ycb_035_power_drill")}
    assert set(YCB_KNOWN) | set(YCB_GAPS) == every
    for (hand, obj), k in sorted(YCB_KNOWN.items()):
        names = [t.name for t in templates_for("mug" if "mug" in obj else "drill")]
        found = run_candidate({"hand": hand, "object": obj, "seed": 0, "index": k, "template": names[k % len(names)]})
        assert found["ok"], (hand, obj, k, found["reason"])
        assert _on_part(found, get_template(found["template"]))


def test_a_hand_tuned_grasp_held_outside_the_templates_heights_is_no_hint():
    # Shadow's tuned spray bottle grasps hold the sprayer head (0.8 of the body), above the trigger: its templates
    # draw their own placement; Inspire's tuned spray bottle grasps (0.65) stay a hint
    spray = get_template("spray_trigger")
    assert table_pose("shadow", "spray_bottle") and table_pose("shadow", "spray_bottle", spray.height) == {}
    assert table_pose("inspire", "spray_bottle", spray.height) == table_pose("inspire", "spray_bottle")
    assert table_pose("shadow", "flashlight", get_template("flashlight_button").height)
    assert table_pose("shadow", "drill", get_template("drill_grip").height) == {}  # measured to hurt (NO_HINT)


def test_the_disturbance_test_is_a_column_of_every_export_and_in_the_dataset_stats(ufg_env, tmp_path, capsys):
    import json

    import pyarrow.parquet as pq

    from annotation_db.engine import make_engine
    from annotation_db.migrate import upgrade
    from server.cli import main
    from server.dataset.engine import LocalEngine
    from server.dataset.generate import generate
    from server.dataset.judge import JudgeParams

    db = make_engine()
    upgrade(db)
    one = LocalEngine(1)
    generate(db, ["inspire"], ["bottle_small"], per_object=1, seed=1, engine=one)  # lift test only
    pushed = JudgeParams(disturbance={"force_x_weight": 0.3})
    generate(db, ["inspire"], ["bottle_small"], per_object=1, seed=2, engine=one, judge=pushed)
    base = ["export", "--hand", "inspire", "--status", "pending", "--source", "generated", "--no-progress"]
    rows = {}
    key = lambda pair: (str(pair[0]), pair[1])  # None sorts beside the booleans
    for fmt in ("jsonl", "parquet", "npz"):
        out = tmp_path / fmt
        assert main([*base, "--format", fmt, "--out", str(out)]) == 0
        manifest = json.loads((out / "manifest.json").read_text())
        assert {"disturbance_passed", "disturbance_translation_m"} <= {c["name"] for c in manifest["schema"]}
        if fmt == "jsonl":
            got = [json.loads(line) for p in out.rglob("*.jsonl") for line in p.read_text().splitlines()]
            rows[fmt] = sorted(((r["disturbance_passed"], r["disturbance_translation_m"] is None) for r in got), key=key)
        elif fmt == "parquet":
            got = [pq.read_table(p).to_pylist() for p in out.rglob("*.parquet")]
            rows[fmt] = sorted(((r["disturbance_passed"], r["disturbance_translation_m"] is None)
                                for t in got for r in t), key=key)  # fmt: skip
        else:
            import numpy as np

            got = [np.load(p) for p in out.rglob("*.npz")]
            rows[fmt] = sorted((({1: True, 0: False, -1: None}[int(v)], bool(np.isnan(t)))
                                for z in got for v, t in zip(z["disturbance_passed"], z["disturbance_translation_m"],
                                                              strict=True)), key=key)  # fmt: skip
    # one grasp pushed from six directions (held), one never pushed: the same in every format
    assert rows["jsonl"] == rows["parquet"] == rows["npz"] == [(None, True), (True, False)]
    capsys.readouterr()
    assert main(["dataset", "stats"]) == 0
    assert "disturbance inspire  passed 1, failed 0, not run 1" in capsys.readouterr().out


def test_round_sizes_follow_the_pass_rate_and_never_change_what_is_stored(ufg_env, tmp_path):
    import sqlalchemy as sa

    from annotation_db.engine import make_engine, session_scope
    from annotation_db.migrate import upgrade
    from annotation_db.models import Grasp
    from server.dataset.engine import LocalEngine
    from server.dataset.generate import generate

    def refs(db):
        with session_scope(db, readonly=True) as s:
            return sorted(s.scalars(sa.select(Grasp.source_ref).where(Grasp.source == "generated")))

    one = LocalEngine(1)
    db = make_engine()
    upgrade(db)
    # Inspire nearly always wraps the bundled bottles: a round of one to measure the rate, then about what is
    # still needed (before: a first round of 12 for 3 grasps, 9 validated grasps thrown away)
    summary = generate(db, ["inspire"], ["bottle_small", "bottle_large"], per_object=3, seed=0, engine=one)
    assert summary.validated == 6 and summary.executed <= 10, summary.to_dict()
    # the same grasps whatever the round sizes: the first 3 validated in candidate order of each pair
    other = make_engine(f"sqlite:///{tmp_path / 'other.sqlite'}")
    upgrade(other)
    generate(other, ["inspire"], ["bottle_small", "bottle_large"], per_object=3, seed=0, engine=one, round_size=1)
    assert refs(db) == refs(other)
