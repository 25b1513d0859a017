"""Validation of a hand description against its compiled model, and the deeper ``ufg hands check``.

``validate_description`` (run by every load): each named joint/body/site/actuator exists, joints are hinge or
slide, every movable joint of the model is listed, W blocks and J have the right shapes, limits are finite with
``lo < hi`` (URDF placeholder limits of about +-3.14 pass with a warning), fingertips move when their finger's
joints move (forward kinematics).

``check_hand`` adds the sanity checks an admin wants before annotating: FK (distinct fingertips, fingers distal of
the palm centre and ordered across the palm as the palm frame says), coupling rank (``rank J = m``: no actuator is
redundant), passive joints, actuator ranges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from server.robots.coupling import coupling_rank, passive_joints
from server.robots.description import FINGER_NAMES, HUMAN_JOINT_NAMES, HandDescription
from server.robots.model import palm_pose_in_world

PLACEHOLDER_LIMIT = 3.1  # |lo| and |hi| at or above this, symmetric: a URDF "-3.14 .. 3.14" placeholder
MOVABLE = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
TIP_MOTION_MIN = 1e-3  # metres a fingertip must move over its finger's range


@dataclass
class Report:
    """Problems found: ``errors`` make the hand unusable, ``warnings`` deserve a look; ``info`` for the CLI."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors


def movable_hand_joints(model: mujoco.MjModel) -> list[str]:
    """Names of the hinge and slide joints of a model, in model order."""
    return [model.joint(j).name for j in range(model.njnt) if int(model.jnt_type[j]) in MOVABLE]


def is_placeholder_limit(lo: float, hi: float) -> bool:
    return abs(lo) >= PLACEHOLDER_LIMIT and abs(hi) >= PLACEHOLDER_LIMIT and abs(lo + hi) < 1e-3


def validate_description(desc: HandDescription, model: mujoco.MjModel) -> Report:
    """Structural validation (see the module docstring); never raises, returns a :class:`Report`."""
    r = Report()
    ids = _ids(model)
    for j in desc.joint_names:
        jid = ids["joint"].get(j)
        if jid is None:
            r.errors.append(f"joint {j!r} ([hand] joints) is not in the model")
        elif int(model.jnt_type[jid]) not in MOVABLE:
            r.errors.append(f"joint {j!r} is not a hinge or slide joint")
    unlisted = [j for j in movable_hand_joints(model) if j not in set(desc.joint_names)]
    if unlisted:
        r.errors.append(f"movable joints missing from [hand] joints: {', '.join(unlisted)}")
    if desc.palm.body not in ids["body"]:
        r.errors.append(f"palm body {desc.palm.body!r} is not in the model")

    seen: dict[str, str] = {}
    for fname, spec in desc.fingers.items():
        if fname not in FINGER_NAMES:
            r.errors.append(f"unknown finger {fname!r}")
        for j in spec.joints:
            if j not in desc.joint_names:
                r.errors.append(f"finger {fname}: joint {j!r} is not in [hand] joints")
            if j in seen:
                r.errors.append(f"joint {j!r} belongs to two fingers ({seen[j]}, {fname})")
            seen[j] = fname
        if spec.tip not in ids[spec.tip_kind]:
            r.errors.append(f"finger {fname}: fingertip {spec.tip_kind} {spec.tip!r} is not in the model")

    n, m = desc.n_joints, desc.n_actuators
    for a in desc.actuator_names:
        if a not in ids["actuator"]:
            r.errors.append(f"actuator {a!r} is not in the model")
    if m == 0:
        r.errors.append(
            "the hand has no actuators: list them in [actuators] names or add [actuators.generate]"
        )
    _check_pairs(r, desc.limits, n, "limits", desc.joint_names)
    _check_pairs(r, desc.actuator_ranges, m, "actuator ranges", desc.actuator_names)
    placeholders = [
        name
        for name, (lo, hi) in zip(desc.joint_names, np.asarray(desc.limits).reshape(-1, 2), strict=False)
        if is_placeholder_limit(lo, hi)
    ]
    if placeholders:
        r.warnings.append(
            f"{len(placeholders)} joint(s) have limits of about +-3.14, URDF placeholders rather than real ranges; "
            f"set them in [limits]: {', '.join(placeholders)}"
        )
    for k in desc.limit_overrides:
        if k not in desc.joint_names:
            r.errors.append(f"[limits] {k!r} is not in [hand] joints")
    J = np.asarray(desc.coupling)
    if J.shape != (n, m):
        r.errors.append(f"coupling J has shape {J.shape}, expected (joints, actuators) = ({n}, {m})")
    elif not np.all(np.isfinite(J)):
        r.errors.append("coupling J has non-finite entries")

    for fname, block in desc.mapping.items():
        W = np.asarray(block.W)
        if W.shape != (len(block.robot), len(block.human)):
            r.errors.append(
                f"mapping {fname}: W has shape {W.shape}, expected ({len(block.robot)}, {len(block.human)})"
            )
        if np.asarray(block.b).shape != (len(block.robot),):
            r.errors.append(f"mapping {fname}: b must have {len(block.robot)} entries")
        for h in block.human:
            if h not in HUMAN_JOINT_NAMES:
                r.errors.append(
                    f"mapping {fname}: {h!r} is not a human joint (K2J names: thumb_cmc_abd, ...)"
                )
        for j in block.robot:
            if j not in desc.joint_names:
                r.errors.append(f"mapping {fname}: robot joint {j!r} is not in [hand] joints")

    if not r.errors:
        _check_tips_move(r, desc, model)
    return r


def check_hand(desc: HandDescription, model: mujoco.MjModel) -> Report:
    """``validate_description`` plus FK sanity and coupling rank; ``info`` holds the figures the CLI prints."""
    r = validate_description(desc, model)
    r.warnings = list(dict.fromkeys([*desc.warnings, *r.warnings]))
    J = np.asarray(desc.coupling)
    r.info.update(dof=desc.dof, actuators=desc.n_actuators, fingers=list(desc.fingers), nq=int(model.nq))
    if r.errors:
        return r
    rank = coupling_rank(J)
    r.info["coupling_rank"] = rank
    if rank < desc.n_actuators:
        r.errors.append(
            f"coupling J has rank {rank} < {desc.n_actuators} actuators: some actuators are redundant"
        )
    passive = passive_joints(J, desc.joint_names)
    if passive:
        r.warnings.append(f"joints no actuator drives (passive): {', '.join(passive)}")
    dead = [a for a, col in zip(desc.actuator_names, J.T, strict=True) if not np.any(np.abs(col) > 1e-12)]
    if dead:
        r.errors.append(f"actuators that move no listed joint: {', '.join(dead)}")
    _check_fk_layout(r, desc, model)
    return r


# ---------------------------------------------------------------------------------------------------------------


def fingertip_positions(
    model: mujoco.MjModel, data: mujoco.MjData, desc: HandDescription
) -> dict[str, np.ndarray]:
    """World positions (3,) of each finger's tip after ``mj_kinematics`` has run on ``data``."""
    out = {}
    for f, spec in desc.fingers.items():
        if spec.tip_kind == "site":
            out[f] = data.site(spec.tip).xpos.copy()
        else:
            out[f] = data.body(spec.tip).xpos.copy()
    return out


def _check_tips_move(r: Report, desc: HandDescription, model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    limits = np.asarray(desc.limits)
    for fname, spec in desc.fingers.items():
        tips = []
        for frac in (0.2, 0.8):
            data.qpos[:] = model.qpos0
            for j in spec.joints:
                jid = model.joint(j).id
                lo, hi = limits[desc.joint_index(j)]
                data.qpos[model.jnt_qposadr[jid]] = lo + frac * (hi - lo)
            mujoco.mj_kinematics(model, data)
            tips.append(fingertip_positions(model, data, desc)[fname])
        moved = float(np.linalg.norm(tips[1] - tips[0]))
        if moved < TIP_MOTION_MIN:
            r.errors.append(
                f"finger {fname}: fingertip {spec.tip!r} moves {moved * 1000:.2f} mm over its joints' range "
                "(is the tip on this finger?)"
            )


def _check_fk_layout(r: Report, desc: HandDescription, model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    R, p = palm_pose_in_world(model, desc.palm)
    tips = fingertip_positions(model, data, desc)
    names = list(tips)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if np.linalg.norm(tips[a] - tips[b]) < 2e-3:
                r.errors.append(f"fingertips of {a} and {b} coincide at the rest pose")
    local = {f: R.T @ (x - p) for f, x in tips.items()}
    r.info["fingertips_in_palm_frame"] = {f: np.round(v, 4).tolist() for f, v in local.items()}
    for f, v in local.items():
        if f != "thumb" and v[0] <= 0:
            r.errors.append(
                f"fingertip of {f} is not distal of the palm centre (palm x = {v[0]:+.3f} m): check [palm]"
            )
    bases = {f: R.T @ (mcp_anchor(model, data, spec.joints) - p) for f, spec in desc.fingers.items()}
    order = [f for f in FINGER_NAMES if f in bases and f != "thumb"]
    sign = 1.0 if desc.handedness == "right" else -1.0
    ys = [sign * bases[f][1] for f in order]
    if len(ys) >= 2 and any(ys[i] <= ys[i + 1] for i in range(len(ys) - 1)):
        r.errors.append(
            "fingers are not ordered index -> little across the palm along -y (right hand) / +y (left hand): "
            f"palm-frame y of the finger bases {dict(zip(order, np.round([bases[f][1] for f in order], 4).tolist(), strict=True))}"
        )
    if "thumb" in bases and len(order) >= 2:
        mid_y = float(np.mean([bases[f][1] for f in order]))
        if sign * bases["thumb"][1] <= sign * mid_y:
            r.warnings.append(
                "the thumb base is on the little-finger side of the palm: check [palm] and handedness"
            )


def mcp_anchor(model: mujoco.MjModel, data: mujoco.MjData, joints: list[str]) -> np.ndarray:
    """A finger's MCP-like joint centre (world): the third distinct joint centre from the tip, or the first."""
    distinct: list[np.ndarray] = []
    for j in joints:
        a = data.xanchor[model.joint(j).id].copy()
        if not distinct or np.linalg.norm(a - distinct[-1]) > 1e-4:
            distinct.append(a)
    return distinct[-3] if len(distinct) >= 3 else distinct[0]


def _check_pairs(r: Report, arr: np.ndarray, n: int, what: str, names: list[str]) -> None:
    a = np.asarray(arr, float)
    if a.shape != (n, 2):
        r.errors.append(f"{what} have shape {a.shape}, expected ({n}, 2)")
        return
    for name, (lo, hi) in zip(names, a, strict=True):
        if not (np.isfinite(lo) and np.isfinite(hi)):
            r.errors.append(f"{what}: {name} is not finite ([{lo}, {hi}]); set it in the model or hand.toml")
        elif not lo < hi:
            r.errors.append(f"{what}: {name} has lo >= hi ([{lo:g}, {hi:g}])")


def _ids(model: mujoco.MjModel) -> dict[str, dict[str, int]]:
    def names(kind: mujoco.mjtObj, count: int) -> dict[str, int]:
        out = {}
        for i in range(count):
            nm = mujoco.mj_id2name(model, kind, i)
            if nm:
                out[nm] = i
        return out

    return {
        "joint": names(mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
        "body": names(mujoco.mjtObj.mjOBJ_BODY, model.nbody),
        "site": names(mujoco.mjtObj.mjOBJ_SITE, model.nsite),
        "actuator": names(mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu),
    }
