"""What the viewer's buttons do, each one authorised afresh from the signed-in token.

viser has no authentication of its own, so the viewer keeps the token a user typed and every action starts with
:func:`signed_in` (``server.api.deps.user_for_token``: the same SHA-256 lookup as the REST API), then the role check
of the API layer: a revoked token or a lowered role stops working on the next click, not at the next sign-in.
Captures and reviews call the API's own functions (``server.studio.capture.capture_grasp``,
``server.studio.review.review``), so the viewer and REST store identical rows under identical rules.

All functions take ``app_state`` (the FastAPI ``app.state``: ``engine``, ``sessions``) and raise
``server.errors.UserError`` subclasses (``AuthError``, ``ForbiddenError``, ``NotFoundError``, ``ConflictError``)
with a message the viewer shows as it is.

Public: :func:`signed_in`, :func:`redeem`, :func:`start_session`, :func:`stop_session`, :func:`my_live_sessions`, :func:`capture`,
:func:`review`, :func:`session_captures`, :func:`pending_grasps`, :func:`pending_annotators`, :func:`grasp_record`, :func:`hand_choices`,
:func:`object_choices`, :func:`calibration_choices`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Hashable
from typing import Any, cast

from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.queries import (
    ForbiddenError,
    annotators_with,
    create_session,
    end_session,
    get_grasp,
    get_user,
    grasp_to_record,
    list_grasps,
)
from server.errors import NotFoundError, UserError
from server.learn.store import list_models
from server.objects import list_objects, load_object
from server.retarget.calibration import list_calibrations
from server.robots import list_hands, load_hand
from server.studio.auth import CurrentUser, user_for_token
from server.studio.capture import capture_grasp, grasp_to_fix, start_from_grasp
from server.studio.core import ensure_hand, ensure_object
from server.studio.proposals import propose as learn_propose
from server.studio.proposals import torch_available
from server.studio.review import review as studio_review
from server.studio.sessions import LiveSession
from server.studio.signin_codes import looks_like_code
from server.studio.state import StudioState
from server.studio.views import grasp_summary


class SignedOutError(UserError):
    """The viewer client has no token: sign in first."""

    code = "unauthorized"


def signed_in(app_state: StudioState, token: str | None) -> CurrentUser:
    """The ``server.api.deps.CurrentUser`` owning ``token``; raises ``AuthError`` / :class:`SignedOutError`."""
    if not token:
        raise SignedOutError("sign in with your API token first")

    return user_for_token(app_state.engine, token)


def redeem(app_state: StudioState, text: str, client: Hashable | None = None) -> str:
    """What the sign-in box holds -> the API token to keep: a one-time sign-in code from the dashboard
    (``POST /api/me/viewer-code``, :mod:`server.studio.signin_codes`) is exchanged for the token that asked for it
    (``AuthError`` when unknown, used or expired; ``TooManyAttemptsError`` after too many wrong codes from
    ``client``, the viewer connection's key); anything else is taken as the token itself."""

    text = (text or "").strip()
    codes = getattr(app_state, "signin_codes", None)
    if codes is not None and looks_like_code(text):
        return codes.redeem(text, client=client)
    return text


def hand_choices() -> list[str]:
    """Every loadable hand, each right hand followed by its mirrored left variant ``<name>_left``."""

    names = list(list_hands())
    out: list[str] = []
    for name in names:
        out.append(name)
        if not name.endswith("_left") and f"{name}_left" not in names:
            out.append(f"{name}_left")
    return out


def object_choices() -> list[str]:

    return list(list_objects())


def calibration_choices(hand: str) -> list[str]:
    """``"active"``, ``"0"`` (the description's mapping) and every stored calibration version of ``hand``
    (mirrored variants share their source's calibrations)."""

    out = ["active", "0"]
    # a broken calibration store must not hide the hand: offer what can be listed
    with contextlib.suppress(OSError, UserError):
        out += [str(v) for v in list_calibrations(hand.removesuffix("_left")) if str(v) not in out]
    return out


def start_session(
    app_state: StudioState, token: str | None, hand: str, obj: str, calibration: str = "active", handedness: str | None = None,
    fix: int | None = None,
) -> LiveSession:  # fmt: skip
    """Open an annotation session (database row + live pipeline) for the signed-in annotator; returns the
    ``LiveSession``. ``handedness`` defaults to the hand's (``<name>_left`` is a left hand). ``fix``: a stored grasp
    of this hand and object (a model proposal) the session corrects (``POST /api/sessions``'s ``fix``)."""

    user = signed_in(app_state, token)
    user.require("annotator")
    desc = load_hand(hand)  # unknown names fail before anything is written
    load_object(obj)
    side = handedness or str(getattr(desc, "handedness", "right") or "right")
    cal: int | str = "active" if calibration in ("", "active") else int(calibration)
    fixed = None if fix is None else grasp_to_fix(app_state.engine, user, int(fix), desc.name, obj)
    store = FileStore(app_state.settings.file_store)
    with session_scope(app_state.engine) as s:
        hand_row = ensure_hand(s, desc.name, store)
        obj_row = ensure_object(s, obj, store)
        row = create_session(s, get_user(s, user.id), hand_row, obj_row, mode="viewer",
                             meta={"calibration": str(cal), "handedness": side,
                                   **({"fixes": int(cast(int, fix))} if fixed else {})})
        session_id = row.id
    try:
        live = app_state.sessions.create(session_id, user.id, user.name, desc.name, obj, calibration=cal,
                                         handedness=side, admin=user.at_least("admin"))
        if fixed is not None:
            try:
                start_from_grasp(live, fixed)
            except BaseException:
                app_state.sessions.close(session_id)
                raise
        return live
    except BaseException:
        with session_scope(app_state.engine) as s:
            end_session(s, session_id)
        raise


def _owned_live(app_state: StudioState, user: CurrentUser, session_id: int) -> LiveSession:
    live = app_state.sessions.get(session_id)
    if live.owner_id != user.id and not user.at_least("admin"):
        raise ForbiddenError(f"session {session_id} belongs to {live.owner_name}")
    return live


def stop_session(app_state: StudioState, token: str | None, session_id: int) -> None:
    """Close the live session and mark its database row ended (owner or admin)."""

    user = signed_in(app_state, token)
    _owned_live(app_state, user, session_id)
    app_state.sessions.close(session_id)
    with session_scope(app_state.engine) as s:
        try:
            end_session(s, session_id)
        except NotFoundError:
            pass


def my_live_sessions(app_state: StudioState, token: str | None) -> list[LiveSession]:
    """The live sessions the signed-in user may watch: their own; reviewers and admins see all (as
    ``GET /api/sessions``). Capturing stays the owner's (or an admin's)."""
    user = signed_in(app_state, token)
    return [live for live in app_state.sessions.list()
            if not live.closed and (live.owner_id == user.id or user.at_least("reviewer"))]


def capture(app_state: StudioState, token: str | None, session_id: int, note: str = "") -> dict[str, Any]:
    """Capture the live session's current grasp (with its lift test) as a pending grasp; returns the stored grasp."""

    user = signed_in(app_state, token)
    user.require("annotator")
    live = _owned_live(app_state, user, session_id)
    return capture_grasp(app_state, live, user, note=note, wait=True)  # the viewer shows the verdict


def review(
    app_state: StudioState, token: str | None, grasp_id: int, decision: str, version: int, note: str = ""
) -> dict[str, Any]:
    """Accept / reject a grasp at row ``version`` under the API's rules (reviewers; annotators reject their own)."""

    user = signed_in(app_state, token)
    return studio_review(app_state, int(grasp_id), user, decision, int(version), note)


def session_captures(app_state: StudioState, token: str | None, session_id: int) -> list[dict[str, Any]]:
    """This session's grasps, newest first (API list view)."""

    signed_in(app_state, token)
    with session_scope(app_state.engine, readonly=True) as s:
        page = list_grasps(s, session_id=int(session_id), limit=200)
        return [grasp_summary(g) for g in page.items]


#: The review queues a reviewer can load: name -> (status, stored lift verdict or None for any, what it holds).
#: ``accepted, lift failed``: accepted grasps whose lift test failed when judged again (``ufg sim relift
#: --apply``), for a second look (a decision can always be revised).
REVIEW_QUEUES: dict[str, tuple[str, bool | None, str]] = {
    "pending": ("pending", None, "pending grasps"),
    "accepted, lift failed": ("accepted", False, "accepted grasps whose lift test failed"),
}


def _queue_filter(queue: str) -> tuple[str, bool | None]:
    """The status and lift verdict a review ``queue`` (:data:`REVIEW_QUEUES`) selects; an unknown one is refused."""
    if queue not in REVIEW_QUEUES:
        raise UserError(f"unknown review queue {queue!r}: use {', '.join(REVIEW_QUEUES)}")
    status, lift_passed, _ = REVIEW_QUEUES[queue]
    return status, lift_passed


def pending_grasps(
    app_state: StudioState,
    token: str | None,
    limit: int = 200,
    hand: str | None = None,
    obj: str | None = None,
    annotator: str | None = None,
    queue: str = "pending",
) -> tuple[list[dict[str, Any]], int]:
    """The review queue (reviewer or admin): the ``limit`` oldest grasps of ``queue`` (:data:`REVIEW_QUEUES`; the
    pending ones by default), of ``hand`` / on ``obj`` / by ``annotator`` (a user name) when given, and how many
    match in all."""

    user = signed_in(app_state, token)
    user.require("reviewer")
    status, lift_passed = _queue_filter(queue)
    with session_scope(app_state.engine, readonly=True) as s:
        annotator_id = get_user(s, annotator).id if annotator else None
        page = list_grasps(s, status=status, hand=hand, obj=obj, annotator_id=annotator_id, limit=limit,
                           oldest_first=True, lift_passed=lift_passed)  # fmt: skip
        return [grasp_summary(g) for g in page.items], page.total


def pending_annotators(app_state: StudioState, token: str | None, queue: str = "pending") -> list[str]:
    """The annotators with grasps in the review ``queue`` (:data:`REVIEW_QUEUES`; pending by default), by name
    (reviewer or admin): the review queue's annotator choices."""

    signed_in(app_state, token).require("reviewer")
    status, lift_passed = _queue_filter(queue)
    with session_scope(app_state.engine, readonly=True) as s:
        return annotators_with(s, status=status, lift_passed=lift_passed)


def grasp_record(app_state: StudioState, token: str | None, grasp_id: int) -> dict[str, Any]:
    """A stored grasp as ``GraspRecord`` fields with numpy arrays (``annotation_db.queries.grasp_to_record``)."""

    signed_in(app_state, token)
    with session_scope(app_state.engine, readonly=True) as s:
        grasp = get_grasp(s, int(grasp_id))
        rec = grasp_to_record(grasp)
        rec["id"] = grasp.id
        rec["version"] = grasp.version
        rec["status"] = grasp.status
        return rec


def proposals_available() -> bool:
    """Whether this studio can propose grasps: torch importable and at least one stored model (the viewer shows its
    Proposals panel only then)."""

    return torch_available() and bool(list_models())


def propose(
    app_state: StudioState, token: str | None, hand: str, obj: str, n: int, model: str | None = None,
    seed: int | None = None, progress: Callable[[int, int], None] | None = None,
    on_item: Callable[..., None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The active model (or ``model``) proposes ``n`` grasps of ``hand`` on ``obj``, judged in MuJoCo (in the lift
    workers, as ``POST /api/proposals``) and stored as pending grasps of the signed-in annotator (its rules and
    reply). ``on_item(item, verdict)``: each proposal as soon as it is judged."""

    user = signed_in(app_state, token)
    user.require("annotator")
    settings = app_state.settings
    return learn_propose(app_state.engine, hand, obj, int(n), model=model, seed=seed, annotator_id=user.id,
                         lift_params=settings.lift_params(), file_store=FileStore(settings.file_store),
                         progress=progress, lifts=getattr(app_state, "lifts", None), on_item=on_item)  # fmt: skip
