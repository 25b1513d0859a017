"""Errors raised by retargeting for bad input (CLI exit code 2, HTTP 4xx)."""

from __future__ import annotations

from server.errors import NotFoundError, UserError


class RetargetError(UserError):
    """Bad retargeting input. Codes: ``shape``, ``unknown_joint``, ``duplicate_joint``, ``nan``, ``limits``,
    ``coupling``, ``too_few_samples``, ``singular``, ``samples_format``, ``handedness``, ``calibration``,
    ``wrong_hand`` (another hand's calibration), ``thumb_cannot_oppose`` (auto-calibration), ``bad_option``."""

    code = "retarget"


class HandednessMismatchError(RetargetError):
    """A left human hand was sent to a right robot hand (or the other way round)."""

    code = "handedness"


class CalibrationNotFoundError(NotFoundError):
    """No calibration file for this hand / version."""

    code = "not_found"
