"""The paper's memoryless quantisers, eqs. (31) and (32).

Ties rule: when the demand is exactly half-way between two levels, the
level nearer zero wins (the actuator at rest, one switching fewer).  A NaN
demand gives 0: the safe command.  An infinite demand gives the end of
the range.
"""
from __future__ import annotations

import math

_INF = math.inf


def quantise_ballast(u1_kg_s: float, alpha1_kg_s: float) -> int:
    """Eq. (31): the nearest of alpha1 * {-1, 0, 1} (-1 eject, 0 stop, +1 inject)."""
    if u1_kg_s != u1_kg_s:          # NaN
        return 0
    if abs(u1_kg_s) >= alpha1_kg_s:  # at or beyond a level: no rounding to decide (and inf safe)
        return 1 if u1_kg_s > 0.0 else -1
    d0 = abs(u1_kg_s)
    if u1_kg_s > 0.0:
        return 1 if abs(u1_kg_s - alpha1_kg_s) < d0 else 0
    if u1_kg_s < 0.0:
        return -1 if abs(u1_kg_s + alpha1_kg_s) < d0 else 0
    return 0


def quantise_pwm(u2_n: float, alpha2_n: float, step_pct: int = 10, max_pct: int = 100) -> int:
    """Eq. (32): PWM percent = step * argmin_k |u2 - alpha2 * step * k|, |k| <= max/step."""
    if u2_n != u2_n:                # NaN
        return 0
    n_max = max_pct // step_pct
    unit = alpha2_n * step_pct      # newtons per quantisation level
    mag = abs(u2_n)
    if mag == _INF:
        lvl = n_max
    else:
        lo = int(mag / unit)
        if lo > n_max:
            lo = n_max
        lvl = lo
        if lo < n_max and abs(mag - unit * (lo + 1)) < abs(mag - unit * lo):
            lvl = lo + 1
    return step_pct * (lvl if u2_n >= 0.0 else -lvl)
