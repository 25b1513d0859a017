"""Browser tests of the viser studio (real Debian chromium + playwright, real server, real recorded keypoints).

1. Sign in, pick Inspire + mug, stream the real recorded keypoints (then the same hand closing into a power grasp)
   to the session's WebSocket; the hand's scene nodes move, the indicator goes from "NO FORCE CLOSURE · n contacts"
   to "FORCE CLOSURE · ε ... · n contacts"; Capture shows the lift test; Accept stores the grasp accepted.
2. A signed-out tab (or one whose token was revoked) cannot capture or accept.

Screenshots go to test-artifacts/ (gitignored).
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import time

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
from conftest import REPO_ROOT, require_shared

from server.objects import make_part
from server.viewer import indicator_text
from server.viewer.scene_view import CONTACT_COLOR, ON_PART_COLOR

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]

HAND, OBJECT = "inspire", "mug_small"


def _wait_for(predicate, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def settled_touching_frame(frames: np.ndarray, repeats: int) -> int:
    """Index of the last of ``frames`` at which the hand, held still for ``repeats`` frames, touches the object
    without force closure (the same pipeline the server builds, anchored on ``frames[0]``; deterministic MuJoCo)."""
    from server.studio.sessions import build_pipeline

    for i in range(len(frames) - 1, 0, -1):
        pipe = build_pipeline(HAND, OBJECT)
        pipe.process(frames[0])
        for _ in range(repeats):
            result = pipe.process(frames[i])
        if result.contacts and not result.force_closure:
            return i
    raise AssertionError("no frame of the recording touches the object")


def stream(ws, frames: np.ndarray, first_seq: int) -> list[dict]:
    """Send each frame (JSON, camera frame) and wait for its reply; returns the replies."""
    replies = []
    for i, kp in enumerate(frames):
        seq = first_seq + i
        ws.send(json.dumps({"seq": seq, "keypoints": kp.tolist(), "frame": "camera", "handedness": "right"}))
        while True:
            msg = json.loads(ws.recv(timeout=30))
            if msg.get("seq") == seq:
                replies.append(msg)
                break
        time.sleep(1 / 60)
    return replies


def drawn_matches_sim(client, live, timeout: float = 3.0) -> bool:
    """Whether every body node's pose equals the live session's ``MjData`` (world, metres) once the newest frame
    is drawn."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with live.lock:
            data = live.pipeline.session.data
            want = {b: (data.xpos[b].copy(), data.xquat[b].copy()) for b in client.view.body_nodes}
        ok = True
        for b, (pos, quat) in want.items():
            got_pos, got_quat = client.view.body_pose(b)
            if not (np.allclose(got_pos, pos, atol=1e-9) and np.allclose(got_quat, quat, atol=1e-9)):
                ok = False
                break
        if ok:
            return True
        time.sleep(0.05)
    return False


OPEN_TEXT = r"NO FORCE CLOSURE · \d+ contacts?"
CLOSED_TEXT = r"FORCE CLOSURE · ε \d\.\d{3} · \d+ contacts"


def wait_indicator(page, want: str, form: str, timeout: float = 15_000) -> str:
    """Wait until the page's indicator reads exactly ``want`` (the text of the session's newest frame: the page may
    still show an earlier frame for a moment) and check it has the indicator's ``form`` (a regex)."""
    assert re.fullmatch(form, want), (want, form)
    loc = page.locator(".ufg-indicator").filter(has_text=re.compile(f"^{re.escape(want)}$"))
    try:
        loc.first.wait_for(timeout=timeout)
    except Exception as exc:
        shown = page.locator(".ufg-indicator").first.inner_text().strip()
        raise AssertionError(f"the indicator reads {shown!r}, not {want!r}") from exc
    return loc.first.inner_text().strip()


def test_viewer_stream_capture_accept(studio, tmp_path):
    from playwright.sync_api import sync_playwright

    from annotation_db.engine import session_scope
    from annotation_db.queries import get_grasp
    from server.client import StudioClient, replay

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    token = create_user(studio, "rita", "reviewer")
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            sign_in(page, studio.viewer_url, token)
            choose(page, "Hand", HAND)
            choose(page, "Object", OBJECT)
            page.get_by_role("button", name="Start", exact=True).click()
            page.get_by_text(re.compile(r"Session #\d+")).first.wait_for(timeout=30_000)
            (live,) = studio.state.sessions.list()
            assert (live.hand, live.object, live.owner_name) == (HAND, OBJECT, "rita")
            client = viewer_client(studio)
            assert client.live is live and client.view is not None
            # the mug's functional part drawn on it; its toggle hides it in the page's own GUI
            parts = live.pipeline.scene.object_description.functional_parts
            assert set(client.view.part_nodes) == set(parts) and "handle" in parts
            box, _ = client.view.part_nodes["handle"]
            assert box.visible
            gui_row(page, "Functional parts").locator("input").click()
            assert _wait_for(lambda: not box.visible), "the Functional parts toggle hides the boxes"
            gui_row(page, "Functional parts").locator("input").click()
            assert _wait_for(lambda: box.visible)
            # an admin's edit of the object's parts (PUT /api/objects/{name}/parts/{part}) reaches the open view
            desc = live.pipeline.scene.object_description
            rim = {"rim": make_part("rim", [0.0, 0.0, 0.08], [0.04, 0.04, 0.004])}
            assert studio.state.sessions.refresh_object_parts(dataclasses.replace(desc, functional_parts=rim)) == 1
            assert _wait_for(lambda: set(client.view.part_nodes) == {"rim"}), "the view redraws the edited parts"
            studio.state.sessions.refresh_object_parts(desc)
            assert _wait_for(lambda: set(client.view.part_nodes) == set(parts))
            box, _ = client.view.part_nodes["handle"]
            palm_body = live.pipeline.scene.palm_body_id
            finger_body = int(live.pipeline.scene.model.body("index_intermediate").id)
            pose0 = client.view.body_pose(palm_body)[0].copy()
            finger0 = client.view.body_pose(finger_body)[0].copy()
            page.screenshot(path=artifact("viewer_0_session.png"))
            shot0 = page.screenshot()

            with StudioClient(studio.url, token) as api, api.stream(live.id) as ws:
                # the real recording through the server's own client: the hand moves, touches the mug here and
                # there, never force closure
                real_frames = recorded[0:240:4]
                stats = replay(ws, real_frames, rate=60.0, start_seq=1)
                assert stats.replies + stats.dropped == len(real_frames) and stats.errors == 0  # newest frame wins
                assert stats.force_closure == 0
                # end on a frame in contact without closure: the indicator reads NO FORCE CLOSURE · n contacts
                touch = settled_touching_frame(real_frames, repeats=12)
                replay(ws, np.repeat(real_frames[touch : touch + 1], 12, axis=0), rate=None, start_seq=1000)
                assert live.last_good.result.contacts and not live.last_good.result.force_closure
            text_open = wait_indicator(page, indicator_text(False, 0.0, len(live.last_good.result.contacts)), OPEN_TEXT)
            page.screenshot(path=artifact("viewer_1_no_force_closure.png"))
            pose1 = client.view.body_pose(palm_body)[0].copy()
            finger1 = client.view.body_pose(finger_body)[0].copy()
            assert np.linalg.norm(pose1 - pose0) > 0.01, "the palm node must move with the stream"
            assert np.linalg.norm(finger1 - finger0) > 0.01
            assert drawn_matches_sim(client, live)
            shot1 = page.screenshot()

            # `ufg replay` of the same person's hand closing around the mug (the recording's first palm pose, K2J
            # angles from open to a power grasp): it opens its own session, which the viewer tab follows
            closing = tmp_path / "closing.npy"
            np.save(closing, closing_keypoints(recorded[0], 24))
            out = subprocess.run(
                [sys.executable, "-m", "server.cli", "replay", "--url", studio.url, "--token", token,
                 "--hand", HAND, "--object", OBJECT, "--frame", "camera", "--rate", "0", "--keep", "--json",
                 str(closing)],
                check=False, capture_output=True, text=True, timeout=120, cwd=REPO_ROOT,
            )
            assert out.returncode == 0, out.stderr
            summary = json.loads(out.stdout.strip().splitlines()[-2])
            assert summary["replies"] == 24 and summary["force_closure_frames"] > 0, summary
            replayed = studio.state.sessions.get(summary["session"])
            assert _wait_for(lambda: client.live is replayed), "the tab follows the new session"
            last = replayed.last_good.result
            assert last.force_closure
            text_fc = wait_indicator(page, indicator_text(True, last.epsilon, len(last.contacts)), CLOSED_TEXT)
            assert text_fc != text_open
            # every drawn body sits where the simulation that judged force closure has it
            assert drawn_matches_sim(client, replayed), "the scene nodes must show the session's MuJoCo state"
            # its contacts drawn green where they lie on the mug's handle, yellow elsewhere
            want = [list(ON_PART_COLOR if c.part else CONTACT_COLOR) for c in last.contacts]
            assert _wait_for(lambda: client.view.contact_points.colors.tolist() == want), want
            page.screenshot(path=artifact("viewer_2_force_closure.png"))
            shot2 = page.screenshot()
            assert shot0 != shot1 != shot2  # the browser's picture changes with the stream
            live = replayed

            page.get_by_role("button", name="Capture", exact=True).click()
            page.get_by_text(re.compile(r"Captured grasp #\d+")).wait_for(timeout=60_000)
            captured = page.get_by_text(re.compile(r"Captured grasp #\d+")).inner_text()
            assert re.search(r"lift test (PASSED|FAILED)", captured), captured
            assert "PASSED" in captured or re.search(r"FAILED \(.*\): object (moved|turned|fell)", captured), captured
            grasp_id = int(re.search(r"#(\d+)", captured).group(1))
            page.screenshot(path=artifact("viewer_3_captured.png"))
            # the capture's lift test, run again and played in the view; then the live session is drawn again
            shown = client.view.frames_shown
            page.get_by_role("button", name="Watch capture's lift test", exact=True).click()
            played = page.get_by_text(re.compile(rf"#{grasp_id} run again: lift test (PASSED|FAILED).* played"))
            played.wait_for(timeout=30_000)
            simulated = float(re.search(r"([\d.]+) s simulated", played.inner_text()).group(1))
            # a frame each 40 ms of the test (it ends early when the object provably fell)
            assert client.view.frames_shown >= shown + round(simulated / 0.04) and client.mode == "live"
            assert drawn_matches_sim(client, replayed), "after the playback the view shows the live session again"

            page.get_by_role("button", name="Accept", exact=True).click()
            deadline = time.monotonic() + 20
            status = None
            while time.monotonic() < deadline:
                with session_scope(studio.state.engine, readonly=True) as s:
                    g = get_grasp(s, grasp_id)
                    status, reviewer, hand, obj = g.status, g.reviewer.name if g.reviewer else None, g.hand.name, \
                        g.object.name
                    fc, session_id = g.force_closure, g.session_id
                if status == "accepted":
                    break
                time.sleep(0.2)
            assert status == "accepted"
            assert (reviewer, hand, obj, session_id) == ("rita", HAND, OBJECT, live.id)
            assert fc is True
            captures = gui_row(page, "Captures").locator("input[role=combobox]")
            deadline = time.monotonic() + 10
            while not captures.input_value().startswith(f"#{grasp_id} · accepted") and time.monotonic() < deadline:
                time.sleep(0.1)
            assert captures.input_value().startswith(f"#{grasp_id} · accepted · FC ε"), captures.input_value()
            page.screenshot(path=artifact("viewer_4_accepted.png"))
        finally:
            browser.close()


def test_a_tab_attaching_to_a_session_that_already_streamed_shows_its_last_frame(studio):
    """A session streamed while no tab watched it (the tab's Follow box off, or ``ufg replay`` done before the tab
    followed): attaching to it draws its newest frame at once, with no further frame coming."""
    from server.client import StudioClient, replay

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    token = create_user(studio, "tom", "annotator")
    with viewer_tab(studio, token, follow=False) as (page, client):
        with StudioClient(studio.url, token) as api:
            session_id = int(api.create_session(HAND, OBJECT)["id"])
            with api.stream(session_id) as ws:
                stats = replay(ws, closing_keypoints(recorded[0], 24), rate=None, start_seq=1)
        assert stats.replies == 24 and stats.force_closure > 0, stats.to_dict()
        live = studio.state.sessions.get(session_id)
        last = live.last_good.result
        assert last.force_closure and client.live is None, "the tab did not follow: Follow is off"
        assert gui_row(page, "Hand").locator("input[role=combobox]").input_value() != HAND  # the list's first
        choose(page, "Live session", f"#{session_id} {HAND} + {OBJECT} (tom)")
        page.get_by_role("button", name="Start", exact=True).click()
        page.get_by_text(f"Session #{session_id}").first.wait_for(timeout=30_000)
        wait_indicator(page, indicator_text(True, last.epsilon, len(last.contacts)), CLOSED_TEXT)
        assert drawn_matches_sim(client, live), "the hand drawn where the session's last frame left it"
        assert live.frames_processed == 24, "no frame was sent after the tab attached"
        # the Session folder names the watched session's hand and object, not the lists' first entries
        for label, want in (("Hand", HAND), ("Object", OBJECT)):
            box = gui_row(page, label).locator("input[role=combobox]")
            assert _wait_for(lambda box=box, want=want: box.input_value() == want), (label, box.input_value())
        page.screenshot(path=artifact("viewer_attached_after_stream.png"))


def test_switching_between_two_streaming_sessions_draws_only_the_watched_one(studio, caplog):
    """A tab switched back and forth between two live sessions while one of them streams (the GUI's Start, a
    followed session and the render thread all touch the drawing): no draw fails on a view being replaced, and once
    on the quiet session B the indicator shows B's newest frame, never the streaming A's, also when A's frame in
    flight at the switch reaches the tab after it (replayed below by handing the tab A's newest frame)."""
    import logging
    import threading

    from server.client import StudioClient, replay

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    token = create_user(studio, "uma", "annotator")
    caplog.set_level(logging.ERROR)
    with viewer_tab(studio, token, follow=False) as (page, client):
        with StudioClient(studio.url, token) as api:
            id_a = int(api.create_session(HAND, OBJECT)["id"])
            id_b = int(api.create_session(HAND, OBJECT)["id"])
            with api.stream(id_b) as ws:
                replay(ws, closing_keypoints(recorded[0], 24), rate=None, start_seq=1)
            live_a, live_b = studio.state.sessions.get(id_a), studio.state.sessions.get(id_b)
            last_b = live_b.last_good.result
            assert last_b.force_closure, "B ends in force closure, unlike A's open hand"
            want_b = indicator_text(True, last_b.epsilon, len(last_b.contacts))

            stop, errors = threading.Event(), []
            ws_a = api.stream(id_a)

            def stream_a() -> None:
                seq = 1
                try:
                    while not stop.is_set():
                        replay(ws_a, recorded[:40], rate=None, start_seq=seq)
                        seq += 40
                except Exception as exc:  # noqa: BLE001 (reported below)
                    errors.append(exc)

            streamer = threading.Thread(target=stream_a, daemon=True)
            streamer.start()
            try:
                assert _wait_for(lambda: live_a.frames_processed > 20)
                rng = np.random.default_rng(0)
                for i in range(24):
                    client.attach(live_a if i % 2 == 0 else live_b)
                    time.sleep(float(rng.uniform(0.0, 0.04)))
                assert client.live is live_b
                client._on_update(live_a, live_a.last_update)  # A's frame in flight at the switch
                # the tab first works through the 24 switches' scene updates while A streams at full speed: on a
                # loaded 2-core machine (load 8) that took over 15 s twice, so the wait is longer than the default
                wait_indicator(page, want_b, CLOSED_TEXT, timeout=45_000)
                time.sleep(1.0)  # A streams on: ~30 render ticks
                assert client.last_indicator == want_b
                assert client._shown_update.session_id == id_b
                assert live_a.frames_processed > 100, "A streamed all along"
            finally:
                stop.set()
                streamer.join(timeout=30)
                ws_a.close()
            assert not errors, errors
        failed = [r.getMessage() for r in caplog.records if "failed" in r.getMessage()]
        assert not failed, failed  # "viewer: drawing a frame failed", "a frame subscriber failed"
        # the tab goes away (viser's disconnect) as a followed session's attach comes: the closed tab is not
        # subscribed again (it would be called for every frame of that session, for good)
        subscribed_a, subscribed_b = len(live_a._subscribers), len(live_b._subscribers)
        client.close()
        client.attach(live_a)
        assert len(live_b._subscribers) == subscribed_b - 1 and len(live_a._subscribers) == subscribed_a
        assert client.live is live_b


def test_signed_out_client_cannot_capture_or_accept(studio):
    from playwright.sync_api import sync_playwright
    from websockets.sync.client import connect

    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp
    from annotation_db.queries import get_user, revoke_tokens

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    token = create_user(studio, "sam", "reviewer")
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            page.goto(studio.viewer_url)
            # never signed in: every action is refused with the sign-in message
            page.get_by_role("button", name="Start", exact=True).click(timeout=90_000)
            page.get_by_text("sign in with your API token first").first.wait_for(timeout=10_000)
            page.get_by_role("button", name="Capture", exact=True).click()
            page.get_by_role("button", name="Accept", exact=True).click()
            client = viewer_client(studio)
            assert client.last_notification[2] is True and "sign in" in client.last_notification[1]
            assert len(studio.state.sessions) == 0

            # signed in, streaming, one capture; then signed out: capture and accept are refused
            sign_in(page, studio.viewer_url, token)
            choose(page, "Hand", HAND)
            choose(page, "Object", OBJECT)
            page.get_by_role("button", name="Start", exact=True).click()
            page.get_by_text(re.compile(r"Session #\d+")).first.wait_for(timeout=30_000)
            (live,) = studio.state.sessions.list()
            client = viewer_client(studio)
            with connect(studio.ws_url(live.id, token), open_timeout=10) as ws:
                ws.recv(timeout=10)
                stream(ws, recorded[0:20:4], first_seq=1)
            page.get_by_role("button", name="Capture", exact=True).click()
            page.get_by_text(re.compile(r"Captured grasp #\d+")).wait_for(timeout=60_000)
            page.get_by_role("button", name="Sign out", exact=True).click()
            page.get_by_text("Not signed in.").wait_for(timeout=10_000)
            client.last_notification = None
            page.get_by_role("button", name="Capture", exact=True).click()
            page.get_by_text("sign in with your API token first").first.wait_for(timeout=10_000)
            page.get_by_role("button", name="Accept", exact=True).click()
            time.sleep(0.5)
            page.screenshot(path=artifact("viewer_signed_out.png"))
            with session_scope(studio.state.engine, readonly=True) as s:
                grasps = s.query(Grasp).all()
                assert [g.status for g in grasps] == ["pending"], "one capture, never accepted"
                grasp_id = grasps[0].id

            # a revoked token stops working on the next click, without signing out
            sign_in(page, studio.viewer_url, token)
            client = viewer_client(studio)
            client.attach(live)
            with session_scope(studio.state.engine) as s:
                revoke_tokens(s, get_user(s, "sam"))
            client.last_notification = None
            page.get_by_role("button", name="Capture", exact=True).click()
            page.get_by_text("this API token was revoked").first.wait_for(timeout=10_000)
            with pytest.raises(Exception, match="revoked"):
                from server.viewer import actions

                actions.review(studio.state, client.token, grasp_id, "accept", 1)
            with session_scope(studio.state.engine, readonly=True) as s:
                assert [g.status for g in s.query(Grasp).all()] == ["pending"]
        finally:
            browser.close()
