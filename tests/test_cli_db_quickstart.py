"""docs/database.md's "Quick start" block runs as written, in a fresh data dir, on the real DexFuncGrasp samples.

Every command exits 0; the import stores the two real grasps; the export then holds them. The import stores no
actuator values (DexFuncGrasp has none): the export writes them as NaN (unknown) instead of skipping the grasps.
"""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

from conftest import require_shared

from server.cli import main

REPO = Path(__file__).resolve().parents[1]


def quickstart_commands() -> list[list[str]]:
    text = (REPO / "docs" / "database.md").read_text(encoding="utf-8")
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```[^\n]*\n(.*?)```", section, re.DOTALL).group(1)
    commands = []
    for line in block.splitlines():
        line = re.split(r"\s#\s", line)[0].strip()
        if line:
            argv = shlex.split(line)
            assert argv[0] == "ufg", line
            commands.append(argv[1:])
    return commands


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _quickstart(ufg_env, tmp_path, capsys, monkeypatch) -> Path:
    """Run the block; return the export folder."""
    samples = require_shared("grasps", "dexfuncgrasp_samples")
    monkeypatch.chdir(tmp_path)  # `--out exports/shadow` lands here
    export_dir = None
    for argv in quickstart_commands():
        argv = [a.replace("../shared/data/grasps/dexfuncgrasp_samples", str(samples)) for a in argv]
        code, out, err = _run(argv, capsys)
        assert code == 0, f"`ufg {' '.join(argv)}` exited {code}: {err.strip()[-400:]}"
        if argv[:2] == ["import", "dexfuncgrasp"]:
            assert len(json.loads(out)["imported"]) == 2, out
        if argv[0] == "export":
            export_dir = tmp_path / argv[argv.index("--out") + 1]
    assert export_dir is not None and (export_dir / "manifest.json").is_file()
    return export_dir


def test_quickstart_commands_run(ufg_env, tmp_path, capsys, monkeypatch):
    names = [tuple(a[:2]) for a in quickstart_commands()]
    assert (
        ("db", "upgrade") in names
        and ("import", "dexfuncgrasp") in names
        and ("export",) in {n[:1] for n in names}
    )
    _quickstart(ufg_env, tmp_path, capsys, monkeypatch)


def test_quickstart_export_holds_the_imported_grasps(ufg_env, tmp_path, capsys, monkeypatch):
    export_dir = _quickstart(ufg_env, tmp_path, capsys, monkeypatch)
    manifest = json.loads((export_dir / "manifest.json").read_text())
    assert manifest["skipped"] == []
    assert sum(manifest["counts"]["grasps"].values()) == 2
    import pyarrow.parquet as pq

    tables = [pq.read_table(f) for f in sorted(export_dir.rglob("*.parquet"))]
    acts = [a for t in tables for a in t.column("actuator_values").to_pylist()]
    assert len(acts) == 2 and all(len(a) == 20 and all(math.isnan(v) for v in a) for a in acts)  # unknown
