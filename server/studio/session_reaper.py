"""Live sessions nobody uses any more are closed by the server.

An annotator who closes the browser tab (or whose laptop sleeps) without **Stop** leaves a live session behind: its
MuJoCo scene stays in memory and it keeps one of the server's ``UFG_MAX_SESSIONS`` places, and only its owner or an
admin may close it. Every ``period_s`` the reaper closes each live session that has had no stream open and no frame
or capture for ``idle_s`` seconds (``UFG_SESSION_IDLE_MIN`` minutes, 120 by default; 0 = never): as
``DELETE /api/sessions/{id}`` does (the scene freed, viewers watching it told, its row ended), with an audit entry
``session.expired``. An open stream keeps a session alive however long nothing moves; the idle time is in
``GET /api/sessions`` (``idle_s``). Grasps captured in an expired session stay as they are.

Public: :class:`SessionReaper`.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from sqlalchemy.engine import Engine

from annotation_db.engine import session_scope
from annotation_db.queries import audit, end_session
from server.studio.periodic import Periodic

if TYPE_CHECKING:
    from server.studio.sessions import SessionRegistry

log = logging.getLogger("ufg.sessions")


class SessionReaper(Periodic):
    """Close the idle sessions of ``sessions`` (a ``SessionRegistry``) and end their rows in ``engine``;
    ``start()`` / ``stop()``; :meth:`check` runs one pass now and returns the ids it closed."""

    thread_name = "ufg-session-reaper"
    failure = "closing idle sessions failed"

    def __init__(self, sessions: SessionRegistry, engine: Engine, idle_s: float) -> None:
        # often enough that a session outlives its limit by a tenth at most, at least once a minute
        super().__init__(min(60.0, max(0.5, float(idle_s) / 10.0)), enabled=idle_s > 0)
        self.sessions = sessions
        self.engine = engine
        self.idle_s = float(idle_s)

    def check(self) -> list[int]:
        if self.idle_s <= 0:
            return []  # 0 = never (not: everything idle for 0 s)
        expired = self.sessions.close_idle(self.idle_s)
        minutes = self.idle_s / 60.0
        for live in expired:
            log.info("session %s of %s closed: idle for %.0f min", live.id, live.owner_name, minutes)
            with session_scope(self.engine) as s:
                end_session(s, live.id)
                audit(s, None, "session.expired", "session", live.id,
                      {"owner": live.owner_name, "idle_min": round(minutes, 2), "frames": live.frames_processed})  # fmt: skip
        return [live.id for live in expired]
