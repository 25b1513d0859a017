"""Users and API tokens: create, authenticate, revoke; role checks.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

import hashlib
import re
import secrets

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.models import (
    ROLES,
    ApiToken,
    User,
    utcnow,
)
from annotation_db.queries.audit import audit
from server.errors import ConflictError, NotFoundError, UserError

TOKEN_BYTES = 32


class AuthError(UserError):
    """Missing, unknown or revoked API token."""

    code = "unauthorized"


class ForbiddenError(UserError):
    """The user's role does not allow the action."""

    code = "forbidden"


# --------------------------------------------------------------------------------------------------- users, tokens


def hash_token(token: str) -> str:
    """SHA-256 hex of an API token: what the database keeps (tokens are 256-bit random, so no salt is needed)."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


USER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""Allowed user names: a letter or digit, then up to 63 of letters, digits, ``.``, ``_``, ``-``."""


def create_user(session: Session, name: str, role: str, actor: User | None = None) -> tuple[User, str]:
    """Create a user with a first API token; returns ``(user, token)``. The token is not stored, only its hash."""
    name = (name or "").strip()
    if not name:
        raise UserError("user name must not be empty", code="bad_name")
    if not USER_NAME.fullmatch(name):
        raise UserError(
            f"bad user name {name!r}: use 1-64 letters, digits, '.', '_' or '-' (it appears in logs and URLs)",
            code="bad_name",
        )
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}: use one of {', '.join(ROLES)}", code="bad_role")
    if session.scalar(sa.select(User.id).where(User.name == name)) is not None:
        raise ConflictError(f"user {name!r} already exists")
    user = User(name=name, role=role)
    session.add(user)
    session.flush()
    token = issue_token(session, user, label="initial", actor=actor, _audit=False)
    audit(session, actor, "user.create", "user", user.id, {"name": name, "role": role})
    return user, token


def issue_token(
    session: Session, user: User, label: str = "", actor: User | int | None = None, _audit: bool = True
) -> str:
    token = "ufg_" + secrets.token_urlsafe(TOKEN_BYTES)
    session.add(ApiToken(user_id=user.id, token_hash=hash_token(token), label=label))
    session.flush()
    if _audit:
        audit(session, actor, "token.issue", "user", user.id, {"label": label})
    return token


def revoke_tokens(session: Session, user: User, actor: User | int | None = None) -> int:
    """Revoke every live token of ``user``; returns how many."""
    result = session.execute(
        sa.update(ApiToken)
        .where(ApiToken.user_id == user.id, ApiToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )
    audit(session, actor, "token.revoke", "user", user.id, {"count": result.rowcount})  # type: ignore[attr-defined]  # sqlalchemy: an UPDATE gives a CursorResult
    return result.rowcount  # type: ignore[attr-defined]  # as above


def authenticate(session: Session, token: str | None) -> User:
    """The active user owning ``token``; :class:`AuthError` otherwise."""
    if not token:
        raise AuthError("an API token is required")
    row = session.execute(
        sa.select(User, ApiToken.revoked_at)
        .join(ApiToken, ApiToken.user_id == User.id)
        .where(ApiToken.token_hash == hash_token(token))
    ).first()
    if row is None:
        raise AuthError("unknown API token")
    user, revoked_at = row
    if revoked_at is not None:
        raise AuthError("this API token was revoked")
    if not user.active:
        raise AuthError(f"user {user.name!r} is disabled")
    return user


def get_user(session: Session, name_or_id: str | int) -> User:
    column = User.id if isinstance(name_or_id, int) else User.name
    user = session.scalar(sa.select(User).where(column == name_or_id))
    if user is None:
        raise NotFoundError(f"no user {name_or_id!r}")
    return user


def list_users(session: Session) -> list[User]:
    return list(session.scalars(sa.select(User).order_by(User.name)))


def require_role(user: User, *roles: str) -> None:
    if user.role not in roles:
        raise ForbiddenError(
            f"user {user.name!r} ({user.role}) may not do this; needs role {' or '.join(roles)}"
        )
