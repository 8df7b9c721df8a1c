"""Warnings an outsider can provoke, logged at a bounded rate.

A flood of junk datagrams, of refused setpoints or of foreign senders must
not become a flood of log lines.  Each kind is logged at once the first
time, then at most once per ``period_s``; what was held back meanwhile is
counted and told on the next line of that kind.  The kinds are the code's
own names, so nothing here grows with the input.
"""
from __future__ import annotations

import logging
import time


class RateGate:
    """Lets one of each kind through per ``period_s``, counting what it holds back."""

    def __init__(self, period_s: float, clock=time.monotonic):
        self.period_s = period_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def allow(self, kind: str) -> tuple[bool, int, float]:
        """(let through?, how many were held back since the last one, seconds since it)."""
        now = self.clock()
        last = self._last.get(kind)
        if last is not None and now - last < self.period_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return False, 0, 0.0
        self._last[kind] = now
        return True, self._held.pop(kind, 0), (0.0 if last is None else now - last)


class RateLimitedLog:
    def __init__(self, logger: logging.Logger, period_s: float = 10.0, clock=time.monotonic):
        self.logger = logger
        self.gate = RateGate(period_s, clock)

    def log(self, level: int, kind: str, msg: str, *args) -> bool:
        """Log msg % args unless this kind was logged less than period_s ago; True if logged."""
        ok, held, since = self.gate.allow(kind)
        if not ok:
            return False
        if held:
            msg += " (%d more of these in the last %.0f s, not logged)"
            args = (*args, held, since)
        self.logger.log(level, msg, *args)
        return True

    def warning(self, kind: str, msg: str, *args) -> bool:
        return self.log(logging.WARNING, kind, msg, *args)

    def info(self, kind: str, msg: str, *args) -> bool:
        return self.log(logging.INFO, kind, msg, *args)
