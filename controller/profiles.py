"""Depth setpoint profiles as pure functions of time (no I/O)."""
from __future__ import annotations

import bisect
from typing import Sequence


def paper_profile(t_s: float) -> float:
    """The paper's reference: 5 m to t = 100 s, ramp at 0.04 m/s to 1 m at 200 s, then 1 m."""
    if t_s <= 100.0:
        return 5.0
    if t_s < 200.0:
        return 5.0 - 0.04 * (t_s - 100.0)
    return 1.0


class PiecewiseLinear:
    """Depth versus time through given points, held constant outside them."""

    def __init__(self, times_s: Sequence[float], depths_m: Sequence[float]):
        if len(times_s) != len(depths_m) or not times_s:
            raise ValueError("a profile needs as many times as depths, and at least one point")
        if any(b <= a for a, b in zip(times_s, times_s[1:])):
            raise ValueError("profile times must increase strictly")
        self.t = [float(x) for x in times_s]
        self.z = [float(x) for x in depths_m]

    def __call__(self, t_s: float) -> float:
        t, z = self.t, self.z
        if t_s <= t[0]:
            return z[0]
        if t_s >= t[-1]:
            return z[-1]
        i = bisect.bisect_right(t, t_s)
        f = (t_s - t[i - 1]) / (t[i] - t[i - 1])
        return z[i - 1] + f * (z[i] - z[i - 1])


def constant(depth_m: float):
    return lambda t_s: depth_m
