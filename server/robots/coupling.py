"""RTJ's coupling matrix ``J`` (joints x actuators, ``theta = J @ u``) derived from a compiled MuJoCo model.

Sources, in this order:

1. actuators with a joint transmission: ``q_j = u / gear``;
2. actuators on a *fixed* tendon ``L = sum_k c_k q_k``: the minimum-norm split ``q_k = c_k u / (gear sum c^2)``
   (Shadow's J1+J2 tendon gives 0.5 / 0.5);
3. joint equality constraints ``q_1 = a_0 + a_1 q_2 + ...`` (MJCF ``<equality><joint polycoef>``, and URDF
   ``<mimic>`` which :func:`server.robots.model.hand_spec` turns into such constraints): row ``q_1`` = ``a_1`` x row
   ``q_2``, followed through chains. The offset ``a_0`` is not part of the linear ``J``.

Joints no actuator reaches keep a zero row (passive); an actuator name the model lacks gets a zero column. The result depends on the model only, not on a description.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import mujoco
import numpy as np

from server.robots.description import HandDescription
from server.robots.model import Mimic, urdf_mimic_joints


def coupling_from_model(
    model: mujoco.MjModel,
    desc_or_joint_names: HandDescription | Sequence[str],
    actuator_names: Sequence[str] | None = None,
    mimic: Sequence[Mimic] = (),
) -> np.ndarray:
    """``J`` (n, m): rows in the given joint order, columns in actuator order (default: the description's).

    ``desc_or_joint_names`` is a ``HandDescription`` (its ``joint_names``/``actuator_names``; for a URDF its
    ``<mimic>`` tags are read as well) or a list of joint names, then ``actuator_names`` is required.
    """
    if isinstance(desc_or_joint_names, Sequence) and not isinstance(desc_or_joint_names, str):
        joint_names = list(desc_or_joint_names)
        if actuator_names is None:
            raise TypeError("actuator_names is required when joint names are given")
    else:
        desc = cast(HandDescription, desc_or_joint_names)  # not a sequence of names: a description
        joint_names = list(desc.joint_names)
        actuator_names = list(actuator_names if actuator_names is not None else desc.actuator_names)
        if getattr(desc, "model_format", None) == "urdf" and not mimic:
            mimic = urdf_mimic_joints(desc.model_path)
    actuator_names = list(actuator_names)
    n, m = len(joint_names), len(actuator_names)
    row_of = {name: i for i, name in enumerate(joint_names)}
    J = np.zeros((n, m))
    driven = np.zeros(n, dtype=bool)

    for col, aname in enumerate(actuator_names):
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, aname)
        if aid < 0:  # validation reports it; its column stays zero
            continue
        gear = float(model.actuator_gear[aid, 0]) or 1.0
        trn = int(model.actuator_trntype[aid])
        target = model.actuator_trnid[aid, 0]
        if trn in (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT)):
            jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, target)
            if jname in row_of:
                J[row_of[jname], col] += 1.0 / gear
                driven[row_of[jname]] = True
        elif trn == int(mujoco.mjtTrn.mjTRN_TENDON):
            coefs = _fixed_tendon_coefficients(model, target)
            total = sum(c * c for _, c in coefs)
            if total <= 0:
                continue
            for jid, c in coefs:
                jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid)
                if jname in row_of:
                    J[row_of[jname], col] += c / (gear * total)
                    driven[row_of[jname]] = True

    followers: list[tuple[str, str, float]] = []
    for e in range(model.neq):
        if (
            int(model.eq_type[e]) != int(mujoco.mjtEq.mjEQ_JOINT)
            or not model.eq_active0[e]
            or model.eq_obj2id[e] < 0
        ):
            continue
        j1 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.eq_obj1id[e])
        j2 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.eq_obj2id[e])
        followers.append((j1, j2, float(model.eq_data[e, 1])))
    followers += [(mm.joint, mm.leader, mm.multiplier) for mm in mimic]

    for _ in range(max(1, n)):  # follow chains of couplings
        changed = False
        for follower, leader, a1 in followers:
            if follower not in row_of or leader not in row_of:
                continue
            i, k = row_of[follower], row_of[leader]
            if driven[i] or not driven[k]:
                continue
            J[i] = a1 * J[k]
            driven[i] = True
            changed = True
        if not changed:
            break
    return J


def passive_joints(J: np.ndarray, joint_names: Sequence[str]) -> list[str]:
    """Joints whose row of ``J`` is zero: no actuator moves them."""
    return [
        name for name, row in zip(joint_names, np.asarray(J), strict=True) if not np.any(np.abs(row) > 1e-12)
    ]


def coupling_rank(J: np.ndarray) -> int:
    """Numerical rank of ``J`` (``m`` when every actuator moves the joints independently)."""
    J = np.asarray(J, float)
    if J.size == 0:
        return 0
    return int(np.linalg.matrix_rank(J, tol=1e-9))


def _fixed_tendon_coefficients(model: mujoco.MjModel, tendon: int) -> list[tuple[int, float]]:
    adr, num = model.tendon_adr[tendon], model.tendon_num[tendon]
    out = []
    for w in range(adr, adr + num):
        if int(model.wrap_type[w]) != int(mujoco.mjtWrap.mjWRAP_JOINT):
            return []  # spatial tendon: no constant linear map
        out.append((int(model.wrap_objid[w]), float(model.wrap_prm[w])))
    return out
