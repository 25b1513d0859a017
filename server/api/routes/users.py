"""Users and tokens (admin); ``GET /api/me`` and ``POST /api/me/viewer-code`` (anyone signed in)."""

from __future__ import annotations

import sqlalchemy as sa
from fastapi import APIRouter, Request

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.models import ApiToken, User
from server.api.deps import (
    AdminUser,
    Name,
    SignedInUser,
    Studio,
    bearer_token,
)
from server.api.replies import (
    Me,
    TokenIssued,
    TokensRevoked,
    UserCreated,
    UserDetail,
    UserList,
    UserView,
    ViewerCode,
)
from server.api.schemas import UserCreate, UserUpdate
from server.errors import ConflictError
from server.studio.views import token_view, user_view

router = APIRouter(tags=["users"])


@router.get("/api/me", response_model=Me, response_model_exclude_unset=True)
def me(user: SignedInUser) -> dict:
    return {"id": user.id, "name": user.name, "role": user.role}


@router.post(
    "/api/me/viewer-code",
    status_code=201,
    response_model=ViewerCode,
    response_model_exclude_unset=True,
)
def viewer_code(request: Request, studio: Studio, user: SignedInUser) -> dict:
    """A one-time code that signs the 3-D viewer in as this token's user (:mod:`server.studio.signin_codes`): the
    token itself is never typed into the viewer, whose text boxes show what is typed."""
    codes = studio.signin_codes
    code = codes.issue(bearer_token(request) or "")
    return {"code": code, "expires_in_s": codes.ttl_s, "user": user.name,
            "viewer_url": studio.viewer_url}


@router.get("/api/users", response_model=UserList, response_model_exclude_unset=True)
def list_users(studio: Studio, _: AdminUser) -> dict:
    with session_scope(studio.engine, readonly=True) as s:
        return {"items": [user_view(u) for u in s.scalars(sa.select(User).order_by(User.id))]}


@router.post("/api/users", status_code=201, response_model=UserCreated, response_model_exclude_unset=True)
def create_user(
    body: UserCreate,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    """Create a user; the reply carries their API token, shown this once."""
    with session_scope(studio.engine) as s:
        user, token = queries.create_user(s, body.name, body.role, actor=s.get(User, actor.id))
        return {**user_view(user), "token": token}


@router.get("/api/users/{name}", response_model=UserDetail, response_model_exclude_unset=True)
def get_user(name: Name, studio: Studio, _: AdminUser) -> dict:
    with session_scope(studio.engine, readonly=True) as s:
        user = queries.get_user(s, name)
        tokens = s.scalars(sa.select(ApiToken).where(ApiToken.user_id == user.id).order_by(ApiToken.id))
        return {**user_view(user), "tokens": [token_view(t) for t in tokens]}


@router.patch("/api/users/{name}", response_model=UserView, response_model_exclude_unset=True)
def update_user(
    name: Name,
    body: UserUpdate,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    with session_scope(studio.engine) as s:
        user = queries.get_user(s, name)
        changes = body.model_dump(exclude_none=True)
        if changes.get("role", "admin") != "admin" or changes.get("active", True) is False:
            _keep_an_admin(s, user, "demoted" if changes.get("role", "admin") != "admin" else "disabled")
        for key, value in changes.items():
            setattr(user, key, value)
        queries.audit(s, actor.id, "user.update", "user", user.id, changes)
        return user_view(user)


@router.post(
    "/api/users/{name}/tokens",
    status_code=201,
    response_model=TokenIssued,
    response_model_exclude_unset=True,
)
def issue_token(name: Name, request: Request, studio: Studio, actor: AdminUser) -> dict:
    """A new API token for the user (shown this once); ``?revoke_others=true`` revokes their old ones first."""
    revoke = request.query_params.get("revoke_others", "").lower() in ("1", "true", "yes")
    with session_scope(studio.engine) as s:
        user = queries.get_user(s, name)
        revoked = queries.revoke_tokens(s, user, actor=actor.id) if revoke else 0
        token = queries.issue_token(s, user, label="api", actor=actor.id)
        return {"name": user.name, "token": token, "revoked": revoked}


@router.delete("/api/users/{name}/tokens", response_model=TokensRevoked, response_model_exclude_unset=True)
def revoke_tokens(name: Name, studio: Studio, actor: AdminUser) -> dict:
    """Revoke every token of the user; refused (409 ``last_admin``) for the last active admin, who would be
    locked out with no one left to issue a token (``POST .../tokens?revoke_others=true`` replaces them)."""
    with session_scope(studio.engine) as s:
        user = queries.get_user(s, name)
        _keep_an_admin(s, user, "left without a token")
        return {"name": user.name, "revoked": queries.revoke_tokens(s, user, actor=actor.id)}


def _keep_an_admin(s, user: User, change: str) -> None:
    """409 ``last_admin`` when ``user`` is the only active admin: demoted, disabled or without tokens, the studio
    would have no one left to manage it over the API (``ufg users`` on the server is the way back)."""
    if user.role != "admin" or not user.active:
        return
    others = s.scalar(
        sa.select(sa.func.count()).select_from(User)
        .where(User.role == "admin", User.active.is_(True), User.id != user.id)
    )  # fmt: skip
    if not others:
        raise ConflictError(
            f"{user.name!r} is the last active admin and cannot be {change}: make another user admin first",
            code="last_admin",
        )
