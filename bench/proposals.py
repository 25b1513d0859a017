"""Benchmark: model proposals (``POST /api/proposals``'s work, ``server.learn.proposals.propose``), end to end.

A fresh data dir: scripted grasps of ``--hand`` on three bundled objects judged in MuJoCo, stored in SQLite and
exported (``ufg learn seed``), a model trained on them for ``--steps`` steps (``--preset``), activated. Cases:

* ``propose N <hand> on <object>``: seconds for ``N`` proposals sampled, each closed, squeezed and judged in MuJoCo
  (force closure, penetration, parts, lift test), ranked and stored as pending grasps (the target: 16 in at most
  2 s on CPU). The baseline: the same sampling and judging without ranking and storing (``ufg learn sample
  --validate``'s loop, what ``ufg learn eval`` runs): the ratio is what ranking and the database cost on top.
* ``first of N proposals judged``: seconds until the first proposal is judged (sampling + one judge): what a
  streamed reply could show first (the target: at most 1 s). The reply is not streamed yet: it comes after all N.
* ``held of N proposals``: the share that held in the lift test (a tiny, briefly trained model: expect few).

Times are the best of ``--repeats`` runs, each with its own seed (other engineers load this machine). Not measured
here: a live session's stream p99 while proposals are judged (bench/stream.py runs the stream alone).

    .venv/bin/python bench/proposals.py [--hand inspire] [--object mug_small] [-n 16] [--preset tiny] [--steps 20]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from _report import emit

TRAIN_OBJECTS = ["mug_small", "mug_large", "bottle_small"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hand", default="inspire")
    ap.add_argument("--object", default="mug_small", dest="obj")
    ap.add_argument("-n", type=int, default=16)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="ufg-bench-proposals-") as tmp:
        os.environ["UFG_DATA_DIR"] = str(Path(tmp) / "data")
        os.environ.pop("UFG_DATABASE_URL", None)
        from annotation_db.engine import make_engine
        from annotation_db.migrate import upgrade
        from server.cli import main as ufg
        from server.core.config import get_settings
        from server.learn.cli import seed_export

        settings = get_settings(fresh=True)
        seed_export(args.hand, Path(tmp) / "export", TRAIN_OBJECTS, [0.0, 180.0], progress=False)
        with contextlib.redirect_stdout(io.StringIO()):
            train = ["learn", "train", "--data", str(Path(tmp) / "export"), "--preset", args.preset]
            assert ufg([*train, "--out", "bench", "--max-steps", str(args.steps), "--no-progress"]) == 0
            assert ufg(["learn", "activate", "bench"]) == 0
        engine = make_engine(settings.database_url)
        upgrade(engine)

        from server.learn.proposals import _loaded, propose, resolve_model
        from server.learn.sample import grasp_scene, sample_grasps, validate

        lift = settings.lift_params()
        info = resolve_model(None)
        propose(engine, args.hand, args.obj, 1, seed=10**6, lift_params=lift)  # warm: model, scene, encoders
        best = first = judge_only = float("inf")
        held = 0
        for r in range(args.repeats):
            t0 = time.perf_counter()
            reply = propose(engine, args.hand, args.obj, args.n, seed=r, lift_params=lift)
            best = min(best, time.perf_counter() - t0)
            held = reply["held"]
            loaded, cache = _loaded(info)
            t0 = time.perf_counter()
            prop = sample_grasps(loaded, args.hand, args.obj, args.n, r, cache)
            scene = grasp_scene(args.hand, args.obj, cache)
            ha = cache[("hand", args.hand)]
            for i in range(args.n):
                validate(scene, ha, prop.pos[i], prop.R[i], prop.theta[i], lift_params=lift)
                if i == 0:
                    first = min(first, time.perf_counter() - t0)
            judge_only = min(judge_only, time.perf_counter() - t0)
        engine.dispose()

    what = f"{args.hand} on {args.obj}, {args.preset} preset, {args.steps} steps"
    emit("proposals", f"propose {args.n} {what}", best, "s", judge_only, "sample + judge, no ranking or storing",
         f"{args.n} judged proposals in <= 2 s on CPU" if args.n == 16 else None)  # fmt: skip
    emit("proposals", f"first of {args.n} proposals judged, {what}", first, "s", None, None,
         "first proposal visible in <= 1 s (the reply is not streamed yet: it comes after all of them)")  # fmt: skip
    emit("proposals", f"held of {args.n} proposals, {what}", held / args.n, "fraction", None, None, None, rate=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
