"""``ufg k2j``: keypoint file -> joint angles (JSON lines), and ``ufg k2j --demo``.

Output, one JSON object per line and per input frame, in frame order::

    {"frame": 0, "angles": {"thumb_cmc_abd": 0.12, ...}, "palm": {"pos": [x, y, z], "quat_wxyz": [w, x, y, z],
     "size": 0.097}}
    {"frame": 7, "error": "frame 7: no hand detected"}

Angles in radians (names and order: ``server.human.HUMAN_JOINT_NAMES``); palm pose in the file's frame, metres
(for a left hand: of the mirrored keypoints, as K2J states). A bad frame does not stop the run; a file that cannot be
read exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import TextIO

import numpy as np

from server.errors import UserError
from server.human.io import read_keypoints
from server.human.k2j import HUMAN_JOINT_NAMES, k2j, k2j_frames, rotation_to_quat_wxyz
from server.human.keypoints import handedness_score
from server.human.metrics import joint_angle_error
from server.human.model import forward_kinematics

DEMO_ANGLES_DEG = np.array(
    [
        -20.0, 30.0, 20.0, 15.0,  # thumb: CMC abd, CMC flex, MCP, IP
        5.0, 40.0, 50.0, 25.0,  # index
        0.0, 45.0, 55.0, 25.0,  # middle
        3.0, 50.0, 55.0, 25.0,  # ring
        5.0, 55.0, 50.0, 20.0,  # little
    ]
)  # fmt: skip
"""The demo's built-in synthetic pose: a cylindrical (power) grasp, degrees."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "k2j",
        help="keypoints -> the 20 human joint angles + palm pose (JSON lines)",
        description=(
            "K2J: read a keypoint file (.npy T x 21 x 3 metres, our keypoint JSON, or MediaPipe Tasks JSON) and "
            "write one JSON line per frame: {frame, angles {name: rad}, palm {pos, quat_wxyz, size}} or "
            "{frame, error}. Bad frames are reported and skipped; an unreadable file exits 2."
        ),
    )
    p.add_argument("file", nargs="?", type=Path, help="keypoint file (.npy, keypoint JSON, MediaPipe JSON)")
    p.add_argument("--out", "-o", type=Path, default=None, help="write the JSON lines here (default: stdout)")
    p.add_argument(
        "--handedness", choices=("right", "left", "auto"), default=None,
        help="override the file's handedness; 'auto' decides from the hand's geometry (MediaPipe labels are "
        "unreliable; .npy files default to right)",
    )  # fmt: skip
    p.add_argument(
        "--demo", action="store_true", help="run K2J on a built-in synthetic pose and print the angles"
    )
    p.set_defaults(func=run_k2j)


def run_k2j(args: argparse.Namespace) -> int:
    if args.demo:
        return run_demo(sys.stdout)
    if args.file is None:
        raise UserError("ufg k2j needs a keypoint FILE (or --demo)", code="usage")
    choice = args.handedness
    rec = read_keypoints(args.file, handedness=None if choice in (None, "auto") else choice)
    hand = rec.handedness
    score = handedness_score(rec.keypoints)
    looks = None
    if np.isfinite(score).any():
        median = float(np.nanmedian(score))
        looks = "right" if median >= 0.0 else "left"
        if choice == "auto":
            hand = looks
        elif looks != hand and abs(median) > 0.05:
            print(
                f"ufg k2j: warning: the keypoints look like a {looks} hand but are read as {hand} "
                f"(from {'--handedness' if choice else 'the file'}); pass --handedness {looks} if that is wrong",
                file=sys.stderr,
            )
    result, valid, errors = k2j_frames(rec.keypoints, hand)
    errors.update(rec.errors)  # the reader's reason ("no hand detected") beats the validator's ("NaN")
    quats = rotation_to_quat_wxyz(result.palm_R) if result.n_frames else np.zeros((0, 4))
    row_of = {int(f): k for k, f in enumerate(valid)}
    target = args.out if args.out is not None and str(args.out) != "-" else None
    try:
        sink = open(target, "w", encoding="utf-8") if target else nullcontext(sys.stdout)  # noqa: SIM115
    except OSError as exc:
        raise UserError(f"cannot write {target}: {exc.strerror or exc}", code="bad_output") from None
    with sink as out:
        for i in range(rec.n_frames):
            k = row_of.get(i)
            if k is None:
                line = {"frame": i, "error": errors.get(i, f"frame {i}: rejected")}
            else:
                line = {
                    "frame": i,
                    "angles": {n: round(float(a), 7) for n, a in zip(HUMAN_JOINT_NAMES, result.angles[k])},
                    "palm": {
                        "pos": [round(float(v), 7) for v in result.palm_T[k]],
                        "quat_wxyz": [round(float(v), 7) for v in quats[k]],
                        "size": round(float(result.palm_size[k]), 7),
                    },
                }
            out.write(json.dumps(line) + "\n")
    n_ok = len(valid)
    dest = f" -> {target}" if target else ""
    mirrored = " (mirrored into the right-hand convention)" if result.mirrored else ""
    print(
        f"ufg k2j: {rec.n_frames} frames from {rec.source} file {args.file}: {n_ok} converted, "
        f"{rec.n_frames - n_ok} rejected; handedness {hand}{mirrored}{dest}",
        file=sys.stderr,
    )
    if n_ok == 0:
        first = next(iter(sorted(errors.items())), (0, "no frames"))[1]
        raise UserError(
            f"no frame of {args.file} could be converted (first: {first})", code="no_valid_frames"
        )
    return 0


def run_demo(out: TextIO) -> int:
    """Synthetic pose -> FK keypoints -> K2J; prints the recovered angles next to the true ones."""
    true = np.radians(DEMO_ANGLES_DEG)
    c, s = np.cos(0.3), np.sin(0.3)
    palm_R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    palm_T = np.array([0.05, -0.02, 0.40])
    kp = forward_kinematics(true, palm_R, palm_T, 0.095)[0]
    res = k2j(kp, "right")
    got = res.angles[0]
    out.write("K2J demo: a synthetic power-grasp pose -> biomimetic FK (21 keypoints, palm 9.5 cm) -> K2J\n")
    out.write(f"{'joint':<18} {'true deg':>9} {'K2J deg':>9}\n")
    rows = zip(HUMAN_JOINT_NAMES, np.degrees(true), np.degrees(got))
    out.writelines(f"{name:<18} {t:9.2f} {g:9.2f}\n" for name, t, g in rows)
    q = rotation_to_quat_wxyz(res.palm_R[0])
    out.write(
        f"palm centre (m): {np.round(res.palm_T[0], 4).tolist()}  quat wxyz: {np.round(q, 4).tolist()}\n"
    )
    out.write(
        f"palm size (m): {res.palm_size[0]:.4f}   E = {np.degrees(joint_angle_error(got, true)):.2e} deg\n"
    )
    return 0
