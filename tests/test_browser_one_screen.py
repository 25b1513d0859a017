"""Browser test of the annotator's one screen (``web/studio.html``): chromium's fake camera plays a clip of the real
hand video; on one page the annotator starts a session, streams the webcam into it (MediaPipe Hands in the page),
sees the 3-D viewer embedded beside it (the page's CSP lets it frame the viewer), captures, proposes grasps from a
tiny trained model and cannot accept one; a reviewer on the same page accepts the capture."""

from __future__ import annotations

import re
import threading

import pytest
from browser_fixtures import (  # noqa: F401
    artifact,
    create_user,
    launch_chromium,
    mediapipe_package,
    studio_fixture,
    video_clip_y4m,
)
from conftest import require_shared

from server.cli import main

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]


def test_one_screen_session_stream_capture_propose_and_review(studio, tmp_path):
    from playwright.sync_api import sync_playwright

    from server.cli.learn import seed_export

    mediapipe_package()
    video = require_shared("human", "hand_video", "human_hand_video.mp4")
    clip = video_clip_y4m(video, tmp_path / "hand.y4m", n_frames=40, start=0, size=(640, 360), step=3)
    annotator = create_user(studio, "ana", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")
    seed_export("inspire", tmp_path / "export", ["mug_small", "mug_large", "bottle_small"], [0.0, 180.0],
                progress=False)  # fmt: skip
    args = ["learn", "train", "--data", str(tmp_path / "export"), "--preset", "tiny", "--out", "tiny_o"]
    assert main([*args, "--max-steps", "2", "--no-progress"]) == 0
    assert main(["learn", "activate", "tiny_o"]) == 0

    with sync_playwright() as p:
        browser = launch_chromium(p, [
            "--use-fake-device-for-media-stream",
            "--use-fake-ui-for-media-stream",
            f"--use-file-for-fake-video-capture={clip}",
        ])  # fmt: skip
        try:
            page = browser.new_context(viewport={"width": 1400, "height": 1000}).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{studio.url}/studio.html")
            page.evaluate("t => localStorage.setItem('ufg_token', t)", annotator)
            page.goto(f"{studio.url}/studio.html")
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            # the session is started from this page
            page.select_option("#one-hand", "inspire")
            page.select_option("#one-object", "mug_small")
            page.click("#one-start-session")
            page.locator("#one-session-result").filter(has_text="started").wait_for(timeout=30_000)
            [live] = [s for s in studio.state.sessions.list() if s.owner_name == "ana"]
            assert (live.hand, live.object) == ("inspire", "mug_small")
            assert page.locator("#session").input_value() == str(live.id)
            # the 3-D viewer is embedded beside the webcam: the page's CSP lets it frame the viewer's port
            assert page.locator("#viewer-frame").get_attribute("src") == studio.viewer_url
            page.frame_locator("#viewer-frame").get_by_text("functional grasps for robot hands").wait_for(
                timeout=60_000
            )
            # the webcam streams into the session
            got = threading.Event()
            unsubscribe = live.subscribe(lambda u: got.set() if u.result.ok else None)
            page.click("#start")
            assert got.wait(120), f"no accepted frame; page {page.evaluate('() => window.ufgCapture')}"
            unsubscribe()
            page.wait_for_function("() => window.ufgCapture.replies >= 1", timeout=30_000)
            assert re.match(r"^(NO )?FORCE CLOSURE", page.locator("#indicator").inner_text())
            # capture here; the session's captures list it, pending
            page.click("#capture")
            page.locator("#capture-result").filter(has_text="captured grasp #").wait_for(timeout=60_000)
            gid = page.evaluate("() => window.ufgCapture.captures[0]")
            row = page.locator(f"#captures tr[data-key='{gid}']")
            row.wait_for(timeout=30_000)
            assert row.locator("td.status").inner_text() == "pending"
            # propose from the active model; an annotator cannot accept a proposal
            page.fill("#proposal-n", "2")
            page.click("#propose")
            page.locator("#proposal-result").filter(has_text="proposals from tiny_o").wait_for(timeout=60_000)
            proposals = page.evaluate("() => window.ufgOneScreen.proposals.map(p => p.grasp_id)")
            assert len(proposals) == 2
            page.locator(f"#proposals tr[data-key='{proposals[0]}'] button[data-decide='accept']").click()
            page.locator("#decision-result").filter(has_text="403").wait_for(timeout=30_000)
            page.screenshot(path=artifact("one_screen.png"))
            page.click("#stop")

            # a reviewer on the same page (another token) accepts the capture from the session's list
            page.evaluate("t => localStorage.setItem('ufg_token', t)", reviewer)
            page.goto(f"{studio.url}/studio.html")
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            page.locator(f"#session option[value='{live.id}']").wait_for(state="attached", timeout=15_000)
            page.select_option("#session", str(live.id))
            page.evaluate("() => refreshCaptures()")
            row = page.locator(f"#captures tr[data-key='{gid}']")
            row.locator("button[data-decide='accept']").click()
            row.locator("td.status").filter(has_text="accepted").wait_for(timeout=30_000)
            assert errors == [], errors
        finally:
            browser.close()
