"""The grasp synthesis CVAE (server.learn) on a small real dataset: scripted grasps on bundled objects, judged in
MuJoCo, stored in a real SQLite database and exported with the studio's exporter; the tiny preset on CPU, real torch
steps, real lift tests."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from server.cli import main
from server.cli.learn import seed_export
from server.learn.data import LearnDataError, read_export
from server.learn.model import CVAE, UnknownHandError
from server.learn.presets import preset
from server.learn.train import (
    HandAssets,
    LoadedModel,
    ModelError,
    ObjectAssets,
    batch_loss,
    load_model,
    object_input,
)
from tests.conftest import REPO_ROOT, require_shared

OBJECTS = ["bottle_small", "bottle_large", "mug_small", "mug_large"]


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """A data dir with a real SQLite database of scripted inspire grasps, exported as NPZ and Parquet, and a tiny
    model trained on the NPZ export by `ufg learn train`."""
    import os

    from server.core.config import _cached, get_settings

    root = tmp_path_factory.mktemp("learn")
    old = os.environ.get("UFG_DATA_DIR")
    os.environ["UFG_DATA_DIR"] = str(root / "data")
    get_settings(fresh=True)
    db = f"sqlite:///{root / 'grasps.sqlite3'}"
    summary = seed_export("inspire", root / "export", OBJECTS, [0.0, 120.0, 240.0], db=db, progress=False)
    from annotation_db.engine import make_engine
    from annotation_db.export import ExportQuery, export_dataset

    engine = make_engine(db)
    export_dataset(engine, root / "export_pq", ExportQuery(hand="inspire", fmt="parquet"))
    engine.dispose()
    code = main(
        [
            "learn",
            "train",
            "--data",
            str(root / "export"),
            "--preset",
            "tiny",
            "--out",
            "tiny1",
            "--max-steps",
            "6",
            "--no-progress",
        ]
    )
    assert code == 0
    yield {"root": root, "db": db, "summary": summary}
    if old is None:
        os.environ.pop("UFG_DATA_DIR", None)
    else:
        os.environ["UFG_DATA_DIR"] = old
    _cached.cache_clear()


def test_the_export_reads_back_the_same_grasps_from_npz_and_parquet(studio):
    s = studio["summary"]
    assert s["tried"] == 12 and s["held"] >= 8 and s["exported"] == s["held"]
    from server.robots import load_hand

    names = list(load_hand("inspire").joint_names)
    a = read_export(studio["root"] / "export", names)
    b = read_export(studio["root"] / "export_pq", names)
    assert len(a) == len(b) == s["held"]
    # test objects are unseen: no object on both sides
    assert not set(a.objects[a.splits == "train"]) & set(a.objects[a.splits == "test"])
    order_a, order_b = np.lexsort(a.pos.T), np.lexsort(b.pos.T)
    assert np.allclose(a.pos[order_a], b.pos[order_b]) and np.allclose(a.theta[order_a], b.theta[order_b])
    lim = load_hand("inspire").limits
    assert np.all(a.theta >= lim[:, 0] - 1e-6) and np.all(a.theta <= lim[:, 1] + 1e-6)


def test_a_few_training_steps_lower_the_loss_on_a_fixed_batch(studio):
    torch.manual_seed(0)
    cfg = preset("tiny")
    table = read_export(studio["root"] / "export")
    hand = HandAssets.build("inspire", cfg["n_hand"], cfg["n_keypoints"])
    obj = ObjectAssets.build(table.objects[0], cfg["n_obj"])
    rows = np.flatnonzero(table.objects == table.objects[0])
    model = CVAE(cfg, {"inspire": hand.limits}, ["bottle", "mug"])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    pts, c, Rz = object_input(obj, cfg["n_obj"], np.random.default_rng(0), 0.4)

    def loss_now(step_seed):
        return batch_loss(
            model,
            cfg,
            hand,
            pts,
            c,
            Rz,
            table.pos[rows],
            table.quat[rows],
            table.theta[rows],
            torch.Generator().manual_seed(step_seed),
        )

    with torch.no_grad():
        before = loss_now(1)[1]
    for i in range(25):
        loss, _ = loss_now(100 + i)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = loss_now(1)[1]
    assert after["loss"] < 0.7 * before["loss"], (before, after)
    assert after["trans_m"] < before["trans_m"] and after["keypoint_m"] < before["keypoint_m"]


def test_train_stores_the_model_and_resumes_from_its_checkpoint(studio, capsys):
    root = studio["root"] / "data" / "models" / "tiny1"
    info = json.loads((root / "model.json").read_text())
    assert info["steps"] == 6 and info["hands"]["inspire"]["joint_names"]
    assert (
        info["data"][0]["manifest_sha256"]
        == __import__("hashlib")
        .sha256((studio["root"] / "export" / "manifest.json").read_bytes())
        .hexdigest()
    )
    assert "ufg-studio" in info["code_version"] and (root / "loss.png").stat().st_size > 1000
    assert (
        main(
            [
                "learn",
                "train",
                "--data",
                str(studio["root"] / "export"),
                "--preset",
                "tiny",
                "--out",
                "tiny1",
                "--max-steps",
                "9",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    resumed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert resumed["steps"] == 9
    assert len((root / "history.jsonl").read_text().splitlines()) == 9
    assert main(["learn", "list", "--json"]) == 0
    assert [m["name"] for m in json.loads(capsys.readouterr().out)] == ["tiny1"]
    assert main(["learn", "show", "tiny1"]) == 0
    assert json.loads(capsys.readouterr().out)["weights_sha256"] == resumed["weights_sha256"]


def test_a_reloaded_model_samples_the_same_grasps_for_the_same_seed(studio):
    a = load_model("tiny1")
    b = load_model("tiny1")
    g1 = __import__("server.learn.sample", fromlist=["x"]).sample_grasps(
        a, "inspire", "mug_small", 16, seed=5
    )
    from server.learn.sample import sample_grasps

    g2 = sample_grasps(b, "inspire", "mug_small", 16, seed=5)
    g3 = sample_grasps(b, "inspire", "mug_small", 16, seed=6)
    assert (
        np.array_equal(g1.pos, g2.pos) and np.array_equal(g1.theta, g2.theta) and np.array_equal(g1.R, g2.R)
    )
    assert not np.allclose(g1.pos, g3.pos)
    assert np.allclose(np.einsum("nij,nkj->nik", g1.R, g1.R), np.eye(3), atol=1e-5)


def test_sampled_joints_stay_within_limits_for_every_bundled_hand_and_an_imported_one(studio):
    from server.learn.sample import sample_grasps
    from server.robots import import_hand

    import_hand(require_shared("hands", "allegro_hand_menagerie") / "right_hand.xml", "allegro_learn")
    cfg = preset("tiny")
    hands = ["inspire", "shadow", "hnu", "allegro_learn"]
    assets = {h: HandAssets.build(h, cfg["n_hand"], cfg["n_keypoints"]) for h in hands}
    torch.manual_seed(3)
    model = CVAE(cfg, {h: a.limits for h, a in assets.items()}, ["mug"])
    for head in model.heads.values():  # large outputs: the squashing must still keep them inside
        torch.nn.init.normal_(head.net[-1].weight, std=5.0)
    loaded = LoadedModel("untrained", {"name": "untrained"}, model.eval())
    cache = {("hand", h): a for h, a in assets.items()}
    for h in hands:
        g = sample_grasps(loaded, h, "mug_small", 64, seed=1, assets=cache)
        lim = assets[h].limits.numpy()
        assert g.theta.shape == (64, len(lim))
        assert np.all(g.theta >= lim[:, 0] - 1e-6) and np.all(g.theta <= lim[:, 1] + 1e-6), h
        assert (
            np.mean(np.isclose(g.theta, lim[:, 0], atol=1e-3) | np.isclose(g.theta, lim[:, 1], atol=1e-3)) < 1
        )


def test_eval_on_two_objects_writes_a_report_from_real_lift_tests(studio, tmp_path, capsys):
    out = tmp_path / "eval"
    assert (
        main(
            [
                "learn",
                "eval",
                "--model",
                "tiny1",
                "--seeds",
                "41",
                "-n",
                "2",
                "--objects",
                "bottle_small",
                "mug_small",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert {r["object"] for r in report["rows"]} == {"bottle_small", "mug_small"}
    assert {r["method"] for r in report["rows"]} == {"tiny1", "nearest-neighbour"}
    for r in report["rows"]:
        assert r["lift_success"] == pytest.approx(np.mean(r["lift_passed"]))
    nn = [r for r in report["rows"] if r["method"] == "nearest-neighbour"]
    assert all(r["source"] in ("bottle_large", "mug_large") for r in nn)
    assert (out / "report.md").read_text().count("|") > 20 and (
        out / "lift_success.png"
    ).stat().st_size > 1000
    # cross-check one sampled grasp's verdict with `ufg sim lift` on its record
    recs = tmp_path / "recs"
    assert (
        main(
            [
                "learn",
                "sample",
                "--model",
                "tiny1",
                "--hand",
                "inspire",
                "--object",
                "bottle_small",
                "-n",
                "1",
                "--validate",
                "--records",
                str(recs),
            ]
        )
        == 0
    )
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    code = main(["sim", "lift", str(recs / "grasp_000.json"), "--json"])
    lifted = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert lifted["passed"] == row["lift_passed"] and code == (0 if row["lift_passed"] else 1)
    if row["lift_passed"]:
        assert abs(lifted["translation_m"] - row["lift_translation_m"]) < 0.005


def test_a_model_refuses_a_hand_it_was_not_trained_for(studio, capsys):
    from server.learn.sample import sample_grasps

    with pytest.raises(UnknownHandError, match="trained for inspire, not 'shadow'"):
        sample_grasps(load_model("tiny1"), "shadow", "mug_small", 4)
    assert main(["learn", "sample", "--model", "tiny1", "--hand", "shadow", "--object", "mug_small"]) == 2
    assert "not 'shadow'" in capsys.readouterr().err


def test_a_corrupt_checkpoint_is_a_clear_error(studio, capsys):
    from annotation_db.filestore import FileStore
    from server.core.config import get_settings

    info = json.loads((studio["root"] / "data" / "models" / "tiny1" / "model.json").read_text())
    path = FileStore(get_settings().file_store).path_for(info["weights_sha256"])
    good = path.read_bytes()
    try:
        path.chmod(0o644)
        path.write_bytes(good[: len(good) // 2])
        with pytest.raises(ModelError) as e:
            load_model("tiny1")
        assert e.value.code == "checkpoint"
        assert (
            main(["learn", "sample", "--model", "tiny1", "--hand", "inspire", "--object", "mug_small"]) == 2
        )
        assert "corrupt" in capsys.readouterr().err
    finally:
        path.write_bytes(good)
    ck = studio["root"] / "data" / "models" / "tiny1" / "checkpoint.pt"
    saved = ck.read_bytes()
    try:
        ck.write_bytes(b"not a checkpoint")
        assert (
            main(
                [
                    "learn",
                    "train",
                    "--data",
                    str(studio["root"] / "export"),
                    "--preset",
                    "tiny",
                    "--out",
                    "tiny1",
                    "--no-progress",
                ]
            )
            == 2
        )
        assert "not a readable model checkpoint" in capsys.readouterr().err
    finally:
        ck.write_bytes(saved)


def test_an_export_with_other_joint_names_is_a_clear_error(studio, tmp_path, capsys):
    from annotation_db import queries
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.export import ExportQuery, export_dataset
    from annotation_db.migrate import upgrade
    from annotation_db.synthetic import seed_library, synthetic_records
    from server.robots import load_hand

    engine = make_engine(f"sqlite:///{tmp_path / 'other.sqlite3'}")
    upgrade(engine)
    names = list(reversed(load_hand("inspire").joint_names))
    with session_scope(engine) as s:
        lib = seed_library(s, hand="inspire", joint_names=names, categories={"mug": 2}, n_actuators=6)
        queries.add_grasps(s, synthetic_records(np.random.default_rng(1), lib, 6), annotator=lib.annotator)
    export_dataset(engine, tmp_path / "other", ExportQuery(hand="inspire", fmt="npz"))
    engine.dispose()
    with pytest.raises(LearnDataError) as e:
        read_export(tmp_path / "other", list(load_hand("inspire").joint_names))
    assert e.value.code == "joint_names"
    assert (
        main(
            [
                "learn",
                "train",
                "--data",
                str(tmp_path / "other"),
                "--preset",
                "tiny",
                "--out",
                "x",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "same names in another order" in capsys.readouterr().err
    assert main(["learn", "train", "--data", str(tmp_path / "nothing"), "--out", "x"]) == 2


def test_the_cli_starts_without_importing_torch():
    code = (
        "import sys, server.cli; p = server.cli.build_parser(); p.parse_args(['learn', 'list']); "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"


def test_the_ablations_train_and_sample(studio):
    from server.learn.sample import sample_grasps

    for cond in ("none", "onehot"):
        name = f"tiny_{cond}"
        assert (
            main(
                [
                    "learn",
                    "train",
                    "--data",
                    str(studio["root"] / "export"),
                    "--preset",
                    "tiny",
                    "--out",
                    name,
                    "--max-steps",
                    "2",
                    "--conditioning",
                    cond,
                    "--no-progress",
                ]
            )
            == 0
        )
        loaded = load_model(name)
        assert loaded.model.conditioning == cond and loaded.info["config"]["conditioning"] == cond
        g = sample_grasps(loaded, "inspire", "mug_small", 4, seed=2)
        assert g.theta.shape[0] == 4 and np.all(np.isfinite(g.pos))
    assert load_model("tiny_onehot").model.categories == ["bottle", "mug"]


def test_sampling_at_z_zero_gives_the_prior_mean_grasp_for_every_seed(studio):
    """``z_scale`` 0 (the bench's diagnosis: the decoder at the prior's mean) decodes one grasp, whatever the seed;
    the default draws differ between seeds."""
    from server.learn.sample import sample_grasps

    loaded = load_model("tiny1")
    obj = str(read_export(studio["root"] / "export").objects[0])
    a = sample_grasps(loaded, "inspire", obj, 3, seed=1, z_scale=0.0)
    b = sample_grasps(loaded, "inspire", obj, 3, seed=2, z_scale=0.0)
    assert np.allclose(a.pos, b.pos) and np.allclose(a.theta, b.theta) and np.allclose(a.pos[0], a.pos[2])
    assert not np.allclose(a.latent, sample_grasps(loaded, "inspire", obj, 3, seed=1).latent)


def test_the_posterior_tells_the_grasps_of_one_object_apart(studio):
    """The CVAE's z carries the grasp: after 100 steps on one object's grasps (azimuths about it) the posterior's
    KL is well above 0 with its coordinates scaled (the presets' ``posterior_pos_scale``); at scale 1 the grasps'
    few-centimetre differences are lost beside the features, KL stays ~0 and the decoder learns the mean grasp."""
    table = read_export(studio["root"] / "export")
    obj_name = table.objects[0]
    rows = np.flatnonzero(table.objects == obj_name)
    got = {}
    for scale in (1.0, 10.0):
        torch.manual_seed(0)
        cfg = preset("tiny", posterior_pos_scale=scale)
        hand = HandAssets.build("inspire", cfg["n_hand"], cfg["n_keypoints"])
        obj = ObjectAssets.build(obj_name, cfg["n_obj"])
        model = CVAE(cfg, {"inspire": hand.limits}, ["bottle", "mug"])
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        pts, c, Rz = object_input(obj, cfg["n_obj"], np.random.default_rng(0), 0.0)
        for i in range(100):
            loss, parts = batch_loss(
                model, cfg, hand, pts, c, Rz, table.pos[rows], table.quat[rows], table.theta[rows],
                torch.Generator().manual_seed(100 + i),
            )  # fmt: skip
            opt.zero_grad()
            loss.backward()
            opt.step()
        got[scale] = parts
    print({s: (round(p["kl"], 3), round(p["trans_m"], 4)) for s, p in got.items()})
    assert got[10.0]["kl"] > 3 * max(got[1.0]["kl"], 0.3), got
    assert got[10.0]["trans_m"] < got[1.0]["trans_m"], got


def test_the_kl_weight_warms_up_and_free_bits_floor_each_dimension():
    """``kl_warmup``: the KL weight ramps linearly from 0 to ``w_kl``; without it the weight is ``w_kl`` from the
    first step. ``free_bits``: a latent dimension whose batch-mean KL is below the floor counts as the floor in the
    loss term (no gradient pulls it lower), the KL reported stays the true one."""
    from server.learn.train import kl_term, kl_weight

    cfg = preset("tiny", w_kl=0.5, kl_warmup=100)
    assert [kl_weight(cfg, s) for s in (0, 50, 100, 400)] == [0.0, 0.25, 0.5, 0.5]
    assert kl_weight(preset("tiny", w_kl=0.5), 0) == 0.5
    mu = torch.tensor([[2.0, 0.0], [0.0, 0.0]], requires_grad=True)
    logvar = torch.zeros(2, 2)
    loss, kl = kl_term(mu, logvar)
    assert torch.isclose(kl, torch.tensor(1.0)) and torch.isclose(loss, kl)  # 0.5 * mean(4, 0) on dimension 0
    loss, kl = kl_term(mu, logvar, free_bits=0.5)
    assert torch.isclose(kl, torch.tensor(1.0)) and torch.isclose(loss, torch.tensor(1.5))  # dim 1 floored
    loss.backward()
    assert mu.grad is not None and mu.grad[:, 1].abs().sum() == 0 and mu.grad[0, 0] > 0


def test_training_keeps_the_aggregate_posterior_and_sampling_draws_from_it(studio):
    """A trained model keeps its training grasps' posteriors (one per train-split grasp, with their category);
    the ``aggregate`` prior (the presets') draws each z from one of them, of the object's category; ``normal``
    draws N(0, I) as the paper's code; a model stored without them samples N(0, I); an unknown prior is refused."""
    from server.errors import UserError
    from server.learn.sample import sample_grasps

    loaded = load_model("tiny1")
    bank = loaded.model.z_bank
    table = read_export(studio["root"] / "export")
    n_train = int((table.splits == "train").sum())
    assert bank is not None and len(bank["mu"]) == len(bank["std"]) == len(bank["category"]) == n_train
    assert set(bank["category"]) == {"bottle", "mug"} and bool((bank["std"] > 0).all())
    assert loaded.model.cfg["prior"] == "aggregate"
    # a bank whose categories sit far apart, with narrow posteriors: each draw lands on its category's side
    mug = torch.tensor([c == "mug" for c in bank["category"]], dtype=torch.float32)[:, None]
    loaded.model.z_bank = {
        **bank,
        "mu": 10 * (2 * mug - 1).expand(-1, 4),
        "std": torch.full((n_train, 4), 1e-3),
    }
    try:
        g = sample_grasps(loaded, "inspire", "mug_small", 32, seed=4)
        b = sample_grasps(loaded, "inspire", "bottle_small", 32, seed=4)
        assert np.allclose(g.latent, 10, atol=0.01) and np.allclose(b.latent, -10, atol=0.01)
        assert np.array_equal(sample_grasps(loaded, "inspire", "mug_small", 32, seed=4).pos, g.pos)
        n = sample_grasps(loaded, "inspire", "mug_small", 32, seed=4, prior="normal")
        assert abs(float(n.latent.mean())) < 0.5 and 0.5 < float(n.latent.std()) < 1.5
        loaded.model.z_bank = None  # a model stored before the bank: N(0, I)
        assert np.array_equal(sample_grasps(loaded, "inspire", "mug_small", 32, seed=4).latent, n.latent)
    finally:
        loaded.model.z_bank = bank
    with pytest.raises(UserError) as err:
        sample_grasps(loaded, "inspire", "mug_small", 2, seed=4, prior="uniform")
    assert err.value.code == "prior"


def test_ranking_keeps_the_best_judged_draw_of_each_group(studio):
    """Sampling-time selection: of each ``k`` consecutive draws, the one the pre-check (close and squeeze in MuJoCo,
    force closure + epsilon, no lift) judges best is kept. A held scripted grasp beats the same grasp with the palm
    moved 30 cm away, in either order; ``k`` 1 keeps every draw unjudged."""
    from server.learn.sample import grasp_scene, precheck, rank_draws
    from server.robots.description import quat_to_matrix

    table = read_export(studio["root"] / "export")
    i = int(np.flatnonzero(table.objects == "bottle_small")[0])
    cfg = preset("tiny")
    ha = HandAssets.build("inspire", cfg["n_hand"], cfg["n_keypoints"])
    scene = grasp_scene("inspire", "bottle_small")
    R = quat_to_matrix(table.quat[[i, i, i, i]])
    good = table.pos[i]
    pos = np.stack([good + [0.3, 0.0, 0.0], good, good, good + [0.3, 0.0, 0.0]])
    theta = table.theta[[i, i, i, i]]
    keep, scores = rank_draws(scene, ha, pos, R, theta, 2)
    assert keep.tolist() == [1, 2]
    assert scores[0] == precheck(scene, ha, pos[1], R[1], theta[1]) and scores[0][0] is True
    assert precheck(scene, ha, pos[0], R[0], theta[0]) < scores[0]
    assert rank_draws(scene, ha, pos, R, theta, 1)[0].tolist() == [0, 1, 2, 3]


def test_ranked_sampling_is_deterministic_by_seed_and_returns_some_of_the_draws(studio):
    """``sample_ranked``: n grasps, each the best of k prior draws; the same seed gives the same grasps, and every
    kept grasp is one of ``sample_grasps``' n * k draws with that seed (whose signature is unchanged)."""
    from server.learn.sample import sample_grasps, sample_ranked

    loaded = load_model("tiny1")
    a = sample_ranked(loaded, "inspire", "bottle_small", n=2, seed=7, k=2)
    b = sample_ranked(loaded, "inspire", "bottle_small", n=2, seed=7, k=2)
    draws = sample_grasps(loaded, "inspire", "bottle_small", 4, 7)
    assert len(a) == 2 and np.array_equal(a.pos, b.pos) and np.array_equal(a.theta, b.theta)
    assert a.scores is not None and len(a.scores) == 2 and a.precheck_s > 0
    for g in range(2):
        match = np.flatnonzero(np.all(np.isclose(draws.pos, a.pos[g]), axis=1))
        assert len(match) and match[0] // 2 == g


def test_a_model_stored_without_the_posterior_bank_gets_it_back(studio):
    """``add_posterior_bank`` recomputes a stored model's training posteriors from its exports (the same ones
    training kept: the posterior is deterministic) and stores them with its weights, checked on the next load."""
    from server.learn.train import add_posterior_bank

    before = load_model("tiny1").model.z_bank
    assert before is not None
    info = add_posterior_bank("tiny1")
    after = load_model("tiny1").model.z_bank
    assert after is not None and info["posterior_bank"] == len(before["mu"])
    assert torch.allclose(after["mu"], before["mu"], atol=1e-5) and after["category"] == before["category"]
