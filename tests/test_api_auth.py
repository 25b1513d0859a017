"""Authorisation matrix: every route x {no token, bad token, annotator, reviewer, admin} on a real server.

Each route names the lowest role allowed (admin ⊇ reviewer ⊇ annotator) and, for the roles allowed, the status a
well-formed request gets. Without a token or with a bad one every protected route is 401; below the role it is 403
and nothing is written (checked on the users/grasps/exports/calibrations tables). Session routes belong to their
annotator: a reviewer may look but not capture or close; the admin may do everything. The same matrix runs once
against PostgreSQL.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import sqlalchemy as sa
from api_harness import ROLES, Studio, recorded_frames, running_studio, wait_export

OK = {200, 201, 202}
_names = itertools.count()


@dataclass
class Route:
    name: str
    method: str
    path: Callable[[dict], str]
    min_role: str | None  # None = public
    body: Callable[[dict, str], dict] | None = None  # -> httpx request kwargs
    expect: dict[str, set[int]] | None = None  # per allowed role, default OK


RANK = {"annotator": 1, "reviewer": 2, "admin": 3}


def _calibration_body(ctx: dict, role: str) -> dict:
    from server.robots import load_hand

    desc = load_hand("inspire")
    blocks = {
        f: {"human": b.human, "robot": b.robot, "W": b.W.tolist(), "b": b.b.tolist()}
        for f, b in desc.mapping.items()
    }
    return {"json": {"blocks": blocks, "note": f"matrix {role}"}}


def _fresh_grasp(ctx: dict, role: str) -> dict:
    ctx["grasp_for_call"] = ctx["studio"].capture(ctx["session"])["id"]
    return {"json": {"version": 1, "note": f"by {role}"}}


def _fresh_session(ctx: dict, role: str) -> dict:
    ctx["session_for_call"] = ctx["studio"].new_session("annotator")
    return {}


ROUTES = [
    Route("health", "GET", lambda c: "/api/health", None),
    Route("openapi", "GET", lambda c: "/openapi.json", None),
    Route("me", "GET", lambda c: "/api/me", "annotator"),
    Route("me.viewer_code", "POST", lambda c: "/api/me/viewer-code", "annotator"),
    Route("users.list", "GET", lambda c: "/api/users", "admin"),
    Route(
        "users.create",
        "POST",
        lambda c: "/api/users",
        "admin",
        lambda c, r: {"json": {"name": f"new{next(_names)}", "role": "annotator"}},
    ),
    Route("users.get", "GET", lambda c: "/api/users/annotator", "admin"),
    Route(
        "users.update",
        "PATCH",
        lambda c: "/api/users/victim",
        "admin",
        lambda c, r: {"json": {"active": True}},
    ),
    Route("users.token", "POST", lambda c: "/api/users/victim/tokens", "admin"),
    Route("users.revoke", "DELETE", lambda c: "/api/users/victim/tokens", "admin"),
    Route("hands.list", "GET", lambda c: "/api/hands", "annotator"),
    Route("hands.get", "GET", lambda c: "/api/hands/inspire", "annotator"),
    Route(
        "hands.upload",
        "POST",
        lambda c: "/api/hands",
        "admin",
        lambda c, r: {"files": {"file": ("bad.xml", b"<mujoco><worldbody>", "application/xml")}},
        {"admin": {400}},
    ),
    Route("hands.delete", "DELETE", lambda c: "/api/hands/not_imported", "admin", None, {"admin": {404}}),
    Route("calibrations.list", "GET", lambda c: "/api/hands/inspire/calibrations", "annotator"),
    Route(
        "calibrations.create", "POST", lambda c: "/api/hands/inspire/calibrations", "admin", _calibration_body
    ),
    Route(
        "calibrations.fit",
        "POST",
        lambda c: "/api/hands/inspire/calibrations/fit",
        "admin",
        lambda c, r: {"files": {"samples": ("s.json", b'{"samples": 1}', "application/json")}},
        {"admin": {400}},
    ),
    Route(
        "calibrations.auto",
        "POST",
        lambda c: "/api/hands/inspire/calibrations/auto",
        "admin",
        lambda c, r: {"json": {"heldout": 2.0}},  # refused before any fit: the roles are what is checked here
        {"admin": {422}},
    ),
    Route("calibrations.get", "GET", lambda c: "/api/hands/inspire/calibrations/1", "annotator"),
    Route("calibrations.activate", "POST", lambda c: "/api/hands/inspire/calibrations/0/activate", "admin"),
    Route("objects.list", "GET", lambda c: "/api/objects", "annotator"),
    Route("objects.get", "GET", lambda c: "/api/objects/bottle_small", "annotator"),
    Route("objects.mesh", "GET", lambda c: "/api/objects/bottle_small/mesh", "annotator"),
    Route("objects.collision", "GET", lambda c: "/api/objects/bottle_small/collision/0", "annotator"),
    Route(
        "objects.upload",
        "POST",
        lambda c: "/api/objects",
        "admin",
        lambda c, r: {
            "files": {"file": ("junk.obj", b"this is not a mesh\n", "model/obj")},
            "data": {"category": "bottle"},
        },
        {"admin": {400}},
    ),
    Route("objects.delete", "DELETE", lambda c: "/api/objects/not_imported", "admin", None, {"admin": {404}}),
    Route(
        "objects.part_put",
        "PUT",
        lambda c: "/api/objects/bottle_small/parts/cap",
        "admin",
        lambda c, r: {"json": {"center": [0, 0, 0.1], "half_extents": [0.01, 0.01, 0.01]}},
        {"admin": {400}},  # bundled: refused, nothing written
    ),
    Route(
        "objects.part_delete",
        "DELETE",
        lambda c: "/api/objects/bottle_small/parts/cap",
        "admin",
        None,
        {"admin": {400}},
    ),
    Route(
        "sessions.create",
        "POST",
        lambda c: "/api/sessions",
        "annotator",
        lambda c, r: {"json": {"hand": "inspire", "object": "bottle_small"}},
    ),
    Route("sessions.list", "GET", lambda c: "/api/sessions", "annotator"),
    Route("sessions.get", "GET", lambda c: f"/api/sessions/{c['session']}", "annotator"),
    Route(
        "captures.create",
        "POST",
        lambda c: f"/api/sessions/{c['session']}/captures",
        "annotator",
        lambda c, r: {"json": {}},
        {"annotator": {201}, "reviewer": {403}, "admin": {201}},
    ),
    Route("captures.list", "GET", lambda c: f"/api/sessions/{c['session']}/captures", "annotator"),
    Route(
        "sessions.close",
        "DELETE",
        lambda c: f"/api/sessions/{c['session_for_call']}",
        "annotator",
        _fresh_session,
        {"annotator": {200}, "reviewer": {403}, "admin": {200}},
    ),
    Route("grasps.list", "GET", lambda c: "/api/grasps", "annotator"),
    Route("grasps.stats", "GET", lambda c: "/api/grasps/stats", "annotator"),
    Route("dataset.stats", "GET", lambda c: "/api/dataset/stats", "reviewer"),
    Route("grasps.get", "GET", lambda c: f"/api/grasps/{c['grasp']}", "annotator"),
    Route(
        "grasps.accept_template",
        "POST",
        lambda c: "/api/grasps/accept-template",
        "reviewer",
        lambda c, r: {"json": {"template": "bottle_wrap", "note": f"by {r}"}},
    ),
    Route(
        "grasps.accept",
        "POST",
        lambda c: f"/api/grasps/{c['grasp_for_call']}/accept",
        "reviewer",
        _fresh_grasp,
    ),
    Route(
        "grasps.reject",
        "POST",
        lambda c: f"/api/grasps/{c['grasp_for_call']}/reject",
        "annotator",
        _fresh_grasp,
    ),
    Route(
        "exports.create",
        "POST",
        lambda c: "/api/exports",
        "admin",
        lambda c, r: {"json": {"hand": "inspire", "format": "jsonl", "statuses": ["pending", "accepted"]}},
    ),
    Route("exports.list", "GET", lambda c: "/api/exports", "reviewer"),
    Route("exports.get", "GET", lambda c: f"/api/exports/{c['export']}", "reviewer"),
    Route(
        "exports.file", "GET", lambda c: f"/api/exports/{c['export']}/files/{c['export_file']}", "reviewer"
    ),
    Route("exports.download", "GET", lambda c: f"/api/exports/{c['export']}/download", "reviewer"),
    # the matrix's studio has no trained model (test_proposals trains one): proposals are a 409 no_model
    Route("models.list", "GET", lambda c: "/api/models", "annotator"),
    Route("models.get", "GET", lambda c: "/api/models/nope", "annotator", None, {r: {404} for r in ROLES}),
    Route("models.activate", "POST", lambda c: "/api/models/nope/activate", "admin", None, {"admin": {404}}),
    Route(
        "proposals.create",
        "POST",
        lambda c: "/api/proposals",
        "annotator",
        lambda c, r: {"json": {"hand": "inspire", "object": "mug_small", "n": 2}},
        {r: {409} for r in ROLES},
    ),
    Route("proposals.job", "GET", lambda c: "/api/proposals/jobs/7", "annotator", None, {r: {404} for r in ROLES}),
    Route("backups.list", "GET", lambda c: "/api/backups", "admin"),
    # the matrix's studio runs without UFG_BACKUP_DIR: the admin is told backups are off (test_api_backups starts one)
    Route("backups.create", "POST", lambda c: "/api/backups", "admin", expect={"admin": {409}}),
]


def _counts(studio: Studio) -> dict[str, int]:
    from annotation_db.engine import session_scope

    with session_scope(studio.app.state.engine, readonly=True) as s:
        return {
            t: s.scalar(sa.text(f"SELECT count(*) FROM {t}"))
            for t in ("users", "grasps", "export_jobs", "calibrations", "sessions", "reviews", "api_tokens")
        }


def _context(studio: Studio) -> dict:
    from annotation_db.engine import session_scope
    from annotation_db.queries import create_user

    with session_scope(studio.app.state.engine) as s:
        create_user(s, "victim", "annotator")
    ctx: dict = {"studio": studio, "session": studio.new_session("annotator")}
    studio.feed(ctx["session"], recorded_frames()[:40])
    ctx["grasp"] = studio.capture(ctx["session"])["id"]
    with studio.http("admin") as c:
        job = c.post(
            "/api/exports", json={"hand": "inspire", "format": "jsonl", "statuses": ["pending"]}
        ).json()
        view = wait_export(c, job["id"])
        assert view["status"] == "done", view
        ctx["export_file"] = view["files"][0]
    ctx["export"] = job["id"]
    return ctx


def run_matrix(studio: Studio) -> list[str]:
    """Every route x every caller; returns the failures (empty = the matrix holds)."""
    ctx = _context(studio)
    failures = []
    callers = [("none", None), ("bad", "ufg_not-a-real-token"), *[(r, r) for r in ROLES]]
    for route in ROUTES:
        for caller, who in callers:
            allowed = route.min_role is None or (caller in RANK and RANK[caller] >= RANK[route.min_role])
            if route.body in (_fresh_grasp, _fresh_session) and not allowed:
                # a denied caller aims at the existing pending grasp / live session: it must stay untouched
                ctx["grasp_for_call"], ctx["session_for_call"] = ctx["grasp"], ctx["session"]
                kwargs = {"json": {"version": 1, "note": "denied"}} if route.body is _fresh_grasp else {}
            else:
                kwargs = route.body(ctx, caller) if route.body else {}
            client = (
                studio.http(token=who) if caller == "bad" else studio.http(who if caller in RANK else None)
            )
            before = _counts(studio)
            with client:
                r = client.request(route.method, route.path(ctx), **kwargs)
            if allowed:
                want = (route.expect or {}).get(caller, OK)
            else:
                want = {401} if caller in ("none", "bad") else {403}
            if r.status_code not in want:
                failures.append(
                    f"{route.name} as {caller}: {r.status_code} (want {sorted(want)}) {r.text[:200]}"
                )
            if not allowed:
                after = _counts(studio)
                if after != before:
                    failures.append(f"{route.name} as {caller} changed the database: {before} -> {after}")
                if r.status_code in (401, 403):
                    body = r.json()
                    if body.get("error", {}).get("code") not in ("unauthorized", "forbidden"):
                        failures.append(f"{route.name} as {caller}: error body {body}")
    return failures


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("auth")) as s:
        yield s


def test_authorisation_matrix_sqlite(studio):
    failures = run_matrix(studio)
    assert not failures, "\n".join(failures)


def test_every_api_route_is_in_the_matrix(studio):
    """A route added later without an entry here fails this test. The routes come from the app's OpenAPI document:
    FastAPI 0.16x keeps included routers as one entry each in ``app.routes``, so walking that list found no
    route at all and this test passed whatever was added."""
    ctx = {
        "session": 7,
        "grasp": 7,
        "export": 7,
        "grasp_for_call": 7,
        "session_for_call": 7,
        "export_file": "x.json",
    }
    covered = [(r.method, r.path(ctx)) for r in ROUTES]
    served = [
        (method.upper(), path)
        for path, item in studio.app.openapi()["paths"].items()
        for method in item
        if method in {"get", "post", "put", "patch", "delete"}
    ]
    assert len(served) > 40, f"the OpenAPI document lists only {len(served)} routes"
    missing = []
    for method, path in served:
        pattern = "^" + re.sub(r"\{[^}]+\}", "[^/]+", path) + "$"
        if not any(m == method and re.match(pattern, p) for m, p in covered):
            missing.append(f"{method} {path}")
    assert not missing, f"routes without an authorisation entry: {missing}"


def test_token_revoked_or_user_disabled_is_401(studio):
    with studio.http("admin") as c:
        r = c.post("/api/users", json={"name": "leaver", "role": "reviewer"})
        token = r.json()["token"]
        with studio.http(token=token) as me:
            assert me.get("/api/me").json()["name"] == "leaver"
            assert c.patch("/api/users/leaver", json={"active": False}).status_code == 200
            r = me.get("/api/me")
            assert r.status_code == 401 and "disabled" in r.json()["error"]["message"]
            assert c.patch("/api/users/leaver", json={"active": True}).status_code == 200
            assert c.delete("/api/users/leaver/tokens").json()["revoked"] == 1
            r = me.get("/api/me")
            assert r.status_code == 401 and "revoked" in r.json()["error"]["message"]
    rows = json.dumps(_counts(studio))
    assert "api_tokens" in rows


@pytest.mark.postgres
def test_authorisation_matrix_postgresql(tmp_path):
    from pg import pg_server

    url = pg_server().create_database()
    with running_studio(tmp_path / "pgdata", db_url=url) as studio:
        assert studio.app.state.engine.dialect.name == "postgresql"
        failures = run_matrix(studio)
    assert not failures, "\n".join(failures)


def test_unknown_paths_and_methods_get_the_studio_error_shape(studio):
    """A mistyped route or a wrong method is answered like every other error, ``{"error": {"code", "message"}}``
    (not the framework's ``{"detail"}``), so a client reads every error one way; 405 keeps its Allow header."""
    client = studio.http("admin")
    r = client.get("/api/grasp")  # the route is /api/grasps
    assert r.status_code == 404
    assert r.json()["error"]["code"] == "not_found" and "/api/grasp" in r.json()["error"]["message"]
    r = client.delete("/api/health")
    assert r.status_code == 405 and "GET" in r.headers["allow"]
    err = r.json()["error"]
    assert err["code"] == "method_not_allowed" and "DELETE" in err["message"] and "GET" in err["message"]
    # a route's own not-found keeps its specific message
    r = client.get("/api/grasps/999999")
    assert r.status_code == 404 and r.json()["error"]["message"] == "no grasp 999999"
    assert studio.http("admin").get("/api/health").status_code == 200  # the server is unharmed
