"""One-time sign-in codes for the 3-D viewer, so an API token never has to be typed into viser.

viser's text boxes show what is typed (there is no password field), so pasting a token into the viewer shows it to
anyone watching the screen or a screen share. A user signed in on the dashboard asks for a code instead
(``POST /api/me/viewer-code``) and types that into the viewer's sign-in box: ``ABCD-EFGH``, 8 characters from an
alphabet without look-alikes (no 0/O, 1/I/L, U), valid for :data:`CODE_TTL_S` seconds and for one sign-in only.

The code stands for the token that asked for it, held in this process's memory until the code is redeemed or
expires; the viewer then keeps that token and authorises every click with it as before, so revoking the token or
lowering the role still stops a signed-in tab on its next click. Codes live in the API process (the viewer runs in
it) and do not survive a restart: that only means asking for a new one.

Guessing is limited twice (:meth:`SignInCodes.redeem`): one connection (a viewer tab, ``client``) may get
:data:`MAX_CLIENT_FAILURES` codes wrong per :data:`FAILURE_WINDOW_S` seconds, after which even a right code is
refused (``too_many_attempts``) until the window has passed; and every wrong code counts against each code then
outstanding, which is dropped after :data:`MAX_CODE_FAILURES` of them, so many connections together cannot try their
way to it either (its user asks for a new one). With ~6.6e11 codes, a code's guessers get a chance below 1e-10.

Public: :class:`SignInCodes` (``app.state.signin_codes``), :func:`looks_like_code`, :data:`CODE_TTL_S`,
:class:`TooManyAttemptsError`.
"""

from __future__ import annotations

import re
import secrets
import threading
import time
from collections.abc import Callable, Hashable

from annotation_db.queries import AuthError

CODE_TTL_S = 120.0
"""Seconds a sign-in code stays valid."""

MAX_CODES = 1000
"""Codes held at once; the oldest are dropped first (a flood of requests cannot grow the server's memory)."""

MAX_CLIENT_FAILURES = 5
"""Wrong codes one connection may send per :data:`FAILURE_WINDOW_S`."""

FAILURE_WINDOW_S = 60.0
"""Seconds over which a connection's wrong codes are counted."""

MAX_CODE_FAILURES = 20
"""Wrong codes (from anyone) an outstanding code survives; then it is dropped."""

MAX_CLIENTS = 10000
"""Connections whose failures are remembered (the oldest are forgotten first)."""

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


class TooManyAttemptsError(AuthError):
    """Too many wrong sign-in codes from this connection: wait, then ask the dashboard for a new code."""

    code = "too_many_attempts"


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
        self._code_failures: dict[str, int] = {}  # outstanding code -> wrong codes seen during its life
        self._client_failures: dict[Hashable, list[float]] = {}  # connection -> times of its recent wrong codes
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

    def redeem(self, code: str, client: Hashable | None = None) -> str:
        """The token ``code`` stands for; the code is used up. :class:`AuthError` when it is unknown, already used
        or expired; :class:`TooManyAttemptsError` when ``client`` (a connection's key; None: not limited per
        connection) got :data:`MAX_CLIENT_FAILURES` codes wrong within :data:`FAILURE_WINDOW_S` seconds."""
        key = _normalise(code)
        with self._lock:
            self._purge()
            now = self._clock()
            recent = self._recent_failures(client, now)
            if client is not None and len(recent) >= MAX_CLIENT_FAILURES:
                wait = max(1.0, recent[0] + FAILURE_WINDOW_S - now)
                raise TooManyAttemptsError(
                    f"too many wrong sign-in codes from this viewer: wait {wait:.0f} s, then type a new code "
                    "from the dashboard"
                )
            entry = self._codes.pop(key, None)
            if entry is None:
                self._count_failure(client, now)
            else:
                self._code_failures.pop(key, None)
        if entry is None:
            raise AuthError(
                f"sign-in code {key} is unknown, used or expired: ask the dashboard for a new one "
                f"(codes last {self.ttl_s:.0f} s and work once)"
            )
        return entry[0]

    def _recent_failures(self, client: Hashable | None, now: float) -> list[float]:
        if client is None:
            return []
        times = [t for t in self._client_failures.get(client, []) if t > now - FAILURE_WINDOW_S]
        if times:
            self._client_failures[client] = times
        else:
            self._client_failures.pop(client, None)
        return times

    def _count_failure(self, client: Hashable | None, now: float) -> None:
        """A wrong code: counted for ``client`` and against every outstanding code (dropped past the limit)."""
        if client is not None:
            self._client_failures.setdefault(client, []).append(now)
            while len(self._client_failures) > MAX_CLIENTS:
                del self._client_failures[next(iter(self._client_failures))]
        for code in list(self._codes):
            seen = self._code_failures.get(code, 0) + 1
            if seen >= MAX_CODE_FAILURES:
                del self._codes[code]
                self._code_failures.pop(code, None)
            else:
                self._code_failures[code] = seen

    def __len__(self) -> int:
        with self._lock:
            self._purge()
            return len(self._codes)

    def _purge(self) -> None:
        now = self._clock()
        for code in [c for c, (_, expiry) in self._codes.items() if expiry <= now]:
            del self._codes[code]
            self._code_failures.pop(code, None)
