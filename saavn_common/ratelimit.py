"""Rate-limited warnings: a peer that floods the bus with bad messages must not flood the log (or slow the service
down by writing it). One line per key (e.g. a rejection reason) per period; the next line says how many were
suppressed meanwhile. Counting every occurrence is the metrics' job."""

from __future__ import annotations

import logging
import threading
import time


class RateLimitedLog:
    def __init__(self, logger: logging.Logger, period_s: float = 60.0) -> None:
        self.logger, self.period_s = logger, period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *args: object) -> bool:
        """Log ``msg % args`` unless ``key`` was logged within the period; True when it was written."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e18) < self.period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False
            self._last[key] = now
            skipped = self._suppressed.pop(key, 0)
        suffix = f" ({skipped} more like it in the last {self.period_s:.0f} s not logged)" if skipped else ""
        self.logger.warning(msg + "%s", *args, suffix)
        return True
