"""The actuator quantisers of the options: the thrusters' (nearest or sigma-delta) and the ballast's.

The paper's quantisers (eqs. 31-32, controller/quantise.py) are memoryless:
a thrust demand under half a PWM step (1.7 N) is rounded to nothing, for
ever, and a ballast flow demand under alpha1/2 likewise.  The sigma-delta
ones keep what they did not deliver and deliver it later.

Both PWM quantisers have ``step(u2_n) -> pwm``, ``reset()``, ``e`` (the
thrust owed, N: always 0 for the memoryless one) and ``take_over(old)``,
which carries what an old quantiser remembered into a retuned one; the
ballast quantiser has ``take_over`` too.

NearestPWM
    Eq. (32) as a part, for ``pwm_quantiser = "nearest"``.

SigmaDeltaPWM
    First-order error feedback:  v = u + e;  pwm = Q(v);  e <- lam (v - alpha2 pwm).
    Without leak (lam = 1) the sum of (demand - applied) over any run is
    e_end - e_start, bounded by half a step: the time-averaged thrust
    follows any demand inside the range, however small.  With a leak
    (lam = exp(-T/leak_s)) a constant demand below alpha2 step T/(2 leak_s)
    is never delivered (a dead zone some 1/(2 leak_s rate) of the paper's)
    and one above it is delivered on average to within that same amount:
    an option for when lone pulses cost more than a tiny force error.
    The error is clamped to half a step so a saturated demand cannot wind it up.

BallastQuantiser
    The ternary valve/pump command {-1, 0, +1} with, optionally, error
    feedback through the tank model and minimum on and off times.  It owns
    the model C1/g (tank mass per unit flow, leaky or integrating,
    discretised exactly for a held input, clamped to the tank limits) run
    on the *applied* flow: m, the water the tank holds as far as the
    controller knows.  ``force_n`` is g m averaged over the coming tick:
    what the applied allocation subtracts.  The target m_d is given by the
    caller each tick: the water the paper's unquantised ballast would hold,
    C1 P1 u_c / g, clamped to the tank limits (computed from u_c directly,
    not by integrating a clamped flow, which would lose it for good once a
    limit is hit).
    mode "nearest": eq. (31) on u1, then the dwell times.
    mode "sigma-delta": the command that brings m nearest to m_d at the end
    of the tick, with hysteresis when the dwell times are set (a pulse is
    started when the mass error reaches half of a minimum-on pulse, so the
    pulse straddles the target); never eject from an empty tank nor inject
    into a full one.
    Dwell: a command once given is held for at least min_on_s (inject or
    eject) or min_off_s (stop), rounded up to whole ticks; reaching a tank
    limit stops the valve at once (there is nothing left to move).

Plain floats; each step allocates nothing.
"""
from __future__ import annotations

import math

from ..quantise import quantise_ballast, quantise_pwm


class NearestPWM:
    """Eq. (32): the nearest PWM level, no memory."""

    e = 0.0                                # nothing is owed

    def __init__(self, alpha2_n: float, step_pct: int = 10, max_pct: int = 100):
        self.alpha2 = alpha2_n
        self.step_pct = step_pct
        self.max_pct = max_pct

    def reset(self) -> None:
        pass

    def take_over(self, old) -> None:
        pass

    def step(self, u2_n: float) -> int:
        return quantise_pwm(u2_n, self.alpha2, self.step_pct, self.max_pct)


class SigmaDeltaPWM:
    """First-order error feedback on the PWM command (``pwm_quantiser = "sigma-delta"``)."""

    def __init__(self, alpha2_n: float, step_pct: int = 10, max_pct: int = 100, leak_s: float = 0.0,
                 rate_hz: float = 10.0):
        self.alpha2 = alpha2_n
        self.step_pct = step_pct
        self.max_pct = max_pct
        self.half_step_n = 0.5 * alpha2_n * step_pct
        self.lam = math.exp(-1.0 / (leak_s * rate_hz)) if leak_s > 0.0 else 1.0
        self.e = 0.0

    def reset(self) -> None:
        self.e = 0.0

    def take_over(self, old) -> None:
        """Keep what the old quantiser owed, within this one's half step."""
        self.e = max(-self.half_step_n, min(self.half_step_n, old.e))

    def step(self, u2_n: float) -> int:
        v = u2_n + self.e
        pwm = quantise_pwm(v, self.alpha2, self.step_pct, self.max_pct)
        e = v - self.alpha2 * pwm
        h = self.half_step_n
        if e > h:
            e = h
        elif e < -h:
            e = -h
        self.e = self.lam * e
        return pwm


class BallastQuantiser:
    """The valve/pump command through the tank model, with dwell times (see the module's doc)."""

    def __init__(self, alpha1_kg_s: float, rate_hz: float, mode: str = "nearest", min_on_s: float = 0.0,
                 min_off_s: float = 0.0, k_model_1_s: float = 8e-3, tank_min_kg: float = 0.0,
                 tank_max_kg: float = 0.35, tank_initial_kg: float = 0.0, g_m_s2: float = 9.81):
        if mode not in ("nearest", "sigma-delta"):
            raise ValueError(f"ballast quantiser mode {mode!r} is not 'nearest' or 'sigma-delta'")
        T = 1.0 / rate_hz
        self.alpha1 = alpha1_kg_s
        self.sigma_delta = mode == "sigma-delta"
        # Exact (zero-order hold) discretisation of m' = -k m + u: m+ = phi m + gam u.
        self.phi = math.exp(-k_model_1_s * T)
        self.gam = (1.0 - self.phi) / k_model_1_s if k_model_1_s > 0.0 else T
        self.q = self.gam * alpha1_kg_s                    # mass moved by one tick of flow
        self.n_on = max(1, math.ceil(min_on_s * rate_hz - 1e-9))
        self.n_off = max(1, math.ceil(min_off_s * rate_hz - 1e-9))
        # a pulse starts when the error reaches half of the smallest pulse the dwell allows, net of
        # the leak over it (inject gains q - (1 - phi) m per tick, eject loses q + (1 - phi) m), so
        # the mass swings symmetrically about the target
        self.h_start = 0.5 * self.q * self.n_on if self.n_on > 1 else 0.5 * self.q
        self.h_leak = 0.5 * (1.0 - self.phi) * self.n_on if self.n_on > 1 else 0.0
        self.lo, self.hi = tank_min_kg, tank_max_kg
        self.g = g_m_s2
        self.m0 = tank_initial_kg
        self.reset()

    def reset(self, tank_kg: float | None = None) -> None:
        m0 = self.m0 if tank_kg is None else tank_kg
        self.m = m0                 # tank water the controller believes is there (applied flow)
        self.md = m0                # tank water the unquantised demand would hold
        self.cmd = 0
        self.age = self.n_off       # at rest long enough: free to act on the first tick
        self.force_n = self.g * m0

    def take_over(self, old: "BallastQuantiser") -> None:
        """Keep what the old quantiser knew of the tank (within this one's limits) and its command."""
        self.m = min(max(old.m, self.lo), self.hi)
        self.md = min(max(old.md, self.lo), self.hi)
        self.cmd, self.age, self.force_n = old.cmd, old.age, old.force_n

    def step(self, u1_kg_s: float, target_kg: float = 0.0) -> int:
        """u1: the flow demand (mode "nearest"); target_kg: the water wanted (mode "sigma-delta")."""
        phi, lo, hi = self.phi, self.lo, self.hi
        md = target_kg
        if md < lo:
            md = lo
        elif md > hi:
            md = hi
        self.md = md
        m, c = self.m, self.cmd
        if self.sigma_delta:
            d = md - phi * m                               # error if nothing flows this tick
            if c == 0:
                hl = self.h_leak * m
                want = 1 if d > self.h_start - hl else (-1 if d < -self.h_start - hl else 0)
            elif self.n_on > 1:
                # past the minimum pulse: carry on until the error is as far past the target as
                # it was before it (symmetric band), stop there
                hl = self.h_leak * m
                want = c if (d + (self.h_start - hl if c > 0 else -self.h_start - hl)) * c > 0.0 else 0
            else:
                want = c if d * c > 0.5 * self.q else 0    # stop when one more tick would overshoot more
            if (want > 0 and m >= hi) or (want < 0 and m <= lo):
                want = 0
        else:
            want = quantise_ballast(u1_kg_s, self.alpha1)
        if want != c:
            at_limit = (c > 0 and m >= hi) or (c < 0 and m <= lo)
            if self.age < (self.n_off if c == 0 else self.n_on) and not at_limit:
                want = c                                   # dwell: hold the current command
        if want != c:
            self.cmd = want
            self.age = 1
        else:
            self.age += 1
        m_next = phi * m + self.gam * self.alpha1 * want
        if m_next < lo:
            m_next = lo
        elif m_next > hi:
            m_next = hi
        self.force_n = 0.5 * self.g * (m + m_next)         # mean ballast force over the coming tick
        self.m = m_next
        return want
