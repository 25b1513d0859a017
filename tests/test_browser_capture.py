"""Browser test of the webcam capture page: chromium's fake camera plays a short clip of the real hand video, the
page's MediaPipe Hands (npm @mediapipe/hands, served by the studio, no network) finds the hand, and the session's
WebSocket receives keypoint frames whose K2J angles are valid.

On 2 CPU cores the first MediaPipe frame takes ~3.5-5.5 s, then ~440 ms per frame (STACK_NOTES): the test waits for a
handful of frames, not for the clip to end.
"""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest
from api_harness import drop_stream_connections
from browser_fixtures import (  # noqa: F401
    artifact,
    create_user,
    launch_chromium,
    mediapipe_package,
    studio_fixture,
    video_clip_y4m,
)
from conftest import require_shared

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]

FRAMES_WANTED = 4


def test_capture_page_streams_valid_keypoints(studio, tmp_path):
    from playwright.sync_api import sync_playwright

    from server.human.k2j import ANATOMICAL_RANGES, HUMAN_JOINT_NAMES
    from server.studio.sessions import KeypointFrame

    mediapipe_package()
    video = require_shared("human", "hand_video", "human_hand_video.mp4")
    clip = video_clip_y4m(video, tmp_path / "hand.y4m", n_frames=40, start=0, size=(640, 360), step=3)
    assert clip.stat().st_size == 40 * (6 + 640 * 360 * 3 // 2) + len(
        clip.read_bytes().split(b"\n", 1)[0]
    ) + 1, "y4m: header + 40 x (FRAME\\n + 4:2:0 planes)"

    token = create_user(studio, "ana", "annotator")
    reply = httpx.post(f"{studio.url}/api/sessions", headers={"Authorization": f"Bearer {token}"},
                       json={"hand": "inspire", "object": "mug_small", "handedness": "right"}, timeout=60)
    assert reply.status_code == 201, reply.text
    live = studio.state.sessions.get(reply.json()["id"])
    received: list = []
    got = threading.Event()

    def on_update(update) -> None:
        received.append(update)
        if sum(1 for u in received if u.result.ok) >= FRAMES_WANTED:
            got.set()

    unsubscribe = live.subscribe(on_update)
    requests: list[str] = []
    with sync_playwright() as p:
        browser = launch_chromium(p, [
            "--use-fake-device-for-media-stream",
            "--use-fake-ui-for-media-stream",
            f"--use-file-for-fake-video-capture={clip}",
        ])
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 800})
            page = context.new_page()
            page.on("request", lambda r: requests.append(r.url))
            console: list[str] = []
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.goto(f"{studio.url}/capture.html")
            page.evaluate("t => localStorage.setItem('ufg_token', t)", token)
            page.goto(f"{studio.url}/capture.html?session={live.id}")
            page.locator("#signed-in-as").wait_for(timeout=15_000)
            page.locator(f"#session option[value='{live.id}']").wait_for(state="attached", timeout=15_000)
            page.click("#start")
            t0 = time.monotonic()
            assert got.wait(120), (
                f"the server got {len(received)} frames; page state "
                f"{page.evaluate('() => window.ufgCapture')}; console {console[-10:]}"
            )
            elapsed = time.monotonic() - t0
            page.wait_for_function("() => window.ufgCapture.replies >= 2", timeout=30_000)
            state = page.evaluate("() => window.ufgCapture")
            page.screenshot(path=artifact("capture_page.png"))
            indicator = page.locator("#indicator").inner_text()
            # read together (one script runs between replies): the line shown and the newest reply's summary
            functional_shown, functional_last = page.evaluate(
                """() => [document.getElementById('functional').textContent,
                          ufg.functionalText(window.ufgCapture.lastReply.functional)]"""
            )
            functional_example = page.evaluate(
                "() => ufg.functionalText({trigger: ['index'], handle: ['middle', 'ring']})"
            )
            connection = page.locator("#connection-status").inner_text()
            # the landmarks are drawn over the video: the overlay has magenta bone pixels
            magenta = page.evaluate(
                """() => { const c = document.getElementById('overlay'); const d = c.getContext('2d')
                    .getImageData(0, 0, c.width, c.height).data; let n = 0;
                    for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i+1] < 90 && d[i+2] > 170) n++;
                    return n; }"""
            )

            # capture from this page: the button, then key C (a pending grasp of this annotator each, with its
            # lift test, said on the page as the viewer says it)
            page.click("#capture")
            result = page.locator("#capture-result")
            result.filter(has_text="captured grasp #").wait_for(timeout=60_000)
            first_capture = result.inner_text()
            page.keyboard.press("c")
            page.wait_for_function("() => window.ufgCapture.captures.length === 2", timeout=60_000)
            captured_ids = page.evaluate("() => window.ufgCapture.captures")

            # the network drops (the stream's TCP connection reset: the page sees 1006): the page says so,
            # reconnects by itself and streams on into the same session
            assert drop_stream_connections(studio.server) == 1
            page.locator("#connection-status").filter(has_text="reconnecting").wait_for(timeout=15_000)
            page.wait_for_function("() => window.ufgCapture.reconnects >= 1 && window.ufgCapture.streaming",
                                   timeout=30_000)  # fmt: skip
            processed = live.frames_processed
            deadline = time.monotonic() + 60
            while live.frames_processed <= processed and time.monotonic() < deadline:
                time.sleep(0.2)
            assert live.frames_processed > processed, "frames reach the session again after the reconnect"
            assert page.locator("#connection-status").inner_text().startswith(f"streaming to session #{live.id}")
            # the session closed by its owner (1001): final, no reconnect
            closed = httpx.delete(f"{studio.url}/api/sessions/{live.id}",
                                  headers={"Authorization": f"Bearer {token}"}, timeout=60)  # fmt: skip
            assert closed.status_code in (200, 204), closed.text
            page.wait_for_function("() => window.ufgCapture.closed === 1001", timeout=15_000)
            reconnects = page.evaluate("() => window.ufgCapture.reconnects")
            time.sleep(2.5)
            assert page.evaluate("() => window.ufgCapture.reconnects") == reconnects
            final = page.locator("#connection-status").inner_text()
            assert "the session was closed" in final and "reconnecting" not in final, final
            page.keyboard.press("c")  # nothing live to capture from: said, nothing stored
            page.locator("#capture-result.error").wait_for(timeout=15_000)
            refused = page.locator("#capture-result").inner_text()
        finally:
            browser.close()
            unsubscribe()

    # the page's captures are the session's pending grasps, of this annotator, with their lift tests
    from annotation_db.engine import session_scope
    from annotation_db.queries import get_grasp

    with session_scope(studio.state.engine, readonly=True) as s:
        stored = [get_grasp(s, gid) for gid in captured_ids]
        rows = [(g.status, g.session_id, g.annotator.name, g.lift_passed is not None) for g in stored]
    assert rows == [("pending", live.id, "ana", True)] * 2, rows
    assert first_capture.startswith(f"captured grasp #{captured_ids[0]} (pending) · "), first_capture
    assert " · lift test PASSED" in first_capture or " · lift test FAILED" in first_capture, first_capture
    if stored[0].lift_passed is False:  # a failure says why, as stored
        assert first_capture.endswith(f": {stored[0].meta['lift_reason']}"), first_capture
    assert refused.startswith("capture failed: 40"), refused

    # MediaPipe ran in the page, detected the hand, and sent world landmarks
    assert state["detections"] >= FRAMES_WANTED and state["framesSent"] >= FRAMES_WANTED, state
    assert state["hello"]["hand"] == "inspire"
    assert not state["errors"], state["errors"]
    assert magenta > 200, "hand landmarks drawn on the overlay"
    assert connection.startswith(f"streaming to session #{live.id}")
    assert indicator.startswith(("NO FORCE CLOSURE · ", "FORCE CLOSURE · ε ")), indicator
    # fingers on the object's functional parts, as the viewer writes them (usually none for this clip)
    assert functional_example == "on trigger: index · on handle: middle, ring"
    assert "functional" in state["lastReply"] and functional_shown == functional_last
    # everything the page loaded came from the studio itself (MediaPipe's wasm and models included)
    assert requests and all(u.startswith((studio.url, "data:", "blob:")) for u in requests), [
        u for u in requests if not u.startswith(studio.url)
    ]
    assert any(u.endswith("hand_landmark_full.tflite") for u in requests)

    # the server received real hand keypoints: K2J accepted them, angles finite and anatomically plausible
    ok = [u for u in received if u.result.ok]
    assert len(ok) >= FRAMES_WANTED
    for u in ok:
        frame: KeypointFrame = u.frame
        assert frame.frame == "camera" and frame.handedness == "right"
        kp = frame.keypoints
        assert kp.shape == (21, 3) and np.all(np.isfinite(kp))
        wrist_to_middle = np.linalg.norm(kp[9] - kp[0])
        assert 0.05 < wrist_to_middle < 0.15, f"MediaPipe world landmarks are metres: {wrist_to_middle}"
        # placed in front of the camera by the hand's apparent size: a hand at arm's length or closer
        assert 0.1 < kp[[0, 5, 9, 13, 17], 2].mean() < 2.0, kp[[0, 5, 9, 13, 17]].mean(0)
        angles = u.result.angles
        assert angles.shape == (len(HUMAN_JOINT_NAMES),) and np.all(np.isfinite(angles))
        slack = np.radians(25)
        assert np.all(angles >= ANATOMICAL_RANGES[:, 0] - slack) and np.all(angles <= ANATOMICAL_RANGES[:, 1] + slack), (
            dict(zip(HUMAN_JOINT_NAMES, np.degrees(angles).round(1), strict=True))
        )
    # the hand moves between frames of the clip (the page streams the video, not a frozen first frame)
    spread = np.ptp(np.array([u.result.angles for u in ok]), axis=0).max()
    assert spread > np.radians(1), spread
    # ... and so does its estimated position, and the robot palm follows it
    palms = np.array([u.frame.keypoints[[0, 5, 9, 13, 17]].mean(0) for u in ok])
    assert np.ptp(palms, axis=0).max() > 0.005, palms
    assert np.ptp(np.array([u.result.palm_T for u in ok]), axis=0).max() > 0.005
    print(f"capture page: {len(ok)} frames in {elapsed:.1f} s, first MediaPipe frame "
          f"{state['firstFrameMs'] / 1000:.1f} s after start")

