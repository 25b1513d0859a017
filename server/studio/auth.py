"""Who is asking: the signed-in user, their role, and the token lookup every adapter shares.

Auth is a bearer token (``ufg_...``); only its SHA-256 is in the database (``annotation_db.queries.authenticate``).
Roles nest: admin ⊇ reviewer ⊇ annotator (:data:`ROLE_RANK`). The HTTP API (``server.api.deps``), the WebSocket
stream and the 3-D viewer's buttons all call :func:`user_for_token`, so a revoked token or a lowered role stops
working everywhere at once.

Public: :class:`CurrentUser`, :func:`user_for_token`, :data:`ROLE_RANK`.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy.engine import Engine

from annotation_db.engine import session_scope
from annotation_db.queries import AuthError, ForbiddenError, authenticate

ROLE_RANK = {"annotator": 1, "reviewer": 2, "admin": 3}


@dataclass(frozen=True)
class CurrentUser:
    """The signed-in user, detached from any database session."""

    id: int
    name: str
    role: str

    def at_least(self, role: str) -> bool:
        return ROLE_RANK.get(self.role, 0) >= ROLE_RANK[role]

    def require(self, role: str) -> None:
        if not self.at_least(role):
            raise ForbiddenError(
                f"user {self.name!r} ({self.role}) may not do this: it needs the {role} role"
            )


def user_for_token(engine: Engine, token: str | None) -> CurrentUser:
    """The user owning ``token``; :class:`AuthError` (401) when missing, unknown, revoked or disabled."""
    if not token:
        raise AuthError("an API token is required: send 'Authorization: Bearer <token>'")
    with session_scope(engine, readonly=True) as s:
        user = authenticate(s, token)
        return CurrentUser(user.id, user.name, user.role)
