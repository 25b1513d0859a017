"""The CVAE's judge (server.learn.sample.validate, what `ufg learn eval` and the proposals run) on grasps the seed-set
generator validated (server.dataset.judge.run_candidate: force closure, penetration, functional part, lift test):
re-executed from their stored palm pose and joints, as a model's proposal is, every one of them holds. Real MuJoCo,
real bundled objects, the generator's own candidates."""

from __future__ import annotations

import numpy as np
import pytest

from server.dataset.judge import run_candidate
from server.dataset.templates import templates_for
from server.learn.evaluate import MAX_START_PENETRATION_M, held
from server.learn.sample import grasp_scene, validate
from server.learn.train import HandAssets
from server.objects import load_object
from server.robots.description import quat_to_matrix

#: (object, candidate index) of seed 0 that the generator validates for the Inspire hand: fingers through the mugs'
#: handles (where re-executing by an approach from an open hand failed: 4 of these 4 dropped) and a spray trigger
CANDIDATES = [
    ("mug_small", 0),
    ("mug_small", 1),
    ("mug_small", 2),
    ("mug_large", 3),
    ("spray_bottle_small", 0),
]


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """The generator's validated records of :data:`CANDIDATES` (as `ufg dataset generate` stores them), in a fresh
    data dir."""
    import os

    from server.core.config import _cached, get_settings

    old = os.environ.get("UFG_DATA_DIR")
    os.environ["UFG_DATA_DIR"] = str(tmp_path_factory.mktemp("judge") / "data")
    get_settings(fresh=True)
    out = []
    for obj, k in CANDIDATES:
        templates = templates_for(load_object(obj).category)
        task = {"hand": "inspire", "object": obj, "seed": 0, "index": k, "judge": {}}
        r = run_candidate({**task, "template": templates[k % len(templates)].name})
        assert r["ok"], (obj, k, r["reason"])
        out.append((obj, r["record"]))
    yield {"records": out, "hand": HandAssets.build("inspire", 64, 16), "scenes": {}}
    if old is None:
        os.environ.pop("UFG_DATA_DIR", None)
    else:
        os.environ["UFG_DATA_DIR"] = old
    _cached.cache_clear()


def _grasp_vector(ha, rec):
    order = {n: i for i, n in enumerate(rec["joint_names"])}
    theta = np.array([rec["joint_values"][order[n]] for n in ha.desc.joint_names])
    R = quat_to_matrix(np.asarray(rec["base_quat_wxyz"], dtype=float)[None])[0]
    return np.asarray(rec["base_pos"], dtype=float), R, theta


def test_the_generators_validated_grasps_hold_when_the_eval_judge_re_executes_them(stored):
    ha = stored["hand"]
    for obj, rec in stored["records"]:
        pos, R, theta = _grasp_vector(ha, rec)
        v = validate(grasp_scene("inspire", obj, stored["scenes"]), ha, pos, R, theta).to_dict()
        assert held(v), (obj, v)
        assert v["force_closure"] and v["penetration_m"] <= 0.005
        # it starts where the generator's run ended (the fingers a little open of it): hardly inside the object
        assert 0.0 <= v["start_penetration_m"] < 0.001


def test_a_grasp_that_starts_inside_the_object_fails_whatever_its_lift(stored):
    ha = stored["hand"]
    obj, rec = stored["records"][0]
    pos, R, theta = _grasp_vector(ha, rec)
    # the palm 3 cm further in along its own normal (the palm faces the object down its -z)
    v = validate(grasp_scene("inspire", obj, stored["scenes"]), ha, pos - 0.03 * R[:, 2], R, theta).to_dict()
    assert v["start_penetration_m"] > MAX_START_PENETRATION_M
    assert not held(v)
