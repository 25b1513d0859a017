"""The studio's application layer: live annotation sessions and everything a running studio does, below its two
adapters (the HTTP/WebSocket API in ``server.api``, the viser viewer in ``server.viewer``) and above the per-frame
pipeline (``server.pipeline``: K2J -> JAM -> RTJ -> MuJoCo -> force closure), the domain packages and the database.

    from server.studio import open_studio, close_studio
    state = open_studio(settings)          # a StudioState: settings, engine, sessions, lifts, ...
    live = state.sessions.create(session_id, user.id, user.name, "inspire", "mug_small")
    update = live.process_now(KeypointFrame(seq=0, keypoints=kp21))   # one frame through the pipeline
    grasp = capture_grasp(state, live, user, wait=True)              # a pending grasp with its lift verdict
    review(state, grasp["id"], reviewer, "accept", grasp["version"])   # server.studio.review.review
    close_studio(state)

Modules: ``sessions`` (LiveSession, FramePool, SessionRegistry and its events), ``capture``, ``review``, ``auth``
(CurrentUser, user_for_token), ``core`` (database start-up, bootstrap), ``lifts`` (lift tests in worker processes),
``signin_codes``, ``parts_watch``, ``session_reaper``, ``backup_schedule``, ``periodic``, ``proposal_jobs``,
``views`` (the grasp / session / user shapes both adapters show), ``state`` (StudioState, open/close). Neither
imports ``server.api`` nor ``server.viewer`` (``tests/test_layers.py``). Picture: ``docs/architecture.md``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from server.studio.auth import CurrentUser, user_for_token
    from server.studio.capture import NoFrameError, capture_grasp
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

# The names above are resolved on first use (PEP 562), not when the package is imported: ``sessions``, ``capture``
# and ``state`` reach the per-frame pipeline and MuJoCo, and importing a light module of the layer
# (``server.studio.review``, ``auth``, ``views``, ``signin_codes``) must not pay for that (measured on the shared
# dev machine at load 16: ``python -c "import server.studio.review"`` 12.4-14.2 s with MuJoCo and the pipeline,
# 5.3-5.7 s without; tests/test_studio_imports.py keeps it so). ``review`` (the function) is imported from ``server.studio.review``: as a package
# attribute it would be shadowed by the submodule of the same name.
_LAZY = {
    "CurrentUser": "auth", "user_for_token": "auth", "NoFrameError": "capture", "capture_grasp": "capture",
    "FramePool": "sessions", "FrameUpdate": "sessions", "KeypointFrame": "sessions", "LiveSession": "sessions",
    "SessionClosedError": "sessions", "SessionRegistry": "sessions", "build_pipeline": "sessions",
    "StudioState": "state", "close_studio": "state", "open_studio": "state",
}  # fmt: skip


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'server.studio' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"server.studio.{module}"), name)
    globals()[name] = value
    return value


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
    "user_for_token",
]
