"""Benchmark: retargeting fidelity (fingertip geometry against the human) and time per frame, per hand.

For each bundled hand (inspire, shadow, hnu) and one imported real hand (``../shared/data/hands``, the Allegro by
default), on the 621 recorded frames: the hand is auto-calibrated (``server.retarget.auto``: the model's postures
plus the recording's training split) with its own options (``options_for``: its row of ``HAND_OPTIONS``, or
``IMPORTED_OPTIONS``; ``--options`` on top) and these mappings are measured on the same frames, the default mapping
being the baseline of every line:

* ``default``: the hand's own JAM (the baseline);
* ``auto``: JAM with the auto-calibrated ``W``, ``b``;
* ``auto+refine``: the same followed by the per-frame fingertip refinement (``server.retarget.refine``: at most
  2 Levenberg-Marquardt steps, each kept only if it lowers the objective) with its pinch closure;
* ``auto+refine/no-closure``: the refinement matching the human's thumb-finger distances literally;
* ``auto/generic-options``: for a hand whose options differ from the defaults, the JAM fitted with the defaults.

Per mapping a ``targets missed`` line lists the targets of issue #32 it misses (mean, pinch gap, Shadow's closest
approach, closure correlation, time), the default mapping's misses as its baseline.

Lines per hand and mapping: ``thumb-finger error`` mean and p90, ``pinch thumb-index gap`` (the human's pinch
frames), ``min thumb-index``, ``inter-finger angle error``, ``closure correlation``; per hand ``auto JAM time per
frame`` (JAM + RTJ on single frames from K2J angles) and ``refinement time per frame`` (JAM + the refinement on
single frames, as a live session calls it), whose baseline is the previous refinement (3 plain damped steps of the
per-term residual, ``server.retarget.auto.damped_steps``) timed interleaved with it in the same run, best of
``--repeats`` passes. Held-out figures (frames the fit did not see: the stratified split of
``server.retarget.auto.recording_split``) ride along as ``heldout``. The fingertips are computed here with the hand's MuJoCo model and its fingertip sites
(``mj_kinematics`` on ``J u``, the joints the actuators really command), independently of the retargeter's solver.

Run: ``.venv/bin/python bench/fidelity.py [--hands inspire,shadow] [--frames N] [--imported allegro_hand_menagerie]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from _report import emit

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from server.human.k2j import k2j
from server.human.model import SEGMENT_LENGTHS
from server.retarget import AutoOptions, FingertipRefiner, Retargeter, auto_calibrate, fidelity, human_tips
from server.retarget.auto import (
    HAND_OPTIONS,
    IMPORTED_OPTIONS,
    TipObjective,
    _finger_actuators,
    damped_steps,
    options_for,
    recording_split,
)
from server.retarget.mapping import FINGERS
from server.sim.fk import RobotFK

SHARED = Path(os.environ.get("UFG_SHARED_DATA", REPO.parent / "shared" / "data"))
FRAMES = SHARED / "human" / "recorded_keypoints" / "human_joint_right.npy"
IMPORTED = {"allegro_hand_menagerie": "right_hand.xml", "shadow_hand_menagerie": "right_hand.xml"}
TARGETS = {
    "shadow": {"mean": 0.10, "pinch": 0.05, "min": 0.10},
    "inspire": {"mean": 0.15, "pinch": 0.08},
    "hnu": {"mean": 0.15, "pinch": 0.08},
}
BASELINE = "default mapping (hand description / derived), same frames"


class ModelTips:
    """Fingertips in the palm frame, hand sizes, straight from MuJoCo (not ``server.retarget``'s FK)."""

    def __init__(self, desc) -> None:
        from server.robots import compile_hand

        self.m = compile_hand(desc)
        self.d = mujoco.MjData(self.m)
        self.adr = [int(self.m.jnt_qposadr[self.m.joint(n).id]) for n in desc.joint_names]
        self.fingers = list(desc.fingers)
        self.tips = [(s.tip_kind, self.m.site(s.tip).id if s.tip_kind == "site" else self.m.body(s.tip).id)
                     for s in desc.fingers.values()]
        self.palm = self.m.body(desc.palm.body).id
        self.off = np.asarray(desc.palm.pos, dtype=float)
        q = np.asarray(desc.palm.quat_wxyz, dtype=float)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q / np.linalg.norm(q))
        self.rot = R.reshape(3, 3)
        self.flip = desc.handedness == "left"
        mujoco.mj_kinematics(self.m, self.d)
        finger = "middle" if "middle" in desc.fingers else "index"
        anchor = self.d.xanchor[self.m.joint(desc.fingers[finger].joints[0]).id]
        self.size = float(np.linalg.norm(anchor - self.d.xpos[self.palm]))  # palm base -> middle base
        kind, i = self.tips[self.fingers.index(finger)]
        length = float(np.linalg.norm((self.d.site_xpos[i] if kind == "site" else self.d.xpos[i]) - anchor))
        if self.size < 0.3 * length:  # a palm body at the knuckles (Allegro): a human hand with this middle finger
            self.size = length / float(np.sum(SEGMENT_LENGTHS[FINGERS.index(finger)]))

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        out = np.empty((theta.shape[0], len(self.tips), 3))
        for t, row in enumerate(theta):
            self.d.qpos[:] = self.m.qpos0
            self.d.qpos[self.adr] = row
            mujoco.mj_kinematics(self.m, self.d)
            Rb = self.d.xmat[self.palm].reshape(3, 3)
            origin = self.d.xpos[self.palm] + Rb @ self.off
            R = Rb @ self.rot
            for k, (kind, i) in enumerate(self.tips):
                p = self.d.site_xpos[i] if kind == "site" else self.d.xpos[i]
                out[t, k] = R.T @ (p - origin)
        if self.flip:
            out[..., 1] *= -1.0
        return out / self.size


def per_frame_us(fn, items, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in items:
            fn(x)
        best = min(best, time.perf_counter() - t0)
    return best / len(items) * 1e6


def targets_met(name: str, f, t_us: float, target: dict) -> list[str]:
    """The issue's targets a mapping misses on these figures (``f`` a Fidelity over all frames; ``t_us`` its
    time per frame): an empty list when it meets every one."""
    miss = []
    if f.thumb_finger_error > target["mean"]:
        miss.append(f"mean {f.thumb_finger_error:.3f} > {target['mean']}")
    if (f.pinch_gap or 0.0) > target["pinch"]:
        miss.append(f"pinch gap {f.pinch_gap:.3f} > {target['pinch']}")
    if "min" in target and (f.min_thumb_index or 0.0) > target["min"]:
        miss.append(f"min thumb-index {f.min_thumb_index:.3f} > {target['min']}")
    if (f.closure_correlation or 0.0) < 0.95:
        miss.append(f"closure r {f.closure_correlation:.3f} < 0.95")
    limit = 300.0 if "refine" in name else 50.0
    if t_us > limit:
        miss.append(f"time {t_us:.0f} us > {limit:.0f}")
    return miss


def bench_hand(desc, kp: np.ndarray, refine_frames: int, overrides: dict, repeats: int) -> None:
    options = options_for(desc.name, overrides)
    tips_of = ModelTips(desc)
    human = human_tips(kp)
    angles = k2j(kp).angles
    J = np.asarray(desc.coupling, dtype=float)
    fk = RobotFK(desc)
    t0 = time.perf_counter()
    calib, _ = auto_calibrate(desc, fk, kp, options=options)
    fit_s = time.perf_counter() - t0
    _, test = recording_split(kp, options)
    default = Retargeter.for_hand(desc, calibration=None)
    auto = Retargeter.for_hand(desc, calibration=calib)
    u_def = default.from_angles(angles)[1]
    u_auto = auto.from_angles(angles)[1]
    refiner = FingertipRefiner(desc, fk)
    literal = FingertipRefiner(desc, fk, closure=False)
    results = {"default": u_def @ J.T, "auto": u_auto @ J.T, "auto+refine": refiner.refine_frames(u_auto, human)[0],
               "auto+refine/no-closure": literal.refine_frames(u_auto, human)[0]}
    row = HAND_OPTIONS.get(desc.name.removesuffix("_left"), IMPORTED_OPTIONS)
    if row:  # the hand's own options (HAND_OPTIONS, IMPORTED_OPTIONS) against the generic defaults, same frames
        generic, _ = auto_calibrate(desc, fk, kp, options=AutoOptions(**overrides))
        results["auto/generic-options"] = Retargeter.for_hand(desc, calibration=generic).from_angles(angles)[1] @ J.T
    fids = {name: fidelity(human, tips_of(theta), tips_of.fingers) for name, theta in results.items()}
    held = {name: fidelity(human[test], tips_of(theta[test]), tips_of.fingers) for name, theta in results.items()}
    single = [angles[t : t + 1] for t in range(0, angles.shape[0], 3)]
    t_jam = per_frame_us(auto.from_angles, single, repeats=9)
    t_def = per_frame_us(default.from_angles, single, repeats=9)
    picks = list(range(0, angles.shape[0], max(1, angles.shape[0] // refine_frames)))[:refine_frames]
    objective = TipObjective(fk, list(fk.tips), float(fk.hand_size))
    ranges, movable = np.asarray(desc.actuator_ranges, dtype=float), _finger_actuators(desc)
    t_new = t_old = float("inf")
    for _ in range(repeats):  # interleaved: the load hits both alike; best of the passes
        t_old = min(t_old, per_frame_us(lambda t: damped_steps(objective, human[t], u_auto[t], J, ranges, movable,
                                                               3, 1e-2, 0.05), picks, repeats=1))
        t_new = min(t_new, per_frame_us(lambda t: refiner.refine_frames(u_auto[t : t + 1], human[t : t + 1]), picks,
                                        repeats=1))
    target = TARGETS.get(desc.name, {"mean": 0.15, "pinch": 0.08})
    base, hbase = fids["default"], held["default"]
    line = f"{desc.name}"
    for name in [n for n in results if n != "default"]:
        f, h = fids[name], held[name]
        common = {"hand": desc.name, "mapping": name, "frames": f.frames, "heldout_frames": h.frames,
                  "hand_options": row or {}}
        emit("fidelity", f"{line} {name} thumb-finger error mean", f.thumb_finger_error, "hand sizes",
             base.thumb_finger_error, BASELINE, f"<= {target['mean']}", heldout=round(h.thumb_finger_error, 4),
             heldout_baseline=round(hbase.thumb_finger_error, 4), **common)
        emit("fidelity", f"{line} {name} thumb-finger error p90", f.thumb_finger_error_p90, "hand sizes",
             base.thumb_finger_error_p90, BASELINE, None, heldout=round(h.thumb_finger_error_p90, 4), **common)
        emit("fidelity", f"{line} {name} pinch thumb-index gap", f.pinch_gap or 0.0, "hand sizes",
             base.pinch_gap, BASELINE, f"<= {target['pinch']}", pinch_frames=f.pinch_frames,
             human=_r(f.pinch_human), robot=_r(f.pinch_robot), baseline_robot=_r(base.pinch_robot),
             heldout=_r(h.pinch_gap), heldout_baseline=_r(hbase.pinch_gap), heldout_pinch_frames=h.pinch_frames,
             **common)
        emit("fidelity", f"{line} {name} min thumb-index", f.min_thumb_index or 0.0, "hand sizes",
             base.min_thumb_index, BASELINE, "<= 0.10" if desc.name == "shadow" else None,
             heldout=_r(h.min_thumb_index), **common)
        emit("fidelity", f"{line} {name} inter-finger angle error", f.inter_finger_angle_error, "deg",
             base.inter_finger_angle_error, BASELINE, None, heldout=_r(h.inter_finger_angle_error), **common)
        emit("fidelity", f"{line} {name} closure correlation", f.closure_correlation or 0.0, "r",
             base.closure_correlation, BASELINE, ">= 0.95", rate=True, heldout=_r(h.closure_correlation), **common)
    times = {"default": t_def, "auto": t_jam, "auto/generic-options": t_jam, "auto+refine": t_new + t_jam,
             "auto+refine/no-closure": t_new + t_jam}
    base_miss = targets_met("default", base, t_def, target)
    for name in results:
        if name == "default":
            continue
        miss = targets_met(name, fids[name], times[name], target)
        emit("fidelity", f"{line} {name} targets missed", len(miss), "count", len(base_miss), BASELINE,
             "0 (mean, pinch, min for shadow, closure r, time)", ratio=None, misses=miss, baseline_misses=base_miss,
             hand=desc.name, mapping=name, load=round(os.getloadavg()[0], 2))
    emit("fidelity", f"{line} auto JAM time per frame", t_jam, "us/frame", t_def, "default JAM + RTJ, same frames",
         "<= 50 us per frame", hand=desc.name, fit_s=round(fit_s, 2))
    emit("fidelity", f"{line} refinement time per frame", t_new + t_jam, "us/frame", t_old + t_jam,
         "before: JAM + 3 plain damped steps of the per-term residual, interleaved, same frames",
         "<= 300 us per frame", hand=desc.name, steps=refiner.steps, refine_us=round(t_new, 1),
         jam_us=round(t_jam, 1), frames=len(picks), repeats=repeats, load=round(os.getloadavg()[0], 2))


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def hands(names: list[str], imported: str):
    from server.robots import load_hand

    for name in names:
        yield load_hand(name)
    if not imported:
        return
    from server.robots import import_hand

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["UFG_DATA_DIR"] = tmp
        from server.core.config import get_settings

        get_settings(fresh=True)
        path = SHARED / "hands" / imported / IMPORTED.get(imported, "right_hand.xml")
        if path.exists():
            yield import_hand(path, name=imported).desc
        else:
            print(f"# no imported hand at {path}", file=sys.stderr)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hands", default="inspire,shadow,hnu")
    parser.add_argument("--imported", default="allegro_hand_menagerie", help="a folder of ../shared/data/hands, or ''")
    parser.add_argument("--frames", type=int, default=0, help="use every k-th recorded frame to reach ~N (0: all)")
    parser.add_argument("--refine-frames", type=int, default=60, help="frames timed for the refinement")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved timing passes (best of)")
    parser.add_argument("--options", default="{}", help='AutoOptions as JSON over each hand\'s own (HAND_OPTIONS), e.g. '
                        '\'{"seed": 1}\' (default: the hand\'s options)')
    args = parser.parse_args()
    if not FRAMES.exists():
        print(f"# no real frames at {FRAMES}", file=sys.stderr)
        return 1
    kp = np.load(FRAMES)
    if args.frames and args.frames < kp.shape[0]:
        kp = kp[:: max(1, kp.shape[0] // args.frames)]
    for desc in hands([h for h in args.hands.split(",") if h], args.imported):
        bench_hand(desc, kp, args.refine_frames, json.loads(args.options), args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
