"""Errors of the object library: each is a :class:`server.errors.UserError` with a stable ``code``.

Codes: ``not_found``, ``name_taken``, ``bad_name``, ``unknown_category``, ``unknown_format``, ``too_large``,
``unreadable``, ``empty_mesh``, ``unrepairable``, ``units``, ``bad_description``, ``bad_mjcf``, ``bad_urdf``,
``bad_mass``.
"""

from __future__ import annotations

from server.errors import ConflictError, NotFoundError, UserError


class ObjectError(UserError):
    """Bad object input (a file, a name, a category, an ``object.toml``)."""

    code = "bad_object"


class ObjectNotFoundError(NotFoundError):
    """No bundled or imported object has this name."""


class ObjectNameTakenError(ConflictError):
    """An object with this name already exists (use ``--force`` to replace an imported one)."""

    code = "name_taken"
