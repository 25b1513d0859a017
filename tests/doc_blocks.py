"""The ``ufg`` commands of a guide's first bash block after a heading, as the guide's reader would type them."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def ufg_commands(doc: str, heading: str) -> list[tuple[list[str], str]]:
    """``(argv after 'ufg', the line's trailing comment)`` for each command line of the first fenced block after
    ``heading`` in ``doc`` (a path relative to the repository). Every line must run ``ufg``."""
    text = (REPO / doc).read_text(encoding="utf-8")
    section = text.split(heading, 1)[1]
    block = re.search(r"```[^\n]*\n(.*?)```", section, re.DOTALL).group(1)
    commands = []
    for line in block.splitlines():
        command, _, comment = line.partition(" # ")
        if command.strip():
            argv = shlex.split(command)
            assert Path(argv[0]).name == "ufg", line
            commands.append((argv[1:], comment.strip()))
    return commands
