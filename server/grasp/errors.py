"""Errors for bad grasp-quality and grasp-record input (a :class:`server.errors.UserError` each)."""

from __future__ import annotations

from server.errors import UserError


class GraspInputError(UserError):
    """Bad contacts or parameters for the grasp quality (codes ``shape``, ``nan``, ``zero_normal``, ``mu``,
    ``rays``, ``torque_length``, ``rotation``)."""

    code = "grasp_input"


class GraspRecordError(UserError):
    """A grasp record that is incomplete or inconsistent (codes ``shape``, ``nan``, ``missing``, ``status``,
    ``type``, ``quaternion``, ``timestamp``)."""

    code = "grasp_record"
