"""Browser test of the viewer drawing a live session whose pipeline runs in a session worker process (issue 31):
real Debian chromium + playwright, the real server with ``UFG_SESSION_WORKERS=1``, the real recorded keypoints.

The worker's ``MjData`` is in the other process: the tab draws each frame from its state snapshot (``mj_kinematics``
of the snapshot's ``qpos`` on the view's own data), so the hand drawn is where the worker's force-closure check had
it, and the page's indicator reads that frame's verdict.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest
from browser_fixtures import choose, closing_keypoints, create_user, studio_fixture, viewer_tab  # noqa: F401
from conftest import require_shared
from test_browser_viewer import CLOSED_TEXT, HAND, OBJECT, _wait_for, wait_indicator

from server.viewer import indicator_text

pytestmark = [pytest.mark.browser, pytest.mark.shared, pytest.mark.slow]


@pytest.fixture
def one_worker(monkeypatch):
    monkeypatch.setenv("UFG_SESSION_WORKERS", "1")
    monkeypatch.setenv("UFG_LIFT_WORKERS", "0")  # no capture here: no lift worker spawning beside it


def _snapshot_poses(live, bodies) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The bodies' world poses of the newest accepted frame's snapshot, computed here (the worker's data is not)."""
    model = live.pipeline.scene.model
    data = mujoco.MjData(model)
    data.qpos[:] = live.last_good.result.state.qpos
    mujoco.mj_kinematics(model, data)
    return {b: (data.xpos[b].copy(), data.xquat[b].copy()) for b in bodies}


def test_the_viewer_draws_a_session_run_in_a_worker(one_worker, studio):
    from server.client import StudioClient, replay

    pool = studio.state.session_workers
    assert pool is not None and pool.workers == 1
    recorded = np.load(require_shared("human", "recorded_keypoints", "human_joint_right.npy"))
    token = create_user(studio, "wanda", "annotator")
    with viewer_tab(studio, token, follow=False) as (page, client), StudioClient(studio.url, token) as api:
        sid = int(api.create_session(HAND, OBJECT)["id"])
        live = studio.state.sessions.get(sid)
        assert pool.worker_of(sid) in pool.pids() and getattr(live.pipeline, "remote", False)
        choose(page, "Live session", f"#{sid} {HAND} + {OBJECT} (wanda)")
        page.get_by_role("button", name="Start", exact=True).click()
        page.get_by_text(f"Session #{sid}").first.wait_for(timeout=30_000)
        assert _wait_for(lambda: client.live is live)
        palm = live.pipeline.scene.palm_body_id
        assert _wait_for(lambda: client.view is not None)
        start = client.view.body_pose(palm)[0].copy()
        with api.stream(sid) as ws:
            replay(ws, recorded[0:120:4], rate=60.0, start_seq=1)  # the real hand moves towards the mug
            stats = replay(ws, closing_keypoints(recorded[0], 24), rate=None, start_seq=1000)
        assert stats.errors == 0 and stats.force_closure > 0, stats.to_dict()
        last = live.last_good.result
        assert last.force_closure
        text = indicator_text(True, last.epsilon, len(last.contacts))
        assert _wait_for(lambda: client.last_indicator == text), (client.last_indicator, client.mode,
            client._pending_update, client._shown_update, live.last_good)  # fmt: skip
        wait_indicator(page, text, CLOSED_TEXT)
        want = _snapshot_poses(live, list(client.view.body_nodes))
        deadline = time.monotonic() + 5.0
        while True:
            got = {b: client.view.body_pose(b) for b in want}
            same = all(np.allclose(got[b][0], p, atol=1e-9) and np.allclose(got[b][1], q, atol=1e-9)
                       for b, (p, q) in want.items())  # fmt: skip
            if same or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert same, "the hand drawn where the worker's last frame left it"
        assert np.linalg.norm(got[palm][0] - start) > 0.01, "the palm node moved with the stream"
