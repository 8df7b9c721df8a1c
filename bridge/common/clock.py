"""Mission time on the monotonic clock, optionally faster than the wall clock."""
from __future__ import annotations

import time


class Clock:
    """Simulated-or-real seconds since start; ``speedup`` N runs N times faster than the wall."""

    def __init__(self, speedup: float = 1.0):
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        self.speedup = float(speedup)
        self._t0 = time.monotonic()

    def restart(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def to_monotonic(self, t_s: float) -> float:
        """time.monotonic() at mission time t_s (CLOCK_MONOTONIC is shared by every process)."""
        return self._t0 + t_s / self.speedup

    def from_monotonic(self, mono_s: float) -> float:
        """Mission time at time.monotonic() = mono_s."""
        return (mono_s - self._t0) * self.speedup

    def wall_until(self, t_s: float) -> float:
        """Wall seconds from now until mission time t_s (negative if past)."""
        return t_s / self.speedup - (time.monotonic() - self._t0)
