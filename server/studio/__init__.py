"""The studio's application layer: live annotation sessions and everything a running studio does, below its two
adapters (the HTTP/WebSocket API in ``server.api``, the viser viewer in ``server.viewer``) and above the per-frame
pipeline (``server.pipeline``: K2J -> JAM -> RTJ -> MuJoCo -> force closure), the domain packages and the database.

    from server.studio import open_studio, close_studio
    state = open_studio(settings)          # a StudioState: settings, engine, sessions, lifts, ...
    live = state.sessions.create(session_id, user.id, user.name, "inspire", "mug_small")
    update = live.process_now(KeypointFrame(seq=0, keypoints=kp21))   # one frame through the pipeline
    grasp = capture_grasp(state, live, user, wait=True)              # a pending grasp with its lift verdict
    review(state, grasp["id"], reviewer, "accept", grasp["version"])
    close_studio(state)

Modules: ``sessions`` (LiveSession, FramePool, SessionRegistry and its events), ``capture``, ``review``, ``auth``
(CurrentUser, user_for_token), ``core`` (database start-up, bootstrap), ``lifts`` (lift tests in worker processes),
``signin_codes``, ``parts_watch``, ``session_reaper``, ``backup_schedule``, ``periodic``, ``proposal_jobs``,
``views`` (the grasp / session / user shapes both adapters show), ``state`` (StudioState, open/close). Neither
imports ``server.api`` nor ``server.viewer`` (``tests/test_layers.py``). Picture: ``docs/architecture.md``.
"""

from server.studio.auth import CurrentUser, user_for_token
from server.studio.capture import NoFrameError, capture_grasp
from server.studio.review import review
from server.studio.sessions import (
    FramePool,
    FrameUpdate,
    KeypointFrame,
    LiveSession,
    SessionClosedError,
    SessionRegistry,
    build_pipeline,
)
from server.studio.state import StudioState, close_studio, open_studio

__all__ = [
    "CurrentUser",
    "FramePool",
    "FrameUpdate",
    "KeypointFrame",
    "LiveSession",
    "NoFrameError",
    "SessionClosedError",
    "SessionRegistry",
    "StudioState",
    "build_pipeline",
    "capture_grasp",
    "close_studio",
    "open_studio",
    "review",
    "user_for_token",
]
