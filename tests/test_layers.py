"""The layers of docs/architecture.md hold: the application layer (``server.studio``) imports neither adapter, the
viewer (``server.viewer``) does not import the HTTP API, and the API (``server.api``) reaches the viewer only in the
wiring of ``server/api/app.py``. Read from the source with ``ast`` (every import, at module level, inside functions
or under ``TYPE_CHECKING``), so a lazy import cannot hide a dependency."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every module ``path`` imports (``import a.b`` -> ``a.b``; ``from a.b import c`` -> ``a.b`` and ``a.b.c``;
    relative imports resolved against the file's package under ``root``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.add(module)
            out.update(f"{module}.{alias.name}" for alias in node.names)
    return out


def _sources(package: str, root: Path = ROOT) -> list[Path]:
    return sorted((root / package.replace(".", "/")).rglob("*.py"))


def _violations(
    package: str, forbidden: tuple[str, ...], allowed_files: tuple[str, ...] = (), root: Path = ROOT
) -> list[str]:
    bad = []
    for path in _sources(package, root):
        rel = path.relative_to(root).as_posix()
        if rel in allowed_files:
            continue
        for module in sorted(imported_modules(path, root)):
            if any(module == f or module.startswith(f + ".") for f in forbidden):
                bad.append(f"{rel} imports {module}")
    return bad


RULES = [
    ("server.studio", ("server.api", "server.viewer"), ()),
    ("server.viewer", ("server.api",), ()),
    ("server.api", ("server.viewer",), ("server/api/app.py",)),
]


@pytest.mark.parametrize(("package", "forbidden", "allowed"), RULES, ids=[r[0] for r in RULES])
def test_layer_imports(package, forbidden, allowed):
    assert _sources(package), f"no source files under {package}"
    assert _violations(package, forbidden, allowed) == []


def test_the_checker_sees_lazy_and_relative_imports(tmp_path):
    """The rule is only as good as the parser: a function-level, a TYPE_CHECKING and a relative import all count."""
    pkg = tmp_path / "server" / "studio"
    pkg.mkdir(parents=True)
    (pkg / "probe.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from server.viewer.client import ViewerClient\n"
        "def f():\n    import server.api.app\n"
        "from ..api import deps\n",
        encoding="utf-8",
    )
    found = imported_modules(pkg / "probe.py", tmp_path)
    assert {"server.viewer.client", "server.api.app", "server.api", "server.api.deps"} <= found
    assert _violations("server.studio", ("server.api", "server.viewer"), root=tmp_path) == [
        "server/studio/probe.py imports server.api",
        "server/studio/probe.py imports server.api.app",
        "server/studio/probe.py imports server.api.deps",
        "server/studio/probe.py imports server.viewer.client",
        "server/studio/probe.py imports server.viewer.client.ViewerClient",
    ]


_PATH = re.compile(r"\b((?:server|annotation_db|bench|tests)/[\w/]+\.py)\b")
_DOTTED = re.compile(r"`((?:server|annotation_db)(?:\.\w+)+)")


@pytest.mark.parametrize("page", ["docs/architecture.md", "docs/contracts.md"])
def test_the_architecture_pages_name_real_files(page):
    """Every source file the layer pages name (``server/studio/sessions.py``) exists: a module that moves takes
    its docs along."""
    text = (ROOT / page).read_text(encoding="utf-8")
    missing = sorted({p for p in _PATH.findall(text) if not (ROOT / p).is_file()})
    assert missing == []


def test_the_architecture_page_names_real_modules_and_names():
    """Every dotted name in docs/architecture.md (``server.studio.capture.capture_grasp``) resolves: the longest
    importable module, then attributes of it."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    unresolved = []
    for name in sorted(set(_DOTTED.findall(text))):
        parts = name.split(".")
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:i]))
            except ImportError:
                continue
            try:
                for attr in parts[i:]:
                    obj = getattr(obj, attr)
            except AttributeError:
                unresolved.append(name)
            break
        else:
            unresolved.append(name)
    assert unresolved == []
