"""Browser test of the reviewer mode: a reviewer walks the pending grasps in the viewer, each posed on its object
exactly as stored, rejects one with a note (button) and accepts the next (keyboard shortcut A)."""

from __future__ import annotations

import re
import time

import mujoco
import numpy as np
import pytest
from browser_fixtures import (  # noqa: F401
    artifact,
    choose,
    closing_keypoints,
    create_user,
    gui_row,
    launch_chromium,
    sign_in,
    studio_fixture,
    viewer_client,
    viewer_tab,
)
from conftest import require_shared

from server.errors import UserError

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]


def _wait(predicate, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return False


def test_reviewer_walks_pending_grasps(studio):
    from annotation_db.engine import session_scope
    from annotation_db.queries import get_grasp, grasp_reviews
    from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp
    from server.studio.sessions import KeypointFrame
    from server.viewer import actions, functional_text
    from server.viewer.scene_view import CONTACT_COLOR, ON_PART_COLOR
    from server.viewer.stored import stored_grasp_qpos

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    annotator = create_user(studio, "ann", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")
    live = actions.start_session(studio.state, annotator, "hnu", "mug_small")
    ids = []
    for seq, kp in enumerate(closing_keypoints(recorded[0], 16), start=1):
        live.process_now(KeypointFrame(seq=seq, keypoints=kp))
        if seq == 12:  # the first grasp: the scripted power grasp, its index finger on the mug's handle
            scene = live.pipeline.scene
            held = execute_grasp(scene, power_grasp(scene, **GRASP_TABLE["hnu"]["mug_small"]))
            with live.lock:
                live.pipeline.session.restore(held.session.state())
        if seq in (12, 16):
            ids.append(actions.capture(studio.state, annotator, live.id)["id"])
    actions.stop_session(studio.state, annotator, live.id)
    # the queue takes the oldest pending grasps first and says how many match in all
    first, total = actions.pending_grasps(studio.state, reviewer, limit=1)
    assert [g["id"] for g in first] == ids[:1] and total == 2
    # and by who captured them: the annotators with pending grasps are the choices
    assert actions.pending_annotators(studio.state, reviewer) == ["ann"]
    assert actions.pending_grasps(studio.state, reviewer, annotator="rev") == ([], 0)

    with viewer_tab(studio, reviewer) as (page, client):
        with pytest.raises(UserError, match="load the pending grasps, or join a session and capture a grasp"):
            client.watch_lift()  # nothing under review, no session
        # filtered by object: none of them is on the bottle; by hand and object: both
        choose(page, "Review object", "bottle_small")
        page.get_by_role("button", name="Load pending grasps", exact=True).click()
        page.get_by_text("No pending grasps (object bottle_small).").wait_for(timeout=30_000)
        choose(page, "Review object", "mug_small")
        choose(page, "Review hand", "hnu")
        assert client.review_annotator.options == ("any", "ann")
        choose(page, "Review annotator", "ann")
        page.get_by_role("button", name="Load pending grasps", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 2")).wait_for(timeout=30_000)
        assert client.review_annotator.value == "ann" and client.review_total == 2
        assert client.review_record["id"] == ids[0]  # oldest first
        # which fingers the capture found on the mug's handle (if any) is part of the reviewer's line
        on_parts = functional_text(client.review_record["meta"]["functional"])
        assert "functional" in client.review_record["meta"] and on_parts in client.review_text.content
        # posed exactly as stored: forward kinematics of the stored palm pose, joints and object pose
        scene = client.view_scene
        data = mujoco.MjData(scene.model)
        data.qpos[:] = stored_grasp_qpos(scene, client.review_record)
        mujoco.mj_kinematics(scene.model, data)
        for b in client.view.body_ids:
            assert np.allclose(client.view.body_pose(b)[0], data.xpos[b], atol=1e-9)
        assert client.view.contact_points.points.shape[0] == len(client.review_record["contact_bodies"]) > 0
        # contacts on the handle green, the others yellow: as the stored contact_parts say
        parts = client.review_record["contact_parts"]
        want = [list(ON_PART_COLOR) if p else list(CONTACT_COLOR) for p in parts]
        assert client.view.contact_points.colors.tolist() == want
        assert {p for p in parts if p} == set(client.review_record["meta"]["functional"]) == {"handle"}
        # the stored grasp's verdict (the browser may draw it a moment after the scene)
        shown = page.locator(".ufg-indicator").filter(has_text=re.compile(r"^(NO )?FORCE CLOSURE · .*contacts?$"))
        shown.first.wait_for(timeout=15_000)
        page.screenshot(path=artifact("review_1.png"))
        # Watch lift test: the grasp's lift test run again and played in the view: the palm rises 10 cm, the mug
        # with it; the stored contacts are hidden meanwhile
        palm, mug = scene.palm_body_id, scene.object_body_id
        palm0, mug0 = client.view.body_pose(palm)[0], client.view.body_pose(mug)[0]
        assert client.review_record["lift_passed"] is True
        page.get_by_role("button", name="Watch lift test", exact=True).click()
        page.get_by_text(re.compile(r"run again: lift test PASSED .*played")).wait_for(timeout=30_000)
        assert client.view.contact_points.points.shape[0] == 0
        rose = client.view.body_pose(palm)[0] - palm0
        assert abs(rose[2] - 0.10) < 0.01 and np.linalg.norm(rose[:2]) < 0.01, rose
        assert client.view.body_pose(mug)[0][2] - mug0[2] > 0.08
        page.screenshot(path=artifact("review_1_lifted.png"))
        shown = client.view.frames_shown  # and again with the L hotkey: the whole test played once more
        page.mouse.click(300, 400)
        page.keyboard.press("l")
        assert _wait(lambda: client.view.frames_shown >= shown + 51 and "played" in client.lift_text.content, 30)

        gui_row(page, "Review note").locator("input").fill("thumb slips off the rim")
        page.get_by_role("button", name="Reject grasp", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 1")).wait_for(timeout=30_000)
        assert client.review_record["id"] == ids[1]
        # the next grasp is shown as stored, the playback's line gone
        assert client.lift_text.content == "" and client.view.contact_points.points.shape[0] > 0

        # keyboard shortcut: A accepts the grasp under review (viser command-palette hotkey)
        page.mouse.click(300, 400)  # focus the 3-D canvas, not a text box
        page.keyboard.press("a")
        assert _wait(lambda: client.review_items == [], 15), "the A hotkey did not accept the grasp"
        page.get_by_text("All pending grasps reviewed.").wait_for(timeout=10_000)
        page.screenshot(path=artifact("review_2_done.png"))

    with session_scope(studio.state.engine, readonly=True) as s:
        first, second = get_grasp(s, ids[0]), get_grasp(s, ids[1])
        assert (first.status, first.reviewer.name) == ("rejected", "rev")
        assert [r.note for r in grasp_reviews(s, ids[0])] == ["thumb slips off the rim"]
        assert (second.status, second.reviewer.name) == ("accepted", "rev")


def test_a_capture_during_a_review_shows_the_live_session_again(studio):
    """A reviewer with a live session of their own loads the review queue (the view shows a stored grasp), then
    captures: the capture is of the live session, and the view goes back to it (its scene, its frames), rather than
    drawing live frames into the stored grasp's scene."""
    from server.studio.sessions import KeypointFrame
    from server.viewer import actions, indicator_text

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    frames = closing_keypoints(recorded[0], 12)
    annotator = create_user(studio, "ann", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")
    live = actions.start_session(studio.state, annotator, "hnu", "mug_small")
    for seq, kp in enumerate(frames, start=1):
        live.process_now(KeypointFrame(seq=seq, keypoints=kp))
    pending = actions.capture(studio.state, annotator, live.id)["id"]
    actions.stop_session(studio.state, annotator, live.id)

    with viewer_tab(studio, reviewer) as (page, client):
        mine = actions.start_session(studio.state, reviewer, "inspire", "bottle_small")
        assert _wait(lambda: client.live is mine), "the tab follows the reviewer's new session"
        for seq, kp in enumerate(frames, start=1):
            mine.process_now(KeypointFrame(seq=seq, keypoints=kp))
        page.get_by_role("button", name="Load pending grasps", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 1")).wait_for(timeout=30_000)
        assert client.mode == "review" and client.review_record["id"] == pending
        assert client.view_scene is not mine.pipeline.scene

        page.get_by_role("button", name="Capture", exact=True).click()
        page.get_by_text(re.compile(r"Captured grasp #\d+ \(pending\)")).first.wait_for(timeout=60_000)
        assert client.mode == "live" and client.view_scene is mine.pipeline.scene
        last = mine.last_good.result
        want = indicator_text(last.force_closure, last.epsilon, len(last.contacts))
        page.locator(".ufg-indicator").filter(has_text=re.compile(f"^{re.escape(want)}$")).first.wait_for(
            timeout=15_000
        )
        assert client.captures and client.captures[0]["hand"] == "inspire"


def test_a_reviewer_looks_again_at_accepted_grasps_whose_lift_failed(studio):
    """After ``ufg sim relift --apply`` stored a failing verdict on an accepted grasp, the Review queue "accepted,
    lift failed" loads it (and not the accepted grasps that still hold); rejecting it there revises the decision."""
    from annotation_db import queries
    from annotation_db.engine import session_scope
    from server.errors import UserError
    from server.studio.sessions import KeypointFrame
    from server.viewer import actions

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    annotator = create_user(studio, "ann", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")
    live = actions.start_session(studio.state, annotator, "hnu", "mug_small")
    for seq, kp in enumerate(closing_keypoints(recorded[0], 12), start=1):
        live.process_now(KeypointFrame(seq=seq, keypoints=kp))
    ids = [actions.capture(studio.state, annotator, live.id)["id"] for _ in range(2)]
    actions.stop_session(studio.state, annotator, live.id)
    with session_scope(studio.state.engine) as s:
        rev = queries.get_user(s, "rev")
        for gid in ids:
            g = queries.get_grasp(s, gid)
            queries.review_grasp(s, gid, rev, "accept", g.version)
        g = queries.get_grasp(s, ids[1])  # judged again: it now fails (as relift --apply stores it)
        failing = {"passed": False, "translation_m": 0.08, "rotation_deg": 3.0, "params": dict(g.lift_params),
                   "reason": "object moved 8.0 cm relative to the palm (limit 5.0 cm), beyond it from 1.40 s (held still)"}
        queries.store_lift_result(s, ids[1], g.version, failing)
        g = queries.get_grasp(s, ids[0])
        holding = {"passed": True, "translation_m": 0.01, "rotation_deg": 2.0, "params": dict(g.lift_params)}
        queries.store_lift_result(s, ids[0], g.version, holding)
    assert [x["id"] for x in actions.pending_grasps(studio.state, reviewer, queue="accepted, lift failed")[0]] == [
        ids[1]
    ]
    assert actions.pending_grasps(studio.state, reviewer) == ([], 0)  # nothing pending
    with pytest.raises(UserError, match="unknown review queue"):
        actions.pending_grasps(studio.state, reviewer, queue="rejected")
    # who has grasps in each queue: nobody pending, ann's in the other
    assert actions.pending_annotators(studio.state, reviewer) == []
    assert actions.pending_annotators(studio.state, reviewer, "accepted, lift failed") == ["ann"]

    with viewer_tab(studio, reviewer) as (page, client):
        page.get_by_role("button", name="Load pending grasps", exact=True).click()
        page.get_by_text("No pending grasps.").wait_for(timeout=30_000)
        assert client.review_annotator.options == ("any",)
        choose(page, "Review queue", "accepted, lift failed")
        assert _wait(lambda: client.review_annotator.options == ("any", "ann")), client.review_annotator.options
        choose(page, "Review annotator", "ann")
        # the button names the queue it loads
        page.get_by_role("button", name="Load accepted grasps whose lift test failed", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 1")).wait_for(timeout=30_000)
        assert client.review_record["id"] == ids[1] and "lift test FAILED (slip 80.0 mm" in client.review_text.content
        assert "°): object moved 8.0 cm relative to the palm (limit 5.0 cm), beyond it from 1.40 s (held still)" in (
            client.review_text.content
        )  # the reason stored with the new verdict
        gui_row(page, "Review note").locator("input").fill("slips out when lifted (relift)")
        page.get_by_role("button", name="Reject grasp", exact=True).click()
        page.get_by_text("All accepted grasps whose lift test failed reviewed.").wait_for(timeout=30_000)
        page.screenshot(path=artifact("review_lift_failed.png"))

    with session_scope(studio.state.engine, readonly=True) as s:
        assert queries.get_grasp(s, ids[1]).status == "rejected"
        assert queries.get_grasp(s, ids[0]).status == "accepted"
        assert [r.decision for r in queries.grasp_reviews(s, ids[1])] == ["accept", "reject"]
