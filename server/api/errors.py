"""How errors reach HTTP clients: every :class:`server.errors.UserError` becomes a 4xx with
``{"error": {"code", "message"}}``; request validation errors become 422 in the same shape, and so do the routing
errors of the framework itself (an unknown path: 404 ``not_found``, a method the path does not take: 405
``method_not_allowed`` with its ``Allow`` header), so a client reads every error one way.

A bug (any other exception) is a 500 ``internal`` whose message names no server path, logged with its traceback by
:class:`LastResortMiddleware`, which answers it itself: Starlette's own error middleware re-raises to the server,
and uvicorn then resets the client's keep-alive connection, so one bad request would break the next one too."""

from __future__ import annotations

import logging
import re
import tempfile

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from annotation_db.queries import AuthError, ForbiddenError
from server.core.config import REPO_ROOT
from server.errors import ConflictError, NotFoundError, UnavailableError, UserError


class PayloadTooLargeError(UserError):
    code = "too_large"


class UnsupportedMediaError(UserError):
    code = "unsupported_media_type"


def status_for(exc: UserError) -> int:
    """HTTP status of a user error: 401, 403, 404, 409, 413, 415, 503, else 400."""
    for cls, status in (
        (AuthError, 401),
        (ForbiddenError, 403),
        (NotFoundError, 404),
        (ConflictError, 409),
        (PayloadTooLargeError, 413),
        (UnsupportedMediaError, 415),
        (UnavailableError, 503),
    ):
        if isinstance(exc, cls):
            return status
    return 400


def scrub_paths(message: str, settings=None) -> str:
    """``message`` without the server's own paths, for a client: an upload's and an importer's temporary folders go
    (the file name stays), the data folder becomes ``<data>``, the studio's install ``<studio>``.
    Importers name the files they read, and those are the server's paths, not the client's."""


    rules: list[tuple[str, str]] = []
    if settings is not None:
        data = str(settings.resolved_data_dir)
        rules.append((re.escape(str(settings.cache_dir / "uploads")) + r"/upload-[^/\s'\"]*/?", ""))
        rules.append((re.escape(data), "<data>"))
    # the importers' own temporary folders (tempfile's "ufg-hand-xxxx", "tmpxxxxxxxx"): a client's text naming
    # some other path (a reference it wrote itself) is left as it wrote it
    tmp = r"(?:/private)?" + re.escape(tempfile.gettempdir())
    rules.append((tmp + r"/(?:ufg-[A-Za-z0-9_-]+|tmp[A-Za-z0-9_]{8})/", ""))
    rules.append((re.escape(str(REPO_ROOT)), "<studio>"))
    for pattern, replacement in rules:
        message = re.sub(pattern, replacement, message)
    return message


def error_body(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message}}


def install(app: FastAPI) -> None:
    @app.exception_handler(UserError)
    async def _user_error(request: Request, exc: UserError) -> JSONResponse:
        status = status_for(exc)
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        message = scrub_paths(str(exc), getattr(request.app.state, "settings", None))
        return JSONResponse(error_body(exc.code, message), status_code=status, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            loc = ".".join(str(x) for x in err.get("loc", ()) if x != "body")
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return JSONResponse(error_body("validation", "; ".join(parts) or "invalid request"), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        path = request.url.path
        if exc.status_code == 404 and exc.detail == "Not Found":
            code, message = "not_found", f"nothing at {path} (the API's routes are listed at /docs)"
        elif exc.status_code == 405:
            headers = exc.headers or {}
            allowed = headers.get("allow", headers.get("Allow", ""))
            code, message = "method_not_allowed", f"{request.method} is not allowed on {path}"
            if allowed:
                message += f" (allowed: {allowed})"
        else:
            code, message = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}"), str(exc.detail)
        return JSONResponse(error_body(code, message), status_code=exc.status_code, headers=exc.headers)


_HTTP_CODES = {400: "bad_input", 401: "unauthorized", 403: "forbidden", 404: "not_found", 409: "conflict"}


log = logging.getLogger("ufg.api")


class LastResortMiddleware:
    """An exception no handler took becomes a plain 500 ``{"error": {"code": "internal", ...}}`` sent here (and
    logged with its traceback), so the connection stays usable; once a reply has started it can only be cut."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def watch(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception as exc:
            log.exception("%s %s failed", scope.get("method"), scope.get("path"))
            if started:
                raise
            body = error_body("internal", f"internal error ({type(exc).__name__}): this is a bug, please report it")
            await JSONResponse(body, status_code=500)(scope, receive, send)
