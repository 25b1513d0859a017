"""Browser test of the dashboard: sign in, counts by status / hand / category, live sessions, the viewer link,
starting a session from the form and an export job from the buttons (admin), the backup status line, the
dataset panel."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from browser_fixtures import artifact, closing_keypoints, create_user, launch_chromium, studio_fixture  # noqa: F401
from conftest import require_shared

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]


def _count(page, table: str, key: str) -> int:
    return int(page.locator(f"#{table} tr[data-key='{key}'] td.num").inner_text())


def test_dashboard_counts_sessions_and_exports(studio, tmp_path):
    from playwright.sync_api import sync_playwright

    from server.studio.sessions import KeypointFrame
    from server.viewer import actions

    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    annotator = create_user(studio, "ann", "annotator")
    live = actions.start_session(studio.state, annotator, "inspire", "mug_small")
    for seq, kp in enumerate(closing_keypoints(recorded[0], 12), start=1):
        live.process_now(KeypointFrame(seq=seq, keypoints=kp))
    grasp = actions.capture(studio.state, annotator, live.id)

    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(studio.url + "/")
            page.fill("#token", studio.admin_token)
            page.click("#signin-button")
            page.locator("#signed-in-as").wait_for(timeout=15_000)
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            assert _count(page, "by-status", "pending") == 1
            assert _count(page, "by-status", "accepted") == 0
            assert _count(page, "by-hand", "inspire") == 1
            assert _count(page, "by-category", "mug") == 1
            assert _count(page, "by-hand", "shadow") == 0  # a hand without grasps is listed with its zero
            ann_row = page.locator("#by-annotator tr[data-key='ann'] td").all_inner_texts()
            held_share = "100 %" if grasp["lift_passed"] else "0 %"  # the capture's own lift test
            assert ann_row == ["ann", "1", "0", "0", "—", held_share], ann_row
            src_row = page.locator("#by-source tr[data-key='human'] td").all_inner_texts()
            assert src_row == ["human", "1", "0", "0", "—"], src_row
            # the dataset panel (admin): the capture as a bar of mug/inspire, never pushed by the disturbance test
            assert page.locator("#dataset-card").is_visible()
            assert page.locator("#dataset-bars rect[data-key='mug/inspire']").count() == 1
            dist_row = page.locator("#dataset-disturbance tr[data-key='inspire'] td").all_inner_texts()
            assert dist_row == ["inspire", "0", "0", "1"], dist_row
            # the viewer on this page's own host name, at the port health reports (so a docker or LAN host works)
            viewer_port = studio.state.viewer.port
            assert page.locator("#viewer-link").get_attribute("href") == f"http://127.0.0.1:{viewer_port}"
            assert studio.viewer_url == f"http://127.0.0.1:{viewer_port}"
            assert page.locator("#backup-status").inner_text().startswith("Backups: off. Set UFG_BACKUP_DIR")
            row = page.locator("#sessions tbody tr").filter(has_text="mug_small")
            assert row.count() == 1 and "ann" in row.inner_text()
            assert re.fullmatch(r"idle \d+ s", row.locator("td").nth(6).inner_text()), row.inner_text()
            assert page.locator("#recent tbody tr").first.inner_text().startswith(str(grasp["id"]))

            # start a session from the form: a live session of the admin, with a link to the webcam page
            page.select_option("#new-hand", "inspire_left")
            page.select_option("#new-object", "bottle_small")
            page.click("#new-session")
            page.locator("#new-session-result a").wait_for(timeout=30_000)
            created = [s for s in studio.state.sessions.list() if s.owner_name == "admin"]
            assert [(s.hand, s.object, s.handedness) for s in created] == [
                ("inspire_left", "bottle_small", "left")
            ]
            href = page.locator("#new-session-result a").get_attribute("href")
            assert href == f"/capture.html?session={created[0].id}"

            # export the pending grasps of the Inspire hand as JSONL
            page.select_option("#export-hand", "inspire")
            page.select_option("#export-status", "pending")
            page.click("button.export[data-format='jsonl']")
            page.locator("#export-result").filter(has_text="export #").wait_for(timeout=15_000)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                page.reload()
                page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
                if "done" in page.locator("#exports tbody").inner_text():
                    break
                time.sleep(0.5)
            assert "done" in page.locator("#exports tbody").inner_text()
            assert page.locator("#exports button.download").count() >= 1
            # the reloads kept both forms' choices (this browser's localStorage)
            kept = {k: page.input_value(f"#{k}") for k in ("new-hand", "new-object", "export-hand", "export-status")}
            assert kept == {"new-hand": "inspire_left", "new-object": "bottle_small", "export-hand": "inspire",
                            "export-status": "pending"}, kept  # fmt: skip
            # filters: the lists offer every object's categories and part names ("any" first); a part no grasp
            # touches is refused with its name (the form sent it), a category alone is exported (its params say so)
            offered = page.locator("#export-part option").all_inner_texts()
            assert offered[0] == "any" and {"handle", "trigger", "button"} <= set(offered), offered
            assert page.locator("#export-category option").all_inner_texts()[0] == "any"
            assert "mug" in page.locator("#export-category option").all_inner_texts()
            untouched = "handle"  # the scripted power grasp holds the mug's body
            assert untouched not in grasp["contact_parts"], grasp["contact_parts"]
            page.select_option("#export-category", "drill")  # the part list follows the category
            drill_parts = page.locator("#export-part option").all_inner_texts()
            assert "trigger" in drill_parts and "button" not in drill_parts, drill_parts
            page.select_option("#export-category", "mug")
            mug_parts = page.locator("#export-part option").all_inner_texts()
            assert "handle" in mug_parts and "trigger" not in mug_parts, mug_parts
            page.select_option("#export-part", untouched)
            page.click("button.export[data-format='jsonl']")
            page.locator("#export-result").filter(has_text=f"'{untouched}'").wait_for(timeout=15_000)
            assert "export #" not in page.locator("#export-result").inner_text()
            page.reload()  # the category and the part it offers come back
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            assert page.input_value("#export-category") == "mug" and page.input_value("#export-part") == untouched
            assert "trigger" not in page.locator("#export-part option").all_inner_texts()
            page.select_option("#export-part", "")
            page.click("button.export[data-format='jsonl']")
            page.locator("#export-result").filter(has_text="export #").wait_for(timeout=15_000)
            deadline = time.monotonic() + 30
            newest = ""
            while time.monotonic() < deadline:
                page.reload()
                page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
                newest = page.locator("#exports tbody tr").first.inner_text()
                if page.locator("#exports tbody tr").count() >= 2 and "done" in newest:
                    break
                time.sleep(0.5)
            assert '"category":"mug"' in newest and '"part":null' in newest and "done" in newest, newest
            page.screenshot(path=artifact("dashboard.png"), full_page=True)

            # with periodic backups: the last one and, after a failed attempt, a warning
            from server.studio.backup_schedule import BackupSchedule

            studio.state.backups = BackupSchedule(
                studio.state.engine, studio.state.settings.resolved_data_dir, tmp_path / "backups", 86400, 3
            )
            studio.state.backups.run_once()
            page.reload()
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            line = page.locator("#backup-status")
            assert line.inner_text().startswith("Backups: every 24 h, the newest 3 kept; last ")
            assert "FAILED" not in line.inner_text() and line.get_attribute("class") == "muted"
            # the admin's "Back up now": a second backup, listed over REST
            page.click("#backup-now")
            page.locator("#backup-result").filter(has_text="backup started").wait_for(timeout=15_000)
            deadline = time.monotonic() + 30
            while studio.state.backups.runs < 2 or studio.state.backups.running:
                assert time.monotonic() < deadline, "the backup started from the dashboard did not finish"
                time.sleep(0.1)
            assert len(list((tmp_path / "backups").glob("ufg-backup-*"))) == 2
            blob = next(p for p in (studio.state.settings.file_store).rglob("*") if p.is_file())
            good = blob.read_bytes()
            blob.write_bytes(b"damaged")  # a backup now refuses to carry the damage
            with pytest.raises(Exception, match="SHA-256"):
                studio.state.backups.run_once()
            blob.write_bytes(good)
            page.reload()
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            assert "The last attempt FAILED" in line.inner_text() and line.get_attribute("class") == "error"
            # a review moves the annotator's grasp from pending to accepted: 100 % of the reviewed ones accepted
            actions.review(studio.state, studio.admin_token, grasp["id"], "accept", grasp["version"])
            page.reload()
            page.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            ann_row = page.locator("#by-annotator tr[data-key='ann'] td").all_inner_texts()
            assert ann_row == ["ann", "0", "1", "0", "100 %", held_share], ann_row
            assert _count(page, "by-status", "accepted") == 1
            # its lift verdict judged again (as ufg sim relift --apply stores it): passing, the dashboard is quiet;
            # failing, it says so, and an export of the accepted grasps whose lift test passed has nothing to export
            from annotation_db import queries
            from annotation_db.engine import session_scope

            def judged_again(passed: bool) -> None:
                with session_scope(studio.state.engine) as s:
                    g = queries.get_grasp(s, grasp["id"])
                    verdict = {"passed": passed, "translation_m": 0.01 if passed else 0.08, "rotation_deg": 4.0,
                               "params": dict(g.lift_params)}  # fmt: skip
                    queries.store_lift_result(s, g.id, g.version, verdict)
                page.reload()
                page.wait_for_selector("body[data-loaded='1']", timeout=30_000)

            judged_again(True)
            assert page.locator("#lift-failed").is_hidden()
            # per hand, the share of its lift-tested grasps that held; "—" for a hand with none
            held = page.locator("#by-hand tr[data-key='inspire'] td.share")
            assert held.inner_text() == "100 % held"
            assert page.locator("#by-hand tr[data-key='shadow'] td.share").inner_text() == "—"
            assert page.locator("#lift-criteria").inner_text() == (
                "Lift test: the palm rises 10 cm in 1 s and holds 1 s; a grasp passes when the object moved less "
                "than 5 cm and turned less than 15° relative to the palm."
            )
            judged_again(False)
            assert held.inner_text() == "0 % held"
            assert page.locator("#by-annotator tr[data-key='ann'] td").all_inner_texts()[-1] == "0 %"
            assert page.locator("#lift-failed").inner_text() == (
                '1 accepted grasp failed the lift test when judged again: in the viewer, Review queue "accepted, '
                'lift failed"'
            )
            page.select_option("#export-status", "accepted")
            page.select_option("#export-category", "")
            page.select_option("#export-lift", "passed")
            page.click("button.export[data-format='npz']")
            page.locator("#export-result").filter(has_text="whose lift test passed").wait_for(timeout=15_000)
            page.select_option("#export-lift", "")  # any verdict: the accepted grasp is exported
            page.click("button.export[data-format='npz']")
            page.locator("#export-result").filter(has_text="export #").wait_for(timeout=15_000)
            assert not errors, errors
        finally:
            browser.close()


def test_viewer_signs_in_with_a_dashboard_code_never_the_token(studio):
    """Dashboard -> *Viewer sign-in code* -> typed into the viewer: the tab is signed in as that user, the token is
    nowhere on the viewer's page, and the code does not work a second time."""
    from browser_fixtures import gui_row, viewer_client
    from playwright.sync_api import sync_playwright

    token = create_user(studio, "vera", "reviewer")
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            dash = browser.new_page(viewport={"width": 1280, "height": 900})
            dash.goto(studio.url + "/")
            dash.fill("#token", token)
            dash.click("#signin-button")
            dash.locator("#signed-in-as").wait_for(timeout=15_000)
            dash.wait_for_selector("body[data-loaded='1']", timeout=30_000)
            assert dash.locator("#backup-now").is_hidden()  # a reviewer: no "Back up now"
            dash.click("#viewer-code")
            dash.locator("#viewer-code-value").wait_for(timeout=15_000)
            code = dash.locator("#viewer-code-value").inner_text().strip()
            assert len(code) == 9 and code[4] == "-", code
            assert dash.locator("#viewer-code-result").inner_text().endswith("2 min, once")
            dash.screenshot(path=artifact("dashboard_viewer_code.png"))
            dash.set_viewport_size(
                {"width": 640, "height": 900}
            )  # a narrow window: the header wraps, no sideways scroll
            assert dash.evaluate("document.documentElement.scrollWidth") <= 640

            viewer = browser.new_page(viewport={"width": 1280, "height": 860})
            viewer.goto(studio.viewer_url)
            box = gui_row(viewer, "API token").locator("input")
            box.fill(code, timeout=90_000)
            viewer.get_by_role("button", name="Sign in", exact=True).click()
            viewer.get_by_text("Signed in as").wait_for(timeout=15_000)
            assert "vera" in viewer.get_by_text("Signed in as").inner_text()
            assert not box.is_visible(), "signed in: the sign-in box is put away"
            assert token not in viewer.content(), "the token must never reach the viewer's page"
            assert viewer_client(studio).token == token  # the tab acts with vera's token from now on
            viewer.screenshot(path=artifact("viewer_signed_in_by_code.png"))
            viewer.get_by_role("button", name="Sign out", exact=True).click()
            viewer.get_by_text("Not signed in.").wait_for(timeout=10_000)
            box.wait_for(state="visible", timeout=10_000)
            assert box.input_value() == ""

            again = browser.new_page(viewport={"width": 1280, "height": 860})
            again.goto(studio.viewer_url)
            gui_row(again, "API token").locator("input").fill(code, timeout=90_000)
            again.get_by_role("button", name="Sign in", exact=True).click()
            again.get_by_text("unknown, used or expired").first.wait_for(timeout=15_000)
            assert again.get_by_text("Not signed in.").count() == 1
        finally:
            browser.close()
