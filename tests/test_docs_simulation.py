"""docs/simulation.md as written: its "Try it" commands run with the exit codes it promises, on the real recording,
and the ``UFG_LIFT_*`` settings it and docs/deployment.md name are the ones the server reads."""

from __future__ import annotations

import json
import re

from conftest import require_shared
from doc_blocks import REPO, ufg_commands

from server.cli import main
from server.core.config import Settings


def test_the_guides_commands_run(ufg_env, tmp_path, capsys):
    recording = require_shared("human", "recorded_keypoints", "human_joint_right.npy")
    shared = recording.parents[2]
    commands = ufg_commands("docs/simulation.md", "## Try it")
    assert [tuple(argv[:2]) for argv, _ in commands] == [("sim", "grasp"), ("sim", "lift"), ("sim", "grasp"),
                                                         ("sim", "replay")]  # fmt: skip
    for argv, comment in commands:
        argv = [a.replace("../shared/data", str(shared)).replace("/tmp/", f"{tmp_path}/") for a in argv]
        code = main(argv)
        out, err = capsys.readouterr()
        expected = 1 if "exit 1" in comment else 0
        assert code == expected, f"`ufg {' '.join(argv)}` exited {code}, the guide says {expected}: {err[-500:]}"
        if argv[:2] == ["sim", "lift"]:
            assert "max_rotation_deg': 10.0" in out and "passed: " in out
        if "--pose" in argv:
            assert "no finger touched" in json.loads(out)["note"]
        if argv[:2] == ["sim", "replay"]:
            assert out.startswith("621 frames (621 valid) of inspire on bottle_small"), out
    record = json.loads((tmp_path / "grasp.json").read_text())
    assert record["hand"] == "inspire" and record["lift_passed"] is True and record["force_closure"] is True
    assert len((tmp_path / "frames.jsonl").read_text().splitlines()) == 621


def test_the_lift_settings_named_in_the_docs_are_the_servers():
    """docs/deployment.md names every lift setting; docs/simulation.md the test's criteria (what
    ``Settings.lift_params`` reads: all but where the test runs, the lift workers)."""
    fields = {f"UFG_{name.upper()}" for name in Settings.model_fields if name.startswith("lift_")}
    workers = {"UFG_LIFT_WORKERS", "UFG_LIFT_WORKER_NICE", "UFG_LIFT_DRAIN_S"}
    assert workers < fields and len(fields - workers) == 6
    for doc, want in (("docs/simulation.md", fields - workers), ("docs/deployment.md", fields)):
        named = set(re.findall(r"UFG_LIFT_[A-Z_]+", (REPO / doc).read_text(encoding="utf-8"))) - {"UFG_LIFT_"}
        assert named == want, (doc, named ^ want)
