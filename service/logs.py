"""Logs that stay readable under floods: a recurring event is logged once per interval with a count of the rest
(the HTTP server's accept errors, malformed requests and evictions; the app's unexpected errors, whose traceback
would otherwise be written once per request)."""

from __future__ import annotations

import logging
import threading
import time

# At most one line per this many seconds for each kind of noisy event.
LOG_EVERY_S = 10.0


class RateLimitedLog:
    """Log a recurring event once per `every_s`, saying how many were suppressed in between."""

    def __init__(self, log: logging.Logger, every_s: float = LOG_EVERY_S) -> None:
        self.log, self.every_s = log, every_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str, level: int, message: str, exc_info: BaseException | None = None) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, float("-inf")) < self.every_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            message += f" ({suppressed} more in the last {self.every_s:g} s)"
        self.log.log(level, message, exc_info=exc_info)
