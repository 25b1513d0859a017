"""docs/database.md's list of audit-log actions names every action the code writes.

The actions are read from the code itself: the string literal each ``audit(session, actor, ACTION, ...)`` call passes
(``queries.audit`` or the bare name), and for a call that passes a variable (hand registration) the string literals
assigned to that variable in the same module.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def written_actions() -> dict[str, str]:
    """Every audit action in ``server/`` and ``annotation_db/``, with the file that writes it."""
    found: dict[str, str] = {}
    for path in sorted([*REPO.glob("server/**/*.py"), *REPO.glob("annotation_db/**/*.py")]):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name != "audit" or len(node.args) < 3:
                continue
            action = node.args[2]
            if isinstance(action, ast.Constant) and isinstance(action.value, str):
                found[action.value] = str(path.relative_to(REPO))
            elif isinstance(action, ast.Name):  # register_hand: ``action = "hand.update"`` / ``"hand.register"``
                for other in ast.walk(tree):
                    if (isinstance(other, ast.Assign) and isinstance(other.value, ast.Constant)
                            and any(isinstance(t, ast.Name) and t.id == action.id for t in other.targets)):  # fmt: skip
                        found[other.value.value] = str(path.relative_to(REPO))
    return found


def documented_actions() -> set[str]:
    text = (REPO / "docs" / "database.md").read_text(encoding="utf-8")
    row = next(line for line in text.splitlines() if line.startswith("| `audit_log` |"))
    return set(re.findall(r"`([a-z_]+\.[a-z_]+)`", row))


def test_every_audit_action_is_documented():
    actions = written_actions()
    assert {"user.create", "hand.register", "hand.update", "grasp.relift", "session.expired"} <= set(actions)
    missing = {a: f for a, f in actions.items() if a not in documented_actions()}
    assert not missing, f"audit actions written but not listed in docs/database.md's audit_log row: {missing}"
    stale = documented_actions() - set(actions)
    assert not stale, f"docs/database.md lists audit actions the code never writes: {sorted(stale)}"
