"""One-time sign-in codes for the 3-D viewer, so an API token never has to be typed into viser.

viser's text boxes show what is typed (there is no password field), so pasting a token into the viewer shows it to
anyone watching the screen or a screen share. A user signed in on the dashboard asks for a code instead
(``POST /api/me/viewer-code``) and types that into the viewer's sign-in box: ``ABCD-EFGH``, 8 characters from an
alphabet without look-alikes (no 0/O, 1/I/L, U), valid for :data:`CODE_TTL_S` seconds and for one sign-in only.

The code stands for the token that asked for it, held in this process's memory until the code is redeemed or
expires; the viewer then keeps that token and authorises every click with it as before, so revoking the token or
lowering the role still stops a signed-in tab on its next click. Codes live in the API process (the viewer runs in
it) and do not survive a restart: that only means asking for a new one.

Public: :class:`SignInCodes` (``app.state.signin_codes``), :func:`looks_like_code`, :data:`CODE_TTL_S`.
"""

from __future__ import annotations

import re
import secrets
import threading
import time
from collections.abc import Callable

from annotation_db.queries import AuthError

CODE_TTL_S = 120.0
"""Seconds a sign-in code stays valid."""

MAX_CODES = 1000
"""Codes held at once; the oldest are dropped first (a flood of requests cannot grow the server's memory)."""

ALPHABET = "ABCDEFGHJKMNPQRSTVWXYZ23456789"
"""Upper-case letters and digits without look-alikes: 30 symbols, 8 per code (~6.6e11 codes)."""


def _squeeze(text: str) -> str:
    return re.sub(r"[\s-]+", "", text).upper()


def _normalise(text: str) -> str:
    """``" abcd efgh "`` / ``"abcd-efgh"`` -> ``"ABCD-EFGH"`` (what the user may type for a code)."""
    squeezed = _squeeze(text)
    return f"{squeezed[:4]}-{squeezed[4:]}"


def looks_like_code(text: str) -> bool:
    """Whether ``text`` has the shape of a sign-in code (API tokens start with ``ufg_`` and are far longer)."""
    squeezed = _squeeze(text)
    return len(squeezed) == 8 and all(c in ALPHABET for c in squeezed)


class SignInCodes:
    """The codes issued by one API process. Thread-safe (REST handlers and viewer tabs call it from any thread).

    ``ttl_s``: validity in seconds; ``max_codes``: bound on codes held; ``clock``: monotonic seconds (tests)."""

    def __init__(
        self, ttl_s: float = CODE_TTL_S, max_codes: int = MAX_CODES, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s = float(ttl_s)
        self.max_codes = int(max_codes)
        self._clock = clock
        self._codes: dict[str, tuple[str, float]] = {}  # code -> (token, expiry), insertion (= expiry) order
        self._lock = threading.Lock()

    def issue(self, token: str) -> str:
        """A new code standing for ``token`` (already authenticated by the caller); valid ``ttl_s`` seconds."""
        if not token:
            raise AuthError("an API token is required to ask for a sign-in code")
        with self._lock:
            self._purge()
            while True:
                code = _normalise("".join(secrets.choice(ALPHABET) for _ in range(8)))
                if code not in self._codes:
                    break
            self._codes[code] = (token, self._clock() + self.ttl_s)
            while len(self._codes) > self.max_codes:
                del self._codes[next(iter(self._codes))]
        return code

    def redeem(self, code: str) -> str:
        """The token ``code`` stands for; the code is used up. :class:`AuthError` when it is unknown, already used
        or expired."""
        key = _normalise(code)
        with self._lock:
            self._purge()
            entry = self._codes.pop(key, None)
        if entry is None:
            raise AuthError(
                f"sign-in code {key} is unknown, used or expired: ask the dashboard for a new one "
                f"(codes last {self.ttl_s:.0f} s and work once)"
            )
        return entry[0]

    def __len__(self) -> int:
        with self._lock:
            self._purge()
            return len(self._codes)

    def _purge(self) -> None:
        now = self._clock()
        for code in [c for c, (_, expiry) in self._codes.items() if expiry <= now]:
            del self._codes[code]
