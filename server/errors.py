"""Errors that reach a user: CLI exit code 2, HTTP 4xx, WebSocket error frames.

Every module raises a subclass of :class:`UserError` for bad *input* (a file, a frame, a request), with a message
that says what is wrong and, where possible, how to fix it. Programming errors stay ordinary exceptions.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from a user. ``code`` is a short stable machine-readable tag (e.g. ``"nan"``, ``"shape"``)."""

    code: str = "bad_input"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code

    @property
    def message(self) -> str:
        return str(self)


class NotFoundError(UserError):
    """A named thing (hand, object, calibration, grasp, ...) does not exist."""

    code = "not_found"


class ConflictError(UserError):
    """The request conflicts with the current state (stale row version, name taken, still in use)."""

    code = "conflict"


class UnavailableError(UserError):
    """A part of the studio this request needs is not installed or not running here (e.g. torch for the
    synthesis model): HTTP 503, the message says how to get it."""

    code = "unavailable"
