"""Fuzz of every route's path and query parameters, generated from the studio's own ``/openapi.json``, on a real
uvicorn server (issue 25, finding 1): ids past SQLite's int64, negative, non-numeric, NUL bytes, overlong strings,
traversal, CRLF, invalid UTF-8. Each request goes over one raw HTTP/1.1 keep-alive connection (``http.client``), so
a server that resets the connection after an error (what uvicorn does after an unhandled exception) is seen as a
*dropped* connection. With the admin's token no reply may be a 5xx and no connection may drop; without a token every
protected route must refuse (401/404/422: a 2xx is *wrongly allowed*). The figures are printed as one JSON line
(``pytest -s``) in the issue's form: tried / refused / wrongly allowed / 5xx / dropped.
"""

from __future__ import annotations

import http.client
import json
import re
from urllib.parse import urlsplit

import pytest
from api_harness import recorded_frames, running_studio, wait_export

INT_VALUES = [
    "9223372036854775808",  # 2^63: one past SQLite's INTEGER
    "9223372036854775807",
    "-9223372036854775809",
    "-1",
    "0",
    "1" * 401,
    "1e400",
    "abc",
    "1%00",
    "0x10",
    "1.5",
    "NaN",
    "%20",
]
STR_VALUES = [
    "%00",
    "a%00b",
    "x" * 5000,
    "a" * 256,
    "%2e%2e",
    "..%2F..%2F..%2Fetc%2Fpasswd",
    "%ff%fe",
    "%E2%80%AE",
    "9223372036854775808",
    "-1",
    "'%20OR%201=1%20--",
    "%0d%0aX-Injected:%201",
    ".hidden",
    "%25",
    "CON",
]
PUBLIC = {"/api/health", "/openapi.json"}
BODIES = {  # a well-formed body, so the handler (not the body check) meets the fuzzed parameter
    ("post", "/api/grasps/{grasp_id}/accept"): {"version": 1, "note": "fuzz"},
    ("post", "/api/grasps/{grasp_id}/reject"): {"version": 1, "note": "fuzz"},
    ("patch", "/api/users/{name}"): {"active": True},
    ("put", "/api/objects/{name}/parts/{part}"): {"center": [0, 0, 0], "half_extents": [0.01, 0.01, 0.01]},
    ("post", "/api/sessions/{session_id}/captures"): {},
}


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("fuzz")) as st:
        session = st.new_session("annotator")
        st.feed(session, recorded_frames()[200:203])
        grasp = st.capture(session)["id"]
        with st.http("admin") as c:
            job = c.post("/api/exports", json={"hand": "inspire", "format": "jsonl", "allow_empty": True,
                                               "statuses": ["pending"]}).json()["id"]  # fmt: skip
            assert wait_export(c, job)["status"] == "done"
        st.defaults = {"session_id": str(session), "grasp_id": str(grasp), "job_id": str(job), "version": "0",
                       "index": "0", "part": "handle", "path": "manifest.json"}  # fmt: skip
        yield st


def _default(path: str, name: str, defaults: dict) -> str:
    if name == "name":
        if path.startswith("/api/users"):
            return "reviewer"
        return "mug_small" if path.startswith("/api/objects") else "inspire"
    return defaults[name]


def fuzz_requests(openapi: dict, defaults: dict) -> list[tuple[str, str, str, bytes | None]]:
    """(method, url, what, json body) for every (route, parameter, bad value) of ``openapi``."""
    out = []
    for path, ops in openapi["paths"].items():
        for method, op in ops.items():
            params = op.get("parameters", [])
            body = BODIES.get((method, path))
            data = json.dumps(body).encode() if body is not None else None
            for param in params:
                schema = param.get("schema", {})
                types = {schema.get("type")} | {s.get("type") for s in schema.get("anyOf", [])}
                values = INT_VALUES if "integer" in types else STR_VALUES
                for value in values:
                    url = path
                    query = []
                    for other in params:
                        given = value if other is param else None
                        if other["in"] == "path":
                            url = url.replace("{" + other["name"] + "}", given or _default(path, other["name"], defaults))
                        elif given is not None:
                            query.append(f"{other['name']}={given}")
                    if query:
                        url += "?" + "&".join(query)
                    out.append((method.upper(), url, f"{method.upper()} {path} {param['name']}={value[:30]}", data))
    return out


def _run(studio, requests, token: str | None) -> dict:
    """Send ``requests`` over one keep-alive connection; the tally and the offending replies."""
    where = urlsplit(studio.url)
    conn = http.client.HTTPConnection(where.hostname, where.port, timeout=60)
    tally = {"tried": 0, "refused": 0, "allowed": 0, "5xx": [], "dropped": [], "wrongly_allowed": []}
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    conn.connect()
    sock = conn.sock
    for method, url, what, body in requests:
        tally["tried"] += 1
        try:
            conn.request(method, url, body=body, headers=headers)
            reply = conn.getresponse()
            text = reply.read()
        except (OSError, http.client.HTTPException) as exc:
            tally["dropped"].append(f"{what}: {type(exc).__name__}")
            conn.close()
            conn.connect()
            sock = conn.sock
            continue
        if reply.status >= 500:
            tally["5xx"].append(f"{what}: {reply.status} {text[:200]!r}")
        elif reply.status >= 400:
            tally["refused"] += 1
        else:
            tally["allowed"] += 1
            if token is None and urlsplit(url).path not in PUBLIC:
                tally["wrongly_allowed"].append(f"{what}: {reply.status}")
        if reply.will_close or conn.sock is not sock:
            tally["dropped"].append(f"{what}: the server closed the connection after {reply.status}")
            conn.close()
            conn.connect()
            sock = conn.sock
    conn.close()
    return tally


def test_every_integer_parameter_is_bounded(studio):
    """A new route with an unbounded integer id would hand 2^63 to the database again: every integer path or
    query parameter of the OpenAPI document has a maximum within SQLite's INTEGER."""
    with studio.http("admin") as c:
        openapi = c.get("/openapi.json").json()
    unbounded = []
    for path, ops in openapi["paths"].items():
        for method, op in ops.items():
            for param in op.get("parameters", []):
                schemas = [param["schema"], *param["schema"].get("anyOf", [])]
                for schema in schemas:
                    if schema.get("type") == "integer" and not schema.get("maximum", 2**64) <= 2**63 - 1:
                        unbounded.append(f"{method} {path} {param['name']}")
    assert unbounded == []


def test_fuzzed_parameters_never_5xx_nor_drop_the_connection(studio):
    with studio.http("admin") as c:
        openapi = c.get("/openapi.json").json()
    requests = fuzz_requests(openapi, studio.defaults)
    assert len(requests) > 300, "the fuzz covers every parameter of every route"
    routes = {re.sub(r"\s\S+=.*$", "", what) for _, _, what, _ in requests}
    assert {"GET /api/grasps/{grasp_id}", "GET /api/exports/{job_id}/files/{path}", "GET /api/grasps"} <= routes
    admin = _run(studio, requests, studio.tokens["admin"])
    anonymous = _run(studio, requests, None)
    figures = {
        "figure": "hardening_fuzz",
        "routes": len(routes),
        "tried": admin["tried"] + anonymous["tried"],
        "refused": admin["refused"] + anonymous["refused"],
        "wrongly_allowed": len(anonymous["wrongly_allowed"]),
        "5xx": len(admin["5xx"]) + len(anonymous["5xx"]),
        "dropped": len(admin["dropped"]) + len(anonymous["dropped"]),
    }
    print(json.dumps(figures))
    assert admin["5xx"] == [] and anonymous["5xx"] == []
    assert admin["dropped"] == [] and anonymous["dropped"] == []
    assert anonymous["wrongly_allowed"] == []
    assert anonymous["refused"] == anonymous["tried"] - anonymous["allowed"]
    # the admin's fuzz reached the handlers: most values are refused (what passes is a filter that matches
    # nothing, e.g. ?hand=%00 -> no items, or an in-range edge such as ?offset=2^63-1)
    assert admin["refused"] >= 0.8 * admin["tried"]
    with studio.http("admin") as c:  # and the studio still answers normally afterwards
        assert c.get(f"/api/grasps/{studio.defaults['grasp_id']}").status_code == 200


def test_big_ids_are_refused_on_the_routes_that_broke(studio):
    """The ten routes of the finding, one by one: 422 (out of range), and the same connection serves the next call."""
    big = "9223372036854775808"
    where = urlsplit(studio.url)
    conn = http.client.HTTPConnection(where.hostname, where.port, timeout=60)
    headers = {"Authorization": f"Bearer {studio.tokens['admin']}", "Content-Type": "application/json"}
    review = json.dumps({"version": 1}).encode()
    calls = [("GET", f"/api/grasps/{big}", None), ("POST", f"/api/grasps/{big}/accept", review),
             ("POST", f"/api/grasps/{big}/reject", review), ("GET", f"/api/sessions/{big}", None),
             ("GET", f"/api/sessions/{big}/captures", None), ("GET", f"/api/exports/{big}", None),
             ("GET", f"/api/exports/{big}/files/manifest.json", None), ("GET", f"/api/exports/{big}/download", None),
             ("GET", f"/api/grasps?session_id={big}", None), ("GET", f"/api/grasps?offset={big}", None)]  # fmt: skip
    for method, url, body in calls:
        conn.request(method, url, body=body, headers=headers)
        reply = conn.getresponse()
        payload = json.loads(reply.read())
        assert reply.status == 422, (url, payload)
        assert payload["error"]["code"] == "validation"
        conn.request("GET", "/api/health")
        health = conn.getresponse()
        health.read()
        assert health.status == 200 and not health.will_close
    conn.request("GET", f"/api/exports/{studio.defaults['job_id']}/files/manifest.json%00.txt", headers=headers)
    reply = conn.getresponse()
    assert reply.status == 404 and json.loads(reply.read())["error"]["code"] == "not_found"
    conn.close()
