"""The layering of the project's own packages, read from the source (issue #26).

The graph is built from the AST of every module under ``server/`` and ``annotation_db/``: every ``import`` and
``from ... import`` anywhere in a file (module level, inside functions, under ``if TYPE_CHECKING:``) and
``importlib.import_module("...")`` with a literal name. A node is a package: ``server.core``, ``server.sim``,
``server.api``, ... (``server.pipeline``, ``server.errors`` and the other top-level modules are nodes of their own),
``annotation_db`` one node with its subpackages.

- No cycle between packages: a lazy import inside a function still ties the two packages together, it only hides
  the cycle from the interpreter.
- The purity rule (docs/contracts.md): the pure math (``server.human``, ``server.retarget``, ``server.grasp``)
  imports neither MuJoCo, FastAPI nor the database; no domain package (``server.robots``, ``server.objects``,
  ``server.sim``, ``server.dataset``, ``server.learn``) imports the database or the app. Commands that need them
  live in the CLI layer, ``server/cli/``.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from functools import cache
from pathlib import Path

import networkx as nx
from conftest import REPO_ROOT

ROOTS = ("server", "annotation_db")

# Package edges that close a cycle today and go away with work in flight this round, each with who removes it.
# The test drops them from the graph before looking for cycles; an entry that no longer exists fails the test,
# so the list cannot outlive the fix.
CYCLE_EDGES_ALLOWED: set[tuple[str, str]] = set()

PURE = ("server.human", "server.retarget", "server.grasp")
DOMAIN = ("server.robots", "server.objects", "server.sim", "server.dataset", "server.learn")
DATABASE = ("annotation_db", "sqlalchemy", "alembic")
APP = ("fastapi", "starlette", "uvicorn", "server.api", "server.viewer", "server.studio", "server.cli")
FORBIDDEN = {
    **{p: ("mujoco", *DATABASE, *APP) for p in PURE},
    **{p: (*DATABASE, *APP) for p in DOMAIN},
}

# Files of those packages that still break the rule, each with what it imports and who removes it. An entry that
# no longer imports what it is listed for fails the test.
PURITY_ALLOWED = {
    # Seed-dataset generation reads and writes grasps (w27 owns server/dataset this round): the reading and storing
    # moves behind the CLI layer or the application layer.
    ("server/dataset/generate.py", "annotation_db"),
    ("server/dataset/generate.py", "sqlalchemy"),
    ("server/dataset/stats.py", "annotation_db"),
    ("server/dataset/stats.py", "sqlalchemy"),
    # The CVAE reads exports and keeps checkpoints in the content-addressed file store, and proposals are stored
    # (server.learn's storing of proposals moved to server/studio/proposals.py).
    ("server/learn/data.py", "annotation_db"),
    ("server/learn/store.py", "annotation_db"),
    ("server/learn/train.py", "annotation_db"),
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO_ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_of(module: str) -> str | None:
    """The graph node of a module of ours (None for a third-party one)."""
    parts = module.split(".")
    if parts[0] == "annotation_db":
        return "annotation_db"
    if parts[0] == "server":
        return ".".join(parts[:2])
    return None


@cache
def imports_of(path: Path) -> list[tuple[str, int]]:
    """Every module ``path`` imports, anywhere in the file, with the line: ``from server import errors`` names
    ``server.errors``, a relative import is resolved against the file's package."""
    module = module_name(path)
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join([*base, *([node.module] if node.module else [])])
            else:
                name = node.module or ""
            if name in ROOTS:  # `from server import errors`: the submodules are what is imported
                out += [(f"{name}.{a.name}", node.lineno) for a in node.names]
            else:
                out.append((name, node.lineno))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.args[0].value, node.lineno))
    return out


def source_files() -> list[Path]:
    return sorted(p for root in ROOTS for p in (REPO_ROOT / root).rglob("*.py"))


@cache
def package_edges() -> dict[tuple[str, str], list[str]]:
    """(importing package, imported package) -> the ``file:line`` of each import that makes the edge."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in source_files():
        src = package_of(module_name(path))
        for name, line in imports_of(path):
            dst = package_of(name)
            if src and dst and dst != src and dst != "server":
                edges[(src, dst)].append(f"{path.relative_to(REPO_ROOT)}:{line}")
    return edges


def test_the_walker_sees_function_level_and_relative_imports():
    pkg = REPO_ROOT / "server" / "cli"
    names = {n for n, _ in imports_of(pkg / "sim.py")}
    assert "server.pipeline" in names  # imported inside cmd_replay
    assert {n for n, _ in imports_of(pkg / "__main__.py")} == {"sys", "server.cli"}
    assert package_of("server.sim.lift") == "server.sim" and package_of("annotation_db.export.jobs") == "annotation_db"
    assert package_of("mujoco") is None


def test_no_import_cycle_between_packages():
    edges = package_edges()
    stale = sorted(e for e in CYCLE_EDGES_ALLOWED if e not in edges)
    assert not stale, f"allowed cycle edges that no longer exist, delete them from CYCLE_EDGES_ALLOWED: {stale}"
    graph = nx.DiGraph([e for e in edges if e not in CYCLE_EDGES_ALLOWED])
    cycles = sorted(nx.simple_cycles(graph), key=len)
    if cycles:
        cycle = cycles[0]
        hops = [f"{a} -> {b} ({', '.join(edges[(a, b)][:3])})" for a, b in zip(cycle, cycle[1:] + cycle[:1])]
        raise AssertionError(f"{len(cycles)} import cycle(s) between packages; the shortest:\n  " + "\n  ".join(hops))


def test_the_allowed_edges_are_exactly_the_ones_that_close_a_cycle():
    """Each allowed edge still closes a cycle (else it is not needed and must go)."""
    graph = nx.DiGraph(list(package_edges()))
    for a, b in CYCLE_EDGES_ALLOWED:
        assert nx.has_path(graph, b, a), f"{a} -> {b} no longer closes a cycle: delete it from CYCLE_EDGES_ALLOWED"


def test_pure_and_domain_packages_import_neither_the_database_nor_the_app():
    found = set()
    bad = []
    for path in source_files():
        forbidden = FORBIDDEN.get(package_of(module_name(path)) or "")
        if not forbidden:
            continue
        rel = path.relative_to(REPO_ROOT).as_posix()
        for name, line in imports_of(path):
            hit = next((f for f in forbidden if name == f or name.startswith(f + ".")), None)
            if hit is None:
                continue
            found.add((rel, hit))
            if (rel, hit) not in PURITY_ALLOWED:
                bad.append(f"{rel}:{line} imports {name}")
    assert not bad, "domain code importing what its layer must not (move the command to server/cli/):\n" + "\n".join(bad)
    stale = sorted(PURITY_ALLOWED - found)
    assert not stale, f"PURITY_ALLOWED entries that no longer apply, delete them: {stale}"
