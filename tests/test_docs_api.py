"""docs/api.md's route table and the studio's OpenAPI agree: every documented route exists, every route is documented.

Routes are compared as (method, path) with path parameters reduced to ``{}`` (`{id}` in the docs, `{grasp_id}` in the
code); `[/{version}]` and `[?query]` in the table are read as the docs mean them.
"""

from __future__ import annotations

import re
from pathlib import Path

from server.api.app import create_app

REPO = Path(__file__).resolve().parents[1]


def _normalise(path: str) -> str:
    return re.sub(r"\{[^}]*\}", "{}", path)


def documented_routes(text: str) -> set[tuple[str, str]]:
    routes = set()
    for line in text.splitlines():
        if not line.startswith("| `"):
            continue
        for span in re.findall(r"`([A-Z]+ /api[^`]*)`", line.split("|")[1]):
            method, path = span.split(" ", 1)
            path = re.split(r"[ ?]", path)[0]
            optional = re.match(r"(.*)\[(/[^\]]*)\](.*)", path)  # `.../calibrations[/{version}]`
            if optional:
                paths = [optional[1] + optional[3], optional[1] + optional[2] + optional[3]]
            else:
                paths = [path.split("[")[0]]  # `.../tokens[?revoke_others=true]`
            routes |= {(method, _normalise(p)) for p in paths}
    return routes


def test_route_table_matches_openapi(ufg_env):
    spec = create_app(bootstrap_db=False, viewer=False).openapi()
    served = {
        (method.upper(), _normalise(path))
        for path, ops in spec["paths"].items()
        if path.startswith("/api")
        for method in ops
    }
    documented = documented_routes((REPO / "docs" / "api.md").read_text(encoding="utf-8"))
    assert len(served) > 20
    assert sorted(documented - served) == [], "docs/api.md documents routes the server does not have"
    assert sorted(served - documented) == [], "routes missing from docs/api.md's table"


def test_route_table_reader():
    text = (
        "| `GET /api/hands/{name}/calibrations[/{version}]` | x |\n"
        "| `POST /api/users/{name}/tokens[?revoke_others=true]`, `DELETE /api/users/{name}/tokens` | x |\n"
        "| `GET /api/grasps?status=&hand=` | x |\n"
    )
    assert documented_routes(text) == {
        ("GET", "/api/hands/{}/calibrations"),
        ("GET", "/api/hands/{}/calibrations/{}"),
        ("POST", "/api/users/{}/tokens"),
        ("DELETE", "/api/users/{}/tokens"),
        ("GET", "/api/grasps"),
    }
