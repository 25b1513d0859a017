"""The annotator's and reviewer's studio in viser: one :class:`ViewerClient` per connected browser tab.

Each tab gets its own GUI and its own scene (``client.gui`` / ``client.scene``): sign in with an API token, choose
hand (right hands and their mirrored ``<name>_left`` variants), object and calibration, start or attach to a live
session, watch the robot hand follow the keypoint stream with the live force-closure indicator and stream stats,
capture (the lift test's result is shown when it returns), accept or reject this session's captures, and, for
reviewers, walk through every pending grasp posed on its object.

Frames arrive from the session's worker thread (:meth:`LiveSession.subscribe`); the subscriber only stores the newest
update, and the viewer's render thread (:class:`server.viewer.server.StudioViewer`) draws at most ``fps`` times a
second, so drawing never slows the stream down.

Keyboard shortcuts (viser's command palette hotkeys): ``C`` capture, ``A`` accept, ``R`` reject (the selected
capture, or the grasp under review in reviewer mode), ``N`` / ``P`` next / previous grasp in reviewer mode,
``F`` frame the camera on hand and object, ``Shift+P`` propose grasps from the active synthesis model (the
Proposals panel, shown when torch and a model are there; the proposals are walked like a review queue).

Public: :class:`ViewerClient`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from server.errors import UserError
from server.objects.description import ObjectDescription
from server.sim.contacts import functional_contacts
from server.sim.scene import Scene
from server.studio.auth import CurrentUser
from server.studio.proposals import MAX_PROPOSALS
from server.studio.sessions import FrameUpdate, LiveSession
from server.studio.state import StudioState
from server.viewer import actions
from server.viewer.indicator import StreamStats, functional_text, indicator_color, indicator_text
from server.viewer.scene_view import SceneView, skeleton_in_sim_world
from server.viewer.stored import (
    stored_grasp_contacts,
    stored_grasp_lift,
    stored_grasp_palm,
    stored_grasp_scene,
)

if TYPE_CHECKING:  # viser is imported when the viewer starts (StudioViewer), not by every importer
    import viser

# Type checking: viser 1.1 defines a helper method between GuiInputHandle.value's getter and its setter, so mypy
# reads the property as read-only; each `handle.value = ...` below carries `# type: ignore[misc]` for that alone.

NEW_SESSION = "new session"
_JUDGING = "the proposals are still being judged: they are stored, ranked, in a moment (then browse, accept or fix)"
ANY = "any"  # the review filters' "no filter" choice


def _load_label(queue: str) -> str:
    """The Review panel's load button for a review ``queue``: "Load pending grasps", "Load accepted grasps whose lift
    test failed"."""
    return f"Load {actions.REVIEW_QUEUES[queue][2]}"


def _indicator_html(text: str, color: tuple[int, int, int]) -> str:
    r, g, b = color
    return (
        f'<div class="ufg-indicator" style="background: rgb({r},{g},{b}); color: white; font-weight: 700; '
        f'padding: 8px 10px; border-radius: 6px; font-family: sans-serif; letter-spacing: 0.02em">{text}</div>'
    )


def _lift_text(grasp: dict[str, Any], why: bool = False) -> str:
    """A grasp's lift verdict in a line (``lift test PASSED (slip 1.2 mm, rotation 0.8°)``); ``why``: a failed one
    with its stored reason (``meta.lift_reason``: what went beyond its limit, from when)."""
    passed = grasp.get("lift_passed")
    if passed is None:
        return "lift test: not run"
    tr = grasp.get("lift_translation_m")
    rot = grasp.get("lift_rotation_deg")
    verdict = "PASSED" if passed else "FAILED"
    detail = []
    if tr is not None:
        detail.append(f"slip {1000 * float(tr):.1f} mm")
    if rot is not None:
        detail.append(f"rotation {float(rot):.1f}°")
    reason = (grasp.get("meta") or {}).get("lift_reason") if why and not passed else ""
    return f"lift test {verdict}" + (f" ({', '.join(detail)})" if detail else "") + (f": {reason}" if reason else "")


def _object_parts(scene: Scene) -> dict[str, Any]:
    """The scene object's functional parts (``{}`` for an object without a description or parts)."""
    return dict(getattr(scene.object_description, "functional_parts", None) or {})


def _body_poses(live: LiveSession, view: SceneView) -> tuple[np.ndarray, np.ndarray] | None:
    """Copies of the world poses (``xpos``, ``xquat``) of ``view``'s bodies in ``live``'s ``MjData`` (call with
    ``live.lock`` held: the state of the newest processed frame). None for a session run in a worker process
    (``server.studio.session_workers``): its ``MjData`` is there; the view poses its bodies from the frame's
    state snapshot instead (``SceneView.show_state``: ``mj_kinematics`` of its ``qpos`` on the view's own data)."""
    if getattr(live.pipeline, "remote", False):
        return None
    data = live.pipeline.session.data
    return data.xpos[view.body_ids].copy(), data.xquat[view.body_ids].copy()


def _grasp_line(g: dict[str, Any]) -> str:
    fc = "FC" if g.get("force_closure") else "no FC"
    eps = g.get("epsilon")
    eps_s = f" ε {float(eps):.3f}" if g.get("force_closure") and eps is not None else ""
    lift = {True: "lift ok", False: "lift failed", None: "no lift"}[g.get("lift_passed")]
    return f"#{g['id']} · {g['status']} · {fc}{eps_s} · {lift}"


class ViewerClient:
    """The studio for one browser tab. ``app_state``: the :class:`~server.studio.StudioState` (``engine``,
    ``sessions``; the API serves the same one as ``app.state``);
    ``client``: the viser ``ClientHandle``; ``links``: URLs shown to the user (``api``: the API's base URL)."""

    def __init__(self, app_state: StudioState, client: viser.ClientHandle, links: dict[str, str] | None = None) -> None:
        self.app_state = app_state
        self.client = client
        self.links = dict(links or {})
        self.token: str | None = None
        self.user: CurrentUser | None = None
        self.live: LiveSession | None = None
        self.view: SceneView | None = None
        self.view_scene: Scene | None = None  # the scene the view draws
        self._parts_of: ObjectDescription | None = None  # the object description whose functional parts the live view shows
        self.stats = StreamStats()
        self._unsubscribe: Callable[[], None] | None = None
        self._pending_update: FrameUpdate | None = None
        self._pending_poses: tuple[np.ndarray, np.ndarray] | None = None
        self._shown_update: FrameUpdate | None = None
        self._lock = threading.Lock()  # the newest frame a session worker handed over (``_pending_*``)
        # The view lock: the drawing (``view``, ``view_scene``, ``live``, ``mode``, what is shown) changes in one
        # thread at a time: the render thread's tick, an attach (the GUI's Start, a followed session, the end of a
        # review), a review, a toggle. Taken before ``_lock`` and a session's ``lock``; a session's worker never
        # takes it.
        self._view_lock = threading.RLock()
        self._camera_framed = False
        self._starting = False
        self._stats_at = 0.0
        self._frame_line = self._frame_line_sent = ""
        self.captures: list[dict[str, Any]] = []
        self.review_items: list[dict[str, Any]] = []
        self.review_total = 0  # pending grasps matching the review filters (the queue holds the oldest 200)
        self._review_label = "pending grasps"  # what the loaded queue holds (actions.REVIEW_QUEUES)
        self.review_index = 0
        self.review_record: dict[str, Any] | None = None
        self.proposal_progress: list[int] = []  # the proposals judged so far in the Propose running (its line)
        self.proposal_seen: list[int] = []  # their draw indices, in the order each was shown as it was judged
        self.mode = "live"  # "live" | "review": what Accept / Reject act on; "lift": a capture's lift test playing
        self._playback: object | None = None  # the lift test playing in the view (watch_lift); None: none
        self.last_indicator = ""
        self.closed = False
        self._build_gui()

    # -- GUI ------------------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.client.gui
        self.client.scene.set_up_direction("+z")
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.add_markdown("**UFG Studio** · functional grasps for robot hands")

        with gui.add_folder("Sign in"):
            self.token_box = gui.add_text(
                "API token", "", hint="your API token, or a one-time sign-in code from the dashboard (ABCD-EFGH)"
            )
            self.sign_in_button = gui.add_button("Sign in")
            self.sign_out_button = gui.add_button("Sign out", visible=False)
            self.user_text = gui.add_markdown("Not signed in.")
            self.code_help = gui.add_markdown(
                "This box shows what you type. Rather than your token, type a one-time **sign-in code**: "
                "dashboard → *Viewer sign-in code* (valid 2 minutes, once)."
            )

        with gui.add_folder("Session"):
            hands = actions.hand_choices()
            objects = actions.object_choices()
            self.hand_box = gui.add_dropdown("Hand", hands, initial_value=hands[0] if hands else None)
            self.object_box = gui.add_dropdown("Object", objects, initial_value=objects[0] if objects else None)
            cals = actions.calibration_choices(self.hand_box.value) if hands else ["active"]
            self.calibration_box = gui.add_dropdown("Calibration", cals, initial_value="active")
            self.attach_box = gui.add_dropdown("Live session", [NEW_SESSION], initial_value=NEW_SESSION)
            self.follow_box = gui.add_checkbox("Follow my new sessions", True,
                                               hint="switch to a session of yours as soon as it opens "
                                                    "(ufg replay, the webcam page, the dashboard)")
            self.start_button = gui.add_button("Start", color="green")
            self.stop_button = gui.add_button("Stop", color="red", disabled=True)
            self.session_text = gui.add_markdown("No session.")

        with gui.add_folder("Live"):
            self.indicator = gui.add_html(_indicator_html(indicator_text(None, 0.0, 0), indicator_color(None)))
            self.stats_text = gui.add_markdown("0.0 frames/s")
            self.frame_text = gui.add_markdown("")
            self.show_contacts = gui.add_checkbox("Contacts", True)
            self.show_cones = gui.add_checkbox("Friction cones", True)
            self.show_skeleton = gui.add_checkbox("Human skeleton", True)
            self.show_collision = gui.add_checkbox("Collision geoms", False)
            self.show_parts = gui.add_checkbox(
                "Functional parts", True, hint="the object's trigger, handle, button...: green boxes"
            )
            self.frame_button = gui.add_button("Frame camera")

        with gui.add_folder("Capture"):
            self.note_box = gui.add_text("Note", "")
            self.capture_button = gui.add_button("Capture", color="blue", hint="keyboard: C")
            self.capture_text = gui.add_markdown("")
            self.captures_box = gui.add_dropdown("Captures", ["(none)"], initial_value="(none)")
            self.accept_button = gui.add_button("Accept", color="green", hint="keyboard: A")
            self.reject_button = gui.add_button("Reject", color="red", hint="keyboard: R")
            self.capture_watch = gui.add_button(
                "Watch capture's lift test", hint="keyboard: L; the selected capture's lift test run again and played"
            )
            self.capture_lift_text = gui.add_markdown("")

        with gui.add_folder("Proposals", visible=False) as self.proposals_folder:
            self.proposal_count = gui.add_slider(
                "How many", min=1, max=MAX_PROPOSALS, step=1, initial_value=8,
                hint="grasps to propose; each is closed, squeezed and lift-tested in MuJoCo",
            )  # fmt: skip
            self.propose_button = gui.add_button(
                "Propose", color="violet",
                hint="keyboard: Shift+P; the active model proposes grasps of the Session folder's hand on its object",
            )  # fmt: skip
            self.proposal_text = gui.add_markdown(
                "The active model proposes judged grasps (stored pending, ranked: held first); browse them with "
                "Next / Previous, reviewers Accept / Reject in Review."
            )
            self.fix_button = gui.add_button(
                "Fix in a live session",
                hint="start a live session at the shown proposal's pose: your hand takes over, and a capture is "
                "stored linked to the proposal",
            )

        with gui.add_folder("Review", visible=True) as self.review_folder:
            self.review_queue = gui.add_dropdown(
                "Review queue", list(actions.REVIEW_QUEUES), initial_value="pending",
                hint="accepted, lift failed: accepted grasps a re-run lift test (ufg sim relift --apply) failed",
            )  # fmt: skip
            self.review_hand = gui.add_dropdown("Review hand", [ANY, *hands], initial_value=ANY)
            self.review_object = gui.add_dropdown("Review object", [ANY, *objects], initial_value=ANY)
            self.review_annotator = gui.add_dropdown(
                "Review annotator", [ANY], initial_value=ANY, hint="who captured them (those with grasps in the queue)"
            )
            self.review_load = gui.add_button(_load_label("pending"))
            self.review_text = gui.add_markdown("Reviewers and admins: load the pending grasps.")
            self.review_prev = gui.add_button("Previous", hint="keyboard: P")
            self.review_next = gui.add_button("Next", hint="keyboard: N")
            self.review_note = gui.add_text("Review note", "")
            self.review_accept = gui.add_button("Accept grasp", color="green")
            self.review_reject = gui.add_button("Reject grasp", color="red")
            self.review_watch = gui.add_button(
                "Watch lift test", hint="keyboard: L; the grasp's lift test run again and played in the view"
            )
            self.lift_text = gui.add_markdown("")

        self.sign_in_button.on_click(lambda _: self._guard(self.sign_in))
        self.sign_out_button.on_click(lambda _: self._guard(self.sign_out))
        self.hand_box.on_update(lambda _: self._guard(self._refresh_calibrations))
        self.start_button.on_click(lambda _: self._guard(self.start))
        self.stop_button.on_click(lambda _: self._guard(self.stop))
        self.frame_button.on_click(lambda _: self._guard(self.frame_camera))
        self.capture_button.on_click(lambda _: self._guard(self.capture))
        self.accept_button.on_click(lambda _: self._guard(lambda: self.decide_capture("accept")))
        self.reject_button.on_click(lambda _: self._guard(lambda: self.decide_capture("reject")))
        self.propose_button.on_click(lambda _: self._guard(self.propose))
        self.fix_button.on_click(lambda _: self._guard(self.fix_in_session))
        self.review_load.on_click(lambda _: self._guard(self.load_review))
        self.review_queue.on_update(lambda _: self._guard(self._refresh_review_annotators))
        self.review_prev.on_click(lambda _: self._guard(lambda: self.review_step(-1)))
        self.review_next.on_click(lambda _: self._guard(lambda: self.review_step(+1)))
        self.review_accept.on_click(lambda _: self._guard(lambda: self.decide_review("accept")))
        self.review_reject.on_click(lambda _: self._guard(lambda: self.decide_review("reject")))
        self.review_watch.on_click(lambda _: self._guard(self.watch_lift))
        self.capture_watch.on_click(lambda _: self._guard(self.watch_lift))
        for box in (self.show_contacts, self.show_parts, self.show_cones, self.show_skeleton, self.show_collision):
            box.on_update(lambda _: self._guard(self._apply_toggles))
        self._add_hotkeys()

    def _add_hotkeys(self) -> None:
        gui = self.client.gui
        bindings = [
            ("Capture grasp", "C", self.capture),
            ("Accept", "A", lambda: self._decide("accept")),
            ("Reject", "R", lambda: self._decide("reject")),
            ("Next grasp (review)", "N", lambda: self.review_step(+1)),
            ("Previous grasp (review)", "P", lambda: self.review_step(-1)),
            ("Frame camera", "F", self.frame_camera),
            ("Watch lift test", "L", self.watch_lift),
        ]
        self.commands = []
        for label, key, fn in bindings:
            cmd = gui.add_command(label, hotkey=key)  # type: ignore[arg-type]  # viser: a Literal of key names
            cmd.on_trigger(lambda _e, fn=fn: self._guard(fn))  # type: ignore[misc]  # fn bound by a default
            self.commands.append(cmd)
        cmd = gui.add_command("Propose grasps", hotkey="P", modifier="shift")  # P alone: previous grasp
        cmd.on_trigger(lambda _e: self._guard(self.propose))
        self.commands.append(cmd)

    def _guard(self, fn: Any) -> None:
        """Run a GUI action; a ``UserError`` (bad token, role, no frame, ...) becomes a red notification."""
        try:
            fn()
        except UserError as exc:
            self.notify("Not done", str(exc), error=True)
        except Exception as exc:  # noqa: BLE001 (a bug must not kill the client's GUI thread)
            self.notify("Error", f"{type(exc).__name__}: {exc}", error=True)

    def notify(self, title: str, body: str, error: bool = False) -> None:
        self.last_notification = (title, body, error)
        with contextlib.suppress(Exception):  # the client may be gone
            self.client.add_notification(
                title, body, color="red" if error else "green", auto_close_seconds=None if error else 4.0
            )

    # -- sign in --------------------------------------------------------------------------------------------------
    def sign_in(self, token: str | None = None) -> None:
        typed = token if token is not None else self.token_box.value
        self.token_box.value = ""  # type: ignore[misc]  # viser: value has a setter. A failed sign-in leaves no token on screen
        token = actions.redeem(self.app_state, typed, client=("viewer", getattr(self.client, "client_id", id(self.client))))
        user = actions.signed_in(self.app_state, token)
        self.token, self.user = token, user
        self.user_text.content = f"Signed in as **{user.name}** ({user.role})."
        self.sign_in_button.visible = False
        self.sign_out_button.visible = True
        self.code_help.visible = self.token_box.visible = False
        self._refresh_attach()
        self._refresh_review_annotators()
        self.proposals_folder.visible = actions.proposals_available()  # hidden without torch or a model

    def sign_in_with_code(self, code: str) -> None:
        """Sign in with the one-time code of the page that embeds this tab (``server.viewer.service.SIGNIN_PATH``):
        a failed code (used: the tab reconnected; expired) leaves the sign-in box, with the reason shown."""
        try:
            self.sign_in(code)
        except UserError as exc:
            self.user_text.content = f"Not signed in: {exc} (reload the page for a new code)"
            self.notify("Not signed in", str(exc), error=True)

    def _refresh_review_annotators(self) -> None:
        """The Review annotator choices: any, then the annotators with grasps in the chosen Review queue (pending by
        default; reviewers and admins); the load button names the queue it loads."""
        queue = self.review_queue.value
        self.review_load.label = _load_label(queue)
        if self.user is None:
            raise actions.SignedOutError("sign in with your API token first")
        names = actions.pending_annotators(self.app_state, self.token, queue) if self.user.at_least("reviewer") else []
        keep = self.review_annotator.value
        self.review_annotator.options = [ANY, *names]
        self.review_annotator.value = keep if keep in names else ANY  # type: ignore[misc]  # viser: value has a setter

    def sign_out(self) -> None:
        """Forget the token; the live session keeps running (its stream is not this tab's)."""
        self._detach()
        self.token = self.user = None
        self.captures, self.review_items, self.review_record = [], [], None
        self.captures_box.options = ["(none)"]
        self.captures_box.value = "(none)"  # type: ignore[misc]  # viser: value has a setter
        self.user_text.content = "Not signed in."
        self.sign_in_button.visible = True
        self.sign_out_button.visible = False
        self.code_help.visible = self.token_box.visible = True

    def _refresh_calibrations(self) -> None:
        self.calibration_box.options = actions.calibration_choices(self.hand_box.value)
        self.calibration_box.value = "active"  # type: ignore[misc]  # viser: value has a setter

    def _refresh_attach(self) -> None:
        lives = actions.my_live_sessions(self.app_state, self.token)
        options = [NEW_SESSION] + [f"#{lv.id} {lv.hand} + {lv.object} ({lv.owner_name})" for lv in lives]
        self.attach_box.options = options
        self.attach_box.value = NEW_SESSION  # type: ignore[misc]  # viser: value has a setter

    # -- sessions -------------------------------------------------------------------------------------------------
    def session_opened(self, live: LiveSession) -> None:
        """Called when any session opens: follow it if it is this user's (and the tab follows), else list it."""
        if self.user is None or self.closed:
            return
        try:
            if self._starting:
                return  # this tab's own Start attaches to it
            if live.owner_id == self.user.id and self.follow_box.value and self.live is not live:
                actions.signed_in(self.app_state, self.token)
                self.attach(live)
                self.notify("Session opened", f"watching session #{live.id} ({live.hand} + {live.object})")
            self._refresh_attach()
        except Exception as exc:  # noqa: BLE001 (a revoked token or a closed tab: nothing to follow)
            self.notify("Session not followed", str(exc), error=True)

    def session_closed(self, live: LiveSession) -> None:
        with self._view_lock:
            if self.live is live:
                self._detach()
                self.session_text.content = f"Session #{live.id} was closed."
        if self.user is not None and not self.closed:
            with contextlib.suppress(Exception):
                self._refresh_attach()

    def start(self) -> None:
        """Start a new session with the chosen hand, object and calibration, or attach to the chosen live one."""
        actions.signed_in(self.app_state, self.token)
        choice = self.attach_box.value
        if choice != NEW_SESSION:
            session_id = int(choice.split()[0].lstrip("#"))
            actions.signed_in(self.app_state, self.token)
            live = next((lv for lv in actions.my_live_sessions(self.app_state, self.token) if lv.id == session_id),
                        None)
            if live is None:
                raise UserError(f"session {session_id} is not live any more")
        else:
            self._starting = True
            try:
                live = actions.start_session(
                    self.app_state, self.token, self.hand_box.value, self.object_box.value,
                    self.calibration_box.value
                )
            finally:
                self._starting = False
        self.attach(live)

    def attach(self, live: LiveSession) -> None:
        """Watch ``live``: build the scene drawing for its model and subscribe to its frames."""
        with self._view_lock:
            if self.closed or (self.live is live and self.mode == "live"):
                return
            self._attach(live)

    def _attach(self, live: LiveSession) -> None:
        """Under the view lock: no tick draws into the view this replaces, nor an older frame into the new one."""
        self._detach()
        self._camera_framed = False
        with self._lock:  # from here on, frames of the session this tab watched before are dropped
            self.live = live
            self._shown_update = None
            self._pending_update, self._pending_poses = None, None
        scene = live.pipeline.scene
        with self.client.atomic():
            self._replace_view(scene)
            with live.lock:
                self._current_view().show_qpos(live.pipeline.session.data.qpos)
        self._apply_toggles()
        self.stats = StreamStats()
        self.indicator.content = _indicator_html(indicator_text(None, 0.0, 0), indicator_color(None))
        self.last_indicator = ""
        self._unsubscribe = live.subscribe(lambda update: self._on_update(live, update))
        self._seed_last_frame(live)
        self._show_choices(live)
        self.mode = "live"
        self.frame_camera()
        api = self.links.get("api", "")
        self.session_text.content = (
            f"Session **#{live.id}** · {live.hand} + {live.object} · calibration v{live.calibration_version} · "
            f"{live.handedness} hand · by {live.owner_name}\n\n"
            f"Stream a webcam into it from the [capture page]({api}/capture.html?session={live.id}); "
            f"`ufg replay --hand {live.hand} --object {live.object} --keep FILE` opens a session of its own, "
            f"which this tab follows."
        )
        self.start_button.disabled = True
        self.stop_button.disabled = False
        self.refresh_captures()

    def _current_view(self) -> SceneView:
        """The scene view, where the code has just made one (or checked that the view is the one it drew on)."""
        if self.view is None:
            raise RuntimeError("viewer: no scene view to draw on")
        return self.view

    def _replace_view(self, scene: Scene) -> None:
        """Under the view lock: drop the drawn scene and draw ``scene`` (a ``server.sim.Scene``), functional parts
        included. A lift test playing in the old view stops."""
        self._playback = None
        if self.view is not None:
            self.view.remove()
        self.view = SceneView(self.client.scene, scene.model, prefix="/studio",
                              hand_geom_mask=scene.hand_geom_mask, object_geom_mask=scene.object_geom_mask)
        self.view_scene = scene
        self.view.show_parts(scene.object_body_id, _object_parts(scene))
        self._parts_of = scene.object_description

    def _show_choices(self, live: LiveSession) -> None:
        """The Session folder's Hand and Object name the watched session's (not whatever was picked before), so
        Start after Stop makes another session like it."""
        for box, value in ((self.hand_box, live.hand), (self.object_box, live.object)):
            if value not in box.options:  # imported after this tab drew its lists
                box.options = [*box.options, value]
            if box.value != value:
                box.value = value  # type: ignore[misc]  # viser: value has a setter

    def _seed_last_frame(self, live: LiveSession) -> None:
        """Queue the newest frame ``live`` accepted before this tab subscribed, so that a tab attaching to a
        session that already streamed (``ufg replay`` finishing before the tab followed it, or a paused stream)
        shows that frame's hand, contacts and indicator instead of waiting for a frame that may never come."""
        with live.lock:
            last = live.last_good
            if last is None or self.view is None:
                return
            poses = _body_poses(live, self.view)  # the state of ``last``: frames are processed under this lock
        with self._lock:
            if self._pending_update is None:  # a frame published since subscribing is newer: keep it
                self._pending_update, self._pending_poses = last, poses

    def _apply_toggles(self) -> None:
        """Show or hide the contacts, cones, skeleton, collision geoms and parts as the Live folder's boxes say."""
        with self._view_lock:
            if self.view is None:
                return
            self.view.set_contacts_visible(self.show_contacts.value)
            self.view.set_cones_visible(self.show_cones.value)
            self.view.set_skeleton_visible(self.show_skeleton.value)
            self.view.set_collision_visible(self.show_collision.value)
            self.view.set_parts_visible(self.show_parts.value)

    def _detach(self) -> None:
        with self._view_lock:
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None
            with self._lock:
                self.live = None
        self.start_button.disabled = False
        self.stop_button.disabled = True

    def stop(self) -> None:
        """Stop the session: close the live pipeline and end its database row."""
        if self.live is None:
            raise UserError("no session is running")
        session_id = self.live.id
        actions.stop_session(self.app_state, self.token, session_id)
        self._detach()
        self.session_text.content = f"Session #{session_id} stopped."
        self._refresh_attach()

    def frame_camera(self) -> None:
        """Point the tab's camera at the object and the shown palm."""
        with self._view_lock:
            if self.view is None or self.view_scene is None:
                return
            palm = None
            if self.mode == "review" and self.review_record is not None:
                # the record's palm pose is in the object frame: its world pose in the review scene
                palm = stored_grasp_palm(self.view_scene, self.review_record)[1]
            elif self._shown_update is not None and self._shown_update.result.ok:
                palm = self._shown_update.result.palm_T
            position, look_at = self.view.framing(self.view_scene.object_bounds, palm)
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = cast(tuple[float, float, float], tuple(float(x) for x in position))  # 3 values
        cam.look_at = cast(tuple[float, float, float], tuple(float(x) for x in look_at))

    # -- frames ---------------------------------------------------------------------------------------------------
    def _on_update(self, live: LiveSession, update: FrameUpdate) -> None:
        """Called from ``live``'s worker thread right after the frame's step: copy the body poses MuJoCo
        computed that frame's contacts from (a few microseconds) and keep only the newest update (drawn by
        :meth:`tick`). A frame of a session this tab no longer watches (one in flight while the tab switched) is
        dropped: drawn, it would stand in the new session's indicator until that session's next frame."""
        if live is not self.live:
            return
        self.stats.add(update.latency_ms)
        view = self.view  # read without the view lock (a worker never waits on a drawing): checked below
        poses = None
        if view is not None and update.result.ok and view.model is live.pipeline.scene.model:
            with live.lock:
                poses = _body_poses(live, view)
        with self._lock:
            if live is self.live:
                self._pending_update = update
                self._pending_poses = poses

    def tick(self) -> bool:
        """Draw the newest frame if there is one not drawn yet; returns whether it drew. Called by the render
        thread; a tab busy switching its view (attach, review) is skipped this tick, not waited for."""
        if not self._view_lock.acquire(blocking=False):
            return False
        try:
            return self._tick()
        finally:
            self._view_lock.release()

    def _tick(self) -> bool:
        with self._lock:
            update, poses = self._pending_update, self._pending_poses
        if self.mode != "live":
            return False
        now = time.perf_counter()
        if self.view is not None and self.view_scene is not None and \
                self.view_scene.object_description is not self._parts_of:  # an admin edited the object's parts
            self._parts_of = self.view_scene.object_description
            self.view.show_parts(self.view_scene.object_body_id, _object_parts(self.view_scene))
        if update is not None and update is not self._shown_update and self.view is not None:
            self.render(update, poses)
        if self.live is not None and now - self._stats_at > 0.5:
            # text panels at 2 Hz: readable, and cheap for the stream sharing this process
            self._stats_at = now
            dropped = self.live.frames_dropped
            self.stats_text.content = f"{self.stats.text()} · {dropped} dropped"
            if self._frame_line != self._frame_line_sent:
                self.frame_text.content = self._frame_line_sent = self._frame_line
        return update is not self._shown_update

    def render(self, update: FrameUpdate, poses: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Draw one processed frame: hand and object posed as when its contacts were computed (``poses``, else its
        state's qpos), its contacts and friction cones, the skeleton, the indicator."""
        self._shown_update = update
        result = update.result
        if not result.ok:
            self._frame_line = f"frame {update.frame.seq} rejected: {result.error}"
            return
        assert self.view is not None
        with self.client.atomic():
            if poses is not None and len(poses[0]) == len(self.view.body_ids):
                self.view.show_body_poses(*poses)
            else:
                if result.state is None:
                    raise RuntimeError(f"frame {update.frame.seq}: an ok pipeline result without a state")
                self.view.show_state(result.state)
            pts = np.array([c.pos for c in result.contacts]).reshape(-1, 3)
            nrm = np.array([c.normal for c in result.contacts]).reshape(-1, 3)
            q = result.quality
            mu = q.mu if q is not None else 0.5
            rays = q.rays if q is not None else 6
            self.view.show_contacts(pts, nrm, mu, rays, on_part=[c.part is not None for c in result.contacts])
            if result.human_palm_R is not None and result.palm_R is not None:
                kp = skeleton_in_sim_world(update.frame.keypoints, result.human_palm_R,
                                           cast(np.ndarray, result.human_palm_T),  # set with human_palm_R
                                           result.palm_R, cast(np.ndarray, result.palm_T))  # set with palm_R
                self.view.show_skeleton(kp)
            text = indicator_text(result.force_closure, result.epsilon, len(result.contacts))
            if text != self.last_indicator:
                self.indicator.content = _indicator_html(text, indicator_color(result.force_closure))
                self.last_indicator = text
            fingers = ", ".join(result.fingers) if result.fingers else "none"
            on_parts = functional_text(functional_contacts(result.contacts))
            on_parts = f" · {on_parts}" if on_parts else ""
            self._frame_line = (
                f"frame {update.frame.seq} · fingers in contact: {fingers}{on_parts} · "
                f"penetration {1000 * result.max_penetration:.1f} mm"
            )
        if not self._camera_framed:
            self._camera_framed = True
            self.frame_camera()

    # -- capture and this session's captures ----------------------------------------------------------------------
    def capture(self) -> dict[str, Any]:
        actions.signed_in(self.app_state, self.token)  # the signed-out message first, whatever else is missing
        if self.live is None:
            raise UserError("start or attach to a session first")
        self.capture_text.content = "Capturing… running the lift test."
        try:
            grasp = actions.capture(self.app_state, self.token, self.live.id, note=self.note_box.value)
        except Exception:
            self.capture_text.content = "Capture failed."
            raise
        fc = indicator_text(bool(grasp.get("force_closure")), float(grasp.get("epsilon") or 0.0),
                            len(grasp.get("contact_bodies") or []))
        self.note_box.value = ""  # type: ignore[misc]  # viser: value has a setter
        live = self.live  # read once: the session may have been closed during the lift test
        if self.mode != "live" and live is not None and not live.closed:
            self.attach(live)  # a capture during a review shows the live session again, not the review's scene
        self.refresh_captures(select=grasp["id"])
        # the line last: once it says "Captured", the view and the captures list already show the live session
        self.capture_text.content = (
            f"Captured grasp **#{grasp['id']}** (pending) · {fc} · {_lift_text(grasp, why=True)}"
        )
        self.notify("Captured", f"grasp #{grasp['id']}: {_lift_text(grasp)}")
        return grasp

    def refresh_captures(self, select: int | None = None) -> None:
        if self.live is None:
            return
        self.captures = actions.session_captures(self.app_state, self.token, self.live.id)
        options = [_grasp_line(g) for g in self.captures] or ["(none)"]
        self.captures_box.options = options
        if select is not None:
            for line, g in zip(options, self.captures, strict=False):
                if g["id"] == select:
                    self.captures_box.value = line  # type: ignore[misc]  # viser: value has a setter
                    return
        self.captures_box.value = options[0]  # type: ignore[misc]  # viser: value has a setter

    def selected_capture(self) -> dict[str, Any]:
        value = self.captures_box.value
        for g in self.captures:
            if _grasp_line(g) == value:
                return g
        raise UserError("no capture selected: capture a grasp first")

    def decide_capture(self, decision: str) -> dict[str, Any]:
        actions.signed_in(self.app_state, self.token)
        g = self.selected_capture()
        out = actions.review(self.app_state, self.token, g["id"], decision, g["version"], self.note_box.value)
        self.note_box.value = ""  # type: ignore[misc]  # viser: value has a setter
        self.refresh_captures(select=g["id"])
        self.notify("Reviewed", f"grasp #{g['id']} {out['status']}")
        return out

    def _decide(self, decision: str) -> dict[str, Any]:
        return self.decide_review(decision) if self.mode == "review" else self.decide_capture(decision)

    # -- proposals ------------------------------------------------------------------------------------------------
    def propose(self) -> dict[str, Any]:
        """The active model proposes grasps of the Session folder's hand on its object (judged in MuJoCo, stored
        pending); they are walked like a review queue, best first, each posed as the MuJoCo state that was judged."""
        actions.signed_in(self.app_state, self.token)
        hand, obj = self.hand_box.value, self.object_box.value
        n = int(self.proposal_count.value)
        self.proposal_text.content = f"Proposing {n} grasps of {hand} on {obj} ..."
        self.proposal_progress = []

        def judged(done: int, total: int) -> None:
            self.proposal_progress.append(done)
            self.proposal_text.content = f"Judging the proposals in MuJoCo: {done} / {total} ..."

        def arrived(item: dict[str, Any], verdict: Any) -> None:
            # each proposal posed as soon as it is judged (not stored yet: Accept / Reject wait for the ranked list)
            self.proposal_seen.append(item["index"])
            rec = verdict.record
            shown = {f.name: getattr(rec, f.name) for f in dataclasses.fields(rec)}
            shown.update(id=None, contacts=rec.contacts_matrix(), meta={**dict(rec.meta), "proposal": {
                "rank": len(self.proposal_seen) - 1, "model": "(judging)"}})  # fmt: skip
            scene, qpos = stored_grasp_scene(shown)
            with self._view_lock:
                self.review_items = [{"id": None}] * len(self.proposal_seen)
                self.review_total = n
                self.review_index = len(self.proposal_seen) - 1
                self._review_label = "proposals, the others being judged"
                self.mode = "review"
                self._show_review(shown, scene, qpos)

        self.proposal_seen = []
        try:
            reply = actions.propose(self.app_state, self.token, hand, obj, n, progress=judged, on_item=arrived)
        except UserError as exc:
            self.proposal_text.content = f"Not proposed: {exc}"
            raise
        self.proposal_text.content = (
            f"**{reply['n']}** proposals from **{reply['model']}** (seed {reply['seed']}): **{reply['held']}** held · "
            f"judged in {reply['judge_s']:.1f} s · stored pending"
        )
        self.review_items = [{"id": item["grasp_id"]} for item in reply["items"]]
        self.review_total = len(self.review_items)
        self.review_index = 0
        self._review_label = f"proposals from {reply['model']}"
        self.mode = "review"
        self.show_review()
        return reply

    def fix_in_session(self) -> LiveSession:
        """Start a live session of yours at the grasp shown (a proposal): posed as stored, then driven by your hand
        from its first keypoint frame; each capture names the grasp it corrects (``meta.fixes``)."""
        actions.signed_in(self.app_state, self.token)
        rec = self.review_record if self.mode == "review" else None
        if rec is None:
            raise UserError("propose grasps (or load the pending ones) first: the one shown is the one fixed")
        if rec.get("id") is None:
            raise UserError(_JUDGING)
        live = actions.start_session(self.app_state, self.token, rec["hand"], rec["object_name"], fix=rec["id"])
        self.attach(live)
        self.proposal_text.content = (
            f"Session #{live.id} starts at grasp #{rec['id']}: stream your hand (webcam page or ufg replay), then "
            "Capture: the capture is linked to it."
        )
        return live

    # -- reviewer mode --------------------------------------------------------------------------------------------
    def load_review(self) -> None:
        """Load the review queue (reviewer or admin): the oldest pending grasps of the chosen hand and object (any
        by default), and show the first, posed on its object."""
        hand = None if self.review_hand.value == ANY else self.review_hand.value
        obj = None if self.review_object.value == ANY else self.review_object.value
        who = None if self.review_annotator.value == ANY else self.review_annotator.value
        queue = self.review_queue.value
        self.review_items, self.review_total = actions.pending_grasps(
            self.app_state, self.token, hand=hand, obj=obj, annotator=who, queue=queue
        )
        self.review_index = 0
        self._review_label = actions.REVIEW_QUEUES[queue][2]
        self._refresh_review_annotators()  # who has pending grasps now (the choice made stays while it has)
        if not self.review_items:
            which = ", ".join(
                x for x in (f"hand {hand}" if hand else "", f"object {obj}" if obj else "", f"by {who}" if who else "") if x
            )
            self.review_text.content = f"No {self._review_label}{' (' + which + ')' if which else ''}."
            return
        self.mode = "review"
        self.show_review()

    def review_step(self, step: int) -> None:
        if not self.review_items:
            raise UserError("load the pending grasps first")
        self.mode = "review"
        self.review_index = (self.review_index + step) % len(self.review_items)
        self.show_review()

    def show_review(self) -> None:
        """Pose the current pending grasp exactly as stored: palm (base) pose, joint values, object pose; stored
        contacts and friction cones."""
        item = self.review_items[self.review_index]
        if item["id"] is None:
            raise UserError(_JUDGING)
        rec = actions.grasp_record(self.app_state, self.token, item["id"])
        scene, qpos = stored_grasp_scene(rec)
        with self._view_lock:
            self._show_review(rec, scene, qpos)

    def _show_review(self, rec: dict[str, Any], scene: Scene, qpos: np.ndarray) -> None:
        """Under the view lock: replace the view with ``scene``'s, posed at ``qpos``, and say what ``rec`` is."""
        self.review_record = rec
        self.lift_text.content = ""
        with self.client.atomic():
            self._replace_view(scene)
            view = self._current_view()
            view.show_qpos(qpos)
            points, normals = stored_grasp_contacts(scene, rec)  # stored in the object frame
            on_part = [bool(p) for p in rec.get("contact_parts") or [""] * len(points)]
            view.show_contacts(points, normals, float(rec.get("mu") or 0.5), int(rec.get("rays") or 6),
                               on_part=on_part)
            view.show_skeleton(None)
        self._apply_toggles()
        fc = indicator_text(bool(rec.get("force_closure")), float(rec.get("epsilon") or 0.0),
                            len(rec["contact_bodies"]))
        self.indicator.content = _indicator_html(fc, indicator_color(bool(rec.get("force_closure"))))
        self.last_indicator = fc
        on_parts = functional_text((rec.get("meta") or {}).get("functional"))
        proposal = (rec.get("meta") or {}).get("proposal")
        if proposal:
            on_parts = (f"{on_parts} · " if on_parts else "") + (
                f"proposal #{int(proposal.get('rank', 0)) + 1} of model {proposal.get('model')}"
            )
        self.review_text.content = (
            f"Grasp **{self.review_index + 1} / {len(self.review_items)}**"
            + (f" (of {self.review_total} {self._review_label})" if self.review_total > len(self.review_items) else "")
            + f" · {'#' + str(rec['id']) if rec.get('id') is not None else 'being judged'} · {rec['hand']} on "
            f"{rec['object_name']} · by {rec.get('annotator') or '?'} · {_lift_text(rec, why=True)}"
            + (f" · {on_parts}" if on_parts else "")
        )
        self.frame_camera()

    def watch_lift(self) -> threading.Thread:
        """Run a grasp's lift test again (its stored parameters, :func:`stored_grasp_lift`) and play it in the view
        in real time, the object held or dropped as the palm rises; contacts are hidden meanwhile. In review mode the
        grasp under review (another grasp shown stops it); else the selected capture of the live session, whose
        frames are not drawn while it plays (mode ``"lift"``), the live view back at the end. Returns the thread."""
        actions.signed_in(self.app_state, self.token)
        scene = self.view_scene
        if self.mode == "review":
            rec, text = self.review_record, self.lift_text
            if rec is None:
                raise UserError("load the pending grasps first")
        else:
            if self.live is None or scene is None:
                raise UserError("load the pending grasps, or join a session and capture a grasp, first")
            rec, text = actions.grasp_record(self.app_state, self.token, self.selected_capture()["id"]), \
                self.capture_lift_text
        text.content = "Running the lift test again ..."
        if scene is None:
            raise RuntimeError("watch_lift: no scene in the view")
        result = stored_grasp_lift(scene, rec, unjudged=self.app_state.settings.lift_params())
        again = _lift_text({"lift_passed": result.passed, "lift_translation_m": result.translation_m,
                            "lift_rotation_deg": result.rotation_deg})  # fmt: skip
        why = f": {result.reason}" if result.reason else ""
        line = f"#{rec['id']} run again: {again}{why} · {result.sim_time_s:.1f} s simulated"
        token = object()
        with self._view_lock:
            if self.view_scene is not scene or (self.mode == "review" and self.review_record is not rec):
                raise UserError("the view changed meanwhile: press Watch lift test again")
            self._playback = token
            if self.mode != "review":
                self.mode = "lift"  # the live frames wait
            self._current_view().show_contacts(np.zeros((0, 3)), np.zeros((0, 3)), 0.5, 6, on_part=[])
            text.content = f"{line} · playing"

        def play() -> None:
            start = time.perf_counter()
            if result.trajectory is None:
                raise RuntimeError("watch_lift: the lift test recorded no trajectory")
            for k, qpos in enumerate(result.trajectory):
                delay = start + k * result.trajectory_dt_s - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                with self._view_lock:  # the view this playback drew on may be gone: another grasp, the live one
                    if self._playback is not token or self.closed or self.view_scene is not scene:
                        return
                    self._current_view().show_qpos(qpos)
            with self._view_lock:
                if self._playback is not token:
                    return
                self._playback = None
                if self.mode == "lift":  # back to the live session: its newest frame drawn again by the next tick
                    self.mode = "live"
                    with self._lock:
                        self._shown_update = None
                    text.content = f"{line} · played"
                else:
                    text.content = f"{line} · played (Next / Previous: back to the stored grasp)"

        thread = threading.Thread(target=play, name="lift-playback", daemon=True)
        thread.start()
        return thread

    def decide_review(self, decision: str) -> dict[str, Any]:
        actions.signed_in(self.app_state, self.token)
        if self.review_record is None:
            raise UserError("load the pending grasps first")
        rec = self.review_record
        if rec.get("id") is None:
            raise UserError(_JUDGING)
        out = actions.review(self.app_state, self.token, rec["id"], decision, rec["version"], self.review_note.value)
        self.review_note.value = ""  # type: ignore[misc]  # viser: value has a setter
        self.notify("Reviewed", f"grasp #{rec['id']} {out['status']}")
        del self.review_items[self.review_index]
        self.review_total = max(self.review_total - 1, len(self.review_items))
        self.review_record = None
        if not self.review_items:
            self.review_text.content = (
                f"All {self._review_label} reviewed." if not self.review_total
                else f"This batch is reviewed; {self.review_total} more {self._review_label}: load them."
            )
            live = self.live
            if live is not None and not live.closed:
                self.attach(live)  # back to the live session this tab was watching
            return out
        self.review_index %= len(self.review_items)
        self.show_review()
        return out

    # -- teardown -------------------------------------------------------------------------------------------------
    def close(self) -> None:
        """The tab went away: unsubscribe (the live session keeps running for its stream). Under the view lock, so
        an attach in progress (a followed session) finishes first and a later one does nothing: a closed tab never
        stays subscribed."""
        with self._view_lock:
            self.closed = True
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None
