"""Reviewers accept a template's generated grasps in bulk (``POST /api/grasps/accept-template``): real grasps
generated in real MuJoCo into a running studio's SQLite file; only that template's pending generated grasps (of the
hand / object asked) are accepted, each with its review row, with one audit entry; roles and bad input are refused
with nothing changed."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from api_harness import running_studio

from annotation_db.engine import session_scope
from annotation_db.models import AuditEntry, Grasp, Review
from server.dataset.engine import LocalEngine
from server.dataset.generate import generate


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("bulk")) as s:
        from server.dataset.stats import log_run

        one = LocalEngine(1)
        for obj, n in (("bottle_small", 2), ("bottle_large", 1)):  # logged as `ufg dataset generate` logs its runs
            log_run(generate(s.app.state.engine, ["inspire"], [obj], per_object=n, seed=0, engine=one).to_dict())
        yield s


def _generated(studio) -> dict[int, tuple[str, str]]:
    """id -> (object name, status) of every generated grasp."""
    from annotation_db.models import GraspObject

    with session_scope(studio.app.state.engine, readonly=True) as s:
        rows = s.execute(
            sa.select(Grasp.id, GraspObject.name, Grasp.status)
            .join(GraspObject, GraspObject.id == Grasp.object_id)
            .where(Grasp.source == "generated")
        ).all()
    return {int(i): (o, st) for i, o, st in rows}


def test_the_dataset_stats_route_shows_sources_template_rates_and_the_disturbance_test(studio):
    """``GET /api/dataset/stats`` (what the dashboard's dataset panel draws): reviewers and admins only."""
    with studio.http("annotator") as c:
        assert c.get("/api/dataset/stats").status_code == 403
    with studio.http("reviewer") as c:
        r = c.get("/api/dataset/stats")
        assert r.status_code == 200, r.text
        st = r.json()
    assert st["grasps"] == 3 and st["by"]["source"] == {"generated": 3}
    assert st["by"]["category_hand"] == {"bottle/inspire": 3}
    rate = st["pass_rate_per_template"]["bottle_wrap"]
    assert rate["validated"] == 3 and rate["tried"] >= 3 and rate["rate"] == round(3 / rate["tried"], 4)
    assert st["disturbance_by_hand"] == {"inspire": {"passed": 0, "failed": 0, "not_run": 3}}  # not asked for
    assert st["diversity"]["inspire"]["grasps"] == 3


def test_a_reviewer_accepts_a_templates_grasps_in_bulk(studio):
    before = _generated(studio)
    assert sorted(o for o, _ in before.values()) == ["bottle_large", "bottle_small", "bottle_small"]
    assert {st for _, st in before.values()} == {"pending"}
    with studio.http("reviewer") as c:
        r = c.post("/api/grasps/accept-template",
                   json={"template": "bottle_wrap", "object": "bottle_small", "note": "looked at all"})  # fmt: skip
        assert r.status_code == 200, r.text
        small = sorted(i for i, (o, _) in before.items() if o == "bottle_small")
        assert r.json() == {"template": "bottle_wrap", "accepted": 2, "ids": small}
        after = _generated(studio)
        assert all(after[i][1] == ("accepted" if i in small else "pending") for i in before)
        for i in small:
            g = c.get(f"/api/grasps/{i}").json()
            assert g["status"] == "accepted" and g["reviews"][-1]["note"] == "looked at all", g["reviews"]
        rest = c.post("/api/grasps/accept-template", json={"template": "bottle_wrap"}).json()
        assert rest["accepted"] == 1 and _generated(studio)[rest["ids"][0]] == ("bottle_large", "accepted")
        assert c.post("/api/grasps/accept-template", json={"template": "bottle_wrap"}).json()["accepted"] == 0
    with session_scope(studio.app.state.engine, readonly=True) as s:
        assert s.scalar(sa.select(sa.func.count(Review.id)).where(Review.grasp_id.in_(list(before)))) == 3
        entries = list(s.scalars(sa.select(AuditEntry).where(AuditEntry.action == "grasp.accept_template")))
        assert [e.detail["accepted"] for e in entries] == [2, 1, 0]


def test_bulk_accept_refuses_annotators_and_unknown_names(studio):
    pending_before = _generated(studio)
    with studio.http("annotator") as c:
        r = c.post("/api/grasps/accept-template", json={"template": "bottle_wrap"})
        assert r.status_code == 403, r.text
    with studio.http("reviewer") as c:
        for body, status, code in (
            ({"template": "teapot_spout"}, 404, "unknown_template"),
            ({"template": "bottle_wrap", "hand": "no_such_hand"}, 404, None),
            ({"template": "bottle_wrap", "object": "no_such_object"}, 404, None),
            ({"template": ""}, 422, "validation"),
            ({"template": "bottle_wrap", "status": "accepted"}, 422, "validation"),
        ):
            r = c.post("/api/grasps/accept-template", json=body)
            assert r.status_code == status, (body, r.text)
            if code:
                assert r.json()["error"]["code"] == code, r.text
        assert "bottle_wrap" in c.post("/api/grasps/accept-template", json={"template": "x"}).json()["error"]["message"]
    assert _generated(studio) == pending_before


def test_a_rest_export_takes_the_accepted_generated_grasps_by_source(studio):
    """After the bulk accept: ``POST /api/exports`` with ``source`` generated holds the three generated grasps (each
    row saying so), with ``source`` human there is nothing to export (400 at once), an unknown source is a 422."""
    import json

    from api_harness import wait_export

    with studio.http("admin") as c:
        r = c.post("/api/exports", json={"hand": "inspire", "format": "jsonl", "source": "generated"})
        assert r.status_code == 202, r.text
        view = wait_export(c, r.json()["id"])
        assert view["status"] == "done" and view["rows_done"] == 3, view
        rows = []
        for name in view["files"]:
            if name.endswith(".jsonl"):
                text = c.get(f"/api/exports/{view['id']}/files/{name}").text
                rows += [json.loads(line) for line in text.splitlines() if line.strip()]
        assert len(rows) == 3 and {row["source"] for row in rows} == {"generated"}
        human = c.post("/api/exports", json={"hand": "inspire", "format": "jsonl", "source": "human"})
        assert human.status_code == 400 and human.json()["error"]["code"] == "empty_export", human.text
        assert c.post("/api/exports", json={"hand": "inspire", "format": "jsonl", "source": "robot"}).status_code == 422
