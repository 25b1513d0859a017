"""``ufg sim``: the simulation core from the command line, headless.

ufg sim replay KEYPOINTS --hand H --object O [--out results.jsonl]   whole per-frame pipeline on a recording
ufg sim grasp --hand H --object O [--pose K=V,...] [--search] [--out grasp.json]   a scripted power grasp
ufg sim lift GRASP.json [...] [--engine local|ray]                     the lift test of stored grasps
ufg sim relift [--hand H] [--status accepted] [--out report.jsonl] [--apply] [--engine local|ray]   judged again
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from annotation_db.engine import check_migrated, make_engine, session_scope
from server import __version__
from server.core.config import get_settings
from server.errors import ConflictError, NotFoundError, UserError
from server.human.io import read_keypoints
from server.objects import set_scripted_grasp

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).


class SimCliError(UserError):
    code = "sim_cli"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="MuJoCo simulation: replay a recording, scripted grasps, lift tests"
    )
    sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")

    r = sub.add_parser(
        "replay", help="run K2J -> JAM -> RTJ -> MuJoCo -> contacts -> force closure on a recording"
    )
    r.add_argument(
        "keypoints", type=Path, help="keypoint file (.npy (T,21,3), our JSON, MediaPipe Tasks JSON)"
    )
    r.add_argument("--hand", required=True, help="hand name or path (ufg hands list)")
    r.add_argument("--object", required=True, dest="obj", help="object name or path (ufg objects list)")
    r.add_argument("--out", type=Path, help="write one JSON line per frame here")
    r.add_argument("--handedness", choices=("right", "left"), help="override the file's handedness")
    r.add_argument("--substeps", type=int, default=8, help="MuJoCo steps per frame (default 8 x 2 ms)")
    r.add_argument("--table", action="store_true", help="put the object on a table")
    r.add_argument("--limit", type=int, help="only the first N frames")
    r.add_argument("--scale", type=float, default=1.0, help="scale of the human palm's travel in the sim")
    r.add_argument(
        "--offset",
        type=_vec3,
        help="sim world position of the first frame's palm: x,y,z metres "
        "(default: the scripted approach pose for the hand and object)",
    )
    r.add_argument("--no-contacts", action="store_true", help="leave the per-contact lists out of --out")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    r.add_argument("--lift", action="store_true",
                   help="lift-test every frame in force closure (as a capture there would be judged): which moments "
                        "of the recording make grasps that hold")  # fmt: skip
    _add_workers(r, "with --lift")
    _add_lift_options(r, "with --lift; default: the studio's UFG_LIFT_* settings, as a capture is judged")
    r.set_defaults(func=cmd_replay)

    g = sub.add_parser("grasp", help="run a scripted power grasp, judge force closure and the lift test")
    g.add_argument("--hand", required=True, help="hand name or path (ufg hands list)")
    g.add_argument("--object", required=True, dest="obj", help="object name or path (ufg objects list)")
    g.add_argument(
        "--pose",
        default="",
        help="power-grasp parameters K=V,... on top of the tabled pose for the hand and object: axis_x (m, along "
        "the fingers from the palm centre), gap (m), azimuth_deg, height (0-1), thumb_abduction (rad), "
        "thumb_up (0/1), standoff (m), overhead (0/1: around the long axis from above, as for a lying object)",
    )
    g.add_argument("--search", action="store_true",
                   help="try the candidate poses until one passes (with --pose: those keys fixed in every candidate)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar on stderr during --search")
    g.add_argument("--save", action="store_true",
                   help="keep the pose with the (imported) object when the grasp holds: later `ufg sim grasp` runs and "
                        "live sessions on it start from it")  # fmt: skip
    g.add_argument("--table", action="store_true", help="put the object on a table")
    g.add_argument("--out", type=Path, help="write the grasp record (JSON) here")
    g.add_argument("--json", action="store_true", help="print the result as JSON")
    _add_lift_options(g, "default: the studio's UFG_LIFT_* settings (10 cm over 1 s, 1 s hold, < 5 cm, < 15 deg)")
    g.set_defaults(func=cmd_grasp)

    lt = sub.add_parser("lift", help="lift test of stored grasp records (JSON files)")
    lt.add_argument("grasp", type=Path, nargs="+",
                    help="grasp JSON files (ufg sim grasp --out, or GraspRecord dicts); several are judged in parallel")
    _add_workers(lt, "for several files")
    _add_engine(lt)
    lt.add_argument("--json", action="store_true", help="print the result as JSON (one line per file for several)")
    _add_lift_options(lt, "default: the parameters the grasp was judged with (its lift_params), else the studio's "
                          "UFG_LIFT_* settings")  # fmt: skip
    lt.set_defaults(func=cmd_lift)

    rl = sub.add_parser(
        "relift",
        help="judge the database's stored grasps again with the lift test (after a simulator upgrade, or to audit "
        "a dataset); reports verdicts that changed, and stores them with --apply",
    )
    rl.add_argument("--hand", help="only this hand's grasps")
    rl.add_argument("--object", dest="obj", help="only grasps on this object")
    rl.add_argument("--status", help="only these statuses, comma-separated (default: all)")
    rl.add_argument("--id", type=int, action="append", default=[], dest="ids", help="only this grasp (repeat)")
    rl.add_argument("--limit", type=int, help="at most this many grasps (the oldest first)")
    _add_workers(rl, "")
    _add_engine(rl)
    rl.add_argument("--out", type=Path, help="write one JSON line per grasp here")
    rl.add_argument("--apply", action="store_true",
                    help="store the new lift result of every grasp whose verdict changed or that had none (audit "
                         "log: grasp.relift; statuses stay); default: report only")  # fmt: skip
    rl.add_argument("--json", action="store_true", help="print the summary as JSON")
    rl.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rl.add_argument("--db", metavar="URL", help="database URL (default: UFG_DATABASE_URL or the data dir's SQLite)")
    _add_lift_options(rl, "default: each grasp's own (the parameters it was judged with); a value given here "
                          "replaces it for every grasp")  # fmt: skip
    rl.set_defaults(func=cmd_relift)

    p.set_defaults(func=lambda args: _help(p))


#: The lift test's options (``ufg sim grasp``, ``lift``, ``relift``): flag, :class:`server.sim.lift.LiftParams` field,
#: help. Each given one replaces that field of the parameters the command starts from.
_LIFT_OPTIONS = (
    ("--height", "height_m", "lift height, m (0.10)"),
    ("--lift-duration", "lift_duration_s", "time the palm takes to rise, s (1)"),
    ("--hold-duration", "hold_duration_s", "time it then holds still, s (1)"),
    ("--max-translation", "max_translation_m", "pass limit: the object's translation relative to the palm, m (0.05)"),
    ("--max-rotation", "max_rotation_deg", "pass limit: the object's rotation relative to the palm, deg (15)"),
    ("--timestep", "timestep", "simulation timestep, s (the scene's, 0.002)"),
)


def _add_workers(p: argparse.ArgumentParser, when: str) -> None:
    """``--workers N``: lift tests run in parallel (checked by :func:`_workers`)."""
    p.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 8),
                   help=f"lift tests run in parallel{' ' + when if when else ''} (default: the CPU count, at most 8)")


def _add_engine(p: argparse.ArgumentParser) -> None:
    """``--engine local|ray`` and ``--ray-address``: the lift tests on a batch engine (:mod:`server.dataset.engine`)."""
    p.add_argument("--engine", default=None,
                   help="run the lift tests on the batch engine: local (--workers processes) or ray (the cluster); "
                        "default UFG_ENGINE, else this process's --workers threads")  # fmt: skip
    p.add_argument("--ray-address", default=None, help="with --engine ray: the cluster (default UFG_RAY_ADDRESS or auto)")


def _batch_engine(args: argparse.Namespace) -> Any:
    """The batch engine ``--engine`` / ``UFG_ENGINE`` names, or None (this process's threads)."""
    name = args.engine or os.environ.get("UFG_ENGINE")
    if not name:
        return None
    from server.dataset.engine import make_engine as make_batch_engine

    return make_batch_engine(name, workers=args.workers, address=args.ray_address)


def _workers(args: argparse.Namespace) -> None:
    """A ``--workers`` below 1 is a clear error (exit 2)."""
    if args.workers < 1:
        raise SimCliError(f"--workers must be >= 1, got {args.workers}")


def _add_lift_options(p: argparse.ArgumentParser, defaults: str) -> None:
    group = p.add_argument_group("lift test", defaults)
    for flag, name, text in _LIFT_OPTIONS:
        group.add_argument(flag, type=float, dest=f"lift_{name}", metavar="X", help=text)


def _lift_override(args: argparse.Namespace) -> dict[str, float]:
    """The lift parameters given on the command line, by :class:`server.sim.lift.LiftParams` field."""
    given = {name: getattr(args, f"lift_{name}") for _, name, _ in _LIFT_OPTIONS}
    return {name: value for name, value in given.items() if value is not None}


def _lift_params(args: argparse.Namespace, base: Any) -> Any:
    """``base`` (a ``LiftParams``) with the command line's lift options; a bad value is a clear error (exit 2)."""
    params = dataclasses.replace(base, **_lift_override(args))
    params.validate()
    return params


def _help(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def _vec3(text: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z numbers, got {text!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    return v


def _parse_pose(text: str) -> dict[str, Any]:
    from server.sim.grasps import BOOL_POSE_KEYS, POSE_KEYS

    out: dict[str, Any] = {}
    allowed = set(POSE_KEYS)
    for item in filter(None, (t.strip() for t in text.split(","))):
        if "=" not in item:
            raise SimCliError(f"--pose items are K=V, got {item!r}")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in allowed:
            raise SimCliError(f"unknown --pose key {k!r}: use {', '.join(sorted(allowed))}")
        try:
            out[k] = bool(int(float(v))) if k in BOOL_POSE_KEYS else float(v)
        except ValueError:
            raise SimCliError(f"--pose {k} must be a number, got {v!r}") from None
    return out


def _print(obj: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(obj))
        return
    for k, v in obj.items():
        print(f"{k}: {v}")


# ----------------------------------------------------------------------------------------------------- replay


def cmd_replay(args: argparse.Namespace) -> int:
    from server.pipeline import FramePipeline, PalmPlacement, summarize
    from server.sim.grasps import approach_pose
    from server.sim.scene import build_scene

    if args.substeps < 1:
        raise SimCliError("--substeps must be >= 1")
    if not (args.scale > 0):
        raise SimCliError("--scale must be > 0")
    if args.limit is not None and args.limit < 1:
        raise SimCliError(f"--limit must be >= 1 (got {args.limit}); leave it out to replay every frame")
    _workers(args)
    if not args.lift and _lift_override(args):
        raise SimCliError(f"the lift options ({', '.join(_lift_override(args))}) need --lift")
    lift_params = _lift_params(args, get_settings().lift_params()) if args.lift else None  # refused before any work
    rec = read_keypoints(args.keypoints, handedness=args.handedness)
    frames = rec.keypoints if args.limit is None else rec.keypoints[: args.limit]
    scene = build_scene(args.hand, args.obj, table=args.table)
    pipe = FramePipeline(scene, substeps=args.substeps, handedness=rec.handedness)
    if args.offset is not None:
        # anchor the first valid frame at the given position, facing the object like the scripted approach
        target_R, _ = approach_pose(scene)
        first = _first_valid(pipe, frames, rec.handedness)
        if first is not None:
            hR, hT = first
            pipe.placement = PalmPlacement.anchored(hR, hT, target_R, args.offset, scale=args.scale)
    elif args.scale != 1.0:
        first = _first_valid(pipe, frames, rec.handedness)
        if first is not None:
            pipe.anchor(*first, scale=args.scale)
    out = args.out.open("w", encoding="utf-8") if args.out else None
    results = []
    bar, closed = None, 0
    if not args.no_progress:
        # stderr: stdout keeps only the summary (one JSON line with --json)
        bar = tqdm(total=len(frames), unit="frame", file=sys.stderr, desc="replay", mininterval=0.5)
    t0 = time.perf_counter()
    try:
        for i, kp in enumerate(frames):
            if i in rec.errors:
                res = pipe.process(np.full((21, 3), np.nan), index=i)
                res.error = rec.errors[i]
            else:
                res = pipe.process(kp, index=i)
            results.append(res)
            if out is not None and not args.lift:  # with --lift, written once the lift verdicts are in
                out.write(json.dumps(res.to_dict(with_contacts=not args.no_contacts)) + "\n")
            if bar is not None:
                closed += bool(res.ok and res.force_closure)
                bar.set_postfix_str(f"{closed} in force closure", refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
            bar = None
        replay_s = time.perf_counter() - t0  # the per-frame pipeline's time; lift tests come on top
        lifted = _lift_frames(scene, results, lift_params, args) if lift_params is not None else {}
        if out is not None and args.lift:
            for res in results:
                line = res.to_dict(with_contacts=not args.no_contacts)
                if res.index in lifted:
                    line["lift"] = lifted[res.index].to_dict()
                out.write(json.dumps(line) + "\n")
    finally:
        if bar is not None:
            bar.close()
        if out is not None:
            out.close()
    summary = summarize(results, replay_s)
    d = {"hand": scene.hand.name, "object": scene.obj.name, **summary.to_dict()}
    if lift_params is not None:
        held = sorted(i for i, r in lifted.items() if r.passed)
        d["lift"] = {"tested": len(lifted), "held": len(held), "frames_held": held, "params": lift_params.to_dict(),
                     "time_s": round(time.perf_counter() - t0 - replay_s, 3)}  # fmt: skip
    if args.json:
        print(json.dumps(d))
    else:
        print(
            f"{d['frames']} frames ({d['valid_frames']} valid) of {scene.hand.name} on {scene.obj.name}: "
            f"{d['frames_in_contact']} in contact, {d['frames_in_force_closure']} in force closure, "
            + "".join(f"{n} on the {part}, " for part, n in d["frames_on_parts"].items())
            + f"max epsilon {d['max_epsilon']:.4f}, max penetration {d['max_penetration'] * 1000:.1f} mm; "
            f"{d['wall_time_s']:.2f} s ({d['frame_ms_p50']:.2f} ms/frame p50, {d['frame_ms_p99']:.2f} ms p99)"
        )
        if args.lift:
            spans = _spans(d["lift"]["frames_held"])
            print(f"lift test: {d['lift']['held']} of the {d['lift']['tested']} frames in force closure hold"
                  + (f" (frames {spans})" if spans else "") + f"; {d['lift']['time_s']:.2f} s")  # fmt: skip
        if args.out:
            print(f"per-frame results: {args.out}")
    return 0


def _lift_frames(scene: Any, results: list[Any], params: Any, args: argparse.Namespace) -> dict[int, Any]:
    """``--lift``: the lift test (``params``: the settings' criteria with the lift options) of every frame in force
    closure, from its state (annotation mode, as a capture there), on ``--workers`` threads with a progress bar; by
    frame index."""
    from server.sim.lift import lift_tests

    frames = [r for r in results if r.ok and r.force_closure and r.state is not None]
    out: dict[int, Any] = {}
    bar = None
    if not args.no_progress and frames:
        bar = tqdm(total=len(frames), unit="lift", file=sys.stderr, desc="lift tests", mininterval=0.5)
    try:
        step = max(16, 4 * args.workers)
        for start in range(0, len(frames), step):
            chunk = frames[start : start + step]
            for r, lift in zip(chunk, lift_tests(scene, [r.state for r in chunk], params, workers=args.workers),
                               strict=True):  # fmt: skip
                out[r.index] = lift
            if bar is not None:
                bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return out


def _spans(indices: list[int]) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"``."""
    spans: list[list[int]] = []
    for i in indices:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in spans)


def _first_valid(pipe: Any, frames: np.ndarray, handedness: str) -> tuple[np.ndarray, np.ndarray] | None:
    for kp in frames:
        try:
            rr = pipe.retargeter(kp, handedness)
        except UserError:
            continue
        return rr.palm_R[0], rr.palm_T[0]
    return None


# ------------------------------------------------------------------------------------------------------ grasp


def cmd_grasp(args: argparse.Namespace) -> int:
    from server.sim.capture import record_from_state
    from server.sim.grasps import (
        GraspOutcome,
        execute_grasp,
        find_power_grasp,
        judge,
        power_grasp,
        tabled_pose,
    )
    from server.sim.scene import build_scene

    params = _parse_pose(args.pose)
    lift_params = _lift_params(args, get_settings().lift_params())
    scene = build_scene(args.hand, args.obj, table=args.table)
    if args.save and scene.object_description.bundled:
        raise SimCliError(
            f"--save: {scene.obj.name} is a bundled object (its poses are in server/sim/grasps.py GRASP_TABLE); "
            "import a copy of it to keep a pose of its own"
        )
    t0 = time.perf_counter()
    if args.search:
        from server.sim.grasps import candidate_grasps

        candidates = [{**c, **params} for c in candidate_grasps(scene)]
        with tqdm(total=len(candidates), unit="pose", file=sys.stderr, desc="search", mininterval=0.5,
                  disable=args.no_progress) as bar:  # fmt: skip
            outcome = find_power_grasp(scene, candidates, progress=lambda n: bar.update(n - bar.n),
                                       lift_params=lift_params)  # fmt: skip
    else:
        grasp = power_grasp(scene, **{**tabled_pose(scene), **params})
        run = execute_grasp(scene, grasp)
        quality, lift = judge(scene, run, lift_params)
        outcome = GraspOutcome(grasp, run, quality, lift)
    wall = time.perf_counter() - t0
    q, lift = outcome.quality, outcome.lift
    result = {
        "hand": scene.hand.name,
        "object": scene.obj.name,
        "pose": outcome.grasp.params,
        "contacts": len(outcome.run.contacts),
        "fingers": outcome.run.fingers,
        "force_closure": bool(q.force_closure),
        "epsilon": float(q.epsilon),
        "torque_length": float(q.torque_length),
        "lift_passed": bool(lift.passed),
        "lift_translation_m": float(lift.translation_m),
        "lift_rotation_deg": float(lift.rotation_deg),
        "lift_reason": lift.reason,
        "time_s": wall,
    }
    if not outcome.run.contacts:
        pose = outcome.grasp.params
        result["note"] = (
            f"no finger touched {scene.obj.name}: the scripted power grasp closes around the axis of the object's "
            f"cross-section ({'its long horizontal axis, from above' if pose.get('overhead') else 'vertical'}; "
            f"radius {pose['radius']:.3f} m here, gap {pose['gap']:+.3f} m); it suits a part a hand can wrap (the "
            "bundled bottles, mugs, drills, spray bottles, flashlights; a lying handle). `--search` tries other "
            "poses; an upright object read lying on its side may need `ufg objects import --up-axis`; any other grasp "
            "is recorded by hand (`ufg replay`, the webcam page)"
        )
    if args.out:
        rec = record_from_state(
            scene,
            outcome.run.state,
            outcome.run.contacts,
            q,
            lift,
            source="scripted",
            meta={"scripted_pose": outcome.grasp.params},
        )
        args.out.write_text(json.dumps(rec.to_dict(), indent=1), encoding="utf-8")
        result["out"] = str(args.out)
    if args.save:
        if outcome.ok:
            from server.sim.grasps import pose_to_keep

            hand = scene.hand.name.removesuffix("_left")
            kept = pose_to_keep(outcome.grasp.params)
            set_scripted_grasp(scene.obj.name, hand, kept)
            result["saved"] = f"pose kept with {scene.obj.name} for {hand}: {kept}"
        else:
            result["saved"] = "nothing kept: the grasp does not hold (force closure and the lift test are needed)"
    _print(result, args.json)
    return 0 if outcome.ok else 1


# ------------------------------------------------------------------------------------------------------- lift


def _grasp_file(path: Path) -> dict[str, Any]:
    """A grasp record read from ``path`` for ``ufg sim lift``; a missing file, bad JSON or bad lift parameters are
    a clear error."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SimCliError(f"no grasp file at {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SimCliError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or "hand" not in doc or "object_name" not in doc:
        raise SimCliError(f"{path}: a grasp record needs 'hand' and 'object_name' (see ufg sim grasp --out)")
    own = doc.get("lift_params")
    if own is not None and not isinstance(own, dict):
        raise SimCliError(f"{path}: lift_params must be an object of lift parameters, got {own!r}")
    return doc


def cmd_lift(args: argparse.Namespace) -> int:
    """Each file's grasp put back into its scene and lift-tested with its own parameters (the settings' when it has
    none), the options replacing some; several files on ``--workers`` threads (:func:`server.sim.relift.rejudge`)."""
    from server.sim.lift import LiftParams
    from server.sim.relift import rejudge

    _workers(args)
    docs = [_grasp_file(path) for path in args.grasp]  # every file checked before any work
    override = _lift_override(args)
    unjudged = get_settings().lift_params()
    for path, doc in zip(args.grasp, docs, strict=True):
        try:
            _lift_params(args, LiftParams.of_record(doc, unjudged))
        except UserError as exc:
            raise SimCliError(f"{path}: {exc}") from None
        except (TypeError, ValueError):
            raise SimCliError(f"{path}: lift_params must be numbers by lift parameter, got {doc['lift_params']!r}") \
                from None
    records = [{**doc, "id": None} for doc in docs]  # a file is not a database grasp
    batch = _batch_engine(args)
    try:
        judged = rejudge(records, override, workers=args.workers, unjudged=unjudged, engine=batch)
    finally:
        if batch is not None:
            batch.close()
    for path, r in zip(args.grasp, judged, strict=True):
        if r.result is None:
            raise SimCliError(f"{path}: {r.error}")
    results = [r.result for r in judged if r.result is not None]  # all of them (checked above)
    if len(docs) == 1:
        r, res = judged[0], results[0]
        _print({"hand": r.hand, "object": r.object_name, **res.to_dict()}, args.json)
        return 0 if res.passed else 1
    for path, r, res in zip(args.grasp, judged, results, strict=True):
        if args.json:
            print(json.dumps({"file": str(path), "hand": r.hand, "object": r.object_name, **res.to_dict()}))
        else:
            verdict = "PASSED" if res.passed else f"FAILED ({res.reason})"
            print(f"{path}: {r.hand} on {r.object_name}: {verdict}; moved {res.translation_m * 100:.2f} cm, "
                  f"turned {res.rotation_deg:.1f} deg")  # fmt: skip
    passed = sum(res.passed for res in results)
    if not args.json:
        print(f"{len(judged)} grasps: {passed} pass, {len(judged) - passed} fail")
    return 0 if passed == len(judged) else 1


# ----------------------------------------------------------------------------------------------------- relift


def _stored_grasps(args: argparse.Namespace) -> tuple[Any, list[int]]:
    """The database engine and the ids of the grasps the filters select, oldest first."""
    from annotation_db import queries
    from annotation_db.models import Grasp

    if args.limit is not None and args.limit < 1:
        raise SimCliError(f"--limit must be >= 1, got {args.limit}")
    if args.ids and (args.hand or args.obj or args.status):
        raise SimCliError("--id picks grasps by id: leave out --hand, --object and --status")
    statuses = [s.strip() for s in args.status.split(",") if s.strip()] if args.status else None
    engine = make_engine(args.db)
    check_migrated(engine)
    with session_scope(engine, readonly=True) as s:
        if args.ids:
            ids = [g.id for g in queries.grasps_by_id(s, list(dict.fromkeys(args.ids)))]
        else:
            where = queries.grasp_filter(hand=args.hand, obj=args.obj, status=statuses)
            query = queries.joined_grasps([Grasp.id]).where(*where).order_by(Grasp.id.asc())
            ids = list(s.scalars(query.limit(args.limit) if args.limit else query))
    if not ids:
        what = ", ".join(f"{k} {v}" for k, v in (("hand", args.hand), ("object", args.obj),
                                                  ("status", args.status)) if v)  # fmt: skip
        raise SimCliError(f"no stored grasps match{' (' + what + ')' if what else ''}: nothing to judge",
                          code="no_grasps")  # fmt: skip
    return engine, ids


RELIFT_WINDOW = 500
"""Grasps read from the database (one short read-only transaction) and judged at a time: a large database is judged
in constant memory."""


def _windows(engine: Any, ids: list[int]):
    """The grasp records of ``ids``, :data:`RELIFT_WINDOW` at a time (in ``ids`` order; one query a window)."""
    from annotation_db import queries

    for start in range(0, len(ids), RELIFT_WINDOW):
        with session_scope(engine, readonly=True) as s:
            window = queries.grasps_by_id(s, ids[start : start + RELIFT_WINDOW])
            yield [queries.grasp_to_record(g) for g in window]


def cmd_relift(args: argparse.Namespace) -> int:
    from server.sim.relift import Rejudged, rejudge

    _workers(args)
    if args.out and not args.out.parent.is_dir():
        raise SimCliError(f"--out {args.out}: no folder {args.out.parent}")
    override = _lift_override(args)
    unjudged = get_settings().lift_params()  # a grasp never judged (imported) gets the studio's lift test
    engine, ids = _stored_grasps(args)
    bar = None
    if not args.no_progress:
        bar = tqdm(total=len(ids), unit="grasp", file=sys.stderr, desc="relift", mininterval=0.5)
    # counts only, and the grasps to name: a large database is judged in constant memory
    hands: Counter[str] = Counter()
    passed, failed, fresh = 0, 0, 0
    changed: list[Rejudged] = []
    broken: list[Rejudged] = []
    scenes: dict[tuple[str, str, bool], Any] = {}
    applied: list[int] = []  # --apply: the grasps whose new result was stored, and those changed meanwhile
    conflicts: list[int] = []
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        out = stack.enter_context(args.out.open("w", encoding="utf-8")) if args.out else None
        if bar is not None:
            stack.callback(bar.close)
        batch = _batch_engine(args)
        if batch is not None:
            stack.callback(batch.close)
        for records in _windows(engine, ids):
            window = rejudge(records, override, workers=args.workers, progress=bar.update if bar else None,
                             scenes=scenes, unjudged=unjudged, engine=batch)  # fmt: skip
            if args.apply:
                stored, stale = _store_verdicts(engine, window, override)
                applied += stored
                conflicts += stale
            for r in window:
                if out is not None:
                    out.write(json.dumps(r.to_dict()) + "\n")
                hands[r.hand] += 1
                if r.result is None:
                    broken.append(r)
                    continue
                passed += bool(r.result.passed)
                failed += not r.result.passed
                fresh += r.stored_passed is None
                if r.changed:
                    changed.append(r)
    wall = time.perf_counter() - t0
    tested = passed + failed
    summary = {
        "grasps": len(ids),
        "hands": dict(hands),
        "passed": passed,
        "failed": failed,
        "never_judged_before": fresh,
        "changed": [r.grasp_id for r in changed],
        "not_rebuilt": [r.grasp_id for r in broken],
        "workers": args.workers,
        "engine": batch.name if batch is not None else "threads",
        "time_s": round(wall, 3),
        "lift_tests_per_s": round(tested / wall, 2) if wall > 0 else None,
        "override": override,
    }
    if args.apply:
        summary["stored"] = applied
        summary["changed_meanwhile"] = conflicts
    if args.out:
        summary["out"] = str(args.out)
    if args.json:
        print(json.dumps(summary))
    else:
        per_hand = ", ".join(f"{h} {n}" for h, n in hands.items())
        print(f"re-judged {len(ids)} stored grasps ({per_hand}) in {wall:.1f} s ({summary['lift_tests_per_s']} lift "
              f"tests/s on {args.workers} workers): {passed} pass, {failed} fail; "
              f"{len(changed)} verdicts changed, {len(broken)} could not be rebuilt")
        for r in changed[:20]:
            before, now = ("passed", "FAILS") if r.stored_passed else ("failed", "passes")
            why = f" ({r.result.reason})" if r.result is not None and r.result.reason else ""
            print(f"  #{r.grasp_id} {r.hand} on {r.object_name} ({r.status}): {before}, now {now}{why}")
        for r in broken[:20]:
            print(f"  #{r.grasp_id} {r.hand} on {r.object_name} ({r.status}): {r.error}")
        if len(changed) > 20 or len(broken) > 20:
            print("  ... the whole list: --out FILE (one JSON line per grasp)")
        if args.apply:
            print(f"stored the new lift result of {len(applied)} grasps (audit log: grasp.relift; statuses unchanged)")
            if conflicts:
                shown = ", ".join(f"#{i}" for i in conflicts[:20]) + (" ..." if len(conflicts) > 20 else "")
                print(f"  not stored, changed while being judged (reviewed or edited meanwhile): {shown}; run relift "
                      "again for them")
        elif changed:
            print("nothing was stored: --apply stores the changed verdicts")
    return 1 if changed or broken or conflicts else 0


def _store_verdicts(engine: Any, window: list[Any], override: dict) -> tuple[list[int], list[int]]:
    """``--apply``: write back the new lift result of each judged grasp that has one worth storing
    (:attr:`server.sim.relift.Rejudged.to_store`), in one transaction, each compare-and-set on the row version it
    was read at. Returns the ids stored and those changed since they were read (left as they are)."""
    from annotation_db import queries

    todo = [r for r in window if r.to_store and r.grasp_id is not None and r.version is not None]
    stored: list[int] = []
    stale: list[int] = []
    if not todo:
        return stored, stale
    detail = {"by": "ufg sim relift --apply", "ufg": __version__, "mujoco": mujoco.__version__, "override": override}
    with session_scope(engine) as s:
        for r in todo:
            try:
                queries.store_lift_result(s, r.grasp_id, r.version, r.result.to_dict(), detail=detail)
            except (ConflictError, NotFoundError):
                stale.append(r.grasp_id)
                continue
            stored.append(r.grasp_id)
    return stored, stale


if __name__ == "__main__":  # pragma: no cover
    from server.cli import main

    sys.exit(main(["sim", *sys.argv[1:]]))
