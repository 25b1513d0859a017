"""`ufg hands list | show | check | import | remove` through server.cli.main (exit codes 0 / 1 / 2)."""

from __future__ import annotations

import json

import pytest

from server.cli import main
from tests.conftest import require_shared


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_list_and_show_bundled(capsys, ufg_env):
    code, out, _ = run(capsys, "hands", "list", "--json")
    assert code == 0
    rows = json.loads(out)
    assert {"shadow", "inspire", "hnu"} <= {r["name"] for r in rows}
    assert all(r["source"] == "bundled" for r in rows)
    code, out, _ = run(capsys, "hands", "show", "inspire", "--json")
    assert code == 0
    doc = json.loads(out)
    assert doc["dof"] == 12 and len(doc["actuators"]) == 6
    assert set(doc["fingertips"]) == {"thumb", "index", "middle", "ring", "little"}
    assert all(j["limits"][0] < j["limits"][1] for j in doc["joints"])
    assert len(doc["coupling"]) == 12 and len(doc["coupling"][0]) == 6
    code, out, _ = run(capsys, "hands", "show", "inspire_left")
    assert code == 0 and "inspire_left (left" in out


def test_check_ok_and_failing(capsys, ufg_env, tmp_path):
    code, out, _ = run(capsys, "hands", "check", "shadow")
    assert code == 0 and "shadow: ok" in out
    # a hand whose palm frame points backwards: loads, but the FK sanity check fails with the reason
    hand = tmp_path / "backwards"
    hand.mkdir()
    (hand / "pinch.xml").write_text("""<mujoco><compiler angle="radian"/><worldbody><body name="palm">
      <geom type="box" size="0.03 0.01 0.04"/>
      <body name="f" pos="0 0 0.05"><joint name="j" axis="1 0 0" range="0 1.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.007"/><site name="tip" pos="0 0 0.04"/></body>
    </body></worldbody><actuator><position name="a" joint="j" ctrlrange="0 1.5"/></actuator></mujoco>""")
    (hand / "hand.toml").write_text("""[hand]
name = "backwards"
model = "pinch.xml"
joints = ["j"]
[palm]
body = "palm"
quat_wxyz = [0.0, 1.0, 0.0, 0.0]
[fingers.index]
joints = ["j"]
tip = "tip"
tip_kind = "site"
[actuators]
names = ["a"]
""")
    code, out, _ = run(capsys, "hands", "check", str(hand))
    assert code == 1
    assert "FAILED" in out and "not distal of the palm centre" in out


def test_check_of_a_hand_that_does_not_compile(capsys, ufg_env, tmp_path):
    hand = tmp_path / "broken"
    hand.mkdir()
    (hand / "m.xml").write_text('<mujoco><worldbody><body name="p"><joint name="j"/><geom type="mesh" mesh="x"/>'
                                "</body></worldbody></mujoco>")  # fmt: skip
    (hand / "hand.toml").write_text(
        '[hand]\nname = "broken"\nmodel = "m.xml"\njoints = ["j"]\n[palm]\nbody = "p"\n'
    )
    code, out, _ = run(capsys, "hands", "check", str(hand))
    assert code == 1 and "FAILED" in out and "cannot compile" in out


def test_missing_hand_is_exit_2(capsys, ufg_env):
    code, _, err = run(capsys, "hands", "show", "nope")
    assert code == 2 and "no hand named 'nope'" in err
    code, _, err = run(capsys, "hands", "check", "nope")
    assert code == 2 and "no hand named 'nope'" in err


@pytest.mark.shared
def test_import_show_check_remove(capsys, ufg_env):
    path = require_shared("hands", "hnu_hand_unifucgrasp", "hunan_hand.urdf")
    code, out, _ = run(capsys, "hands", "import", str(path), "--name", "hnu_cli", "--json")
    assert code == 0
    doc = json.loads(out)
    assert doc["fingers"]["thumb"] == "thumb_tip" and doc["dof"] == 20
    code, out, _ = run(capsys, "hands", "list")
    assert "hnu_cli" in out and "imported" in out
    code, out, _ = run(capsys, "hands", "check", "hnu_cli")
    assert code == 0 and "placeholders" in out
    code, _, err = run(capsys, "hands", "import", str(path), "--name", "hnu_cli")
    assert code == 2 and "already imported" in err
    code, _, err = run(capsys, "hands", "import", str(path), "--name", "hnu_cli2", "--finger", "thumb")
    assert code == 2 and "FINGER=VALUE" in err
    code, out, _ = run(
        capsys, "hands", "import", str(path), "--name", "hnu_cli2", "--tip", "thumb=th_mid_link"
    )
    assert code == 0 and "th_mid_link" in out
    code, out, _ = run(capsys, "hands", "remove", "hnu_cli")
    assert code == 0
    code, _, err = run(capsys, "hands", "remove", "hnu_cli")
    assert code == 2
    code, _, err = run(capsys, "hands", "remove", "shadow")
    assert code == 2 and "bundled" in err
