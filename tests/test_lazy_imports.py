"""Imports sit at module level unless a lazy one is measured to matter (issue #26; docs/architecture.md, "Lazy
imports").

Read from the source, as ``tests/test_import_graph.py`` reads it. An import inside a function is allowed when it

- names a module of :data:`HEAVY` (each measured at 100 ms or more to import, the table in docs/architecture.md) or
  an optional dependency of :data:`OPTIONAL` (the studio starts without it) that the importing module does not
  load already;
- names one of our modules that, through its module-level imports, loads a :data:`HEAVY` or :data:`OPTIONAL`
  module the importing module does not load already (the light studio modules load no MuJoCo, the API loads no
  torch);
- in a command module of ``server/cli``, names one of our modules that loads any module the command module does not
  load at its top: ``ufg`` imports every command module to build its parser, so whatever they import at the top
  every ``ufg`` command pays, ``--help`` included (measured in docs/architecture.md), and a command module stays
  as light as its domain package (``server.cli.retarget`` loads no MuJoCo, tests/test_retarget_mapping.py);
- would close an import cycle at module level (the imported module already reaches the importing one);
- or is listed in :data:`LAZY_ALLOWED` with its reason.

Everything else goes to the top of the file: a reader sees a module's dependencies in one place, and a missing
one fails at import, not on the first call of a rarely used command.
"""

from __future__ import annotations

import ast
import re
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from conftest import REPO_ROOT
from test_import_graph import module_name, source_files

from server.cli import COMMAND_MODULES

# Third-party modules measured at 100 ms or more to import on the 2-core machine (`python -X importtime -c "import
# M"`, warm cache, the cumulative figure; docs/architecture.md lists each with its figure).
HEAVY = frozenset(
    {
        "mujoco", "viser", "trimesh", "cv2", "uvicorn", "fastapi", "sqlalchemy", "alembic", "psycopg",
        "pyarrow", "coacd", "scipy", "httpx", "networkx", "websockets",
    }
)  # fmt: skip
# Optional dependencies: extras (`learn`, `cluster`, `dev`) or the capture venv; the studio runs without them.
OPTIONAL = frozenset({"torch", "matplotlib", "ray", "mediapipe", "playwright", "pytorch_kinematics"})
SLOW = HEAVY | OPTIONAL

# (file, imported module) -> why it stays inside its function. An entry that no longer matches a lazy import fails.
LAZY_ALLOWED: dict[tuple[str, str], str] = {}

ROOTS = ("server", "annotation_db")


@dataclass(frozen=True)
class Lazy:
    path: str
    line: int
    names: tuple[str, ...]  # the modules the statement imports (for `from a import b`: a, and a.b if a module)
    statement: str


def _files() -> dict[str, Path]:
    return {module_name(p): p for p in source_files()}


def _resolve(node: ast.Import | ast.ImportFrom, package: list[str], files: dict[str, Path]) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = package[: len(package) - node.level + 1]
        name = ".".join([*base, *([node.module] if node.module else [])])
    else:
        name = node.module or ""
    return [name, *(f"{name}.{a.name}" for a in node.names if f"{name}.{a.name}" in files)]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


@cache
def _scan() -> tuple[dict[str, frozenset[str]], tuple[Lazy, ...]]:
    """Per module, what it imports at module level (with the parent packages each import loads); and every import
    inside a function. ``if TYPE_CHECKING:`` blocks import nothing at run time and are left out."""
    files = _files()
    module_level: dict[str, frozenset[str]] = {}
    lazy: list[Lazy] = []
    for mod, path in files.items():
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        rel = path.relative_to(REPO_ROOT).as_posix()
        top: set[str] = set()

        def walk(body: list[ast.stmt], in_function: bool) -> None:
            for st in body:
                if isinstance(st, (ast.Import, ast.ImportFrom)):
                    names = _resolve(st, package, files)  # noqa: B023 (walk runs before the loop moves on)
                    if in_function:
                        lazy.append(Lazy(rel, st.lineno, tuple(names), ast.unparse(st)))  # noqa: B023
                    else:
                        top.update(names)  # noqa: B023
                elif isinstance(st, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    walk(st.body, True)
                elif isinstance(st, ast.If):
                    if not _is_type_checking(st.test):
                        walk(st.body, in_function)
                        walk(st.orelse, in_function)
                elif isinstance(st, ast.Try):
                    for block in (st.body, st.orelse, st.finalbody, *(h.body for h in st.handlers)):
                        walk(block, in_function)
                elif isinstance(st, (ast.ClassDef, ast.With, ast.AsyncWith, ast.For, ast.AsyncFor, ast.While)):
                    walk(st.body, in_function)

        walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)).body, False)
        loaded = {".".join(n.split(".")[: i + 1]) for n in top for i in range(len(n.split(".")))}
        loaded |= {".".join(mod.split(".")[:i]) for i in range(1, len(mod.split(".")))}  # its own packages
        module_level[mod] = frozenset(loaded)
    return module_level, tuple(lazy)


@cache
def _reach(mod: str) -> frozenset[str]:
    """Every module importing ``mod`` loads, ours and third-party (module-level imports, followed through ours)."""
    module_level, _ = _scan()
    seen: set[str] = set()
    stack = [mod]
    while stack:
        m = stack.pop()
        if m in seen:
            continue
        seen.add(m)
        stack += [n for n in module_level.get(m, ()) if n not in seen]
    return frozenset(seen)


def _slow(mods: frozenset[str]) -> set[str]:
    return {m.split(".")[0] for m in mods} & SLOW


def why_lazy(item: Lazy) -> str | None:
    """The reason an import may stay inside its function, or None (it belongs at module level)."""
    importer = module_name(REPO_ROOT / item.path)
    ours = [n for n in item.names if n.split(".")[0] in ROOTS]
    if not ours:
        top = item.names[0].split(".")[0]
        if top in SLOW and top not in _slow(_reach(importer)):
            return f"{top} is slow to import or optional"
        return None
    reached = frozenset().union(*(_reach(n) for n in ours))
    if importer in reached:
        return "closes a module-level cycle"
    extra = _slow(reached) - _slow(_reach(importer))
    if extra:
        return "loads " + ", ".join(sorted(extra))
    if importer in COMMAND_MODULES and not reached <= _reach(importer):
        return "ufg start-up: loads modules its command module does not"
    for (path, module), reason in LAZY_ALLOWED.items():
        if path == item.path and module in item.names:
            return reason
    return None


def test_the_scan_tells_module_level_from_function_level():
    _, lazy = _scan()
    # `ufg serve` imports the FastAPI app inside its handler, so `ufg --help` never loads FastAPI
    serve = [x for x in lazy if x.path == "server/cli/api.py" and "server.api.app" in x.names]
    assert serve and why_lazy(serve[0]) is not None and "fastapi" in why_lazy(serve[0])
    module_level, _ = _scan()
    assert "server.errors" in module_level["server.studio.capture"]
    assert "server.studio" in module_level["server.studio.capture"]  # the package is loaded with its module


def test_every_function_level_import_has_a_measured_reason():
    _, lazy = _scan()
    bad = [f"{x.path}:{x.line}: {x.statement}" for x in lazy if why_lazy(x) is None]
    assert not bad, (
        f"{len(bad)} import(s) inside functions that load nothing slow: move them to the top of the file "
        "(or, if one must stay, add it to LAZY_ALLOWED with the reason):\n  " + "\n  ".join(bad)
    )


def test_the_allowed_lazy_imports_still_exist():
    _, lazy = _scan()
    present = {(x.path, n) for x in lazy for n in x.names}
    stale = sorted(k for k in LAZY_ALLOWED if k not in present)
    assert not stale, f"LAZY_ALLOWED entries with no such import any more, delete them: {stale}"


def test_the_slow_modules_are_the_documented_ones():
    """docs/architecture.md's table names each module of HEAVY and OPTIONAL, with a figure for each heavy one."""
    text = (REPO_ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## Lazy imports", 1)[1].split("\n## ", 1)[0]
    rows = dict(re.findall(r"^\| `([\w.]+)` \| ([^|]+) \|", section, flags=re.MULTILINE))
    assert set(rows) == set(SLOW), (sorted(set(SLOW) - set(rows)), sorted(set(rows) - set(SLOW)))
    for name in HEAVY:
        ms = re.search(r"(\d+) ms", rows[name])
        assert ms and int(ms.group(1)) >= 100, f"{name}: {rows[name]!r} (HEAVY means measured at >= 100 ms)"
    assert not (set(SLOW) & set(sys.stdlib_module_names))
