"""The API's OpenAPI document describes every reply (``server.api.replies``): each JSON route has a 2xx schema with
named fields, the file routes their media type; the replies of a real workflow (a new user signs in, streams real
recorded frames over the WebSocket, captures, a reviewer accepts, an admin exports) validate against that schema;
and a client generated from ``/openapi.json`` at run time (method names from the operationIds) calls the API."""

from __future__ import annotations

import dataclasses
import re
import typing
from typing import Any

import httpx
import jsonschema
import numpy as np
import pytest
from api_harness import recorded_frames, running_studio, wait_export
from pydantic import ValidationError

from server.api import replies

JSON = "application/json"


def _spec() -> dict:
    from server.api.app import create_app

    return create_app(bootstrap_db=False, viewer=False).openapi()


def _resolve(spec: dict, schema: dict) -> dict:
    ref = schema.get("$ref")
    if ref is None:
        return schema
    return spec["components"]["schemas"][ref.rsplit("/", 1)[1]]


def _operations(spec: dict):
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            yield method.upper(), path, op


def test_every_json_route_declares_a_reply_schema(ufg_env):
    spec = _spec()
    json_routes = files = 0
    for method, path, op in _operations(spec):
        ok = {code: r for code, r in op["responses"].items() if code.startswith("2")}
        assert ok, f"{method} {path} documents no 2xx reply"
        for code, response in ok.items():
            content = response.get("content", {})
            assert content, f"{method} {path} {code}: no content"
            if JSON not in content:  # a file: bytes of a named media type, never an empty JSON schema
                assert all(c["schema"] == {"type": "string", "format": "binary"} for c in content.values())
                files += 1
                continue
            json_routes += 1
            schema = content[JSON]["schema"]
            members = [_resolve(spec, s) for s in schema.get("anyOf", [schema])]
            for member in members:
                assert member.get("properties"), f"{method} {path} {code}: a reply schema with no fields"
                if member["title"] != "ModelInfo":  # the one open-ended reply: a stored model.json
                    assert member.get("additionalProperties") is False, f"{method} {path}: {member['title']}"
    assert json_routes >= 45 and files == 4, (json_routes, files)


def test_the_proposal_verdict_is_one_model_of_the_sim_verdict():
    """``server.sim.verdict.Verdict`` (what MuJoCo judged) and the reply's :class:`replies.Verdict` name the same
    fields with the same types; a proposal item *is* a verdict plus where it is stored and what was proposed."""
    from server.sim.lift import LiftParams
    from server.sim.verdict import Verdict

    hints = typing.get_type_hints(Verdict)
    sim = {f.name: hints[f.name] for f in dataclasses.fields(Verdict) if f.name != "record"}
    assert {k: f.annotation for k, f in replies.Verdict.model_fields.items()} == sim
    assert issubclass(replies.ProposalItem, replies.Verdict)
    spec_fields = replies.ProposalItem.model_json_schema()["properties"]
    assert set(sim) <= set(spec_fields)
    lift = typing.get_type_hints(LiftParams)
    assert {k: f.annotation for k, f in replies.LiftParamsView.model_fields.items()} == lift


def test_a_key_a_model_does_not_name_fails_instead_of_vanishing():
    row = {"id": 1, "decision": "accept", "note": "", "grasp_version": 1, "reviewer_id": 2, "reviewer": "r",
           "created_at": "2026-01-01T00:00:00"}  # fmt: skip
    replies.ReviewView.model_validate(row)
    with pytest.raises(ValidationError, match="extra"):
        replies.ReviewView.model_validate({**row, "new_key": 1})
    opened = replies.ModelInfo.model_validate({"active": True, "config": {"preset": "cpu"}})
    assert opened.model_dump(exclude_unset=True) == {"active": True, "config": {"preset": "cpu"}}  # as the route


# ------------------------------------------------------------------------------------ replies vs the OpenAPI


class Checker:
    """Validates replies against the schema the server publishes (``/openapi.json``), and counts which operations
    it saw."""

    def __init__(self, spec: dict) -> None:
        self.spec = spec
        self.seen: set[str] = set()
        self.routes = []
        for method, path, op in _operations(spec):
            pattern = re.sub(r"\\\{[^}]*\\\}", "[^/]+", re.escape(path))
            self.routes.append((method, re.compile(f"^{pattern}$"), path.count("{"), op))

    def __call__(self, r: httpx.Response) -> Any:
        assert r.is_success, f"{r.request.method} {r.request.url.path}: {r.status_code} {r.text[:300]}"
        method, path = r.request.method, r.request.url.path
        ops = sorted((n, op["operationId"], op) for m, rx, n, op in self.routes if m == method and rx.match(path))
        assert ops, f"{method} {path} is not in the OpenAPI document"
        op = ops[0][2]  # /api/grasps/stats before /api/grasps/{grasp_id}: the fewest parameters wins
        schema = op["responses"][str(r.status_code)]["content"][JSON]["schema"]
        body = r.json()
        jsonschema.validate(body, {**schema, "components": self.spec["components"]},
                            cls=jsonschema.Draft202012Validator)  # fmt: skip
        self.seen.add(op["operationId"])
        return body


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("schema")) as s:
        yield s


def test_a_real_workflows_replies_validate_against_the_openapi_schema(studio):
    from server.client import StudioClient
    from server.robots import load_hand

    with httpx.Client(base_url=studio.url) as anon:
        check = Checker(anon.get("/openapi.json").json())
        check(anon.get("/api/health"))
    admin, reviewer = studio.http("admin"), studio.http("reviewer")
    created = check(admin.post("/api/users", json={"name": "schema_annotator", "role": "annotator"}))
    check(admin.get("/api/users"))
    check(admin.get("/api/users/schema_annotator"))
    check(admin.patch("/api/users/schema_annotator", json={"active": True}))
    me = studio.http(token=created["token"])  # the new user signs in with their token
    assert check(me.get("/api/me"))["name"] == "schema_annotator"
    check(me.post("/api/me/viewer-code"))
    hands = check(me.get("/api/hands"))
    assert any(h["name"] == "inspire" for h in hands["items"])
    check(me.get("/api/hands/inspire"))
    check(me.get("/api/hands/inspire/calibrations"))
    check(me.get("/api/objects", params={"limit": 5}))
    check(me.get("/api/objects/bottle_small"))
    check(me.get("/api/models"))

    session = check(me.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small"}))
    frames = recorded_frames()[100:130]
    with StudioClient(studio.url, created["token"]) as api, api.stream(session["id"]) as ws:
        answers = [ws.round_trip(i + 1, kp) for i, kp in enumerate(frames)]
    assert all("error" not in a for a in answers) and all(isinstance(a["force_closure"], bool) for a in answers)
    live = check(me.get(f"/api/sessions/{session['id']}"))
    assert live["live"] and live["last_frame"]["seq"] == len(frames)
    check(me.get("/api/sessions"))
    grasp = check(me.post(f"/api/sessions/{session['id']}/captures", json={"note": "schema"},
                          params={"wait": "true"}))  # fmt: skip
    assert grasp["lift_state"] == "done" and np.allclose(grasp["human_keypoints"], frames[-1])
    check(me.get(f"/api/sessions/{session['id']}/captures"))
    check(me.get(f"/api/grasps/{grasp['id']}"))
    check(me.get("/api/grasps"))
    check(me.get("/api/grasps/stats"))
    accepted = check(reviewer.post(f"/api/grasps/{grasp['id']}/accept", json={"version": grasp["version"]}))
    assert accepted["status"] == "accepted" and accepted["reviews"][0]["decision"] == "accept"
    closed = check(me.delete(f"/api/sessions/{session['id']}"))
    assert check(me.get(f"/api/sessions/{session['id']}"))["ended_at"] == closed["ended_at"]

    job = check(admin.post("/api/exports", json={"hand": "inspire", "format": "jsonl"}))
    assert wait_export(admin, job["id"])["status"] == "done"
    done = check(admin.get(f"/api/exports/{job['id']}"))
    assert done["files"] and done["download_url"]
    check(admin.get("/api/exports"))
    check(admin.get("/api/backups"))
    desc = load_hand("inspire")  # a calibration given as JAM's W blocks: the description's own, saved as version 1
    blocks = {f: {"human": b.human, "robot": b.robot, "W": np.asarray(b.W).tolist(), "b": np.asarray(b.b).tolist()}
              for f, b in desc.mapping.items()}  # fmt: skip
    cal = check(admin.post("/api/hands/inspire/calibrations", json={"blocks": blocks, "note": "schema"}))
    assert check(admin.get(f"/api/hands/inspire/calibrations/{cal['version']}"))["blocks"] == cal["blocks"]
    assert check(admin.post("/api/hands/inspire/calibrations/0/activate"))["active"] == 0
    check(admin.post("/api/users/schema_annotator/tokens"))
    check(admin.delete("/api/users/schema_annotator/tokens"))
    for client in (admin, reviewer, me):
        client.close()
    assert len(check.seen) == 32, sorted(check.seen)  # every operation called above, each validated


# ------------------------------------------------------------------------------------- a generated client


def generated_client(base_url: str, token: str) -> Any:
    """A client built from ``/openapi.json`` alone: one method per operation, named after its operationId (less
    the path-and-method suffix FastAPI appends), path parameters by keyword, ``params=`` / ``json=`` passed on;
    each reply is validated against the operation's schema before it is returned."""
    http = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=60)
    spec = http.get("/openapi.json").json()
    methods: dict[str, Any] = {}

    def make(method: str, path: str, op: dict):
        def call(params: dict | None = None, json: Any = None, **path_args: Any) -> Any:
            r = http.request(method, path.format(**path_args), params=params, json=json)
            r.raise_for_status()
            schema = op["responses"][str(r.status_code)]["content"][JSON]["schema"]
            body = r.json()
            jsonschema.validate(body, {**schema, "components": spec["components"]},
                                cls=jsonschema.Draft202012Validator)  # fmt: skip
            return body

        call.__name__ = op["operationId"]
        call.__doc__ = op.get("description") or op.get("summary")
        return call

    for method, path, op in _operations(spec):
        suffix = re.sub(r"\W", "_", path) + "_" + method.lower()
        name = op["operationId"].removesuffix(suffix)
        assert name not in methods, f"two operations named {name}"
        methods[name] = make(method, path, op)
    methods["close"] = http.close
    return type("GeneratedClient", (), {k: staticmethod(v) for k, v in methods.items()})()


def test_a_client_generated_from_openapi_calls_the_api(studio):
    client = generated_client(studio.url, studio.tokens["annotator"])
    try:
        assert client.health()["status"] == "ok"
        assert client.me()["name"] == "annotator"
        hand = client.get_hand(name="inspire")
        assert hand["fingers"]["thumb"]["joints"] and len(hand["joint_names"]) == hand["dof"]
        obj = client.get_object(name="mug_small")
        assert obj["mesh_url"] == "/api/objects/mug_small/mesh" and obj["category"] == "mug"
        page = client.list_grasps(params={"limit": 3})
        assert set(page) == {"items", "total", "offset", "limit", "next_offset"}
        with pytest.raises(httpx.HTTPStatusError):
            client.get_grasp(grasp_id=999999)  # 404: the generated client raises like any other
    finally:
        client.close()


def test_docs_name_the_reply_module_and_its_open_ended_replies():
    """docs/api.md says where the reply models are and which replies are open-ended (every ``OpenReply``)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "api.md").read_text(encoding="utf-8")
    section = text.split("## Reply schemas", 1)[1].split("\n## ", 1)[0]
    assert "`server/api/replies.py`" in section and "`/docs`" in section
    opened = [m.__name__ for m in vars(replies).values()
              if isinstance(m, type) and issubclass(m, replies.OpenReply) and m is not replies.OpenReply]  # fmt: skip
    assert opened == ["ModelInfo"]
    assert all(f"`{name}`" in section for name in opened)
