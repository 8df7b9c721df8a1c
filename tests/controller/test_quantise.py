"""The paper's memoryless quantisers, eqs. (31) and (32) (controller.quantise).

Ties rule (documented in controller/quantise.py and checked here): a
demand exactly half-way between two levels goes to the level nearer zero
(the actuator at rest, one switching fewer).  The tie cases below use
values for which the half-way point is exact in binary floating point
(alpha1 / 2, unit / 2 with unit = alpha2 * step, and alpha2 = 0.5 where
every level and half-level is a dyadic number), so they really are ties.
"""
from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.quantise import quantise_ballast, quantise_pwm

A1 = 1e-4            # alpha1, eq. (29)
A2 = 0.343           # alpha2, eq. (30)
UNIT = A2 * 10       # newtons per PWM level (10 %), as the quantiser computes it


# --- eq. (31): ballast ------------------------------------------------------

@pytest.mark.parametrize("u1, expected", [
    (0.0, 0),
    (-0.0, 0),
    (A1, 1),
    (-A1, -1),
    (A1 / 2, 0),                 # tie: 0 and +alpha1 equally near -> the level nearer zero
    (-A1 / 2, 0),                # tie on the eject side
    (math.nextafter(A1 / 2, 1.0), 1),      # just past the tie
    (math.nextafter(-A1 / 2, -1.0), -1),
    (4.9e-5, 0),
    (-4.9e-5, 0),
    (0.8e-4, 1),
    (3e-4, 1),                   # beyond the range: the end
    (-3e-4, -1),
    (1.0, 1),
    (-1.0, -1),
    (1e6, 1),
    (-1e6, -1),
    (math.nan, 0),               # NaN: the safe command
    (5e-324, 0),                 # smallest subnormal
])
def test_ballast_table(u1, expected):
    assert quantise_ballast(u1, A1) == expected


@pytest.mark.parametrize("u1, expected", [(math.inf, 1), (-math.inf, -1), (2.0 ** 41, 1), (-1e300, -1)])
def test_ballast_infinite_or_huge_demand_gives_range_end(u1, expected):
    assert quantise_ballast(u1, A1) == expected


# --- eq. (32): thruster PWM -------------------------------------------------

@pytest.mark.parametrize("u2, expected", [
    (0.0, 0),
    (-0.0, 0),
    (UNIT, 10),
    (-UNIT, -10),
    (UNIT / 2, 0),               # tie between 0 and 10 % -> 0 (nearer zero)
    (-UNIT / 2, 0),
    (math.nextafter(UNIT / 2, 100.0), 10),
    (math.nextafter(-UNIT / 2, -100.0), -10),
    (1.7, 0),
    (1.8, 10),
    (-1.8, -10),
    (5 * UNIT, 50),
    (-7 * UNIT, -70),
    (9.4 * UNIT, 90),
    (9.6 * UNIT, 100),
    (34.3, 100),                 # the range end, +-34.3 N
    (-34.3, -100),
    (1.5 * 34.3, 100),           # beyond the range: clamps
    (-1.5 * 34.3, -100),
    (1e300, 100),
    (-1e300, -100),
    (math.inf, 100),             # +-inf: the ends
    (-math.inf, -100),
    (math.nan, 0),               # NaN: the safe command
])
def test_pwm_table(u2, expected):
    assert quantise_pwm(u2, A2) == expected


@pytest.mark.parametrize("u2, expected", [
    # alpha2 = 0.5 N/%: unit 5 N, every level and half-level exact in binary.
    (2.5, 0),                    # tie 0 / 10 -> 0
    (7.5, 10),                   # tie 10 / 20 -> 10 (nearer zero)
    (-7.5, -10),                 # negative tie -> -10 (nearer zero)
    (47.5, 90),                  # tie 90 / 100 -> 90
    (-47.5, -90),
    (52.5, 100),                 # beyond 100 %: clamps (no tie with a level outside the range)
    (-52.5, -100),
    (12.5, 20),                  # tie 20 / 30 -> 20
])
def test_pwm_exact_ties_go_towards_zero(u2, expected):
    assert quantise_pwm(u2, 0.5) == expected


@pytest.mark.parametrize("u2, step, max_pct, expected", [
    (1.0, 5, 50, 5),             # 1 N / (0.343 * 5) = 0.58 levels -> 1 level of 5 %
    (100.0, 5, 50, 50),          # clamps at max_pct
    (-100.0, 5, 50, -50),
    (0.9, 1, 100, 3),            # 0.9 / 0.343 = 2.62 -> 3 %
    (-0.9, 1, 100, -3),
    (math.inf, 20, 60, 60),
    (-math.inf, 20, 60, -60),
])
def test_pwm_other_steps_and_ranges(u2, step, max_pct, expected):
    assert quantise_pwm(u2, A2, step, max_pct) == expected


# --- properties -------------------------------------------------------------
#
# "No other level is strictly closer" is checked in exact rational
# arithmetic on the levels unit * k (unit = alpha2 * step as a float, the
# quantiser's own level spacing).  The quantiser decides in floating
# point, so within a few ulps of an exact tie it may pick either
# neighbour; the slack below is 8 ulps of the largest magnitude involved,
# which is float rounding and nothing else.

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


def _slack(*mags: float) -> Fraction:
    return Fraction(8 * math.ulp(max(abs(m) for m in mags) or 1.0))


@settings(max_examples=400, deadline=None)
@given(u2=finite,
       alpha2=st.floats(min_value=1e-3, max_value=10.0),
       step_and_n=st.tuples(st.sampled_from([1, 2, 5, 10, 20, 25]), st.integers(1, 20)))
def test_pwm_property_nearest_multiple_within_range(u2, alpha2, step_and_n):
    step, n = step_and_n
    max_pct = step * n
    if max_pct > 100:
        max_pct = step * (100 // step)
        n = max_pct // step
    r = quantise_pwm(u2, alpha2, step, max_pct)
    assert isinstance(r, int)
    assert r % step == 0
    assert -max_pct <= r <= max_pct
    unit = Fraction(alpha2 * step)
    x = Fraction(u2)
    dist = {k: abs(x - unit * k) for k in range(-n, n + 1)}
    chosen = dist[r // step]
    best = min(dist.values())
    assert chosen <= best + _slack(u2, float(unit) * n), (u2, alpha2, step, max_pct, r)


@settings(max_examples=300, deadline=None)
@given(u=finite, v=finite)
def test_pwm_property_odd_and_monotone(u, v):
    assert quantise_pwm(-u, A2) == -quantise_pwm(u, A2)
    lo, hi = sorted((u, v))
    assert quantise_pwm(lo, A2) <= quantise_pwm(hi, A2)


@settings(max_examples=400, deadline=None)
@given(u1=st.floats(allow_nan=False, allow_infinity=False, min_value=-1.0, max_value=1.0),
       alpha1=st.floats(min_value=1e-7, max_value=1.0))
def test_ballast_property_nearest_of_three_levels(u1, alpha1):
    r = quantise_ballast(u1, alpha1)
    assert r in (-1, 0, 1)
    a, x = Fraction(alpha1), Fraction(u1)
    dist = {k: abs(x - a * k) for k in (-1, 0, 1)}
    assert dist[r] <= min(dist.values()) + _slack(u1, alpha1)
    assert quantise_ballast(-u1, alpha1) == -r


@settings(max_examples=200, deadline=None)
@given(u=finite, v=finite)           # |u| <= 1e6 kg/s; huge and infinite demands have their own table test
def test_ballast_property_monotone(u, v):
    lo, hi = sorted((u, v))
    assert quantise_ballast(lo, A1) <= quantise_ballast(hi, A1)
