"""FastAPI dependencies: the running studio, the database engine, the signed-in user and role checks.

``Studio`` (``Annotated[StudioState, Depends(get_studio)]``) hands a route the application layer's state
(``server.studio.StudioState``, which the lifespan made ``app.state``): ``def route(studio: Studio)`` then
``studio.sessions``, ``studio.settings``, typed, instead of ``request.app.state.sessions``.

Auth is a bearer token (``Authorization: Bearer ufg_...``); only its SHA-256 is in the database
(``annotation_db.queries.authenticate``). Roles nest: admin ⊇ reviewer ⊇ annotator (:data:`ROLE_RANK`). A missing or
unknown token is 401, a role too low is 403.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request
from sqlalchemy.engine import Engine
from starlette.requests import HTTPConnection

from server.studio.auth import ROLE_RANK, CurrentUser, user_for_token
from server.studio.state import StudioState

__all__ = ["ROLE_RANK", "CurrentUser", "user_for_token"]  # re-exported: the studio layer's, used by every route

SQL_INT_MAX = 2**63 - 1
"""The largest integer SQLite (and PostgreSQL's BIGINT) stores: an id or offset above it can name no row, and handing
it to the driver is an ``OverflowError``, so every integer path and query parameter is bounded by it (422)."""

RowId = Annotated[int, Path(ge=1, le=SQL_INT_MAX, description="a row id (1 .. 2^63-1)")]
"""A path parameter naming a database row (grasp, session, export job): out of range is a 422, never a 500."""

OptionalRowId = Annotated[int | None, Query(ge=1, le=SQL_INT_MAX, description="a row id (1 .. 2^63-1)")]
"""A query filter naming a row (``?session_id=``)."""

Offset = Annotated[int, Query(ge=0, le=SQL_INT_MAX, description="rows to skip")]

Version = Annotated[int, Path(ge=0, le=SQL_INT_MAX, description="a version number (0 .. 2^63-1)")]
"""A path parameter numbering a version (a calibration's; 0 = the description's own mapping)."""

Index = Annotated[int, Path(ge=0, le=SQL_INT_MAX, description="a position in a list (0 .. 2^63-1)")]

MAX_NAME_CHARS = 128
"""Longer than any name the studio gives (hands and objects 64, users 120): a longer one names nothing (and as a
file name the OS would refuse it, ``File name too long``)."""

Name = Annotated[str, Path(min_length=1, max_length=MAX_NAME_CHARS, description="a name (1-128 characters)")]
"""A path parameter naming a hand, object, part or user."""


def get_studio(conn: HTTPConnection) -> StudioState:
    """The running studio (``app.state``, set by the lifespan), for an HTTP route and a WebSocket alike."""
    return conn.app.state


Studio = Annotated[StudioState, Depends(get_studio)]
"""A route parameter ``studio: Studio``: the :class:`~server.studio.StudioState` the API serves."""


def get_engine(studio: Studio) -> Engine:
    return studio.engine


def bearer_token(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    return None


def current_user(request: Request, engine: Annotated[Engine, Depends(get_engine)]) -> CurrentUser:
    return user_for_token(engine, bearer_token(request))


def require_role(role: str):
    """A dependency that returns the current user when their role is at least ``role`` (else 403)."""

    def dependency(user: Annotated[CurrentUser, Depends(current_user)]) -> CurrentUser:
        user.require(role)
        return user

    dependency.__name__ = f"require_{role}"
    return dependency


annotator = require_role("annotator")
reviewer = require_role("reviewer")
admin = require_role("admin")

AnnotatorUser = Annotated[CurrentUser, Depends(annotator)]
"""A route parameter ``user: AnnotatorUser``: the signed-in user, at least an annotator (else 401 / 403)."""
ReviewerUser = Annotated[CurrentUser, Depends(reviewer)]
"""At least a reviewer."""
AdminUser = Annotated[CurrentUser, Depends(admin)]
"""An admin."""
SignedInUser = Annotated[CurrentUser, Depends(current_user)]
"""Any signed-in user (a valid token, whatever the role)."""
