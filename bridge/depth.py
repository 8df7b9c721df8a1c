"""Depth samples: every one checked and stamped with its arrival time, rejections counted."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DepthSample:
    t_s: float                  # arrival time on the daemon's clock
    depth_m: float
    source_time_ms: int = -1    # the sender's own stamp (time_boot_ms), -1 if none


REJECT_REASONS = ("not_finite", "out_of_range", "rate_of_change", "wrong_source", "stale_stamp", "duplicate")


class DepthValidator:
    """Accepts a sample only if finite, within [min, max] and at a plausible rate of change.

    The rate check compares with the last accepted sample; once that one
    is older than ``reseed_after_s`` (the stale timeout), the next sample in
    range re-seeds the check, so a real jump is not rejected forever.
    Within that window a sample whose sender's stamp is older than the last
    accepted one is ``stale_stamp`` (reordered or late), and one with the same
    stamp is a ``duplicate``: neither may make the reading look fresher.
    ``changed_t`` is when the reading last changed (the stuck-sensor check).
    """

    def __init__(self, min_m: float, max_m: float, max_rate_m_s: float, reseed_after_s: float):
        self.min_m, self.max_m = min_m, max_m
        self.max_rate = max_rate_m_s
        self.reseed_after_s = reseed_after_s
        self.latest: DepthSample | None = None
        self.accepted = 0
        self.rejected = {r: 0 for r in REJECT_REASONS}
        self.changed_t = -1.0     # arrival of the last accepted sample whose reading differed from the one before
        self.fresh = False        # set on every accepted sample; the lockstep loop clears it
        self.duplicate = False    # set by a source that saw a sample it already had

    def distrust(self) -> None:
        """Forget the sample in hand (its source is in doubt): the reading is stale from now."""
        self.latest = None

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def offer(self, t_s: float, depth_m: float, source_time_ms: int = -1) -> str | None:
        """Returns None if accepted, else the reason it was rejected."""
        if not (isinstance(depth_m, (int, float)) and math.isfinite(depth_m)):
            reason = "not_finite"
        elif not self.min_m <= depth_m <= self.max_m:
            reason = "out_of_range"
        else:
            last = self.latest
            reason = None
            if last is not None and t_s - last.t_s < self.reseed_after_s:
                if source_time_ms >= 0 and last.source_time_ms >= 0 and source_time_ms <= last.source_time_ms:
                    # older than what we have (reordered or late), or the same message again
                    reason = "stale_stamp" if source_time_ms < last.source_time_ms else "duplicate"
                else:
                    dt = max(t_s - last.t_s, 1e-3)
                    if source_time_ms >= 0 and last.source_time_ms >= 0 and source_time_ms > last.source_time_ms:
                        dt = max(dt, (source_time_ms - last.source_time_ms) / 1000.0)
                    if abs(depth_m - last.depth_m) > self.max_rate * dt + 0.05:
                        reason = "rate_of_change"
            if reason is None:
                if last is None or depth_m != last.depth_m:
                    self.changed_t = t_s
                self.latest = DepthSample(t_s, float(depth_m), source_time_ms)
                self.accepted += 1
                self.fresh = True
                return None
        self.rejected[reason] += 1
        return reason
