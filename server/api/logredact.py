"""No API token in any log line: uvicorn logs a WebSocket's path with its query (``/api/sessions/1/stream?token=
ufg_...``), the access log does the same for HTTP, and websockets' debug log prints frames (``{"token": ...}``).

:func:`install` wraps the process's log record factory once, so every record of every logger, at every level, has
its message and string arguments redacted before any handler formats it: a ``token=`` query value becomes
``token=<redacted>`` and anything shaped like a studio token (``ufg_`` + 20 or more URL-safe characters) becomes
``ufg_<redacted>``. The arguments keep their places (uvicorn's access formatter unpacks them). Public:
:func:`install`, :func:`redact`.
"""

from __future__ import annotations

import logging
import re
from typing import Any

_QUERY = re.compile(r"((?:^|[?&;\s])(?:token|access_token)=)[^&\s\"';]+", re.IGNORECASE)
_TOKEN = re.compile(r"ufg_[A-Za-z0-9_\-]{20,}")
_installed = False


def redact(text: str) -> str:
    """``text`` with ``token=...`` query values and studio tokens replaced."""
    if "token" not in text and "ufg_" not in text:
        return text
    return _TOKEN.sub("ufg_<redacted>", _QUERY.sub(r"\1<redacted>", text))


def _clean(value: Any) -> Any:
    if isinstance(value, str):
        return redact(value)
    if isinstance(value, bytes):
        try:
            return redact(value.decode("utf-8", "replace"))
        except Exception:  # noqa: BLE001 (a log line must never fail)
            return value
    if value is None or isinstance(value, (int, float)):
        return value
    try:  # an object printed with %s (websockets' Frame, a request): redacted text when its text holds a token
        text = str(value)
    except Exception:  # noqa: BLE001
        return value
    cleaned = redact(text)
    return cleaned if cleaned != text else value


def install() -> None:
    """Redact every log record of this process from now on (idempotent)."""
    global _installed
    if _installed:
        return
    previous = logging.getLogRecordFactory()

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        try:
            if isinstance(record.msg, str):
                record.msg = redact(record.msg)
            if isinstance(record.args, tuple):
                record.args = tuple(_clean(a) for a in record.args)
            elif isinstance(record.args, dict):
                record.args = {k: _clean(v) for k, v in record.args.items()}
            if record.exc_info and record.exc_info[1] is not None and not record.exc_text:
                text = logging.Formatter().formatException(record.exc_info)
                if redact(text) != text:
                    record.exc_text = redact(text)
        except Exception:  # noqa: BLE001, S110 (a log line must never fail, nor log about itself)
            pass
        return record

    logging.setLogRecordFactory(factory)
    _installed = True
