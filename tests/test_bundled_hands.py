"""The three hands of the paper, bundled as our own MJCF + hand.toml (assets/hands/<name>/).

Checked straight from the files with MuJoCo (no loader needed): the model compiles with the DoF of the real hand,
every name in hand.toml exists in the model, the palm frame follows the contract (x distal, z dorsal, y = z x x),
the coupling matrix J (joints = J @ u) is what the simulation does, fingertips move when fingers flex, position
actuators hold random targets within 2 s at timestep 0.002, a scripted power grasp stays finite, and the kinematics
match the public models in ../shared/data/hands (joint origins and axes, palm frame).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from tests.conftest import REPO_ROOT, require_shared

HANDS_DIR = REPO_ROOT / "assets" / "hands"

HUMAN_JOINT_NAMES = [
    f"{finger}_{joint}"
    for finger, joints in (
        ("thumb", ("cmc_abd", "cmc_flex", "mcp_flex", "ip_flex")),
        ("index", ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex")),
        ("middle", ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex")),
        ("ring", ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex")),
        ("little", ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex")),
    )
    for joint in joints
]

# name -> (nq, nu): the DoF of the real hands (issue 2).
EXPECTED_DOF = {"inspire": (12, 6), "shadow": (24, 20), "hnu": (20, 15)}
BUNDLED = [name for name in EXPECTED_DOF if (HANDS_DIR / name / "hand.toml").exists()]

# Scripted postures: per hand and finger, the actuators that flex it and the sign of flexion in their ctrlrange;
# OPPOSITION: the thumb actuators that swing the thumb in front of the palm.
FLEXION = {
    "inspire": {
        "thumb": {"thumb_bend_act": 1}, "index": {"index_act": 1}, "middle": {"middle_act": 1},
        "ring": {"ring_act": 1}, "little": {"little_act": 1},
    },
    "shadow": {
        "thumb": {"rh_A_THJ1": 1},
        **{f: {f"rh_A_{p}J3": 1, f"rh_A_{p}J0": 1}
           for f, p in (("index", "FF"), ("middle", "MF"), ("ring", "RF"), ("little", "LF"))},
    },
    "hnu": {
        "thumb": {"th_mid_act": 1},
        "index": {"in_pro_act": 1, "in_mid_act": -1}, "middle": {"mi_pro_act": 1, "mi_mid_act": -1},
        "ring": {"ri_pro_act": 1, "ri_mid_act": -1}, "little": {"li_pro_act": -1, "li_mid_act": -1},
    },
}
# The robot's counterparts of K2J's palm keypoints 0, 5, 9, 13, 17: the wrist point (in the palm body) and the MCP
# flexion joints of index, middle, ring, little. hand.toml's [palm] must be K2J's palm frame built from them.
PALM_KEYPOINTS = {
    "inspire": ((0.0, 0.0, 0.0), ("index_proximal", "middle_proximal", "ring_proximal", "little_proximal")),
    "shadow": ((0.0, 0.0, 0.0), ("rh_FFJ3", "rh_MFJ3", "rh_RFJ3", "rh_LFJ3")),
    "hnu": ((0.0, 0.0, 0.0), ("in_pro_joint", "mi_pro_joint", "ri_pro_joint", "li_pro_joint")),
}
# A cylinder for the power-grasp hold test, in the palm body's frame: (x, z) of its axis (along the palm's y), radius.
# It lies against the palm under the proximal phalanges, where a person puts a handle.
HELD_CYLINDER = {"inspire": (0.115, -0.0445, 0.02), "shadow": (0.12, -0.0355, 0.022), "hnu": (0.09, -0.045, 0.025)}
OPPOSITION = {
    "inspire": {"thumb_yaw_act": 1},
    "shadow": {"rh_A_THJ5": 1, "rh_A_THJ4": 1},
    "hnu": {"th_ankle_act": 1, "th_pro_act": 1},
}


@dataclass
class Hand:
    name: str
    toml: dict
    model: mujoco.MjModel

    @property
    def joints(self) -> list[str]:
        return self.toml["hand"]["joints"]

    @property
    def actuators(self) -> list[str]:
        return self.toml["actuators"]["names"]

    @property
    def J(self) -> np.ndarray:
        return np.asarray(self.toml["coupling"]["matrix"], dtype=float)

    def qpos_index(self) -> np.ndarray:
        return np.array([self.model.jnt_qposadr[self.model.joint(j).id] for j in self.joints])

    def actuator_index(self) -> np.ndarray:
        return np.array([self.model.actuator(a).id for a in self.actuators])


_CACHE: dict[str, Hand] = {}


def load(name: str) -> Hand:
    if name not in _CACHE:
        folder = HANDS_DIR / name
        toml = tomllib.loads((folder / "hand.toml").read_text())
        model = mujoco.MjModel.from_xml_path(str(folder / toml["hand"]["model"]))
        _CACHE[name] = Hand(name, toml, model)
    return _CACHE[name]


def palm_pose(hand: Hand, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (columns x, y, z of the palm frame) and origin of the palm frame declared in hand.toml."""
    palm = hand.toml["palm"]
    body = hand.model.body(palm["body"]).id
    R_body = data.xmat[body].reshape(3, 3)
    R_off = np.zeros(9)
    quat = np.asarray(palm["quat_wxyz"], dtype=float)
    mujoco.mju_quat2Mat(R_off, quat / np.linalg.norm(quat))
    R = R_body @ R_off.reshape(3, 3)
    return R, data.xpos[body] + R_body @ np.asarray(palm["pos"], dtype=float)


def tip_in_palm(hand: Hand, data: mujoco.MjData, finger: str) -> np.ndarray:
    spec = hand.toml["fingers"][finger]
    pos = data.site_xpos[hand.model.site(spec["tip"]).id] if spec["tip_kind"] == "site" else \
        data.xpos[hand.model.body(spec["tip"]).id]
    R, p = palm_pose(hand, data)
    return R.T @ (pos - p)


def rest_ctrl(hand: Hand) -> np.ndarray:
    lo, hi = hand.model.actuator_ctrlrange[hand.actuator_index()].T
    return np.clip(0.0, lo, hi)


def settle(hand: Hand, ctrl: np.ndarray, seconds: float = 1.5, contacts: bool = False) -> mujoco.MjData:
    """Simulate from q = 0 with the actuators (in hand.toml order) at ``ctrl``; optionally without contacts."""
    model = hand.model
    saved = model.opt.disableflags
    if not contacts:
        model.opt.disableflags = saved | mujoco.mjtDisableBit.mjDSBL_CONTACT
    try:
        data = mujoco.MjData(model)
        data.ctrl[hand.actuator_index()] = ctrl
        for _ in range(round(seconds / model.opt.timestep)):
            mujoco.mj_step(model, data)
    finally:
        model.opt.disableflags = saved
    return data


def joint_values(hand: Hand, data: mujoco.MjData) -> np.ndarray:
    return data.qpos[hand.qpos_index()].copy()


# --------------------------------------------------------------------------------------------------------------
# structure


@pytest.mark.parametrize("name", BUNDLED)
def test_compiles_with_the_dof_of_the_real_hand(name):
    hand = load(name)
    nq, nu = EXPECTED_DOF[name]
    assert (hand.model.nq, hand.model.nv, hand.model.nu) == (nq, nq, nu)
    assert hand.model.opt.timestep == pytest.approx(0.002)
    assert all(hand.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in range(hand.model.njnt))
    assert hand.model.nmesh == 0, "primitive geometry only: no third-party meshes"
    data = mujoco.MjData(hand.model)
    mujoco.mj_forward(hand.model, data)
    assert data.ncon == 0, "the open hand touches itself"


def test_all_three_hands_of_the_paper_are_bundled():
    assert sorted(BUNDLED) == sorted(EXPECTED_DOF)


@pytest.mark.parametrize("name", BUNDLED)
def test_hand_toml_names_exist_in_the_model(name):
    hand = load(name)
    t, model = hand.toml, hand.model
    assert t["hand"]["name"] == name and t["hand"]["handedness"] == "right" and t["hand"]["format"] == "mjcf"
    assert isinstance(t["hand"]["version"], int) and t["hand"]["version"] >= 1
    assert t["calibration"]["version"] == 0
    model_joints = [model.joint(j).name for j in range(model.njnt)]
    assert sorted(hand.joints) == sorted(model_joints) and len(set(hand.joints)) == len(hand.joints)
    model_actuators = [model.actuator(a).name for a in range(model.nu)]
    assert sorted(hand.actuators) == sorted(model_actuators)
    model.body(t["palm"]["body"])  # raises KeyError when missing
    assert len(t["palm"]["pos"]) == 3 and np.linalg.norm(t["palm"]["quat_wxyz"]) == pytest.approx(1.0, abs=1e-5)
    assert set(t["fingers"]) == {"thumb", "index", "middle", "ring", "little"}
    finger_joints = []
    for finger, spec in t["fingers"].items():
        assert spec["tip_kind"] == "site", finger
        model.site(spec["tip"])
        assert set(spec["joints"]) <= set(hand.joints), finger
        finger_joints += spec["joints"]
        # joints listed proximal -> distal: each is on a body strictly below the previous one
        depth = [_body_depth(model, model.jnt_bodyid[model.joint(j).id]) for j in spec["joints"]]
        assert depth == sorted(depth), finger
        # the tip site hangs below the finger's last joint
        tip_body = model.site_bodyid[model.site(spec["tip"]).id]
        assert _is_descendant(model, tip_body, model.jnt_bodyid[model.joint(spec["joints"][-1]).id]), finger
    assert len(finger_joints) == len(set(finger_joints))
    assert hand.J.shape == (len(hand.joints), len(hand.actuators))
    assert np.linalg.matrix_rank(hand.J) == len(hand.actuators)


@pytest.mark.parametrize("name", BUNDLED)
def test_mapping_blocks_use_contract_names_and_shapes(name):
    hand = load(name)
    mapping = hand.toml["mapping"]
    assert set(mapping) == {"thumb", "index", "middle", "ring", "little"}
    seen = []
    for finger, block in mapping.items():
        W = np.asarray(block["W"], dtype=float)
        assert W.shape == (len(block["robot"]), len(block["human"])), finger
        assert np.asarray(block["b"]).shape == (len(block["robot"]),), finger
        assert set(block["human"]) <= set(HUMAN_JOINT_NAMES), finger
        assert all(h.startswith(finger + "_") for h in block["human"]), "a block reads only its own finger"
        assert set(block["robot"]) <= set(hand.toml["fingers"][finger]["joints"]), finger
        assert np.all(np.isfinite(W)) and np.any(W != 0), finger
        seen += block["robot"]
    assert len(seen) == len(set(seen))


@pytest.mark.parametrize("name", [n for n in BUNDLED if n != "inspire"])
def test_unifucgrasp_export_order_names_every_finger_joint(name):
    """[export] unifucgrasp_joints: the finger joints (no wrist) in UniFucGrasp's order, each once."""
    hand = load(name)
    order = hand.toml["export"]["unifucgrasp_joints"]
    finger_joints = [j for spec in hand.toml["fingers"].values() for j in spec["joints"]]
    assert len(order) == len(set(order)) == len(finger_joints) == {"shadow": 22, "hnu": 20}[name]
    assert set(order) == set(finger_joints)


# --------------------------------------------------------------------------------------------------------------
# palm frame


@pytest.mark.parametrize("name", BUNDLED)
def test_palm_frame_is_k2j_palm_frame_of_the_robot_hand(name):
    """[palm] is what K2J's construction gives on the robot's wrist point and MCP joint centres at q = 0."""
    from server.human.keypoints import palm_frame

    hand = load(name)
    data = mujoco.MjData(hand.model)
    mujoco.mj_forward(hand.model, data)
    body = hand.model.body(hand.toml["palm"]["body"]).id
    R_body, p_body = data.xmat[body].reshape(3, 3), data.xpos[body]
    wrist, mcps = PALM_KEYPOINTS[name]
    kp = np.zeros((1, 21, 3))
    kp[0, 0] = p_body + R_body @ np.asarray(wrist)
    for k, joint in zip((5, 9, 13, 17), mcps):
        kp[0, k] = data.xanchor[hand.model.joint(joint).id]
    R_k2j, centre = palm_frame(kp)
    R, p = palm_pose(hand, data)
    assert np.allclose(p, centre[0], atol=2e-4), (p, centre[0])
    assert np.allclose(R, R_k2j[0], atol=2e-3), (R, R_k2j[0])
    # the model marks the same frame with its site palm_centre
    site = hand.model.site("palm_centre").id
    assert np.allclose(data.site_xpos[site], p, atol=1e-5)
    assert np.allclose(data.site_xmat[site].reshape(3, 3), R, atol=1e-5)


@pytest.mark.parametrize("name", BUNDLED)
def test_palm_frame_follows_the_contract(name):
    """Middle fingertip at +x, thumb side +y, fingers flex towards -z (z out of the back of the hand)."""
    hand = load(name)
    data = mujoco.MjData(hand.model)
    mujoco.mj_forward(hand.model, data)
    R, p = palm_pose(hand, data)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    tips = {f: tip_in_palm(hand, data, f) for f in hand.toml["fingers"]}
    middle = tips["middle"]
    # K2J's x points from the palm centre to the middle MCP, ~15-25 degrees radial of the finger itself
    assert middle[0] > 0.06 and np.degrees(np.arctan2(abs(middle[1]), middle[0])) < 35.0
    assert abs(middle[2]) < 0.2 * middle[0]
    assert tips["index"][1] > tips["middle"][1] > tips["ring"][1] > tips["little"][1]
    thumb_base = hand.model.jnt_bodyid[hand.model.joint(hand.toml["fingers"]["thumb"]["joints"][0]).id]
    assert (R.T @ (data.xpos[thumb_base] - p))[1] > 0.0
    assert tips["thumb"][1] > tips["index"][1]
    # flexing every finger but the thumb moves the tips to the palm side (-z)
    ctrl = rest_ctrl(hand)
    for finger in ("index", "middle", "ring", "little"):
        for a in _finger_actuators(hand, finger):
            ctrl[a] = _flex_target(hand, a, 0.6)
    closed = settle(hand, ctrl)
    for finger in ("index", "middle", "ring", "little"):
        moved = tip_in_palm(hand, closed, finger) - tips[finger]
        assert moved[2] < -0.02, (finger, moved)


# --------------------------------------------------------------------------------------------------------------
# dynamics: coupling, fingertips, stability


@pytest.mark.parametrize("name", BUNDLED)
def test_coupling_matrix_is_what_the_simulation_does(name):
    """Drive one actuator at a time: every joint goes to J @ u (the coupled joints follow their ratios)."""
    hand = load(name)
    J, base = hand.J, rest_ctrl(hand)
    lo, hi = hand.model.actuator_ctrlrange[hand.actuator_index()].T
    for a in range(len(hand.actuators)):
        ctrl = base.copy()
        far = hi[a] if hi[a] - base[a] >= base[a] - lo[a] else lo[a]
        ctrl[a] = base[a] + 0.7 * (far - base[a])
        q = joint_values(hand, settle(hand, ctrl))
        expected = J @ ctrl
        assert np.allclose(q, expected, atol=0.02), (hand.actuators[a], q - expected)
        moved = np.abs(J[:, a]) > 0
        assert np.all(np.abs(q[moved] - (J @ base)[moved]) > 0.05), hand.actuators[a]


@pytest.mark.parametrize("name", BUNDLED)
def test_random_targets_are_reached_and_held(name):
    """2 s free simulation with random in-range targets: finite, at rest, joints near J @ u."""
    hand = load(name)
    rng = np.random.default_rng(7)
    lo, hi = hand.model.actuator_ctrlrange[hand.actuator_index()].T
    for _ in range(3):
        ctrl = rng.uniform(lo, hi)
        data = settle(hand, ctrl, seconds=2.0)
        assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
        assert np.abs(data.qvel).max() < 0.05
        assert np.allclose(joint_values(hand, data), hand.J @ ctrl, atol=0.03)
        # with contacts on (thumb against fingers may block a target) the hand stays finite and un-jammed
        data = settle(hand, ctrl, seconds=2.0, contacts=True)
        assert np.all(np.isfinite(data.qpos)) and np.abs(data.qvel).max() < 0.5
        assert _max_penetration(data) < 0.004


@pytest.mark.parametrize("name", BUNDLED)
def test_fingertips_move_when_their_finger_flexes(name):
    hand = load(name)
    rest = settle(hand, rest_ctrl(hand), seconds=0.5)
    for finger in hand.toml["fingers"]:
        ctrl = rest_ctrl(hand)
        for a in _finger_actuators(hand, finger, flexion_only=True):
            ctrl[a] = _flex_target(hand, a, 0.8)
        flexed = settle(hand, ctrl)
        moved = {f: np.linalg.norm(tip_in_palm(hand, flexed, f) - tip_in_palm(hand, rest, f)) for f in hand.toml["fingers"]}
        assert moved[finger] > 0.02, (finger, moved)
        assert all(v < 1e-3 for f, v in moved.items() if f != finger), (finger, moved)


@pytest.mark.parametrize("name", BUNDLED)
def test_scripted_power_grasp_closes_without_blowing_up(name):
    """A fist, as a person makes one: the four fingers close, then the thumb swings over them. Contacts on: the
    fingers curl back under the palm, the thumb lands on them without passing through, everything stays finite."""
    hand = load(name)
    fingers_closed = rest_ctrl(hand)
    for finger in ("index", "middle", "ring", "little"):
        for a in _finger_actuators(hand, finger):
            fingers_closed[a] = _flex_target(hand, a, 0.9)
    fist = fingers_closed.copy()
    for a in _finger_actuators(hand, "thumb") + _opposition_actuators(hand):
        fist[a] = _flex_target(hand, a, 0.8)
    open_data = settle(hand, rest_ctrl(hand), seconds=0.2)
    data = mujoco.MjData(hand.model)
    for ctrl in (fingers_closed, fist):
        data.ctrl[hand.actuator_index()] = ctrl
        for _ in range(750):
            mujoco.mj_step(hand.model, data)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qacc))
    assert np.abs(data.qvel).max() < 0.5
    assert _max_penetration(data) < 0.004
    for finger in ("index", "middle", "ring", "little"):
        open_tip, closed_tip = tip_in_palm(hand, open_data, finger), tip_in_palm(hand, data, finger)
        assert closed_tip[0] < open_tip[0] - 0.05, finger  # curled back towards the wrist
        assert closed_tip[2] < 0.0, finger  # on the palm side of the palm frame
    thumb_open, thumb_closed = tip_in_palm(hand, open_data, "thumb"), tip_in_palm(hand, data, "thumb")
    assert thumb_closed[1] < thumb_open[1] - 0.03  # swung in front of the palm, towards the little finger
    assert np.all(hand.model.jnt_range[:, 0] - 0.02 <= data.qpos)
    assert np.all(data.qpos <= hand.model.jnt_range[:, 1] + 0.02)


@pytest.mark.parametrize("name", BUNDLED)
def test_power_grasp_holds_a_cylinder_against_gravity_from_any_side(name):
    """Collision geometry good enough to grasp with: a 150 g cylinder (radius 2-2.5 cm) is held still while the thumb
    opposes, the fingers close and the thumb closes (as the annotator's hand holds the object), then released: under
    gravity from each of the six palm-frame directions it stays in the hand (moves < 2.5 cm in 2 s, several contacts,
    shallow penetration)."""
    hand = load(name)
    x, z, radius = HELD_CYLINDER[name]
    spec = mujoco.MjSpec.from_file(str(HANDS_DIR / name / hand.toml["hand"]["model"]))
    body = spec.worldbody.add_body(name="held", pos=[x, 0.0, z], quat=[np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])
    body.add_freejoint()
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, 0.05, 0.0], mass=0.15,
                  friction=[1.0, 0.005, 0.0001], condim=4)
    model = spec.compile()
    held = model.body("held").id
    qadr, vadr = model.jnt_qposadr[model.body_jntadr[held]], model.jnt_dofadr[model.body_jntadr[held]]
    act = [model.actuator(a).id for a in hand.actuators]
    oppose = rest_ctrl(hand)
    for a in _opposition_actuators(hand):
        oppose[a] = _flex_target(hand, a, 0.7)
    wrap = oppose.copy()
    for finger in ("index", "middle", "ring", "little"):
        for a in _finger_actuators(hand, finger):
            wrap[a] = _flex_target(hand, a, 0.8)
    close = wrap.copy()
    for a in _finger_actuators(hand, "thumb"):
        close[a] = _flex_target(hand, a, 0.7)
    hand_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] != held and model.geom_bodyid[g] != 0}
    for gravity in np.vstack([np.eye(3), -np.eye(3)]) * 9.81:
        data = mujoco.MjData(model)
        model.opt.gravity[:] = 0.0
        pinned = data.qpos[qadr:qadr + 7].copy()
        for ctrl in (oppose, wrap, close):
            data.ctrl[act] = ctrl
            for _ in range(400):
                mujoco.mj_step(model, data)
                data.qpos[qadr:qadr + 7] = pinned
                data.qvel[vadr:vadr + 6] = 0.0
        for _ in range(100):  # released, no gravity yet: the grasp settles
            mujoco.mj_step(model, data)
        start = data.xpos[held].copy()
        model.opt.gravity[:] = gravity
        for _ in range(1000):
            mujoco.mj_step(model, data)
        model.opt.gravity[:] = [0.0, 0.0, -9.81]
        touching = [i for i in range(data.ncon) if held in (model.geom_bodyid[data.contact[i].geom1],
                                                            model.geom_bodyid[data.contact[i].geom2])
                    and {data.contact[i].geom1, data.contact[i].geom2} & hand_geoms]
        assert np.all(np.isfinite(data.qpos)), gravity
        assert np.linalg.norm(data.xpos[held] - start) < 0.025, (gravity, data.xpos[held] - start)
        assert len(touching) >= 3, (gravity, len(touching))
        assert _max_penetration(data) < 0.004, gravity


# --------------------------------------------------------------------------------------------------------------
# kinematics against the public models in ../shared/data/hands


# reference model, its palm body, rotation from that body's frame to our palm convention (rows: our x, y, z),
# joint name pairs (ours, theirs) and the largest allowed origin difference in metres.
def _reference(name: str):
    if name == "inspire":
        folder = require_shared("hands", "inspire_hand_robosuite")
        model = mujoco.MjModel.from_xml_path(str(folder / "inspire_right_hand.xml"))
        theirs = {"thumb_yaw": "joint_r_thumb_proximal_1", "thumb_pitch": "joint_r_thumb_proximal_2",
                  "thumb_intermediate": "joint_r_thumb_middle", "thumb_distal": "joint_r_thumb_distal"}
        for finger, their in (("index", "index"), ("middle", "middle"), ("ring", "ring"), ("little", "pinky")):
            theirs[f"{finger}_proximal"] = f"joint_r_{their}_proximal"
            theirs[f"{finger}_intermediate"] = f"joint_r_{their}_distal"
        return model, "r_palm", np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float), theirs
    if name == "shadow":
        folder = require_shared("hands", "shadow_hand_menagerie")
        model = mujoco.MjModel.from_xml_path(str(folder / "right_hand.xml"))
        theirs = {model.joint(j).name: model.joint(j).name for j in range(model.njnt)}
        return model, "rh_palm", np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float), theirs
    if name == "hnu":
        folder = require_shared("hands", "hnu_hand_unifucgrasp")
        spec = mujoco.MjSpec.from_file(str(folder / "hunan_hand.urdf"))
        for mesh in spec.meshes:
            mesh.file = os.path.basename(mesh.file)
        spec.meshdir = str(folder / "meshes")
        spec.compiler.fusestatic = False
        model = spec.compile()
        theirs = {model.joint(j).name: model.joint(j).name for j in range(model.njnt)}
        return model, "plam_link", np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float), theirs
    raise AssertionError(name)


def _joint_frames(model: mujoco.MjModel, body: str, P: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    b = model.body(body).id
    R0, p0 = data.xmat[b].reshape(3, 3), data.xpos[b]
    return {model.joint(j).name: (P @ R0.T @ (data.xanchor[j] - p0), P @ R0.T @ data.xaxis[j]) for j in range(model.njnt)}


@pytest.mark.shared
@pytest.mark.parametrize("name", BUNDLED)
def test_joint_origins_and_axes_match_the_public_model(name):
    hand = load(name)
    ref_model, ref_body, P, theirs = _reference(name)
    ours = _joint_frames(hand.model, hand.toml["palm"]["body"], np.eye(3))
    ref = _joint_frames(ref_model, ref_body, P)
    assert set(theirs) == set(hand.joints)
    for joint, their in theirs.items():
        (p, a), (p_ref, a_ref) = ours[joint], ref[their]
        assert np.linalg.norm(p - p_ref) < 1e-3, (joint, p, p_ref)
        assert float(a @ a_ref) > 0.999, (joint, a, a_ref)


# --------------------------------------------------------------------------------------------------------------
# through server.robots, once the loader has landed


def _has_loader() -> bool:
    try:
        from server.robots import compile_hand, load_hand  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _has_loader(), reason="server.robots.load_hand has not landed yet")
@pytest.mark.parametrize("name", BUNDLED)
def test_loads_and_validates_through_server_robots(name):
    """The loader reads our files as we wrote them: names, limits, J; `check_hand` has nothing to object to; J derived
    from the model's tendons/equalities equals hand.toml's matrix; the hand mounts on the six-DoF base; the mirrored
    left hand compiles with the same DoF."""
    from server.robots import (
        check_hand,
        compile_hand,
        coupling_from_model,
        load_hand,
        mirror_hand,
        mount_on_base,
    )

    hand = load(name)
    desc = load_hand(name)
    assert desc.name == name and desc.model_format == "mjcf" and desc.handedness == "right"
    assert list(desc.joint_names) == hand.joints and list(desc.actuator_names) == hand.actuators
    assert np.allclose(desc.coupling, hand.J)
    model = compile_hand(desc)
    assert (model.nq, model.nu) == EXPECTED_DOF[name]
    expected_limits = np.array([hand.model.jnt_range[hand.model.joint(j).id] for j in hand.joints])
    assert np.allclose(desc.limits, expected_limits)
    assert np.allclose(desc.actuator_ranges, hand.model.actuator_ctrlrange[hand.actuator_index()])
    report = check_hand(desc, model)
    assert report.ok, report.errors
    assert not [w for w in report.warnings if "placeholder" in w], report.warnings
    assert np.allclose(coupling_from_model(model, desc), hand.J, atol=1e-6)
    mounted = mount_on_base(desc).compile()
    assert mounted.nq == EXPECTED_DOF[name][0] + 6 and mounted.nu == EXPECTED_DOF[name][1] + 6
    left = mirror_hand(desc)
    left_model = compile_hand(left)
    assert left.handedness == "left" and (left_model.nq, left_model.nu) == EXPECTED_DOF[name]


# --------------------------------------------------------------------------------------------------------------
# helpers


def _body_depth(model: mujoco.MjModel, body: int) -> int:
    depth = 0
    while body != 0:
        body = model.body_parentid[body]
        depth += 1
    return depth


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body != 0:
        if body == ancestor:
            return True
        body = model.body_parentid[body]
    return ancestor == 0


def _finger_actuators(hand: Hand, finger: str, flexion_only: bool = True) -> list[int]:
    """Actuators (hand.toml order) that flex this finger (or, with flexion_only=False, every actuator it has)."""
    names = list(FLEXION[hand.name][finger])
    if not flexion_only:
        rows = [hand.joints.index(j) for j in hand.toml["fingers"][finger]["joints"]]
        names = [n for a, n in enumerate(hand.actuators) if np.any(hand.J[rows, a] != 0)]
    return [hand.actuators.index(n) for n in names]


def _opposition_actuators(hand: Hand) -> list[int]:
    return [hand.actuators.index(n) for n in OPPOSITION[hand.name]]


def _flex_target(hand: Hand, a: int, fraction: float) -> float:
    """A target ``fraction`` of the way from rest to the end of the actuator's range that closes the hand."""
    name = hand.actuators[a]
    sign = {**OPPOSITION[hand.name], **{k: v for f in FLEXION[hand.name].values() for k, v in f.items()}}[name]
    lo, hi = hand.model.actuator_ctrlrange[hand.model.actuator(name).id]
    rest = float(np.clip(0.0, lo, hi))
    end = hi if sign > 0 else lo
    return rest + fraction * (end - rest)


def _max_penetration(data: mujoco.MjData) -> float:
    return max([-data.contact[i].dist for i in range(data.ncon)] + [0.0])


@pytest.mark.parametrize("name", ["shadow", "hnu"])
def test_unifucgrasp_exporter_uses_the_hand_toml_order(name):
    """The exporter's joint order and the hand description's [export] list are one order, not two."""
    from annotation_db.export import unifucgrasp

    order = load(name).toml["export"]["unifucgrasp_joints"]
    exporter = {"shadow": unifucgrasp.SHADOW_JOINTS, "hnu": unifucgrasp.HNU_JOINTS}[name]
    assert list(exporter) == list(order)
