"""Errors of the robot-hand module: every one is a :class:`server.errors.UserError` (CLI exit 2, HTTP 4xx)."""

from __future__ import annotations

from server.errors import ConflictError, NotFoundError, UserError


class HandFormatError(UserError):
    """A ``hand.toml`` (or a description dict) is malformed: missing key, wrong type, wrong shape."""

    code = "hand_format"


class HandModelError(UserError):
    """The hand's model (MJCF/URDF) cannot be read or does not compile in MuJoCo."""

    code = "hand_model"


class HandValidationError(UserError):
    """The description does not match its model (a named joint/body/site/actuator is missing, shapes differ...)."""

    code = "hand_invalid"

    def __init__(self, message: str, problems: list[str] | None = None, code: str | None = None) -> None:
        super().__init__(message, code)
        self.problems = list(problems or [])


class MeshNotFoundError(UserError):
    """A mesh (or texture) the model refers to is not in the model's folder or archive."""

    code = "missing_mesh"


class ImportRejectedError(UserError):
    """An import was refused (zip-slip, archive too large, no movable joints, unknown file type ...)."""

    code = "import_rejected"


class HandNotFoundError(NotFoundError):
    """No bundled or imported hand has that name."""


class HandExistsError(ConflictError):
    """The hand store already holds a hand with that name (use ``--force`` to replace it)."""


__all__ = [
    "HandExistsError",
    "HandFormatError",
    "HandModelError",
    "HandNotFoundError",
    "HandValidationError",
    "ImportRejectedError",
    "MeshNotFoundError",
    "UserError",
]
