"""The studio's REST workflow on a real server: capture from a live session on the real recording, review with row
versions (stale -> 409, an annotator rejecting their own pending grasp), grasp filters and paging, exports in the
background with downloads, hand and object uploads (a real hand zip; zip-slip, oversize and wrong types refused with
nothing stored), hand deletion rules, OpenAPI."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import sqlalchemy as sa
from api_harness import recorded_frames, running_studio, wait_export
from conftest import require_shared


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("workflow")) as s:
        yield s


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


def _count(studio, table: str) -> int:
    from annotation_db.engine import session_scope

    with session_scope(studio.app.state.engine, readonly=True) as s:
        return int(s.scalar(sa.text(f"SELECT count(*) FROM {table}")))


def test_capture_stores_the_live_state_with_lift_test(studio, frames):
    sid = studio.new_session()
    with studio.http("annotator") as c:
        r = c.post(f"/api/sessions/{sid}/captures", json={})
        assert r.status_code == 409 and r.json()["error"]["code"] == "no_frame"
    update = studio.feed(sid, frames[:200])
    live = studio.app.state.sessions.get(sid)
    grasp = studio.capture(sid)
    assert grasp["status"] == "pending" and grasp["version"] == 1 and grasp["annotator"] == "annotator"
    assert (
        grasp["session_id"] == sid and grasp["hand"] == "inspire" and grasp["object_name"] == "bottle_small"
    )
    assert grasp["source"] == "capture" and grasp["calibration_version"] == live.calibration_version
    assert np.allclose(grasp["human_keypoints"], update.frame.keypoints)
    assert np.allclose(grasp["human_angles"], update.result.angles)
    assert grasp["joint_names"] == list(live.pipeline.scene.hand.joint_names)
    assert len(grasp["joint_values"]) == len(grasp["joint_names"])
    assert np.allclose(grasp["joint_values"], list(live.pipeline.session.state().q.values()), atol=1e-9)
    assert isinstance(grasp["force_closure"], bool) and grasp["epsilon"] >= 0
    assert grasp["torque_length"] > 0 and grasp["penetration"] >= 0
    assert isinstance(grasp["lift_passed"], bool)
    assert grasp["lift_params"]["height_m"] == pytest.approx(0.10)
    assert len(grasp["contact_positions"]) == len(grasp["contact_fingers"])
    with studio.http("annotator") as c:
        assert c.get(f"/api/grasps/{grasp['id']}").json() == grasp
        listed = c.get(f"/api/sessions/{sid}/captures").json()
        assert [g["id"] for g in listed["items"]] == [grasp["id"]]


def test_a_capture_runs_the_studios_lift_test(studio, frames):
    """The lift test a capture runs is the server's ``UFG_LIFT_*`` settings, stored with the grasp."""
    sid = studio.new_session()
    studio.feed(sid, frames[:200])
    settings = studio.app.state.settings
    strict = settings.model_copy(update={"lift_height_m": 0.04, "lift_hold_s": 0.5, "lift_max_rotation_deg": 0.001})
    studio.app.state.settings = strict  # (pytest's monkeypatch does not restore a starlette State's attribute)
    try:
        grasp = studio.capture(sid)
        with studio.http() as c:  # what the dashboard states: the parameters the grasp was judged with
            assert c.get("/api/health").json()["lift_test"] == grasp["lift_params"]
    finally:
        studio.app.state.settings = settings
    params = grasp["lift_params"]
    assert (params["height_m"], params["hold_duration_s"], params["max_rotation_deg"]) == (0.04, 0.5, 0.001)
    assert params["max_translation_m"] == settings.lift_max_translation_m == 0.05
    assert grasp["lift_passed"] is False and "(limit 0.0 deg)" in grasp["meta"]["lift_reason"]


def test_review_versions_and_own_rejection(studio, frames):
    sid = studio.new_session("annotator")
    studio.feed(sid, frames[100:140])
    g1, g2, g3 = (studio.capture(sid)["id"] for _ in range(3))
    with studio.http("reviewer") as rev, studio.http("annotator") as ann, studio.http("annotator2") as other:
        r = rev.post(f"/api/grasps/{g1}/accept", json={"version": 1, "note": "good thumb"})
        assert r.status_code == 200 and r.json()["status"] == "accepted" and r.json()["version"] == 2
        assert r.json()["reviewer"] == "reviewer"
        stale = rev.post(f"/api/grasps/{g1}/reject", json={"version": 1})
        assert stale.status_code == 409 and stale.json()["error"]["code"] == "conflict"
        r = rev.post(f"/api/grasps/{g1}/reject", json={"version": 2, "note": "changed my mind"})
        assert r.status_code == 200 and r.json()["status"] == "rejected"
        notes = [(x["decision"], x["note"]) for x in r.json()["reviews"]]
        assert notes == [("accept", "good thumb"), ("reject", "changed my mind")]
        # an annotator may reject their own pending grasp, nothing more
        assert ann.post(f"/api/grasps/{g2}/accept", json={"version": 1}).status_code == 403
        assert other.post(f"/api/grasps/{g2}/reject", json={"version": 1}).status_code == 403
        assert other.get(f"/api/grasps/{g2}").status_code == 403
        r = ann.post(f"/api/grasps/{g2}/reject", json={"version": 1, "note": "bad capture"})
        assert r.status_code == 200 and r.json()["status"] == "rejected"
        assert ann.post(f"/api/grasps/{g1}/reject", json={"version": 3}).status_code == 409  # not pending
        assert rev.post(f"/api/grasps/{g3}/accept", json={"version": 0}).status_code == 422
        assert rev.post("/api/grasps/999999/accept", json={"version": 1}).status_code == 404


def test_grasp_filters_and_paging(studio, frames):
    sid = studio.new_session("annotator2", obj="mug_small")
    studio.feed(sid, frames[:30])
    ids = [studio.capture(sid, "annotator2")["id"] for _ in range(3)]
    own = studio.new_session("annotator")  # a grasp of the other annotator too (the test may run alone)
    studio.feed(own, frames[:30])
    studio.capture(own, "annotator")
    with studio.http("reviewer") as c:
        page = c.get("/api/grasps", params={"annotator": "annotator2", "limit": 2}).json()
        assert page["total"] == 3 and [g["id"] for g in page["items"]] == ids[::-1][:2]
        nxt = c.get(
            "/api/grasps", params={"annotator": "annotator2", "limit": 2, "offset": page["next_offset"]}
        )
        assert [g["id"] for g in nxt.json()["items"]] == [ids[0]] and nxt.json()["next_offset"] is None
        by_cat = c.get("/api/grasps", params={"category": "mug"}).json()
        assert {g["id"] for g in by_cat["items"]} == set(ids)
        assert all(
            g["object"] == "mug_small"
            for g in c.get("/api/grasps", params={"object": "mug_small"}).json()["items"]
        )
        assert c.get("/api/grasps", params={"hand": "shadow"}).json()["total"] == 0
        mine = {g["id"]: g["lift_passed"] for g in c.get("/api/grasps", params={"annotator": "annotator2"}).json()["items"]}
        for verdict in (True, False):  # the stored lift verdicts split the list
            got = c.get("/api/grasps", params={"annotator": "annotator2", "lift_passed": verdict}).json()["items"]
            assert {g["id"] for g in got} == {i for i, v in mine.items() if v is verdict}
        assert c.get("/api/grasps", params={"lift_passed": "maybe"}).status_code == 422
        assert c.get("/api/grasps", params={"status": "bogus"}).status_code == 400
        assert c.get("/api/grasps", params={"limit": 0}).status_code == 422
    with studio.http("annotator") as c:  # annotators only see their own
        mine = c.get("/api/grasps", params={"limit": 1000}).json()["items"]
        assert mine and all(g["annotator"] == "annotator" for g in mine)
        own = c.get("/api/grasps/stats").json()  # their counts too
        assert own["total"] == len(mine) and list(own["by_annotator"]) == ["annotator"]
    with studio.http("reviewer") as c:  # the dashboard's counts: everyone's, as the lists count them
        stats = c.get("/api/grasps/stats").json()
        assert stats["total"] == c.get("/api/grasps").json()["total"]
        assert stats["by_annotator"]["annotator2"]["pending"] == c.get(
            "/api/grasps", params={"annotator": "annotator2", "status": "pending"}
        ).json()["total"] >= 3
        assert stats["by_category"]["mug"] == by_cat["total"] and "shadow" not in stats["by_hand"]


def test_a_capture_records_which_fingers_touch_which_functional_part(studio, frames):
    """Shadow on the small flashlight, in the scripted power grasp's state: the index finger is on the button.
    The capture stores it in the grasp's meta (exported with it), as ``{part: [fingers]}``."""
    from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp

    sid = studio.new_session(hand="shadow", obj="flashlight_small")
    studio.feed(sid, frames[:5])  # a frame the capture can point at
    live = studio.app.state.sessions.get(sid)
    scene = live.pipeline.scene
    grasped = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE["shadow"]["flashlight_small"]))
    with live.lock:
        live.pipeline.session.restore(grasped.session.state())
    grasp = studio.capture(sid)
    assert "index" in grasp["meta"]["functional"]["button"]
    assert set(grasp["meta"]["functional"]) == {"button"}
    # each contact names its part too; the summary is those labels grouped by part
    parts, fingers = grasp["contact_parts"], grasp["contact_fingers"]
    assert len(parts) == len(fingers) == len(grasp["contact_positions"])
    by_part = {
        p: sorted({f for q, f in zip(parts, fingers, strict=True) if q == p}) for p in set(parts) - {""}
    }
    assert by_part == {p: sorted(f) for p, f in grasp["meta"]["functional"].items()}
    # and the accepted grasp's training-set row carries them
    with studio.http("reviewer") as rev:
        assert rev.post(f"/api/grasps/{grasp['id']}/accept", json={"version": 1}).status_code == 200
    with studio.http("admin") as c:
        # reviewers find the grasps on a part; the export can hold only those
        ids = {
            g["id"] for g in c.get("/api/grasps", params={"part": "button", "limit": 1000}).json()["items"]
        }
        assert grasp["id"] in ids
        assert grasp["id"] not in {
            g["id"] for g in c.get("/api/grasps", params={"part": "head"}).json()["items"]
        }
        bad = c.get("/api/grasps", params={"part": "Button!"})
        assert bad.status_code == 400 and bad.json()["error"]["code"] == "bad_part"
        job = c.post("/api/exports", json={"hand": "shadow", "format": "jsonl", "part": "button"}).json()[
            "id"
        ]
        view = wait_export(c, job)
        assert view["status"] == "done", view
        rows = [
            json.loads(line)
            for name in view["files"]
            if name.endswith(".jsonl")
            for line in c.get(f"/api/exports/{job}/files/{name}").text.splitlines()
        ]
    row = next(r for r in rows if r["grasp_id"] == grasp["id"])
    assert row["contact_parts"] == parts and "button" in parts
    assert all("button" in r["contact_parts"] for r in rows)


def test_an_export_of_nothing_is_refused_at_once(studio):
    """An unknown hand (404) or a filter no grasp matches (400 ``empty_export``, with what the hand does have) is
    answered by POST /api/exports itself, not as a failed job to poll; no job is created. ``allow_empty`` starts
    the job anyway."""
    with studio.http("admin") as c:
        before = len(c.get("/api/exports").json()["items"])
        r = c.post("/api/exports", json={"hand": "nope", "format": "npz"})
        assert r.status_code == 404 and "no hand 'nope'" in r.json()["error"]["message"]
        body = {"hand": "inspire", "format": "npz", "statuses": ["imported"]}
        r = c.post("/api/exports", json=body)
        assert r.status_code == 400, r.text
        err = r.json()["error"]
        assert err["code"] == "empty_export" and "no imported grasps of inspire" in err["message"]
        r = c.post("/api/exports", json={"hand": "inspire", "format": "npz", "lift_passed": True})
        assert r.status_code == 400 and "inspire whose lift test passed" in r.json()["error"]["message"], r.text
        assert c.post("/api/exports", json={"hand": "inspire", "format": "npz", "lift_passed": "maybe"}).status_code == 422
        assert len(c.get("/api/exports").json()["items"]) == before
        r = c.post("/api/exports", json={**body, "allow_empty": True})
        assert r.status_code == 202 and r.json()["params"]["allow_empty"] is True
        job = r.json()["id"]
        view = wait_export(c, job)
        assert view["status"] == "done" and view["rows_done"] == 0, view


def test_export_job_runs_in_the_background_and_downloads(studio, frames):
    sid = studio.new_session()
    studio.feed(sid, frames[:20])
    gid = studio.capture(sid)["id"]
    with studio.http("reviewer") as rev:
        assert rev.post(f"/api/grasps/{gid}/accept", json={"version": 1}).status_code == 200
    with studio.http("admin") as c:
        r = c.post("/api/exports", json={"hand": "inspire", "format": "jsonl"})
        assert r.status_code == 202 and r.json()["status"] in ("queued", "running", "done")
        job = r.json()["id"]
        assert c.get("/api/health").status_code == 200  # the server answers while the job runs
        view = wait_export(c, job)
        assert view["status"] == "done", view
        assert view["rows_done"] >= 1 and view["progress"] == 1.0 and view["manifest_sha256"]
        archive = c.get(f"/api/exports/{job}/download")
        assert archive.status_code == 200 and archive.headers["content-type"] == "application/zip"
        names = zipfile.ZipFile(io.BytesIO(archive.content)).namelist()
        assert len(names) == len(view["files"]) and any(n.endswith("manifest.json") for n in names)
        manifest = next(f for f in view["files"] if f.endswith("manifest.json"))
        one = c.get(f"/api/exports/{job}/files/{manifest}")
        assert one.status_code == 200 and one.json()
        assert c.get(f"/api/exports/{job}/files/..%2F..%2Fufg.sqlite3").status_code == 404
        assert c.post("/api/exports", json={"hand": "inspire", "format": "csv"}).status_code == 422


def _zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _stored_state(studio) -> tuple[int, list[str], list[str]]:
    settings = studio.app.state.settings
    hands = sorted(p.name for p in settings.hand_store.glob("*")) if settings.hand_store.exists() else []
    uploads = settings.cache_dir / "uploads"
    left = sorted(p.name for p in uploads.glob("*")) if uploads.exists() else []
    return _count(studio, "hands"), hands, left


def test_upload_hardening_stores_nothing(studio):
    before = _stored_state(studio)
    model = b"<mujoco><worldbody><body name='palm'/></worldbody></mujoco>"
    with studio.http("admin") as c:
        slip = _zip({"../../evil.xml": model, "hand/model.xml": model})
        r = c.post("/api/hands", files={"file": ("hand.zip", slip, "application/zip")})
        assert r.status_code == 400 and r.json()["error"]["code"] == "zip_slip", r.text
        absolute = _zip({"/etc/evil.xml": model})
        r = c.post("/api/hands", files={"file": ("abs.zip", absolute, "application/zip")})
        assert r.status_code == 400 and r.json()["error"]["code"] == "zip_slip", r.text
        r = c.post("/api/hands", files={"file": ("hand.png", b"\x89PNG....", "image/png")})
        assert r.status_code == 415
        r = c.post("/api/hands", files={"file": ("hand.exe", model, "application/octet-stream")})
        assert r.status_code == 415
        r = c.post("/api/hands", files={"file": ("hand.zip", b"PK\x03\x04 not really", "application/zip")})
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_zip"
        r = c.post("/api/objects", files={"file": ("m.obj", b"", "model/obj")}, data={"category": "mug"})
        assert r.status_code == 400
        r = c.post(
            "/api/objects", files={"file": ("m.obj", b"v 0 0 0\n", "model/obj")}, data={"category": "car"}
        )
        assert r.status_code == 400 and r.json()["error"]["code"] == "unknown_category"
        r = c.post(
            "/api/objects",
            files={"file": ("m.obj", b"v 0 0 0\n", "model/obj")},
            data={"category": "mug", "up_axis": "up"},
        )
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_up_axis", r.text
        assert "z, y, x, -z, -y, -x" in r.json()["error"]["message"]
        settings = studio.app.state.settings
        studio.app.state.settings = settings.model_copy(update={"max_upload_bytes": 4096})
        try:
            r = c.post("/api/hands", files={"file": ("big.xml", model + b" " * 10_000, "application/xml")})
            assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
            r = c.post(
                "/api/objects",
                files={"file": ("big.obj", b"v 0 0 0\n" * 2000, "model/obj")},
                data={"category": "mug"},
            )
            assert r.status_code == 413
            # far over the limit: refused from Content-Length before the body is read, or while a chunked body
            # (no Content-Length) streams in
            huge = b"x" * (3 * 2**20)
            r = c.post("/api/hands", files={"file": ("huge.xml", huge, "application/xml")})
            assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"

            def chunks():
                yield b'--b\r\nContent-Disposition: form-data; name="file"; filename="c.xml"\r\n\r\n'
                for _ in range(3):
                    yield huge
                yield b"\r\n--b--\r\n"

            r = c.post(
                "/api/hands", content=chunks(), headers={"Content-Type": "multipart/form-data; boundary=b"}
            )
            assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
        finally:
            studio.app.state.settings = settings
    assert _stored_state(studio) == before


def test_real_hand_zip_upload_then_delete(studio):
    root = require_shared("hands", "allegro_hand_menagerie")
    entries = {"right_hand.xml": (root / "right_hand.xml").read_bytes()}
    entries.update({f"assets/{p.name}": p.read_bytes() for p in (root / "assets").glob("*.stl")})
    with studio.http("admin") as c:
        r = c.post(
            "/api/hands",
            files={"file": ("allegro.zip", _zip(entries), "application/zip")},
            data={"name": "allegro_api", "model": "right_hand.xml"},
        )
        assert r.status_code == 201, r.text
        hand = r.json()
        assert hand["name"] == "allegro_api" and hand["dof"] == 16 and len(hand["fingers"]) == 4
        assert "allegro_api" in [h["name"] for h in c.get("/api/hands").json()["items"]]
        again = c.post(
            "/api/hands",
            files={"file": ("allegro.zip", _zip(entries), "application/zip")},
            data={"name": "allegro_api", "model": "right_hand.xml"},
        )
        assert again.status_code == 409  # same name, no force
        assert c.delete("/api/hands/inspire").status_code == 409  # bundled
        r = c.delete("/api/hands/allegro_api")
        assert r.status_code == 200
        assert c.get("/api/hands/allegro_api").status_code == 404


def test_delete_refused_while_a_grasp_uses_the_hand(studio, frames):
    root = require_shared("hands", "allegro_hand_menagerie")
    entries = {"right_hand.xml": (root / "right_hand.xml").read_bytes()}
    entries.update({f"assets/{p.name}": p.read_bytes() for p in (root / "assets").glob("*.stl")})
    with studio.http("admin") as c:
        assert (
            c.post(
                "/api/hands",
                files={"file": ("a.zip", _zip(entries), "application/zip")},
                data={"name": "allegro_used", "model": "right_hand.xml"},
            ).status_code
            == 201
        )
    sid = studio.new_session("annotator", hand="allegro_used", obj="bottle_small")
    studio.feed(sid, frames[:10])
    studio.capture(sid)
    with studio.http("admin") as c:
        r = c.delete("/api/hands/allegro_used")
        assert r.status_code == 409 and "grasp" in r.json()["error"]["message"]
        assert c.get("/api/hands/allegro_used").status_code == 200


def test_object_upload_and_mesh_download(studio, tmp_path):
    import trimesh

    from server.objects.orientation import up_rotation

    mesh = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=24)
    data = mesh.export(file_type="stl")
    with studio.http("admin") as c:
        r = c.post(
            "/api/objects",
            files={"file": ("can.stl", data, "model/stl")},
            data={"category": "bottle", "name": "can_api", "mass": "0.2", "part": ["lid=0,0,0.06,0.01,0.01"]},
        )
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_part", r.text
        r = c.post(
            "/api/objects",
            files={"file": ("can.stl", data, "model/stl")},
            data={
                "category": "bottle",
                "name": "can_api",
                "mass": "0.2",
                "part": ["lid=0,0,0.06,0.03,0.03,0.005", "label=0.03,0,0,0.005,0.02,0.04"],
            },
        )
        assert r.status_code == 201, r.text
        obj = r.json()
        assert sorted(obj["functional_parts"]) == ["label", "lid"]
        assert obj["name"] == "can_api" and obj["category"] == "bottle" and obj["mass"] == pytest.approx(0.2)
        assert obj["radius"] == pytest.approx(np.hypot(0.03, 0.06), rel=0.05)
        # the same can in a Y-up file (as glTF writes it): lying unless its up axis is given
        lying = trimesh.Trimesh(mesh.vertices @ up_rotation("y"), mesh.faces).export(file_type="stl")
        for up_axis, name in ((None, "can_lying"), ("y", "can_yup")):
            form = {"category": "bottle", "name": name, "mass": "0.2"} | ({"up_axis": up_axis} if up_axis else {})
            r = c.post("/api/objects", files={"file": ("can.stl", lying, "model/stl")}, data=form)
            assert r.status_code == 201, r.text
            hinted = any("--up-axis y" in note and "longest side" in note for note in r.json()["notes"])
            size = np.subtract(*r.json()["bounds"][::-1])
            assert hinted == (up_axis is None) and np.argmax(size) == (2 if up_axis else 1), r.json()
    with studio.http("annotator") as c:
        got = c.get("/api/objects/can_api")
        assert got.status_code == 200 and got.json()["collision_parts"]
        dl = c.get("/api/objects/can_api/mesh")
        assert dl.status_code == 200
        back = trimesh.load(
            io.BytesIO(dl.content), file_type=dl.headers["content-disposition"].rsplit(".", 1)[1].strip('"')
        )
        assert np.allclose(
            np.sort(back.bounds[1] - back.bounds[0]), np.sort(mesh.bounds[1] - mesh.bounds[0]), atol=1e-6
        )
        assert c.get("/api/objects/can_api/collision/0").status_code == 200
        assert c.get("/api/objects/can_api/collision/99").status_code == 404
        assert c.get("/api/objects/..%2Fetc").status_code == 404
        assert "can_api" in [
            o["name"] for o in c.get("/api/objects", params={"category": "bottle"}).json()["items"]
        ]


def test_the_object_library_pages_by_name(studio):
    """GET /api/objects a page at a time: pages of 3 walk the whole library by name once each (``next_offset``
    null on the last), the category filter pages its own ``total``, a bad page size is a 422."""
    with studio.http("annotator") as c:
        whole = c.get("/api/objects").json()
        assert whole["next_offset"] is None and whole["total"] == len(whole["items"]) >= 10
        names, offset, pages = [], 0, 0
        while offset is not None:
            page = c.get("/api/objects", params={"limit": 3, "offset": offset}).json()
            assert page["total"] == whole["total"] and len(page["items"]) <= 3
            names += [o["name"] for o in page["items"]]
            offset, pages = page["next_offset"], pages + 1
        assert names == [o["name"] for o in whole["items"]] and pages == -(-whole["total"] // 3)
        mugs = c.get("/api/objects", params={"category": "mug", "limit": 1}).json()
        assert mugs["total"] == sum(o.get("category") == "mug" for o in whole["items"]) >= 2
        assert len(mugs["items"]) == 1 and mugs["next_offset"] == 1
        assert c.get("/api/objects", params={"offset": mugs["total"], "category": "mug"}).json()["items"] == []
        for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}):
            r = c.get("/api/objects", params=bad)
            assert r.status_code == 422, (bad, r.text)


def test_admin_edits_functional_parts_and_live_sessions_use_them_at_once(studio):
    """PUT / DELETE /api/objects/{name}/parts/{part}: the object's parts change on disk, a live session on it labels
    contacts with the new part from its next frame (no restart), the edit is audited; bad boxes, bundled objects,
    unknown objects and parts are refused with nothing changed."""
    import trimesh

    from annotation_db.engine import session_scope
    from annotation_db.queries import list_audit
    from server.sim.contacts import _parts_of

    data = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=24).export(file_type="stl")
    with studio.http("admin") as c:
        r = c.post("/api/objects", files={"file": ("can.stl", data, "model/stl")},
                   data={"category": "bottle", "name": "can_parts"})  # fmt: skip
        assert r.status_code == 201 and r.json()["functional_parts"] == {}, r.text
    sid = studio.new_session(hand="inspire", obj="can_parts")
    live = studio.app.state.sessions.get(sid)
    scene, sim = live.pipeline.scene, live.pipeline.session.data

    def label(local):  # the part the live session gives a point on the can (object frame, metres)
        R, o = sim.xmat[scene.object_body_id].reshape(3, 3), sim.xpos[scene.object_body_id]
        with live.lock:
            return _parts_of(scene, sim, (R @ np.asarray(local, float) + o)[None])[0]

    lid = {"center": [0.0, 0.0, 0.06], "half_extents": [0.03, 0.03, 0.005], "description": "the lid"}
    with studio.http("admin") as c:
        assert label([0.0, 0.0, 0.06]) is None
        r = c.put("/api/objects/can_parts/parts/lid", json=lid)
        assert r.status_code == 200, r.text
        assert r.json()["functional_parts"]["lid"]["description"] == "the lid"
        assert r.json()["live_sessions_updated"] == 1
        assert label([0.0, 0.0, 0.06]) == "lid" and label([0.0, 0.0, -0.06]) is None
        assert c.get("/api/objects/can_parts").json()["functional_parts"]["lid"]["center"] == [0.0, 0.0, 0.06]
        # refused, nothing changed: a box off the can, a flat box, NaN, a missing field, a bundled or unknown object
        off = c.put("/api/objects/can_parts/parts/lid", json={**lid, "center": [0.0, 0.0, 60.0]})
        assert off.status_code == 400 and off.json()["error"]["code"] == "bad_part", off.text
        flat = c.put("/api/objects/can_parts/parts/lid", json={**lid, "half_extents": [0.03, 0.03, 0.0]})
        assert flat.status_code == 400 and "half-extents" in flat.json()["error"]["message"]
        nan = c.put("/api/objects/can_parts/parts/lid", content='{"center": [NaN, 0, 0], "half_extents": [1, 1, 1]}',
                    headers={"Content-Type": "application/json"})  # fmt: skip
        assert nan.status_code in (400, 422), nan.text
        assert c.put("/api/objects/can_parts/parts/lid", json={"center": [0, 0, 0]}).status_code == 422
        assert c.put("/api/objects/can_parts/parts/Bad%20Name", json=lid).status_code == 400
        bundled = c.put("/api/objects/bottle_small/parts/cap", json=lid)
        assert bundled.status_code == 400 and bundled.json()["error"]["code"] == "bundled_object"
        assert c.put("/api/objects/no_such_can/parts/lid", json=lid).status_code == 404
        assert c.get("/api/objects/can_parts").json()["functional_parts"]["lid"]["half_extents"][2] == 0.005
        assert label([0.0, 0.0, 0.06]) == "lid"
        # removed: the live session stops labelling it; removing it again is a 404
        r = c.delete("/api/objects/can_parts/parts/lid")
        assert r.status_code == 200 and r.json()["functional_parts"] == {}, r.text
        assert label([0.0, 0.0, 0.06]) is None
        gone = c.delete("/api/objects/can_parts/parts/lid")
        assert gone.status_code == 404 and "no functional part 'lid'" in gone.json()["error"]["message"]
    with studio.http("annotator") as c:
        assert c.put("/api/objects/can_parts/parts/lid", json=lid).status_code == 403
    with session_scope(studio.app.state.engine) as s:
        edits = [e.detail for e in list_audit(s, action="object.parts") if e.target_id == "can_parts"]
    assert {"set": [], "removed": ["lid"], "live_sessions": 1} in edits
    assert {"set": ["lid"], "removed": [], "live_sessions": 1} in edits
    # DELETE /api/objects/{name}: refused while the live session simulates it, done once it is closed
    with studio.http("admin") as c:
        busy = c.delete("/api/objects/can_parts")
        assert busy.status_code == 409 and "1 not ended" in busy.json()["error"]["message"], busy.text
        assert c.delete("/api/objects/bottle_small").status_code == 409  # bundled
        assert c.delete("/api/objects/no_such_can").status_code == 404
    with studio.http("annotator") as c:
        assert c.delete(f"/api/sessions/{sid}").status_code in (200, 204)
    with studio.http("admin") as c:
        r = c.delete("/api/objects/can_parts")
        assert r.status_code == 200 and r.json() == {"deleted": "can_parts"}, r.text
        assert c.get("/api/objects/can_parts").status_code == 404


def test_a_cli_edit_of_parts_reaches_the_live_sessions_of_a_running_server(studio):
    """``ufg objects part`` (another process) rewrites object.toml; the server's parts watcher hands the new parts to
    the live sessions on that object within its period (UFG_PARTS_WATCH_S, 2 s), no restart. A broken file or a
    re-imported object (another version: other meshes) is not applied: the sessions keep the parts they have."""
    import os
    import subprocess
    import sys
    import time
    import tomllib

    import trimesh
    from conftest import REPO_ROOT

    from server.objects import _toml, load_object
    from server.sim.contacts import _parts_of

    data = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=24).export(file_type="stl")
    with studio.http("admin") as c:
        r = c.post("/api/objects", files={"file": ("can.stl", data, "model/stl")},
                   data={"category": "bottle", "name": "can_watch"})  # fmt: skip
        assert r.status_code == 201, r.text
    live = studio.app.state.sessions.get(studio.new_session(hand="inspire", obj="can_watch"))
    scene, sim = live.pipeline.scene, live.pipeline.session.data
    watcher = studio.app.state.parts_watch
    assert watcher.period_s == 2.0 and watcher._thread is not None  # the default, running

    def label(local):  # the part the live session gives a point on the can (object frame, metres)
        R, o = sim.xmat[scene.object_body_id].reshape(3, 3), sim.xpos[scene.object_body_id]
        with live.lock:
            return _parts_of(scene, sim, (R @ np.asarray(local, float) + o)[None])[0]

    assert label([0.0, 0.0, 0.06]) is None
    env = {**os.environ, "UFG_DATA_DIR": str(studio.app.state.settings.resolved_data_dir)}
    out = subprocess.run([sys.executable, "-m", "server.cli", "objects", "part", "can_watch", "--set",
                          "lid=0,0,0.06,0.03,0.03,0.005"], check=False, capture_output=True, text=True, env=env,
                         cwd=REPO_ROOT, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    deadline = time.monotonic() + 15
    while label([0.0, 0.0, 0.06]) != "lid" and time.monotonic() < deadline:
        time.sleep(0.1)
    assert label([0.0, 0.0, 0.06]) == "lid", "the CLI's new part reached the live session"
    assert watcher.check() == [], "nothing changed since: nothing refreshed"

    # what is not applied: a broken object.toml, then a re-imported object (other version) with other parts
    path = load_object("can_watch").root / "object.toml"
    good = path.read_text(encoding="utf-8")
    try:
        path.write_text(good.replace("[functional", "[[[functional"), encoding="utf-8")
        assert watcher.check() == [] and label([0.0, 0.0, 0.06]) == "lid"
        doc = tomllib.loads(good)
        doc["object"]["version"] = scene.object_description.version + 1
        doc["functional"]["lid"]["center"] = [0.0, 0.0, -0.06]
        path.write_text(_toml.dumps(doc), encoding="utf-8")
        assert load_object("can_watch").version == scene.object_description.version + 1
        assert watcher.check() == [] and label([0.0, 0.0, 0.06]) == "lid" and label([0.0, 0.0, -0.06]) is None
    finally:
        path.write_text(good, encoding="utf-8")
    with studio.http("annotator") as c:
        assert c.delete(f"/api/sessions/{live.id}").status_code in (200, 204)


def test_calibration_create_activate_and_sessions_use_it(studio, frames):
    from server.robots import load_hand

    desc = load_hand("inspire")
    blocks = {
        f: {"human": b.human, "robot": b.robot, "W": (np.asarray(b.W) * 0.5).tolist(), "b": b.b.tolist()}
        for f, b in desc.mapping.items()
    }
    with studio.http("admin") as c:
        r = c.post(
            "/api/hands/inspire/calibrations", json={"blocks": blocks, "note": "half", "activate": True}
        )
        assert r.status_code == 201, r.text
        version = r.json()["version"]
        assert c.get("/api/hands/inspire").json()["active_calibration"] == version
        bad = {"index": {"human": ["index_mcp_flex"], "robot": ["no_such_joint"], "W": [[1.0]], "b": [0.0]}}
        assert c.post("/api/hands/inspire/calibrations", json={"blocks": bad}).status_code == 400
        assert c.post("/api/hands/inspire/calibrations/999/activate").status_code == 404
    sid = studio.new_session()
    assert studio.app.state.sessions.get(sid).calibration_version == version
    with studio.http("admin") as c:
        assert c.post("/api/hands/inspire/calibrations/0/activate").json()["active"] == 0
        listed = c.get("/api/hands/inspire/calibrations").json()
        assert listed["active"] == 0 and version in [x["version"] for x in listed["items"]]


def test_openapi_and_docs(studio):
    with studio.http() as c:
        spec = c.get("/openapi.json").json()
        for path in (
            "/api/sessions",
            "/api/sessions/{session_id}/captures",
            "/api/grasps/{grasp_id}/accept",
            "/api/exports/{job_id}/download",
            "/api/hands",
            "/api/users",
        ):
            assert path in spec["paths"], path
        assert c.get("/docs").status_code == 200


def test_calibration_fit_from_uploaded_samples(studio, frames, tmp_path):
    """Samples recorded (``ufg calibrate record``) from the real frames with robot targets from a known W, b:
    the fit over the API recovers W and reports the per-finger residuals."""
    import json

    from server.cli import main
    from server.human.k2j import k2j
    from server.robots import load_hand

    index, middle = ["index_proximal", "index_intermediate"], ["middle_proximal", "middle_intermediate"]
    W, b = np.array([[0.50, 0.30, 0.10], [0.20, 0.55, 0.15]]), np.array([0.02, 0.01])
    kp = frames[:200]
    angles = k2j(kp).angles
    desc = load_hand("inspire")
    lim = desc.limits[[desc.joint_names.index(j) for j in index]]
    idx, mid = angles[:, 5:8] @ W.T + b, angles[:, 9:12] @ W.T + b
    inside = np.all((idx > lim[:, 0]) & (idx < lim[:, 1]) & (mid > lim[:, 0]) & (mid < lim[:, 1]), axis=1)
    ok = np.flatnonzero(inside)
    chosen = ok[np.linspace(0, len(ok) - 1, 14).astype(int)]
    targets = {
        "units": "rad",
        "targets": [
            {
                "frame": int(f),
                "robot": {**dict(zip(index, idx[f].tolist())), **dict(zip(middle, mid[f].tolist()))},
            }
            for f in chosen
        ],
    }
    np.save(tmp_path / "rec.npy", kp)
    (tmp_path / "targets.json").write_text(json.dumps(targets))
    samples = tmp_path / "samples.json"
    assert (
        main(
            [
                "calibrate",
                "record",
                "--hand",
                "inspire",
                "--keypoints",
                str(tmp_path / "rec.npy"),
                "--targets",
                str(tmp_path / "targets.json"),
                "--out",
                str(samples),
            ]
        )
        == 0
    )
    with studio.http("admin") as c:
        r = c.post(
            "/api/hands/inspire/calibrations/fit",
            files={"samples": ("samples.json", samples.read_bytes(), "application/json")},
            data={"note": "api fit"},
        )
        assert r.status_code == 201, r.text
        cal = r.json()
        for finger in ("index", "middle"):
            np.testing.assert_allclose(cal["blocks"][finger]["W"], W, atol=1e-6)
            assert cal["residuals"][finger]["joint_rms"] < 1e-7 and cal["residuals"][finger]["samples"] == 14
        assert cal["author"] == "admin" and cal["active"] is False
        got = c.get(f"/api/hands/inspire/calibrations/{cal['version']}").json()
        assert got["blocks"]["index"]["W"] == cal["blocks"]["index"]["W"]
    from annotation_db.engine import session_scope
    from annotation_db.models import Calibration

    with session_scope(studio.app.state.engine, readonly=True) as s:
        row = s.scalar(sa.select(Calibration).where(Calibration.version == cal["version"]))
        assert row is not None and row.sample_count == 14


def test_a_cli_fit_is_listed_over_rest_with_no_file_import(studio, tmp_path):
    """``ufg calibrate fit`` writes through the studio's calibrations (``server.studio.calibrations``): the REST
    listing and the live path see the new version at once, no calibration file is imported, and the file store
    holds its arrays."""
    from annotation_db.engine import session_scope
    from annotation_db.filestore import FileStore
    from annotation_db.models import AuditEntry, Calibration
    from server.cli import main
    from server.retarget.retargeter import Retargeter
    from server.retarget.samples import HUMAN_JOINT_NAMES, CalibrationSamples
    from server.robots import load_hand

    desc = load_hand("inspire")
    block = desc.mapping["index"]
    rng = np.random.default_rng(3)
    human = np.full((12, len(HUMAN_JOINT_NAMES)), np.nan)
    cols = [HUMAN_JOINT_NAMES.index(n) for n in block.human]
    human[:, cols] = rng.uniform(0.1, 0.7, (12, len(cols)))
    W = np.full((len(block.robot), len(cols)), 0.3)
    samples = CalibrationSamples(human=human, robot=human[:, cols] @ W.T + 0.02, robot_joint_names=list(block.robot),
                                 hand="inspire")  # fmt: skip
    path = samples.write(tmp_path / "cli_samples.json")

    def imports() -> int:
        with session_scope(studio.app.state.engine, readonly=True) as s:
            return s.scalar(sa.select(sa.func.count(AuditEntry.id)).where(AuditEntry.action == "calibration.import"))

    before = imports()
    assert main(["calibrate", "fit", "inspire", str(path), "--note", "from the cli", "--activate"]) == 0
    with studio.http("annotator") as c:
        listed = c.get("/api/hands/inspire/calibrations").json()
        mine = [x for x in listed["items"] if x["note"] == "from the cli"]
        assert len(mine) == 1 and mine[0]["active"] and listed["active"] == mine[0]["version"]
        version = mine[0]["version"]
        got = c.get(f"/api/hands/inspire/calibrations/{version}").json()
        np.testing.assert_allclose(got["blocks"]["index"]["W"], W, atol=1e-6)
        assert c.get("/api/hands/inspire").json()["active_calibration"] == version
    assert imports() == before
    assert Retargeter.for_hand(desc).calibration_version == version  # what a new live session would use
    with session_scope(studio.app.state.engine, readonly=True) as s:
        payload = s.scalar(sa.select(Calibration.payload).where(Calibration.version == version))
    assert "W" not in payload["blocks"]["index"]
    assert FileStore(studio.app.state.settings.file_store).verify(payload["arrays"]["sha256"])
    assert main(["calibrate", "activate", "inspire", "0"]) == 0
    with studio.http("annotator") as c:
        assert c.get("/api/hands/inspire/calibrations").json()["active"] == 0


def test_another_annotators_session_is_off_limits(studio, frames):
    sid = studio.new_session("annotator")
    studio.feed(sid, frames[:10])
    before = _count(studio, "grasps")
    with studio.http("annotator2") as other:
        for method, path in (
            ("POST", f"/api/sessions/{sid}/captures"),
            ("DELETE", f"/api/sessions/{sid}"),
            ("GET", f"/api/sessions/{sid}"),
            ("GET", f"/api/sessions/{sid}/captures"),
        ):
            r = other.request(method, path, json={} if method == "POST" else None)
            assert r.status_code == 403, (method, path, r.text)
        assert sid not in [s["id"] for s in other.get("/api/sessions").json()["items"]]
    assert _count(studio, "grasps") == before
    assert studio.app.state.sessions.find(sid) is not None  # still live
