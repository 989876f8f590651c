"""Logging that a flood of bad samples cannot flood."""

from __future__ import annotations

import logging
import threading
import time


class LogThrottle:
    """Log at most once per ``interval_s``, telling how many messages were suppressed meanwhile.

    Streams run at hundreds of Hz; a bad publisher must not flood the log.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._logger = logger
        self._interval_ns = int(interval_s * 1e9)
        self._last_ns: int | None = None
        self._suppressed = 0
        self._lock = threading.Lock()

    def __call__(self, level: int, msg: str, *args: object) -> None:
        now = time.monotonic_ns()
        with self._lock:
            if self._last_ns is not None and now - self._last_ns < self._interval_ns:
                self._suppressed += 1
                return
            suppressed, self._suppressed, self._last_ns = self._suppressed, 0, now
        if suppressed:
            msg += f" (+{suppressed} similar suppressed)"
        self._logger.log(level, msg, *args)
