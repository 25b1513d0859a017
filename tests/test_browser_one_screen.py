"""Browser test of the annotator's one screen (``web/studio.html``): chromium's fake camera plays a clip of the real
hand video; on one page the annotator starts a session, streams the webcam into it (MediaPipe Hands in the page),
sees the 3-D viewer embedded beside it (the page's CSP lets it frame the viewer), captures, proposes grasps from a
tiny trained model and cannot accept one; a reviewer on the same page accepts the capture."""

from __future__ import annotations

import re
import threading
import time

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


def press(page, selector: str) -> None:
    """Click ``selector`` as its handler sees it, without playwright's wait for two steady animation frames: the
    page runs MediaPipe on every camera frame, and on a loaded machine its frames come seconds apart."""
    page.locator(selector).dispatch_event("click")


def _wait_for(fn, timeout: float):
    """``fn()``'s first truthy value within ``timeout`` seconds (None after)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.05)
    return None


def test_one_screen_session_stream_capture_propose_and_review(studio, tmp_path):
    from playwright.sync_api import sync_playwright

    from server.cli.learn import seed_export

    mediapipe_package()
    video = require_shared("human", "hand_video", "human_hand_video.mp4")
    clip = video_clip_y4m(video, tmp_path / "hand.y4m", n_frames=24, start=0, size=(640, 360), step=3)
    annotator = create_user(studio, "ana", "annotator")
    reviewer = create_user(studio, "rev", "reviewer")

    def train() -> None:  # beside the browser's start (the model is needed at Propose only)
        seed_export("inspire", tmp_path / "export", ["mug_small", "mug_large", "bottle_small"], [0.0, 180.0],
                    progress=False)  # fmt: skip
        args = ["learn", "train", "--data", str(tmp_path / "export"), "--preset", "tiny", "--out", "tiny_o"]
        trained.append(main([*args, "--max-steps", "2", "--no-progress"]) == 0 and main(["learn", "activate", "tiny_o"]) == 0)
        from server.learn.store import read_info

        studio.state.lifts.warm_model("tiny_o", read_info("tiny_o")["weights_sha256"])  # torch in the worker now

    trained: list[bool] = []
    trainer = threading.Thread(target=train, name="one-screen-train")
    trainer.start()

    with sync_playwright() as p:
        browser = launch_chromium(p, [
            "--use-fake-device-for-media-stream",
            "--use-fake-ui-for-media-stream",
            f"--use-file-for-fake-video-capture={clip}",
            # the viewer (same site, another port) in its own renderer: its software WebGL drawing the followed
            # session does not hold this page's main thread (clicks wait for two steady animation frames)
            f"--isolate-origins={studio.viewer_url}",
        ])  # fmt: skip
        try:
            context = browser.new_context(viewport={"width": 1400, "height": 1000})
            context.add_init_script(f"localStorage.setItem('ufg_token', {annotator!r})")  # signed in, one load
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{studio.url}/studio.html")
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            # the 3-D viewer is embedded beside the webcam (the page's CSP lets it frame the viewer's port) and
            # signed in as the page's user by a one-time code in its websocket's path: no token typed or shown
            src = page.locator("#viewer-frame").get_attribute("src")
            assert src.startswith(studio.viewer_url + "/?websocket=") and "signin" in src and annotator not in src
            viewer = _wait_for(lambda: next((c for c in list(studio.state.viewer.clients.values())
                                             if c.user is not None and c.user.name == "ana"), None), 60)  # fmt: skip
            assert viewer is not None, "the embedded viewer did not sign in with the page's session"
            assert viewer.token_box.value == "" and viewer.token == annotator  # the token that asked for the code
            # the session is started from this page; the embedded viewer follows it
            page.select_option("#one-hand", "inspire")
            page.select_option("#one-object", "mug_small")
            press(page, "#one-start-session")
            page.locator("#one-session-result").filter(has_text="started").wait_for(timeout=30_000)
            [live] = [s for s in studio.state.sessions.list() if s.owner_name == "ana"]
            assert (live.hand, live.object) == ("inspire", "mug_small")
            assert page.locator("#session").input_value() == str(live.id)
            assert _wait_for(lambda: viewer.live is live, 30), "the embedded viewer did not follow the new session"
            # from here on the page alone: the viewer's tab closed, so its software WebGL stops taking the CPU that
            # MediaPipe and the stream need on this machine (what follows does not use it)
            page.evaluate("() => { document.getElementById('viewer-frame').src = 'about:blank'; }")
            assert _wait_for(lambda: viewer.closed, 30), "the viewer's tab did not close"
            # the webcam streams into the session
            got = threading.Event()
            unsubscribe = live.subscribe(lambda u: got.set() if u.result.ok else None)
            press(page, "#start")
            assert got.wait(120), f"no accepted frame; page {page.evaluate('() => window.ufgCapture')}"
            unsubscribe()
            page.wait_for_function("() => window.ufgCapture.replies >= 1", timeout=30_000)
            assert re.match(r"^(NO )?FORCE CLOSURE", page.locator("#indicator").inner_text())
            # capture here; the session's captures list it, pending
            press(page, "#capture")
            page.locator("#capture-result").filter(has_text="captured grasp #").wait_for(timeout=60_000)
            gid = page.evaluate("() => window.ufgCapture.captures[0]")
            row = page.locator(f"#captures tr[data-key='{gid}']")
            row.wait_for(timeout=30_000)
            assert row.locator("td.status").inner_text() == "pending"
            press(page, "#stop")  # the camera off: proposing needs no stream (MediaPipe would take the CPU)
            # propose from the active model; each proposal is listed as soon as it is judged; an annotator cannot
            # accept one
            trainer.join(120)
            assert trained == [True]
            page.evaluate("() => window.ufgOneScreen.refreshModels()")  # the model trained meanwhile is there now
            page.locator("#proposals-card").wait_for(timeout=30_000)
            page.fill("#proposal-n", "2")
            press(page, "#propose")
            page.locator("#proposal-result").filter(has_text="proposals from tiny_o").wait_for(timeout=60_000)
            proposals = page.evaluate("() => window.ufgOneScreen.proposals.map(p => p.grasp_id)")
            assert len(proposals) == 2
            shown = page.evaluate("() => [window.ufgOneScreen.judged.map(p => p.index), window.ufgOneScreen.firstShownMs]")
            assert sorted(shown[0]) == [0, 1] and shown[1] is not None, shown
            page.locator(f"#proposals tr[data-key='{proposals[0]}'] button[data-decide='accept']").dispatch_event("click")
            page.locator("#decision-result").filter(has_text="403").wait_for(timeout=30_000)
            page.screenshot(path=artifact("one_screen.png"))

            # a reviewer on the same page (another token) accepts the capture from the session's list
            context.add_init_script(f"localStorage.setItem('ufg_token', {reviewer!r})")
            page.goto(f"{studio.url}/studio.html")
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            page.locator(f"#session option[value='{live.id}']").wait_for(state="attached", timeout=15_000)
            page.select_option("#session", str(live.id))
            page.evaluate("() => refreshCaptures()")
            row = page.locator(f"#captures tr[data-key='{gid}']")
            row.locator("button[data-decide='accept']").dispatch_event("click")
            row.locator("td.status").filter(has_text="accepted").wait_for(timeout=30_000)
            assert errors == [], errors
        finally:
            browser.close()
