"""HandDescription: hand.toml parsing and writing, dict round trip, validation errors, coupling from the model,
and the bundled hands (assets/hands: shadow, inspire, hnu must be there) loading through server.robots."""

from __future__ import annotations

import json
import tomllib

import mujoco
import numpy as np
import pytest

from server.robots import (
    HandDescription,
    HandFormatError,
    HandNotFoundError,
    HandValidationError,
    check_hand,
    compile_hand,
    coupling_from_model,
    list_hands,
    load_hand,
)
from server.robots.description import HUMAN_JOINT_NAMES, dumps_toml, parse_hand_table
from server.robots.loader import BUNDLED_HANDS_DIR

# name -> (joints, actuators): the DoF issue 2 asks of the paper's three hands
BUNDLED_DOF = {"shadow": (24, 20), "inspire": (12, 6), "hnu": (20, None)}

TWO_FINGER = """<mujoco model="pinch">
  <compiler angle="radian"/>
  <worldbody>
    <body name="palm">
      <geom type="box" size="0.03 0.01 0.04"/>
      <body name="index_base" pos="0.015 0 0.045">
        <joint name="index_mcp" axis="1 0 0" range="0 1.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.007"/>
        <body name="index_mid" pos="0 0 0.04">
          <joint name="index_pip" axis="1 0 0" range="0 1.5"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.03" size="0.007"/>
          <site name="index_tip" pos="0 0 0.03"/>
        </body>
      </body>
      <body name="thumb_base" pos="0.03 -0.02 0.0">
        <joint name="thumb_j" axis="0 1 0" range="0 1.2"/>
        <geom type="capsule" fromto="0 0 0 0 -0.02 0.04" size="0.008"/>
        <site name="thumb_tip" pos="0 -0.02 0.04"/>
      </body>
    </body>
  </worldbody>
  <equality><joint joint1="index_pip" joint2="index_mcp" polycoef="0 0.8 0 0 0"/></equality>
  <actuator>
    <position name="index_act" joint="index_mcp" ctrlrange="0 1.5" kp="2"/>
    <position name="thumb_act" joint="thumb_j" kp="2" gear="2"/>
  </actuator>
</mujoco>
"""

TWO_FINGER_TOML = """
[hand]
name = "pinch"
version = 3
handedness = "right"
model = "pinch.xml"
joints = ["index_mcp", "index_pip", "thumb_j"]
description = "a test gripper"

[palm]
body = "palm"
pos = [0.0, 0.0, 0.02]
quat_wxyz = [0.7071068, 0.0, -0.7071068, 0.0]

[fingers.index]
joints = ["index_mcp", "index_pip"]
tip = "index_tip"
tip_kind = "site"

[fingers.thumb]
joints = ["thumb_j"]
tip = "thumb_tip"
tip_kind = "site"

[limits]
thumb_j = [0.1, 1.0]

[actuators]
names = ["index_act", "thumb_act"]

[mapping.index]
human = ["index_mcp_flex", "index_pip_flex"]
robot = ["index_mcp", "index_pip"]
W = [[1.0, 0.0], [0.0, 0.9]]
b = [0.0, 0.05]

[calibration]
version = 2
"""


@pytest.fixture()
def pinch(tmp_path):
    (tmp_path / "pinch.xml").write_text(TWO_FINGER)
    (tmp_path / "hand.toml").write_text(TWO_FINGER_TOML)
    return tmp_path


def test_load_fills_from_model(pinch):
    desc = load_hand(pinch)
    assert desc.name == "pinch" and desc.version == 3 and desc.calibration_version == 2
    assert desc.dof == 3 and desc.n_actuators == 2
    np.testing.assert_allclose(desc.limits, [[0, 1.5], [0, 1.5], [0.1, 1.0]])  # override wins for thumb_j
    np.testing.assert_allclose(desc.actuator_ranges[0], [0, 1.5])
    np.testing.assert_allclose(
        desc.actuator_ranges[1], [0.1, 1.0]
    )  # unlimited servo borrows its joint's limits
    # no [coupling]: J from the model: actuator joints (1/gear) and the equality index_pip = 0.8 index_mcp
    assert desc.coupling_source == "model"
    np.testing.assert_allclose(desc.coupling, [[1.0, 0.0], [0.8, 0.0], [0.0, 0.5]])
    assert desc.mapping["index"].W.shape == (2, 2)
    assert check_hand(desc, compile_hand(desc)).ok


def test_toml_and_dict_round_trip(pinch):
    desc = load_hand(pinch)
    text = desc.to_toml("pinch.xml", explicit_coupling=True)
    (pinch / "hand.toml").write_text(text)
    again = load_hand(pinch)
    assert again.coupling_source == "matrix"
    for field in ("name", "version", "handedness", "joint_names", "actuator_names", "calibration_version"):
        assert getattr(again, field) == getattr(desc, field)
    np.testing.assert_allclose(again.coupling, desc.coupling)
    np.testing.assert_allclose(again.limits, desc.limits)
    np.testing.assert_allclose(again.palm.quat_wxyz, desc.palm.quat_wxyz)
    assert again.fingers == desc.fingers
    np.testing.assert_allclose(again.mapping["index"].b, [0.0, 0.05])
    d = json.loads(json.dumps(desc.to_dict()))
    back = HandDescription.from_dict(d)
    assert back.joint_names == desc.joint_names and back.fingers == desc.fingers
    np.testing.assert_allclose(back.coupling, desc.coupling)
    np.testing.assert_allclose(back.actuator_ranges, desc.actuator_ranges)
    assert back.limit_overrides == {"thumb_j": (0.1, 1.0)}


def test_dumps_toml_is_valid_toml():
    doc = {
        "a": {"x": 1, "y": [1.5, 2.0], "s": 'q"uote', "t": {"m": [[1.0, 0.0], [0.0, 1.0]]}},
        "b": {"flag": True},
    }
    assert tomllib.loads(dumps_toml(doc)) == doc


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('name = "pinch"', 'name = "bad name!"'), "name"),
        (lambda t: t.replace('handedness = "right"', 'handedness = "both"'), "handedness"),
        (lambda t: t.replace("[palm]", "[palmx]"), r"missing table \[palm\]"),
        (lambda t: t.replace("[fingers.thumb]", "[fingers.sixth]"), "unknown finger"),
        (lambda t: t.replace("W = [[1.0, 0.0], [0.0, 0.9]]", "W = [[1.0, 0.0]]"), "shape"),
        (
            lambda t: t.replace("quat_wxyz = [0.7071068, 0.0, -0.7071068, 0.0]", "quat_wxyz = [0, 0, 0, 0]"),
            "zero quaternion",
        ),
        (lambda t: t + "\n[coupling]\nmatrix = [[1.0]]\n", "shape"),
        (lambda t: t.replace("[hand]", "[hand"), "not valid TOML"),
    ],
)
def test_malformed_hand_toml(pinch, edit, message):
    (pinch / "hand.toml").write_text(edit(TWO_FINGER_TOML))
    with pytest.raises(HandFormatError, match=message):
        load_hand(pinch)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('tip = "index_tip"', 'tip = "nowhere"'), "fingertip site 'nowhere'"),
        (
            lambda t: t.replace(
                'joints = ["index_mcp", "index_pip", "thumb_j"]', 'joints = ["index_mcp", "thumb_j"]'
            ),
            "missing from",
        ),
        (
            lambda t: t.replace('names = ["index_act", "thumb_act"]', 'names = ["index_act", "ghost"]'),
            "'ghost'",
        ),
        (lambda t: t.replace('body = "palm"', 'body = "hand"'), "palm body"),
        (
            lambda t: t.replace(
                'human = ["index_mcp_flex", "index_pip_flex"]', 'human = ["index_mcp_flex", "elbow"]'
            ),
            "not a human joint",
        ),
        (lambda t: t.replace("thumb_j = [0.1, 1.0]", "thumb_j = [1.0, 0.1]"), "lo >= hi"),
        (
            lambda t: t.replace('tip = "thumb_tip"', 'tip = "palm"\ntip_kind = "body"').replace(
                'tip_kind = "site"\n\n[limits]', "\n[limits]"
            ),
            "moves 0.00 mm",
        ),
    ],
)
def test_description_that_does_not_match_its_model(pinch, edit, message):
    (pinch / "hand.toml").write_text(edit(TWO_FINGER_TOML))
    with pytest.raises(HandValidationError, match=message):
        load_hand(pinch)


def test_unknown_hand_name():
    with pytest.raises(HandNotFoundError, match="no hand named"):
        load_hand("no_such_hand")


def test_coupling_from_urdf_mimic(tmp_path):
    urdf = tmp_path / "g.urdf"
    urdf.write_text("""<robot name="gripper">
  <link name="base"><visual><geometry><box size="0.05 0.02 0.05"/></geometry></visual>
    <inertial><mass value="0.1"/><inertia ixx="1e-5" iyy="1e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="left"><collision><geometry><box size="0.01 0.01 0.04"/></geometry></collision>
    <inertial><mass value="0.01"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="right"><collision><geometry><box size="0.01 0.01 0.04"/></geometry></collision>
    <inertial><mass value="0.01"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j_left" type="revolute"><parent link="base"/><child link="left"/><origin xyz="0.02 0 0.05"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="1.0" effort="1" velocity="1"/></joint>
  <joint name="j_right" type="revolute"><parent link="base"/><child link="right"/><origin xyz="-0.02 0 0.05"/>
    <axis xyz="0 1 0"/><limit lower="-1.0" upper="0" effort="1" velocity="1"/><mimic joint="j_left" multiplier="-1" offset="0"/></joint>
</robot>""")
    from server.robots.importer import _Ref
    from server.robots.model import urdf_mimic_joints

    mimic = urdf_mimic_joints(urdf)
    assert [(m.joint, m.leader, m.multiplier) for m in mimic] == [("j_right", "j_left", -1.0)]
    from server.robots.description import GeneratedActuators

    ref = _Ref(urdf, "urdf", ["j_left_act"], GeneratedActuators(["j_left"]))
    model = compile_hand(ref)
    assert model.neq == 1  # the mimic became a joint equality the simulation enforces
    J = coupling_from_model(model, ["j_left", "j_right"], ["j_left_act"])
    np.testing.assert_allclose(J, [[1.0], [-1.0]])
    data = mujoco.MjData(model)
    data.ctrl[0] = 0.6
    for _ in range(1500):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos, [0.6, -0.6], atol=0.03)


def test_human_joint_names_match_k2j():
    k2j = pytest.importorskip("server.human.k2j")
    assert tuple(k2j.HUMAN_JOINT_NAMES) == HUMAN_JOINT_NAMES


def test_parse_table_rejects_wrong_types(tmp_path):
    with pytest.raises(HandFormatError, match="list of names"):
        parse_hand_table(
            {"hand": {"name": "x", "model": "x.xml", "joints": "j1"}, "palm": {"body": "p"}},
            tmp_path / "hand.toml",
        )


# ---------------------------------------------------------------------------------------------------------------
# bundled hands (written by the hand-assets issue; must be present)
# ---------------------------------------------------------------------------------------------------------------


def test_bundled_paper_hands_are_present():
    present = {d.name for d in BUNDLED_HANDS_DIR.iterdir() if (d / "hand.toml").is_file()}
    assert {"shadow", "inspire", "hnu"} <= present
    assert {"shadow", "inspire", "hnu"} <= set(list_hands())


@pytest.mark.parametrize(
    "name", sorted(d.name for d in BUNDLED_HANDS_DIR.iterdir() if (d / "hand.toml").is_file())
)
def test_bundled_hand_loads_validates_and_checks(name):
    desc = load_hand(name)
    model = compile_hand(desc)
    report = check_hand(desc, model)
    assert report.ok, report.errors
    assert desc.handedness == "right"
    if name in BUNDLED_DOF:
        joints, actuators = BUNDLED_DOF[name]
        assert desc.dof == joints
        if actuators is not None:
            assert desc.n_actuators == actuators
    assert set(desc.fingers) == {"thumb", "index", "middle", "ring", "little"}
    derived = coupling_from_model(model, desc)
    if desc.coupling_source == "matrix":  # a hand-written J must agree with what the model does
        np.testing.assert_allclose(derived, desc.coupling, atol=1e-6)


@pytest.mark.parametrize(
    "name", sorted(d.name for d in BUNDLED_HANDS_DIR.iterdir() if (d / "hand.toml").is_file())
)
def test_detection_reproduces_the_bundled_descriptions(name):
    """The importer's detector, run on a bundled model, finds the fingers, tips and palm frame written by hand."""
    from server.robots.description import quat_to_matrix
    from server.robots.detect import detect_hand

    desc = load_hand(name)
    det = detect_hand(compile_hand(desc))
    assert det.handedness == desc.handedness
    assert det.palm.body == desc.palm.body
    np.testing.assert_allclose(det.palm.pos, desc.palm.pos, atol=2e-3)
    R = quat_to_matrix(det.palm.quat_wxyz).T @ desc.palm.rotation()
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 3.0
    assert det.fingers == desc.fingers


@pytest.mark.parametrize(
    ("names", "finger"),
    [
        (["rh_ffknuckle", "rh_FFJ4"], "index"),
        (["lh_lfmetacarpal", "lh_LFJ5"], "little"),
        (["r_pinky_proximal"], "little"),
        (["thj0", "th_base"], "thumb"),
        (["in_ankle_link", "in_pro_joint"], "index"),
        (["mi_mid_link"], "middle"),
        (["li_dis_link"], "little"),
        (["ri_pro_link"], "ring"),
        (["RightThumbTip"], "thumb"),
        (["IndexFinger2"], "index"),
    ],
)
def test_finger_names_recognised(names, finger):
    from server.robots.detect import finger_votes

    votes = finger_votes(names)
    assert max(votes, key=votes.get) == finger


@pytest.mark.parametrize(
    "names", [["spring_joint"], ["link_3"], ["third_link"], ["mid_link"], ["left_wrist"]]
)
def test_non_finger_names_give_no_vote(names):
    from server.robots.detect import finger_votes

    assert finger_votes(names) == {}


def test_quat_to_matrix_matches_mujoco_one_at_a_time_and_batched():
    """The one numpy quaternion -> matrix helper (the learn, interop and fingertip-FK code use it) against
    MuJoCo's ``mju_quat2Mat``, for unnormalised quaternions, singly and as a batch."""
    from server.robots.description import quat_to_matrix

    q = np.random.default_rng(0).normal(size=(64, 4))
    batch = quat_to_matrix(q)
    assert batch.shape == (64, 3, 3)
    for qi, Ri in zip(q, batch):
        want = np.zeros(9)
        mujoco.mju_quat2Mat(want, qi / np.linalg.norm(qi))
        assert np.allclose(Ri, want.reshape(3, 3), atol=1e-12)
        assert np.allclose(quat_to_matrix(qi), Ri, atol=1e-15)
