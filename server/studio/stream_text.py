"""The stream's reply text: one processed frame's message (``FrameUpdate.to_message``) as compact JSON.

It lives in the application layer because it is written where the frame is processed: by the frame pool's thread
in the server process (``--workers 0``), or by the session worker process that ran the frame
(``server.studio.session_workers``), which sends the finished text over its pipe so the server process only
forwards it. ``server.api.stream`` sends it on the WebSocket.

Public: :func:`encode`, :func:`error_message`.
"""

from __future__ import annotations

import json
from typing import Any

import msgspec

_ENCODER = msgspec.json.Encoder()
_PART_NULL = b'"part":null'


def error_message(code: str, reason: str, seq: Any = None) -> dict[str, Any]:
    """The stream's error reply ``{"seq", "error": {"code", "reason"}}`` (``docs/api.md``)."""
    return {"seq": seq, "error": {"code": code, "reason": reason}}


def encode(message: dict[str, Any]) -> str:
    """Compact JSON; a non-finite number (a diverged simulation) becomes an error reply instead of invalid JSON.

    msgspec writes the same values as ``json.dumps`` (floats bit-exact through ``json.loads``; small ones as
    ``0.0000149`` rather than ``1.49e-05``, non-ASCII as UTF-8) in a fraction of the time (the worker thread holds
    the GIL meanwhile), but writes NaN/inf as ``null``. A reply's own nulls are a contact's ``"part":null`` (a
    contact off the object's functional parts; ``part`` is a name or None, never a number); any other ``null`` in
    the text sends the message through ``json.dumps(allow_nan=False)``, which decides (an error reply for a
    non-finite value, else its text). Before, every ``null`` did: half the frames of the real recording (a contact
    off the parts) were written twice.
    """
    try:
        text = _ENCODER.encode(message)
    except (TypeError, OverflowError, msgspec.EncodeError):
        text = b"null"
    nulls = text.count(b"null")
    if nulls == 0 or nulls == text.count(_PART_NULL):
        return text.decode()
    try:
        return json.dumps(message, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(
            error_message("non_finite", "the simulation produced a non-finite value", message.get("seq"))
        )
