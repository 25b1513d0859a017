"""JAM (server.retarget.mapping) and RTJ (server.retarget.actuation) on synthetic hand descriptions."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from server.human.k2j import HUMAN_JOINT_NAMES
from server.retarget import Actuation, FingerBlock, JointMapping, JointRole, RetargetError, default_mapping
from server.retarget.mapping import FINGERS, HUMAN_FINGER_JOINTS

PAPER_W_INDEX = [[0.3530, 0.4310, 0.2827], [0.2584, 0.4130, -0.0018]]


def synthetic_hand(joints_per_finger: dict[str, list[str]], limits=(-0.3, 1.6), coupling=None, mapping=None):
    """A HandDescription-shaped record (the fields JAM/RTJ read), built here so these tests need no model file."""
    names = [j for js in joints_per_finger.values() for j in js]
    n = len(names)
    lim = np.tile(np.asarray(limits, float), (n, 1))
    J = np.eye(n) if coupling is None else np.asarray(coupling, float)
    return SimpleNamespace(
        name="synthetic",
        version=1,
        handedness="right",
        joint_names=names,
        fingers={f: SimpleNamespace(joints=js, tip=f"{f}_tip", tip_kind="site") for f, js in joints_per_finger.items()},
        limits=lim,
        actuator_names=[f"act{k}" for k in range(J.shape[1])],
        actuator_ranges=np.tile(np.asarray(limits, float), (J.shape[1], 1)) * (2 if coupling is not None else 1),
        coupling=J,
        mapping=mapping or {},
    )


def test_paper_index_block_is_applied_and_clipped():
    desc = synthetic_hand({"index": ["idx_prox", "idx_inter"]}, limits=(0.0, 1.0))
    block = FingerBlock(["index_mcp_flex", "index_pip_flex", "index_dip_flex"], ["idx_prox", "idx_inter"],
                        PAPER_W_INDEX, [0.0, 0.0])
    jam = JointMapping.from_blocks(desc.joint_names, desc.limits, {"index": block})
    angles = np.zeros((3, 20))
    x = np.array([0.5, 0.8, 0.3])
    angles[0, 5:8] = x
    angles[1, 5:8] = 3 * x  # saturates
    angles[2, 5:8] = -x  # below the lower limit
    theta = jam.apply(angles)
    np.testing.assert_allclose(theta[0], np.asarray(PAPER_W_INDEX) @ x, atol=1e-12)
    np.testing.assert_allclose(theta[1], [1.0, 1.0])
    np.testing.assert_allclose(theta[2], [0.0, 0.0])
    # Other human angles (abduction, other fingers) do not reach the index block.
    other = np.zeros((1, 20))
    other[0, [0, 4, 9, 13]] = 0.7
    np.testing.assert_allclose(jam.apply(other), [[0.0, 0.0]])


def test_unknown_and_duplicate_names_are_rejected():
    desc = synthetic_hand({"index": ["a", "b"]})
    with pytest.raises(RetargetError, match="unknown human joints") as e:
        JointMapping.from_blocks(desc.joint_names, desc.limits, {"index": FingerBlock(["index_knuckle"], ["a"], [[1.0]], [0])})
    assert e.value.code == "unknown_joint"
    with pytest.raises(RetargetError, match="does not have") as e:
        JointMapping.from_blocks(desc.joint_names, desc.limits, {"index": FingerBlock(["index_mcp_flex"], ["zz"], [[1.0]], [0])})
    assert e.value.code == "unknown_joint"
    twice = {
        "index": FingerBlock(["index_mcp_flex"], ["a"], [[1.0]], [0]),
        "middle": FingerBlock(["middle_mcp_flex"], ["a"], [[1.0]], [0]),
    }
    with pytest.raises(RetargetError, match="more than one") as e:
        JointMapping.from_blocks(desc.joint_names, desc.limits, twice)
    assert e.value.code == "duplicate_joint"


def test_block_shape_errors():
    with pytest.raises(RetargetError, match="expected") as e:
        FingerBlock(["index_mcp_flex", "index_pip_flex"], ["a"], [[1.0, 2.0, 3.0]], [0.0])
    assert e.value.code == "shape"
    with pytest.raises(RetargetError, match="b has shape"):
        FingerBlock(["index_mcp_flex"], ["a"], [[1.0]], [0.0, 1.0])
    with pytest.raises(RetargetError, match="NaN"):
        FingerBlock(["index_mcp_flex"], ["a"], [[np.nan]], [0.0])
    jam = JointMapping.from_blocks(["a"], [[0, 1]], {})
    with pytest.raises(RetargetError, match="expected") as e:
        jam.apply(np.zeros((2, 19)))
    assert e.value.code == "shape"


@pytest.mark.parametrize("count", [1, 2, 3, 4, 5])
def test_default_spread_preserves_total_flexion(count):
    joints = [f"f{k}" for k in range(count)]
    roles = {j: JointRole("flexion") for j in joints}
    desc = synthetic_hand({"middle": joints}, limits=(-5, 5))
    blocks = default_mapping(desc, roles)
    W = blocks["middle"].W
    assert blocks["middle"].human == HUMAN_FINGER_JOINTS["middle"]
    np.testing.assert_allclose(W[:, 0], 0.0)  # no abduction joint: abduction is dropped
    np.testing.assert_allclose(W[:, 1:].sum(axis=0), 1.0)  # each human flexion fully distributed
    assert np.all(W >= 0)
    # proximal robot joints read proximal human joints: the weighted centre moves distally down the chain
    centres = (W[:, 1:] @ np.arange(3)) / W[:, 1:].sum(axis=1)
    assert np.all(np.diff(centres) > 0) or count == 1


def test_default_two_joint_finger_and_abduction():
    desc = synthetic_hand({"index": ["index_abd", "index_p", "index_d"]})
    W = default_mapping(desc)["index"].W
    expected = np.array([[1, 0, 0, 0], [0, 1, 0.5, 0], [0, 0, 0.5, 1]], float)
    np.testing.assert_allclose(W, expected)


def test_default_roles_from_names_and_limits():
    # Shadow style: J4 abduction + J3..J1; a joint flexing with negative angles gets sign -1.
    desc = synthetic_hand({"ring": ["RFJ4", "RFJ3", "RFJ2", "RFJ1"], "thumb": ["t0", "t1", "t2", "t3"]})
    desc.limits[desc.joint_names.index("RFJ3")] = [-1.6, 0.2]
    blocks = default_mapping(desc)
    W = blocks["ring"].W
    assert W[0, 0] == 1.0 and np.all(W[0, 1:] == 0)  # RFJ4 <- ring_mcp_abd
    np.testing.assert_allclose(W[1:, 1:], np.diag([-1.0, 1.0, 1.0]))
    np.testing.assert_allclose(blocks["thumb"].W, np.eye(4))  # thumb: CMC rotation first, then the flexions
    # measured roles override the heuristics
    roles = {"RFJ4": JointRole("flexion", 1.0), "RFJ3": JointRole("abduction", -1.0)}
    W2 = default_mapping(desc, roles)["ring"].W
    assert W2[1, 0] == -1.0 and W2[0, 1] == 1.0


def test_default_mapping_drives_every_fingered_joint():
    desc = synthetic_hand({f: [f"{f}{k}" for k in range(3)] for f in FINGERS})
    jam = JointMapping.from_description(desc)
    assert bool(np.all(jam.mapped))
    rng = np.random.default_rng(0)
    angles = rng.uniform(-0.2, 1.2, (50, 20))
    theta = jam.apply(angles)
    assert theta.shape == (50, 15)
    assert np.all(theta >= desc.limits[:, 0]) and np.all(theta <= desc.limits[:, 1])
    # robot joints of a finger depend only on that finger's human angles (block sparsity)
    for f_i, f in enumerate(FINGERS):
        cols = [HUMAN_JOINT_NAMES.index(h) for h in HUMAN_FINGER_JOINTS[f]]
        rows = [desc.joint_names.index(j) for j in desc.fingers[f].joints]
        mask = np.ones(20, bool)
        mask[cols] = False
        assert np.all(jam.W[np.ix_(rows, np.flatnonzero(mask))] == 0)


def test_description_blocks_override_defaults_per_finger():
    block = FingerBlock(["index_mcp_flex", "index_pip_flex", "index_dip_flex"], ["i0", "i1"], PAPER_W_INDEX, [0.1, 0])
    desc = synthetic_hand({"index": ["i0", "i1"], "middle": ["m0", "m1"]}, mapping={"index": block})
    jam = JointMapping.from_description(desc)
    np.testing.assert_allclose(jam.W[0, 5:8], PAPER_W_INDEX[0])
    np.testing.assert_allclose(jam.b[:2], [0.1, 0.0])
    np.testing.assert_allclose(jam.W[2, 9:12], [1, 0.5, 0])  # middle: default spread


# -- RTJ -------------------------------------------------------------------------------------------------------------
def test_pinv_identities_and_coupling_reproduced():
    # 4 joints, 3 actuators: joints 2 and 3 are driven by one tendon, intermediate = 1.13 * proximal.
    J = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, 1.13]])
    act = Actuation(J, np.array([[-1.0, 2.0]] * 3))
    np.testing.assert_allclose(J @ act.J_pinv @ J, J, atol=1e-12)
    np.testing.assert_allclose(act.J_pinv @ J @ act.J_pinv, act.J_pinv, atol=1e-12)
    rng = np.random.default_rng(1)
    u_true = rng.uniform(-1.0, 2.0, (100, 3))
    theta = act.joints(u_true)
    u, residual = act.command(theta)
    np.testing.assert_allclose(u, u_true, atol=1e-12)
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    # off the coupling: the residual is the distance to the range of J
    off = theta.copy()
    off[:, 3] += 0.1
    _, r = act.command(off)
    expected = 0.1 * 1 / np.sqrt(1 + 1.13**2)
    np.testing.assert_allclose(r, expected, rtol=1e-9)


def test_commands_are_clipped_and_residual_reports_it():
    act = Actuation(np.eye(2), [[0.0, 1.0], [-1.0, 1.0]])
    u, r = act.command(np.array([[2.0, 0.5]]))
    np.testing.assert_allclose(u, [[1.0, 0.5]])
    np.testing.assert_allclose(r, [1.0])
    u1, r1 = act.command(np.array([0.5, 0.5]))
    assert u1.shape == (2,) and float(r1) == 0.0


def test_actuation_bad_input():
    with pytest.raises(RetargetError, match="actuator ranges"):
        Actuation(np.eye(3), [[0, 1]] * 2)
    with pytest.raises(RetargetError, match="lower > upper"):
        Actuation(np.eye(1), [[1, 0]])
    with pytest.raises(RetargetError, match="expected"):
        Actuation(np.eye(2), [[0, 1]] * 2).command(np.zeros((4, 3)))


def test_retarget_package_stays_pure_numpy():
    """server.retarget (and its CLI module, at import) pulls in no MuJoCo, web, database or robot-model code."""
    import subprocess
    import sys

    code = (
        "import sys, server.retarget, server.cli.retarget, server.retarget.record\n"
        "bad = [m for m in ('mujoco', 'fastapi', 'sqlalchemy', 'annotation_db', 'trimesh', 'viser', 'server.robots')"
        " if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
