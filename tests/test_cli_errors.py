"""Bad invocations across the `ufg` CLI: exit code 2 and one line `ufg: error: ...` on stderr, never a traceback.

A table of what newcomers get wrong (an unknown hand or object, a missing file, a junk file, a typo'd revision, a
studio that is not running), each run in-process through ``server.cli.main`` in a fresh ``UFG_DATA_DIR``, and one run
through the installed console script in a subprocess. Each row also names a word the message must contain, so a
generic message ("error") would fail.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from server.cli import main, one_line
from server.human.model import forward_kinematics

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def files(tmp_path) -> dict[str, Path]:
    """Inputs, good and bad, written into the test's folder."""
    rng = np.random.default_rng(7)
    out = {}
    angles = np.zeros((3, 20))
    kp = forward_kinematics(angles, np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3)), 0.09)
    out["keypoints"] = tmp_path / "hand.npy"
    np.save(out["keypoints"], kp)
    junk = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    for suffix in ("npy", "zip", "stl", "json"):
        out[f"junk_{suffix}"] = tmp_path / f"junk.{suffix}"
        out[f"junk_{suffix}"].write_bytes(junk)
    out["not_json"] = tmp_path / "broken.json"
    out["not_json"].write_text('{"samples": [1, 2', encoding="utf-8")
    out["bad_mjcf"] = tmp_path / "bad.xml"
    out["bad_mjcf"].write_text("<mujoco><worldbody>", encoding="utf-8")
    out["empty_folder"] = tmp_path / "empty"
    out["empty_folder"].mkdir()
    out["missing"] = tmp_path / "nowhere" / "missing.npy"
    return out


def _closed_port() -> int:
    """A local port nobody listens on (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# (id, argv with {placeholders}, a word the message must contain)
CASES = [
    # unknown hand / object
    ("hands show: unknown hand", ["hands", "show", "nosuchhand"], "nosuchhand"),
    ("hands check: unknown hand", ["hands", "check", "nosuchhand"], "known: "),
    ("hands remove: bundled hand", ["hands", "remove", "inspire"], "bundled"),
    ("retarget: unknown hand", ["retarget", "{keypoints}", "--hand", "nosuchhand"], "nosuchhand"),
    ("calibrate show: unknown hand", ["calibrate", "show", "nosuchhand"], "nosuchhand"),
    ("calibrate activate: unknown version", ["calibrate", "activate", "inspire", "7"], "version 7"),
    ("objects show: unknown object", ["objects", "show", "nosuchobject"], "nosuchobject"),
    ("objects remove: bundled object", ["objects", "remove", "mug_small"], "bundled"),
    (
        "sim grasp: unknown object",
        ["sim", "grasp", "--hand", "inspire", "--object", "nosuchobject"],
        "nosuchobject",
    ),
    (
        "sim replay: unknown hand",
        ["sim", "replay", "{keypoints}", "--hand", "nosuchhand", "--object", "mug_small"],
        "nosuchhand",
    ),
    (
        "sim replay: --limit below 1",
        ["sim", "replay", "{keypoints}", "--hand", "inspire", "--object", "mug_small", "--limit", "-1"],
        "--limit",
    ),
    (
        "sim grasp: bad pose",
        ["sim", "grasp", "--hand", "inspire", "--object", "mug_small", "--pose", "gap"],
        "K=V",
    ),
    # missing files
    ("k2j: missing file", ["k2j", "{missing}"], "not found"),
    ("hands import: missing file", ["hands", "import", "{missing}"], "missing.npy"),
    ("objects import: missing file", ["objects", "import", "{missing}", "--category", "mug"], "no such file"),
    ("sim lift: missing file", ["sim", "lift", "{missing}"], "missing.npy"),
    ("calibrate fit: missing samples", ["calibrate", "fit", "inspire", "{missing}"], "does not exist"),
    ("import dexfuncgrasp: not a folder", ["import", "dexfuncgrasp", "{missing}"], "not a folder"),
    ("k2j: a folder", ["k2j", "{empty_folder}"], "directory"),
    # junk files
    ("k2j: junk .npy", ["k2j", "{junk_npy}"], "not a keypoint file"),
    ("retarget: junk JSON", ["retarget", "{junk_json}", "--hand", "inspire"], "not a keypoint file"),
    ("hands import: junk zip", ["hands", "import", "{junk_zip}"], "zip"),
    ("hands import: wrong file type", ["hands", "import", "{junk_npy}"], ".urdf"),
    ("hands import: malformed MJCF", ["hands", "import", "{bad_mjcf}"], "malformed XML"),
    (
        "objects import: junk STL",
        ["objects", "import", "{junk_stl}", "--category", "mug"],
        "no triangle mesh",
    ),
    ("objects import: malformed MJCF", ["objects", "import", "{bad_mjcf}", "--category", "mug"], "MJCF"),
    ("objects import: unknown category", ["objects", "import", "{junk_stl}", "--category", "spoon"], "spoon"),
    ("sim lift: junk JSON", ["sim", "lift", "{junk_json}"], "JSON"),
    ("calibrate fit: truncated JSON", ["calibrate", "fit", "inspire", "{not_json}"], "JSON"),
    # database and server
    ("db upgrade: unknown revision", ["db", "upgrade", "--revision", "nosuchrev"], "nosuchrev"),
    ("db downgrade: below the first", ["db", "downgrade", "--revision", "-1"], "revision"),
    ("db current: bad URL", ["db", "current", "--db", "bogus://x"], "bogus"),
    (
        "export: not migrated",
        ["export", "--hand", "inspire", "--format", "npz", "--out", "{empty_folder}"],
        "ufg db",
    ),
    ("users token: unknown user", ["users", "token", "nosuchuser"], "nosuchuser"),
    ("serve: bad port", ["serve", "--port", "70000"], "65535"),
    (
        "replay: no token",
        [
            "replay",
            "{keypoints}",
            "--hand",
            "inspire",
            "--object",
            "mug_small",
            "--url",
            "http://127.0.0.1:{port}",
        ],
        "token",
    ),
    (
        "replay: no studio running",
        [
            "replay",
            "{keypoints}",
            "--hand",
            "inspire",
            "--object",
            "mug_small",
            "--token",
            "ufg_x",
            "--url",
            "http://127.0.0.1:{port}",
        ],
        "cannot reach",
    ),
]


def _argv(template: list[str], files: dict[str, Path], port: int) -> list[str]:
    values = {k: str(v) for k, v in files.items()} | {"port": str(port)}
    return [a.format(**values) for a in template]


@pytest.mark.parametrize(("argv", "needle"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_invocation_exits_2_with_one_line(ufg_env, files, capsys, monkeypatch, argv, needle):
    monkeypatch.delenv("UFG_TOKEN", raising=False)
    code = main(_argv(argv, files, _closed_port()))
    out, err = capsys.readouterr()
    assert code == 2, f"exit {code}; stderr: {err!r}"
    lines = err.strip().splitlines()
    assert lines, "no error message on stderr"
    assert lines[-1].startswith("ufg: error: "), err
    assert "Traceback" not in err and "Traceback" not in out
    assert needle in lines[-1], f"{needle!r} not in {lines[-1]!r}"
    errors = [ln for ln in lines if ln.startswith("ufg: error")]
    assert len(errors) == 1 and errors[0] == lines[-1], err


def test_nothing_was_written_for_refused_imports(ufg_env, files, capsys):
    """Refused hand and object imports leave the stores empty (no half-written folder)."""
    assert main(["hands", "import", str(files["bad_mjcf"])]) == 2
    assert main(["objects", "import", str(files["junk_stl"]), "--category", "mug"]) == 2
    capsys.readouterr()
    for store in ("hands", "objects"):
        folder = ufg_env / store
        assert not folder.exists() or not any(p for p in folder.iterdir() if not p.name.startswith(".")), (
            store
        )


def test_one_line_joins_multi_line_messages():
    assert one_line("bad.xml: not valid (XML parse error 15:\nError=XML_ERROR_PARSING\n)") == (
        "bad.xml: not valid (XML parse error 15: Error=XML_ERROR_PARSING)"
    )
    assert one_line("3 problems\n  joint a missing\n\n  joint  b missing") == (
        "3 problems; joint a missing; joint b missing"
    )
    assert one_line("") == "unknown error"


def test_argparse_mistakes_exit_2_with_usage(ufg_env, capsys):
    """A missing required option or an unknown subcommand is argparse's exit 2 with the command's usage."""
    with pytest.raises(SystemExit) as exc:
        main(["sim", "replay", "x.npy", "--hand", "inspire"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "the following arguments are required: --object" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as exc:
        main(["hand", "list"])
    assert exc.value.code == 2
    assert "invalid choice: 'hand'" in capsys.readouterr().err


def _console_script() -> list[str]:
    script = Path(sys.executable).with_name("ufg")
    return [str(script)] if script.exists() else [sys.executable, "-m", "server.cli"]


def test_console_script_unknown_hand_subprocess(tmp_path):
    env = {**os.environ, "UFG_DATA_DIR": str(tmp_path / "data")}
    env.pop("UFG_DATABASE_URL", None)
    proc = subprocess.run(
        [*_console_script(), "hands", "show", "nosuchhand"],
        check=False,
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.splitlines() == [
        "ufg: error: no hand named 'nosuchhand' (known: hnu, inspire, shadow; a path to a hand folder also works)"
    ]


@pytest.mark.parametrize(
    ("variable", "value", "needle"),
    [
        ("UFG_MAX_SESSIONS", "lots", "valid integer"),
        ("UFG_PARTS_WATCH_S", "-1", "greater than or equal to 0"),
        ("UFG_PORT", "80a", "valid integer"),
    ],
)
def test_a_bad_setting_in_the_environment_is_named_not_a_traceback(tmp_path, variable, value, needle):
    """A typo'd ``UFG_*`` variable: exit 2 and one line naming the variable, its value and what it must be (the
    server does not start, no command runs)."""
    env = {**os.environ, "UFG_DATA_DIR": str(tmp_path / "data"), variable: value}
    env.pop("UFG_DATABASE_URL", None)
    proc = subprocess.run([*_console_script(), "serve", "--port", "0"], check=False, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    (line,) = proc.stderr.splitlines()
    assert line.startswith(f"ufg: error: bad setting {variable}={value!r}: ") and needle in line, line
    assert not (tmp_path / "data").exists(), "nothing was created"


def test_capture_without_mediapipe_points_to_the_capture_page(ufg_env, capsys, monkeypatch):
    import importlib.util

    monkeypatch.setenv("UFG_CAPTURE_PYTHON", "")  # as if `make capture-venv` was never run

    if importlib.util.find_spec("mediapipe") is not None:
        pytest.skip("mediapipe is installed here: ufg capture would open a camera")
    code = main(["capture", "--hand", "inspire", "--object", "mug_small", "--token", "ufg_x"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith("ufg: error: ") and "numpy<2" in err and "/capture.html" in err
