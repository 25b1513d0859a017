"""``ufg calibrate ...`` and ``ufg retarget``: record, fit, check, show and activate JAM calibrations; retarget
keypoint files.

``ufg retarget FILE --hand NAME [--out FILE]`` writes JSON lines, one per keypoint frame:
``{"frame": t, "joints": {name: rad}, "actuators": {name: value}, "residual": rad}``; a frame K2J rejects gives
``{"frame": t, "error": "..."}`` and the run goes on; ``--palm`` adds ``"palm": {"pos", "quat_wxyz"}`` (the human
palm frame in the keypoints' frame). The hand's active calibration is used unless ``--calibration`` says otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from server.core.config import get_settings
from server.errors import UserError
from server.human.io import read_keypoints
from server.human.k2j import rotation_to_quat_wxyz
from server.retarget.auto import AutoOptions, auto_calibrate, options_for
from server.retarget.calibration import (
    Calibration,
    FingerFit,
    calibration_hand,
    check_calibration,
    evaluate_calibration,
    fit_calibration,
)
from server.retarget.errors import RetargetError
from server.retarget.mapping import JointMapping
from server.retarget.retargeter import Retargeter
from server.retarget.samples import read_samples

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).


# -- helpers ---------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _calibrations():
    """The studio's calibrations (``server.studio.calibrations.CalibrationBook`` on the settings' database, the
    arrays in its file store), legacy calibration files adopted first (once): what ``ufg calibrate`` reads and
    writes, the same rows the REST API and the live sessions use."""
    from server.studio.calibrations import CalibrationBook, adopt_legacy_files
    from server.studio.core import prepare_database

    settings = get_settings()
    engine = prepare_database(settings)
    try:
        book = CalibrationBook.for_settings(engine, settings)
        adopt_legacy_files(book)
        yield book
    finally:
        engine.dispose()


def _load_hand(name: str):
    from server.robots import load_hand

    return load_hand(name)


def load_keypoint_file(path: str | Path, handedness: str | None = None) -> tuple[np.ndarray, str, dict[int, str]]:
    """Keypoints ``(T, 21, 3)`` metres (NaN rows for frames with no hand), handedness, per-frame errors.

    Any format ``server.human.io.read_keypoints`` reads (``.npy``, keypoint JSON, MediaPipe Tasks JSON);
    ``handedness`` overrides the file's.
    """
    recording = read_keypoints(path, handedness=handedness)
    return recording.keypoints, recording.handedness, dict(recording.errors)


def _calibration_for(desc: Any, which: str):
    """``"active"`` (default): the database's active one; ``"default"``/``"0"``: none; ``N``: that version; a path."""
    if which in ("default", "0", "none"):
        return None
    if which == "active" or which.isdigit():
        with _calibrations() as book:
            hand = calibration_hand(desc)
            calib = book.active(hand) if which == "active" else book.load(hand, int(which))
    else:
        path = Path(which)
        if not path.is_file():
            raise RetargetError(f"--calibration {which!r}: not 'active', 'default', a version number or a file",
                                code="calibration")
        calib = Calibration.from_json(path.read_text())
    if calib is not None:
        for w in check_calibration(calib, desc):
            print(f"ufg: warning: {w}", file=sys.stderr)
    return calib


def _store_name(hand: str) -> str:
    """The calibration store name for a hand name: a mirrored variant shares its source hand's calibrations."""
    try:
        return calibration_hand(_load_hand(hand))
    except UserError:
        return hand


def _roles_if_unmapped(desc: Any):
    """Measured joint roles for fingers with no mapping block (imported hands); None when all are mapped."""
    missing = [f for f in desc.fingers if f not in (desc.mapping or {})]
    if not missing:
        return None
    try:
        from server.sim.fk import joint_roles

        return joint_roles(desc)
    except UserError:
        return None


def _fmt(x: float | None, unit: str, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f} {unit}"


def _print_calibration(calib, out=None) -> None:
    out = out or sys.stdout
    print(f"hand {calib.hand}  calibration v{calib.version}  samples {calib.sample_count}  "
          f"created {calib.created_at or '-'}  author {calib.author or '-'}", file=out)
    if calib.fingertips:
        print(f"fit with fingertip consistency, weight {calib.weight:g} rad^2/mm^2"
              + (f", human->robot scale {calib.tip_scale:.3f}" if calib.tip_scale else ""), file=out)
    print(f"{'finger':8} {'samples':>7} {'joint RMS':>12} {'joint max':>12} {'tip mean':>11} {'tip max':>11}  limits",
          file=out)
    for f, r in calib.residuals.items():
        print(f"{f:8} {r.samples:7d} {_fmt(r.joint_rms, 'rad'):>12} {_fmt(r.joint_max, 'rad'):>12} "
              f"{_fmt(r.fingertip_mm, 'mm', 2):>11} {_fmt(r.fingertip_max_mm, 'mm', 2):>11}  "
              f"{'active' if r.limits_active else '-'}", file=out)
    for f, block in calib.blocks.items():
        print(f"[{f}] human {block.human}", file=out)
        for name, row, b in zip(block.robot, block.W, block.b):
            print(f"  {name:28} = " + " ".join(f"{w:+.4f}" for w in row) + f"  {b:+.4f}", file=out)


# -- handlers --------------------------------------------------------------------------------------------------------
def cmd_fit(args: argparse.Namespace) -> int:
    desc = _load_hand(args.hand)
    samples = read_samples(args.samples, handedness=args.handedness)
    if samples.hand and samples.hand != desc.name:
        print(f"ufg: warning: samples were recorded for {samples.hand!r}, fitting {desc.name!r}", file=sys.stderr)
    tip_fk = tip_jac = None
    try:
        from server.sim.fk import RobotFK

        robot_fk = RobotFK(desc)
        tip_fk, tip_jac = robot_fk.tip_fk, robot_fk.tip_fk_jac
    except UserError as exc:
        if args.fingertips:
            raise
        print(f"ufg: warning: no robot FK for fingertip errors ({exc})", file=sys.stderr)
    fingers = args.fingers.split(",") if args.fingers else None
    calib = fit_calibration(
        desc, samples, fingertips=args.fingertips, weight=args.weight, tip_fk=tip_fk, tip_jac=tip_jac,
        regularization=args.regularize, fingers=fingers, human_palm_size=args.human_palm_size,
        author=args.author, note=args.note,
    )
    if not args.no_save:
        with _calibrations() as book:
            book.save(calib, activate=args.activate)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(calib.to_json())
    if args.json:
        print(calib.to_json(), end="")
    else:
        _print_calibration(calib)
        if not args.no_save:
            state = "active" if args.activate else f"not active (ufg calibrate activate {calib.hand} {calib.version})"
            print(f"saved as {calib.hand} v{calib.version}, {state}")
    return 0


def _print_auto_report(report, out=None) -> None:
    out = out or sys.stdout
    print(f"auto-calibration of {report.hand}: {report.model_postures} model postures + {report.recording_frames} "
          f"recorded frames (seed {report.seed}); {report.heldout_frames} held-out frames", file=out)
    print("thumb reach on the model's pinches (hand sizes): "
          + ", ".join(f"{f} {d:.3f}" for f, d in report.thumb_reach.items()), file=out)
    own = {k: v for k, v in report.options.items() if getattr(AutoOptions(), k, v) != v}
    print("options: " + (", ".join(f"{k}={v}" for k, v in own.items()) + " (the hand's row of HAND_OPTIONS and "
          "what was set here)" if own else "the defaults"), file=out)
    if report.baseline is None or report.fitted is None:
        print("(no recording: give --keypoints FILE to measure the fit on held-out real frames)", file=out)
        return
    b, a = report.baseline, report.fitted
    print("held-out fidelity, default -> auto (hand sizes):", file=out)
    print(f"  {'finger':8} {'thumb-finger error':>20}", file=out)
    for f in a.per_finger_error:
        print(f"  {f:8} {b.per_finger_error[f]:9.3f} -> {a.per_finger_error[f]:.3f}", file=out)
    print(f"  mean {b.thumb_finger_error:.3f} -> {a.thumb_finger_error:.3f}, p90 {b.thumb_finger_error_p90:.3f} -> "
          f"{a.thumb_finger_error_p90:.3f}; inter-finger angle {b.inter_finger_angle_error:.1f} -> "
          f"{a.inter_finger_angle_error:.1f} deg; closure correlation {_fmt(b.closure_correlation, '', 3)}-> "
          f"{_fmt(a.closure_correlation, '', 3)}", file=out)
    if a.pinch_frames:
        print(f"  pinch frames ({a.pinch_frames}): human thumb-index {a.pinch_human:.3f}, robot "
              f"{b.pinch_robot:.3f} -> {a.pinch_robot:.3f}; closest approach {b.min_thumb_index:.3f} -> "
              f"{a.min_thumb_index:.3f}", file=out)


def cmd_auto(args: argparse.Namespace) -> int:
    from server.sim.fk import RobotFK

    if args.seed < 0:
        raise RetargetError(f"--seed must be >= 0, got {args.seed}", code="bad_option")
    if not 0.0 <= args.heldout < 1.0:
        raise RetargetError(f"--heldout must be in [0, 1), got {args.heldout}", code="bad_option")
    if args.max_frames is not None and args.max_frames < 1:
        raise RetargetError(f"--max-frames must be >= 1, got {args.max_frames}", code="bad_option")
    desc = _load_hand(args.hand)
    kp = None
    handedness = "right"
    if args.keypoints:
        kp, handedness, _ = load_keypoint_file(args.keypoints, args.handedness)
    options = options_for(desc.name, {"seed": args.seed, "heldout": args.heldout, "max_frames": args.max_frames})
    bar = None
    progress = None
    if not args.no_progress:
        bar = tqdm(unit="posture", file=sys.stderr, desc=f"auto {desc.name}", mininterval=0.5)

        def progress(done: int, total: int, what: str) -> None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        calib, report = auto_calibrate(desc, RobotFK(desc), kp, handedness, options, progress,
                                       author=args.author, note=args.note)
    finally:
        if bar is not None:
            bar.close()
    if not args.no_save:
        with _calibrations() as book:
            book.save(calib, activate=args.activate)
    if args.json:
        print(json.dumps({"calibration": calib.to_dict(), "report": report.to_dict()}, indent=1))
        return 0
    _print_calibration(calib)
    _print_auto_report(report)
    if not args.no_save:
        state = "active" if args.activate else f"not active (ufg calibrate activate {calib.hand} {calib.version})"
        print(f"saved as {calib.hand} v{calib.version}, {state}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    desc = _load_hand(args.hand)
    samples = read_samples(args.samples, handedness=args.handedness)
    calib = _calibration_for(desc, args.calibration)
    tip_fk = None
    try:
        from server.sim.fk import RobotFK

        tip_fk = RobotFK(desc).tip_fk
    except UserError as exc:
        print(f"ufg: warning: no robot FK for fingertip errors ({exc})", file=sys.stderr)
    report: dict[str, FingerFit] = evaluate_calibration(desc, samples, calib, tip_fk, args.human_palm_size)
    version = calib.version if calib is not None else 0
    if args.json:
        print(json.dumps({"hand": desc.name, "calibration_version": version, "samples": len(samples),
                          "residuals": {f: asdict(r) for f, r in report.items()}}, indent=1))
        return 0
    print(f"hand {desc.name}: calibration v{version} on {len(samples)} samples from {args.samples}")
    print(f"{'finger':8} {'samples':>7} {'joint RMS':>12} {'joint max':>12} {'tip mean':>11} {'tip max':>11}  at limit")
    for f, r in report.items():
        print(f"{f:8} {r.samples:7d} {_fmt(r.joint_rms, 'rad'):>12} {_fmt(r.joint_max, 'rad'):>12} "
              f"{_fmt(r.fingertip_mm, 'mm', 2):>11} {_fmt(r.fingertip_max_mm, 'mm', 2):>11}  "
              f"{'yes' if r.limits_active else '-'}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    hand = _store_name(args.hand)
    with _calibrations() as book:
        versions = book.versions(hand)
        active = book.active_version(hand)
        version = active if args.version is None else args.version
        shown = book.load(hand, version) if version else None
    if args.json:
        payload: dict[str, Any] = {"hand": hand, "versions": versions, "active": active}
        if shown is not None:
            payload["calibration"] = shown.to_dict()
        print(json.dumps(payload, indent=1))
        return 0
    print(f"hand {hand}: versions {versions or 'none'}; active: {'v' + str(active) if active else 'default (v0)'}")
    if shown is not None:
        _print_calibration(shown)
    else:
        desc = _load_hand(args.hand)
        jam = JointMapping.from_description(desc, roles=_roles_if_unmapped(desc))
        print("default mapping (hand description" + (", derived blocks" if not desc.mapping else "") + "):")
        for f, block in jam.blocks.items():
            print(f"[{f}] human {block.human}")
            for name, row, b in zip(block.robot, block.W, block.b):
                print(f"  {name:28} = " + " ".join(f"{w:+.4f}" for w in row) + f"  {b:+.4f}")
    return 0


def cmd_activate(args: argparse.Namespace) -> int:
    hand = _store_name(args.hand)
    if args.version < 0:
        raise RetargetError("calibration versions are >= 0", code="calibration")
    with _calibrations() as book:
        version = book.activate(hand, args.version)
    print(f"{hand}: active calibration is now " + (f"v{version}" if version else "the default mapping (v0)"))
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from server.retarget.record import prompt_targets, read_targets, record_samples

    desc = _load_hand(args.hand)
    kp, handedness, file_errors = load_keypoint_file(args.keypoints, args.handedness)
    if args.targets:
        targets = read_targets(args.targets)
    else:
        if not args.frames:
            raise RetargetError("give --targets FILE, or --frames 10,250,... to be prompted for robot postures")
        try:
            frames = [int(f) for f in args.frames.split(",") if f.strip()]
        except ValueError:
            raise RetargetError(f"--frames {args.frames!r}: a comma-separated list of frame numbers") from None
        targets = prompt_targets(frames, desc.joint_names, degrees=args.degrees)
    for t in targets:
        if t.frame in file_errors:
            raise RetargetError(f"target frame {t.frame} has no usable hand in {args.keypoints}: {file_errors[t.frame]}",
                                code="nan")
    samples = record_samples(kp, targets, desc.joint_names, handedness=handedness, window=args.window, hand=desc.name)
    samples.check_against(desc.joint_names, desc.limits, desc.name)
    samples.write(args.out)
    print(f"wrote {len(samples)} samples for {desc.name} to {args.out}")
    return 0


def cmd_retarget(args: argparse.Namespace) -> int:
    desc = _load_hand(args.hand)
    kp, handedness, file_errors = load_keypoint_file(args.file, args.handedness)
    calib = _calibration_for(desc, args.calibration)
    from server.sim import fk  # the MuJoCo joint roles an imported hand's unmapped fingers need

    retargeter = Retargeter.for_hand(desc, calibration=calib, on_mismatch=args.on_mismatch, kinematics=fk)
    result, valid, errors = retargeter.retarget_frames(kp, handedness)
    quats = rotation_to_quat_wxyz(result.palm_R) if args.palm else None
    row_of = {int(t): k for k, t in enumerate(valid)}
    try:
        with open(args.out, "w") if args.out else contextlib.nullcontext(sys.stdout) as out:
            for t in range(kp.shape[0]):
                if t in row_of:
                    k = row_of[t]
                    line = {"frame": t, **result.frame(k)}
                    if quats is not None:
                        line["palm"] = {"pos": result.palm_T[k].tolist(), "quat_wxyz": quats[k].tolist()}
                else:
                    line = {"frame": t, "error": file_errors.get(t) or errors.get(t, "invalid frame")}
                out.write(json.dumps(line) + "\n")
            out.flush()
    except BrokenPipeError:  # `ufg retarget ... | head`: the reader has all it wants
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - stays open so the interpreter's final flush is quiet
        return 0
    version = getattr(calib, "version", 0) if calib is not None else 0
    print(f"retargeted {len(valid)}/{kp.shape[0]} frames to {desc.name} (calibration v{version})"
          + (f"; {len(errors)} invalid frames" if errors else "")
          + (f"; wrote {args.out}" if args.out else ""), file=sys.stderr)
    return 0


# -- registration ----------------------------------------------------------------------------------------------------
def register(subparsers: argparse._SubParsersAction) -> None:
    cal = subparsers.add_parser("calibrate", help="fit, show and activate JAM calibrations (W, b per finger)")
    csub = cal.add_subparsers(dest="calibrate_command", metavar="ACTION")
    cal.set_defaults(func=lambda a: (cal.print_help(), 2)[1])

    fit = csub.add_parser("fit", help="fit W and b per finger from paired samples (saved as the next version)")
    fit.add_argument("hand")
    fit.add_argument("samples", help="samples file (.json or .csv, see docs/calibration.md)")
    fit.add_argument("--fingertips", action="store_true", help="add the fingertip-position consistency term")
    fit.add_argument("--weight", type=float, default=1e-3, help="fingertip weight, rad^2 per mm^2 (default 1e-3)")
    fit.add_argument("--regularize", type=float, default=0.0,
                     help="ridge towards the current mapping, for samples that do not move every human joint")
    fit.add_argument("--fingers", help="comma-separated fingers to fit (default: every finger the samples set)")
    fit.add_argument("--human-palm-size", type=float, default=None,
                     help="human wrist-to-middle-MCP length in metres when the samples have no keypoints")
    fit.add_argument("--handedness", choices=("right", "left"), default=None)
    fit.add_argument("--author", default="")
    fit.add_argument("--note", default="")
    fit.add_argument("--out", help="also write the calibration JSON here")
    fit.add_argument("--activate", action="store_true", help="make the new version the active one")
    fit.add_argument("--no-save", action="store_true", help="do not add a version to the calibration store")
    fit.add_argument("--json", action="store_true", help="print the calibration as JSON")
    fit.set_defaults(func=cmd_fit)

    auto = csub.add_parser("auto", help="fit W and b from fingertip geometry, no person needed (model postures + "
                                        "an optional recording)")
    auto.add_argument("hand")
    auto.add_argument("--keypoints", help="a real recording (.npy, keypoint JSON, MediaPipe JSON): its training split "
                                          "joins the model's postures, the held-out split measures the fit")
    auto.add_argument("--seed", type=int, default=0, help="seed of the posture jitter and the frame split (default 0)")
    auto.add_argument("--heldout", type=float, default=0.3, help="share of recorded frames held out (default 0.3)")
    auto.add_argument("--max-frames", type=int, default=None, help="use at most this many recorded training frames")
    auto.add_argument("--handedness", choices=("right", "left"), default=None)
    auto.add_argument("--author", default="")
    auto.add_argument("--note", default="")
    auto.add_argument("--activate", action="store_true", help="make the new version the active one")
    auto.add_argument("--no-save", action="store_true", help="do not add a version to the calibration store")
    auto.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    auto.add_argument("--json", action="store_true", help="print the calibration and the report as JSON")
    auto.set_defaults(func=cmd_auto)

    chk = csub.add_parser("check", help="evaluate a calibration on a samples file (e.g. held-out postures)")
    chk.add_argument("hand")
    chk.add_argument("samples")
    chk.add_argument("--calibration", default="active", help="'active' (default), 'default', a version, or a file")
    chk.add_argument("--human-palm-size", type=float, default=None)
    chk.add_argument("--handedness", choices=("right", "left"), default=None)
    chk.add_argument("--json", action="store_true")
    chk.set_defaults(func=cmd_check)

    show = csub.add_parser("show", help="list a hand's calibrations and show the active (or a given) one")
    show.add_argument("hand")
    show.add_argument("--version", type=int, default=None)
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_show)

    act = csub.add_parser("activate", help="make a calibration version active (0 = the default mapping)")
    act.add_argument("hand")
    act.add_argument("version", type=int)
    act.set_defaults(func=cmd_activate)

    rec = csub.add_parser("record", help="pair keypoint frames with robot joint targets into a samples file")
    rec.add_argument("--hand", required=True)
    rec.add_argument("--keypoints", required=True, help="keypoint recording (.npy, keypoint JSON, MediaPipe JSON)")
    rec.add_argument("--targets", help="robot targets per frame (.json or .csv); without it you are prompted")
    rec.add_argument("--frames", help="frames to prompt for, comma-separated (with no --targets)")
    rec.add_argument("--degrees", action="store_true", help="prompted values are in degrees")
    rec.add_argument("--window", type=int, default=1, help="average this many frames around each target (odd)")
    rec.add_argument("--handedness", choices=("right", "left"), default=None)
    rec.add_argument("--out", required=True)
    rec.set_defaults(func=cmd_record)

    ret = subparsers.add_parser("retarget", help="retarget a keypoint file to a robot hand (JSON lines per frame)")
    ret.add_argument("file", help="keypoints (T, 21, 3) metres: .npy, keypoint JSON or MediaPipe Tasks JSON")
    ret.add_argument("--hand", required=True)
    ret.add_argument("--out", help="output file (default: stdout)")
    ret.add_argument("--handedness", choices=("right", "left"), default=None, help="default: the file's, else right")
    ret.add_argument("--on-mismatch", choices=("error", "mirror"), default="error",
                     help="a left human hand on a right robot hand (or vice versa): fail, or drive it mirrored")
    ret.add_argument("--calibration", default="active", help="'active' (default), 'default', a version, or a file")
    ret.add_argument("--palm", action="store_true",
                     help="add the human palm pose per frame (pos metres, quat_wxyz, in the keypoints' frame)")
    ret.set_defaults(func=cmd_retarget)
