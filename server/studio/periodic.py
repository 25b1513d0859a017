"""A pass every so many seconds in a background thread: the server's watchers (functional-part edits, idle sessions).

A subclass sets :attr:`Periodic.thread_name` and :attr:`Periodic.failure` and writes :meth:`Periodic.check` (one
pass, also callable by hand); ``start()`` runs it every ``period_s`` seconds in a daemon thread until ``stop()``. A pass
that raises is logged and the next one runs.

Public: :class:`Periodic`.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Self

log = logging.getLogger("ufg")


class Periodic:
    thread_name = "ufg-periodic"
    failure = "a periodic check failed"  # what the log says when a pass raises

    def __init__(self, period_s: float, enabled: bool = True) -> None:
        self.period_s = float(period_s)
        self.enabled = bool(enabled) and self.period_s > 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Self:
        if self.enabled and self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.check()
            except Exception:
                log.exception(self.failure)

    def check(self) -> Any:
        raise NotImplementedError
