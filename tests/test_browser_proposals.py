"""Browser test of the viewer's Proposals panel: hidden while no model is stored; with a tiny model trained on
scripted grasps and activated, an annotator proposes grasps, walks them posed on the object as the MuJoCo state that
was judged, cannot accept one and fixes one in a live session of theirs; a reviewer proposes with the Shift+P hotkey and accepts one."""

from __future__ import annotations

import re
import time

import mujoco
import numpy as np
import pytest
from browser_fixtures import choose, create_user, gui_row, studio_fixture, viewer_tab  # noqa: F401

from server.cli import main

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _wait(predicate, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return False


def test_proposals_panel_proposes_shows_and_reviews(studio, tmp_path):
    from annotation_db.engine import session_scope
    from annotation_db.queries import get_grasp
    from server.cli.learn import seed_export
    from server.viewer import actions
    from server.viewer.stored import stored_grasp_qpos

    annotator = create_user(studio, "ann", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")
    assert actions.proposals_available() is False  # no model yet: the panel stays hidden
    seed_export("inspire", tmp_path / "export", ["mug_small", "mug_large", "bottle_small"], [0.0, 180.0],
                progress=False)  # fmt: skip
    args = ["learn", "train", "--data", str(tmp_path / "export"), "--preset", "tiny", "--out", "tiny_v"]
    assert main([*args, "--max-steps", "3", "--no-progress"]) == 0
    assert main(["learn", "activate", "tiny_v"]) == 0

    with viewer_tab(studio, annotator) as (page, client):
        assert client.proposals_folder.visible is True
        choose(page, "Hand", "inspire")
        choose(page, "Object", "mug_small")
        client.proposal_count.value = 3
        page.get_by_role("button", name="Propose", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 3")).wait_for(timeout=60_000)
        assert client.proposal_progress == [1, 2, 3]  # the progress line counted each judged proposal
        assert sorted(client.proposal_seen) == [0, 1, 2]  # each one posed in the view as soon as it was judged
        rec = client.review_record
        assert rec["source"] == "model" and rec["status"] == "pending" and rec["hand"] == "inspire"
        assert rec["meta"]["proposal"]["model"] == "tiny_v" and rec["meta"]["proposal"]["rank"] == 0
        assert "proposal #1 of model tiny_v" in client.review_text.content
        assert re.search(r"\*\*3\*\* proposals from \*\*tiny_v\*\*", client.proposal_text.content)
        # posed as the judged MuJoCo state that was stored
        scene = client.view_scene
        data = mujoco.MjData(scene.model)
        data.qpos[:] = stored_grasp_qpos(scene, rec)
        mujoco.mj_kinematics(scene.model, data)
        for b in client.view.body_ids:
            assert np.allclose(client.view.body_pose(b)[0], data.xpos[b], atol=1e-9)
        page.get_by_role("button", name="Next", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 2 / 3")).wait_for(timeout=30_000)
        assert client.review_record["meta"]["proposal"]["rank"] == 1
        # an annotator cannot accept a proposal: a reviewer decides
        first = client.review_items[0]["id"]
        page.get_by_role("button", name="Accept grasp", exact=True).click()
        assert _wait(lambda: getattr(client, "last_notification", ("", "", False))[2] is True)
        assert "a reviewer accepts" in client.last_notification[1]
        with session_scope(studio.state.engine, readonly=True) as s:
            assert get_grasp(s, first).status == "pending"
        # fix the one shown in a live session of the annotator: it starts at that grasp's joints
        shown = client.review_record
        page.get_by_role("button", name="Fix in a live session", exact=True).click()
        assert _wait(lambda: client.live is not None and client.mode == "live", 30)
        assert client.live.fixes == shown["id"] and client.live.owner_name == "ann"
        assert np.allclose(client.live.pipeline.session.state().joint_values, shown["joint_values"], atol=1e-9)
        page.get_by_text(re.compile(rf"starts at grasp #{shown['id']}")).wait_for(timeout=15_000)

        # the same tab signed in again as a reviewer (signing out leaves the live session running)
        page.get_by_role("button", name="Sign out", exact=True).click()
        page.get_by_text("Not signed in.").wait_for(timeout=15_000)
        gui_row(page, "API token").locator("input").fill(reviewer)
        page.get_by_role("button", name="Sign in", exact=True).click()
        page.get_by_text("Signed in as").wait_for(timeout=15_000)
        assert client.user.name == "rev"
        choose(page, "Hand", "inspire")
        choose(page, "Object", "bottle_small")
        client.proposal_count.value = 2
        page.mouse.click(300, 400)  # focus the 3-D canvas, not a text box
        page.keyboard.press("Shift+P")
        page.get_by_text(re.compile(r"Grasp 1 / 2")).wait_for(timeout=60_000)
        gid = client.review_record["id"]
        assert client.review_record["object_name"] == "bottle_small"
        page.get_by_role("button", name="Accept grasp", exact=True).click()
        page.get_by_text(re.compile(r"Grasp 1 / 1")).wait_for(timeout=30_000)
        with session_scope(studio.state.engine, readonly=True) as s:
            g = get_grasp(s, gid)
            assert g.status == "accepted" and g.source == "model"
        # the dashboard: the model's proposals, the share accepted, the time to a decision; the source's share
        page.goto(studio.url + "/")
        page.fill("#token", reviewer)
        page.click("#signin-button")
        page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
        row = page.locator("#by-model tr[data-key='tiny_v'] td").all_inner_texts()
        assert row[:5] == ["tiny_v", "4", "1", "0", "100 %"], row  # 3 + 2 proposed, one accepted
        assert re.fullmatch(r"\d+ s", row[5]), row
        assert page.locator("#by-source tr[data-key='model'] td").all_inner_texts()[:4] == ["model", "4", "1", "0"]
