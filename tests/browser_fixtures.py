"""Fixtures for the browser tests: Debian chromium driven by python playwright, a real studio server, real data.

- ``chromium``: a headless Debian chromium (``/usr/bin/chromium``; never ``playwright install``) launched with the
  flags STACK_NOTES lists for running as root. Missing chromium skips outside CI and fails in CI.
- ``studio``: the real FastAPI app (``server.api.create_app``) under uvicorn in a thread, on free ports, with the
  viser viewer started by its lifespan, on a fresh ``UFG_DATA_DIR`` (embedded SQLite) and its first admin's token.
- ``write_y4m``: a YUV4MPEG2 4:2:0 file from BGR frames (chromium's fake webcam reads it, looping from frame 0).
- ``viewer_tab``: a chromium tab signed in to the viewer, with its server-side ``ViewerClient``.
- ``closing_keypoints``: keypoints of the real recording's first frame with its fingers closed towards a power
  grasp (human FK of K2J angles), the way a person closes their hand around the object.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import REPO_ROOT, in_ci

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ARTIFACTS = REPO_ROOT / "test-artifacts"


def require_chromium() -> str:
    if not Path(CHROMIUM).exists():
        reason = f"{CHROMIUM} not found (make test installs it: scripts/system-deps.sh)"
        if in_ci():
            pytest.fail(f"CI=true but {reason}", pytrace=False)
        pytest.skip(reason)
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.fail("python playwright is missing: it is a dev dependency (pip install -e '.[dev,learn,cluster]')")
    return CHROMIUM


def launch_chromium(playwright: Any, extra_args: list[str] | None = None) -> Any:
    """A headless chromium with the root-safe flags (+ ``extra_args``)."""
    return playwright.chromium.launch(
        executable_path=require_chromium(), headless=True, args=CHROMIUM_FLAGS + list(extra_args or [])
    )


def artifact(name: str) -> Path:
    """A path under ``test-artifacts/`` (gitignored) for screenshots."""
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS / name


@dataclass
class Studio:
    url: str
    viewer_url: str
    app: Any
    admin_token: str
    server: Any

    @property
    def state(self) -> Any:
        return self.app.state

    def ws_url(self, session_id: int, token: str) -> str:
        return f"ws://{self.server.host}:{self.server.port}/api/sessions/{session_id}/stream?token={token}"


@pytest.fixture(name="studio")
def studio_fixture(ufg_env, monkeypatch) -> Iterator[Studio]:
    from server.api.app import create_app
    from server.api.server import ServerThread, free_port
    from server.core.config import get_settings

    port, viewer_port = free_port(), free_port()
    monkeypatch.setenv("UFG_PORT", str(port))
    monkeypatch.setenv("UFG_VIEWER_PORT", str(viewer_port))
    monkeypatch.setenv("UFG_VIEWER", "1")
    settings = get_settings(fresh=True)
    app = create_app(settings)
    server = ServerThread(app, host="127.0.0.1", port=port).start()
    try:
        viewer = getattr(app.state, "viewer", None)
        assert viewer is not None, f"the viewer did not start: {app.state.startup.warnings}"
        assert app.state.admin_token, "a fresh database must create the first admin"
        yield Studio(server.url, app.state.viewer_url, app, app.state.admin_token, server)
    finally:
        server.stop()


def create_user(studio: Studio, name: str, role: str) -> str:
    """A user of ``role`` in the studio's database; returns their token."""
    from annotation_db.engine import session_scope
    from annotation_db.queries import create_user as db_create_user

    with session_scope(studio.state.engine) as s:
        _, token = db_create_user(s, name, role)
    return token


# -- driving the viser GUI -----------------------------------------------------------------------------------------
def gui_row(page, label: str):
    """The viser GUI row whose label is ``label`` (viser's labels are not bound to their inputs)."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
    )


def choose(page, label: str, option: str) -> None:
    gui_row(page, label).locator("input[role=combobox]").click()
    page.get_by_role("option", name=option, exact=True).click()
    assert gui_row(page, label).locator("input[role=combobox]").input_value() == option


def sign_in(page, url: str, token: str) -> None:
    page.goto(url)
    gui_row(page, "API token").locator("input").fill(token, timeout=90_000)
    page.get_by_role("button", name="Sign in", exact=True).click()
    page.get_by_text("Signed in as").wait_for(timeout=15_000)


def viewer_client(studio, timeout: float = 20.0):
    return studio.state.viewer.wait_for_clients(1, timeout)[-1]


@contextlib.contextmanager
def viewer_tab(studio, token: str, follow: bool = True) -> Iterator[tuple[Any, Any]]:
    """A headless chromium tab on the viewer signed in with ``token``: yields ``(page, client)``, ``client`` the
    tab's ``server.viewer.ViewerClient``. ``follow=False`` unticks "Follow my new sessions" first."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            sign_in(page, studio.viewer_url, token)
            client = viewer_client(studio)
            if not follow:
                gui_row(page, "Follow my new sessions").locator("input").click()
                deadline = time.monotonic() + 20.0
                while client.follow_box.value is not False:
                    assert time.monotonic() < deadline, "the Follow box did not untick"
                    time.sleep(0.05)
            yield page, client
        finally:
            browser.close()



def write_y4m(frames_bgr: list[np.ndarray], path: Path, fps: int = 30) -> Path:
    """Write BGR uint8 frames (all ``(h, w, 3)``, even ``h`` and ``w``) as YUV4MPEG2 4:2:0 (``C420jpeg``, full
    range BT.601, as opencv converts) for chromium's ``--use-file-for-fake-video-capture``."""
    import cv2

    h, w = frames_bgr[0].shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"4:2:0 needs even frame sizes, got {w}x{h}")
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode("ascii"))
        for frame in frames_bgr:
            if frame.shape[:2] != (h, w):
                raise ValueError("all frames must have the same size")
            yuv = cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420)  # (h * 3/2, w): Y plane, then U, then V
            f.write(b"FRAME\n")
            f.write(yuv.tobytes())
    return path


def video_clip_y4m(video: Path, out: Path, n_frames: int = 40, start: int = 0, size: tuple[int, int] = (640, 360),
                   step: int = 3) -> Path:
    """A short y4m clip of ``video``: ``n_frames`` frames from ``start`` every ``step``, resized to ``size``."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    frames: list[np.ndarray] = []
    index = 0
    try:
        while len(frames) < n_frames:
            ok, frame = cap.read()
            if not ok:
                break
            if index >= start and (index - start) % step == 0:
                frames.append(cv2.resize(frame, size, interpolation=cv2.INTER_AREA))
            index += 1
    finally:
        cap.release()
    if not frames:
        raise RuntimeError(f"no frame could be read from {video}")
    return write_y4m(frames, out)


def closing_keypoints(keypoints: np.ndarray, n: int, thumb_abduction: float = -1.3) -> np.ndarray:
    """``(n, 21, 3)`` keypoints: a hand with the palm pose and size of the real frame ``keypoints (21,3)`` (K2J)
    going from flat open (``server.sim.grasps.HUMAN_OPEN``) to a cylindrical power grasp (``HUMAN_POWER``), thumb
    opposed by ``thumb_abduction`` rad, rebuilt with the biomimetic hand model's FK."""
    from server.human.k2j import HUMAN_JOINT_NAMES, k2j
    from server.human.model import forward_kinematics
    from server.sim.grasps import HUMAN_OPEN, HUMAN_POWER

    r = k2j(keypoints)
    abd = list(HUMAN_JOINT_NAMES).index("thumb_cmc_abd")
    open_, power = (np.array([p.get(name, 0.0) for name in HUMAN_JOINT_NAMES]) for p in (HUMAN_OPEN, HUMAN_POWER))
    open_[abd] = power[abd] = thumb_abduction
    s = np.linspace(0.0, 1.0, n)[:, None]
    angles = (1.0 - s) * open_ + s * power
    return forward_kinematics(angles, np.repeat(r.palm_R, n, 0), np.repeat(r.palm_T, n, 0),
                              np.repeat(r.palm_size, n, 0))


def mediapipe_package() -> Path:
    """The locally installed npm ``@mediapipe/hands`` (``make test`` runs ``npm install`` in web/)."""
    path = REPO_ROOT / "web" / "node_modules" / "@mediapipe" / "hands" / "hands.js"
    if not path.exists():
        reason = f"{path} missing: run `make web-deps` (npm install in web/)"
        if in_ci() or os.environ.get("UFG_REQUIRE_BROWSER"):
            pytest.fail(reason, pytrace=False)
        pytest.skip(reason)
    return path.parent
