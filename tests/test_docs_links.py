"""The newcomer's path through the docs: links resolve, and every `ufg ...` command the docs show exists.

- Every relative Markdown link in README.md and docs/*.md points at a file (or folder) that exists, and every
  `#anchor` (own page or another) names a heading of that page (GitHub's slug rules).
- Every `ufg ...` command in a fenced code block of README.md and docs/*.md, and every inline `` `ufg ...` `` span,
  names subcommands that exist in the argparse tree of ``server.cli.build_parser()`` and only options that the
  command's parser knows. Placeholders (`NAME`, `[--name NAME]`, `parquet|npz`) are read as the docs mean them.
- The README starts with what the studio is and then the two commands, `make run` and `make test`.
"""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from server.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

_FENCE = re.compile(r"^[ \t]*```[^\n]*\n(.*?)^[ \t]*```", re.DOTALL | re.MULTILINE)
_LINK = re.compile(r"(?<!!)\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_INLINE = re.compile(r"`(?:\S*/)?(ufg [^`\n]+)`")
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)


def _rel(page: Path) -> str:
    return page.relative_to(REPO).as_posix()


def _without_code(text: str) -> str:
    """The page without fenced blocks and inline code: links and headings are only read from prose."""
    text = _FENCE.sub("", text)
    return re.sub(r"`[^`\n]*`", "", text)


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, markup and punctuation dropped, spaces to '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
    text = text.replace("`", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = _FENCE.sub("", page.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for heading in _HEADING.findall(text):
        slug = github_slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def relative_links(page: Path) -> list[str]:
    links = _LINK.findall(_without_code(page.read_text(encoding="utf-8")))
    return [t for t in links if not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE)]  # http:, mailto:, ...


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_resolve(page):
    broken = []
    for target in relative_links(page):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading '#{anchor}' in {_rel(dest)}")
    assert not broken, f"{_rel(page)} has broken links:\n" + "\n".join(broken)


def test_the_link_checker_sees_links_and_anchors(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "# Left hands\n\n## The `hand.toml` format\n\n"
        "[ok](#left-hands) [bad](#right-hands) [fmt](#the-handtoml-format) [web](https://x.org/a) ![img](pic.png)\n"
        "```\n[not a link](nowhere.md)\n```\n",
        encoding="utf-8",
    )
    assert relative_links(page) == ["#left-hands", "#right-hands", "#the-handtoml-format"]
    assert anchors(page) == {"left-hands", "the-handtoml-format"}


# -- `ufg ...` commands --------------------------------------------------------------------------------------------
def _command_lines(text: str) -> list[str]:
    """`ufg ...` invocations: from fenced blocks (continuation lines joined, comments cut) and inline spans."""
    found = []
    for block in _FENCE.findall(text):
        block = re.sub(r"\\\n\s*", " ", block)
        for line in block.splitlines():
            line = re.split(r"\s#\s|\s#$", line)[0]
            m = re.search(r"(?:^|[\s;&|(])(?:\S*/)?ufg\s+(.*)$", line.strip())
            if m and not line.lstrip().startswith(("from ", "import ", ">>>")):
                found.append("ufg " + m.group(1))
    found += _INLINE.findall(_without_fences(text))
    return found


def _without_fences(text: str) -> str:
    return _FENCE.sub("", text)


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def _tokens(command: str) -> list[str]:
    try:
        return shlex.split(command)
    except ValueError:  # an unbalanced quote in prose
        return command.split()


def check_command(root: argparse.ArgumentParser, command: str) -> list[str]:
    """Problems with one documented command line ('' when it matches the parser tree)."""
    tokens = _tokens(command)[1:]
    parser, path = root, ["ufg"]
    problems = []
    i = 0
    while i < len(tokens):
        subs = _subparsers(parser)
        tok = tokens[i].strip("[]()")
        if not subs or tok.startswith("-"):
            break
        # `record/fit`, `upgrade|downgrade`: every alternative must exist
        names = [n for n in re.split(r"[/|]", tok) if n]
        if not names or any(n not in subs for n in names):
            if tok.isupper() or tok in {"...", "COMMAND", "ACTION"}:  # `ufg COMMAND` in prose
                return []
            problems.append(f"{' '.join(path)}: no subcommand {tok!r} (has {', '.join(sorted(subs))})")
            return problems
        if len(names) > 1:  # several commands at once: what follows is prose about them all
            return problems
        parser = subs[names[0]]
        path.append(names[0])
        i += 1
    if _subparsers(parser) and not any(t.strip("[]()").startswith("-h") for t in tokens[i:]):
        required = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).required
        if required and i == len(tokens):
            problems.append(f"{' '.join(path)} needs a subcommand")
    known = _options(parser)
    for tok in tokens[i:]:
        for flag in re.findall(r"(?:^|[\[(|])(--?[A-Za-z][\w-]*)", tok):
            if flag not in known:
                problems.append(f"{' '.join(path)}: unknown option {flag}")
    return problems


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def test_readme_code_blocks_name_ufg_commands(parser):
    """The README shows real commands: at least the tour's and the two make targets are found by the scanner."""
    commands = _command_lines((REPO / "README.md").read_text(encoding="utf-8"))
    named = {tuple(_tokens(c)[1:3]) for c in commands}
    assert ("hands", "list") in named and ("sim", "replay") in named, commands


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_documented_ufg_commands_exist(parser, page):
    problems = []
    for command in _command_lines(page.read_text(encoding="utf-8")):
        problems += [f"`{command}`: {p}" for p in check_command(parser, command)]
    assert not problems, f"{_rel(page)} shows commands that `ufg` does not have:\n" + "\n".join(problems)


def test_the_command_checker_catches_wrong_subcommands_and_flags(parser):
    assert check_command(parser, "ufg hands show inspire --json") == []
    assert check_command(parser, "ufg calibrate record/fit --handedness left") == []
    assert check_command(parser, "ufg export --hand H [--category C] --format parquet|npz --out DIR") == []
    assert check_command(parser, "ufg hand list")  # no `hand`
    assert check_command(parser, "ufg hands lists")
    assert check_command(parser, "ufg hands show inspire --jsn")
    assert check_command(parser, "ufg sim replay K.npy --hand inspire --obj mug_small")
    assert check_command(parser, "ufg db")  # needs an action


def test_readme_starts_with_the_studio_and_the_two_commands():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    first_block = _FENCE.search(text)
    assert first_block is not None
    before = text[: first_block.start()]
    assert "UniFucGrasp" in before and "grasp" in before.lower(), "say what the studio is before any command"
    commands = [ln.split("#")[0].strip() for ln in first_block.group(1).splitlines() if ln.strip()]
    assert commands[:2] == ["make run", "make test"], commands
    for role in ("annotator", "reviewer", "admin", "researcher"):
        assert role in text.lower(), f"README does not address the {role}"
