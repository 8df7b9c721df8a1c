"""Event counters by name, as the daemon's transports and the bus link report them (``counters()``)."""
from __future__ import annotations


class Counters(dict):
    """A dict of counts; ``inc`` adds to one, starting at 0."""

    def inc(self, key: str, n: int = 1) -> None:
        self[key] = self.get(key, 0) + n
