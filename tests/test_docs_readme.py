"""The README's "first tour" runs as written: every command in that block exits 0 on the real recording.

The block is read from README.md itself (so the test follows the docs), `../shared/data` is the shared data folder
(``UFG_SHARED_DATA``) and `/tmp/` a per-test folder; each command runs in-process through ``server.cli.main`` in a
fresh ``UFG_DATA_DIR``.
"""

from __future__ import annotations

import json
from pathlib import Path

from conftest import require_shared
from doc_blocks import ufg_commands

from server.cli import main


def tour_commands() -> list[list[str]]:
    return [argv for argv, _ in ufg_commands("README.md", "## A first tour")]


def test_tour_block_is_found():
    names = [tuple(a[:2]) for a in tour_commands()]
    assert ("sim", "replay") in names and ("hands", "list") in names and len(names) >= 6, names


def test_readme_tour_runs(ufg_env, tmp_path, capsys):
    recording = require_shared("human", "recorded_keypoints", "human_joint_right.npy")
    shared = recording.parents[2]
    outputs = []
    for argv in tour_commands():
        argv = [a.replace("../shared/data", str(shared)).replace("/tmp/", f"{tmp_path}/") for a in argv]
        try:
            code = main(argv)
        except SystemExit as exc:  # `ufg --help`
            code = exc.code
        out, err = capsys.readouterr()
        assert code == 0, f"`ufg {' '.join(argv)}` exited {code}: {err.strip()[-500:]}"
        if "--out" in argv:
            outputs.append(Path(argv[argv.index("--out") + 1]))
        if argv[:2] == ["hands", "show"] and "--json" in argv:
            assert json.loads(out)["name"] == argv[2]
        if argv[:2] == ["hands", "list"]:
            assert {"shadow", "inspire", "hnu"} <= {line.split()[0] for line in out.splitlines() if line}
        if argv[:2] == ["sim", "replay"]:
            assert out.startswith("621 frames (621 valid)"), out
    assert outputs, "the tour writes no file"
    for path in outputs:
        lines = path.read_text(encoding="utf-8").splitlines()
        assert len(lines) == 621, path
        assert all("error" not in json.loads(line) for line in lines), path
