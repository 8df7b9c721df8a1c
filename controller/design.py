"""The continuous design objects of the paper's section 4, as data.

Everything here is a transfer function in the Laplace variable ``s``,
stored as numerator and denominator coefficients in descending powers
(scipy.signal's convention).  Nothing in this module does I/O.

Units: depth error in m, forces in N, ballast flow in kg/s, time in s.
Force and depth are positive down.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy import signal

ALLOCATIONS = ("complementary", "thrusters-only")


@dataclass(frozen=True)
class TF:
    """A continuous transfer function num(s)/den(s).

    ``zpk`` optionally holds the same function in factored form (zeros,
    poles, gain).  Where the design knows it, it is given: roots found from
    a polynomial with a double pole are only accurate to sqrt(eps).
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    zpk: tuple[tuple[float, ...], tuple[float, ...], float] | None = None

    @classmethod
    def from_zpk(cls, zeros, poles, gain) -> "TF":
        num, den = signal.zpk2tf(zeros, poles, gain)
        return cls(tuple(np.atleast_1d(num).tolist()), tuple(np.atleast_1d(den).tolist()),
                   (tuple(zeros), tuple(poles), float(gain)))

    def __mul__(self, other: "TF") -> "TF":
        return TF(tuple(np.polymul(self.num, other.num)), tuple(np.polymul(self.den, other.den)))

    def __add__(self, other: "TF") -> "TF":
        num = np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den))
        return TF(tuple(num), tuple(np.polymul(self.den, other.den)))

    def freq(self, w_rad_s: np.ndarray) -> np.ndarray:
        """Complex frequency response at the angular frequencies given."""
        _, h = signal.freqs(self.num, self.den, worN=np.asarray(w_rad_s, dtype=float))
        return h

    @property
    def is_zero(self) -> bool:
        return not np.any(np.asarray(self.num))


@dataclass(frozen=True)
class ControllerParams:
    """Parameters of the complementary controller (paper Table 1 and eqs. 26-30).

    ``force_limit_n`` is the saturation of the anti-windup PI (Fig. 5).
    ``None`` means: take it from the actuators' force authority, that is
    the thrusters' full force plus the steady force the ballast model can
    hold (alpha1 * g / k), or the thrusters alone when they take all of
    the force.
    """

    g_m_s2: float = 9.81
    k_tank_1_s: float = 8e-3
    tau_f_s: float = 80.8725
    k_pi: float = 0.1201          # N per (m s): the PI gain K_PI of Table 1
    tau_pi_s: float = 30.0
    aw_pole_1_s: float = 0.3      # the pole of A(s) and B(s), eq. (26)
    alpha1_kg_s: float = 1e-4     # ballast flow per command unit, eq. (29)
    alpha2_n: float = 0.343       # thrust per PWM percent, eq. (30)
    pwm_step_pct: int = 10
    pwm_max_pct: int = 100
    force_limit_n: float | None = None
    rate_hz: float = 10.0
    allocation: str = "complementary"

    @property
    def thruster_force_max_n(self) -> float:
        return self.alpha2_n * self.pwm_max_pct

    @property
    def ballast_force_max_n(self) -> float:
        """Steady force the paper's leaky tank can hold at full flow."""
        return self.alpha1_kg_s * self.g_m_s2 / self.k_tank_1_s

    @property
    def effective_force_limit_n(self) -> float:
        if self.force_limit_n is not None:
            return float(self.force_limit_n)
        if self.allocation == "thrusters-only":
            return self.thruster_force_max_n
        return self.thruster_force_max_n + self.ballast_force_max_n

    def with_(self, **changes) -> "ControllerParams":
        return replace(self, **changes)


@dataclass(frozen=True)
class Design:
    """The design objects of section 4 for one parameter set."""

    params: ControllerParams
    C1: TF   # ballast flow (kg/s) -> force (N)
    C2: TF   # thruster force -> force
    P1: TF   # force command -> ballast flow command
    P2: TF   # force command -> thruster force command
    PI: TF   # depth error -> force command, eq. (23)
    A: TF    # anti-windup forward part, eq. (26)
    B: TF    # anti-windup feedback part, eq. (26)


class ComplementaryError(ValueError):
    """The weights do not satisfy C1 P1 + C2 P2 = 1."""


def design(params: ControllerParams) -> Design:
    p = params
    if p.allocation not in ALLOCATIONS:
        raise ValueError(f"allocation {p.allocation!r} is not one of {ALLOCATIONS}")
    tau, k, g = p.tau_f_s, p.k_tank_1_s, p.g_m_s2
    C1 = TF.from_zpk((), (-k,), g)
    C2 = TF.from_zpk((), (), 1.0)
    pf = -1.0 / tau                                             # double pole of the split
    if p.allocation == "complementary":
        P2 = TF.from_zpk((0.0, 0.0), (pf, pf), 1.0)             # eq. (24)
        P1 = TF.from_zpk((-0.5 / tau, -k), (pf, pf), 2.0 / (g * tau))  # eq. (25)
    else:
        P2 = TF.from_zpk((), (), 1.0)
        P1 = TF.from_zpk((), (), 0.0)
    K, tpi, a = p.k_pi, p.tau_pi_s, p.aw_pole_1_s
    PI = TF.from_zpk((-1.0 / tpi,), (0.0,), K * tpi)            # eq. (23)
    A = TF.from_zpk((-1.0 / tpi,), (-a,), K * tpi)              # eq. (26)
    B = TF.from_zpk((), (-a,), a)
    return Design(p, C1, C2, P1, P2, PI, A, B)


def default_grid(params: ControllerParams, n: int = 400) -> np.ndarray:
    """Angular frequencies from well below the split to the Nyquist frequency."""
    w_lo = 1e-3 / params.tau_f_s
    w_hi = np.pi * params.rate_hz
    return np.logspace(np.log10(w_lo), np.log10(w_hi), n)


def complementary_residual(d: Design, w_rad_s: np.ndarray | None = None) -> tuple[float, float]:
    """Largest |C1 P1 + C2 P2 - 1| over the grid, and the frequency where it is."""
    w = default_grid(d.params) if w_rad_s is None else np.asarray(w_rad_s, dtype=float)
    total = d.C1.freq(w) * d.P1.freq(w) + d.C2.freq(w) * d.P2.freq(w)
    err = np.abs(total - 1.0)
    i = int(np.argmax(err))
    return float(err[i]), float(w[i])


def check_complementary(d: Design, w_rad_s: np.ndarray | None = None, tol: float = 1e-9) -> float:
    """Refuse a design whose weights are not complementary; return the residual."""
    res, w_at = complementary_residual(d, w_rad_s)
    if not res <= tol:
        raise ComplementaryError(
            f"complementary condition C1*P1 + C2*P2 = 1 fails: |C1 P1 + C2 P2 - 1| reaches "
            f"{res:.3g} at w = {w_at:.4g} rad/s (tolerance {tol:g})"
        )
    return res


# --- discretisation ---------------------------------------------------------

@dataclass(frozen=True)
class Section:
    """First-order discrete section (b0 + b1 z^-1) / (1 + a1 z^-1)."""

    b0: float
    b1: float
    a1: float


@dataclass(frozen=True)
class DiscreteFilter:
    """A cascade of first-order sections: well conditioned even with poles near z = 1."""

    sections: tuple[Section, ...]

    def freq(self, w_rad_s: np.ndarray, fs_hz: float) -> np.ndarray:
        zinv = np.exp(-1j * np.asarray(w_rad_s, dtype=float) / fs_hz)
        h = np.ones_like(zinv)
        for s in self.sections:
            h = h * (s.b0 + s.b1 * zinv) / (1.0 + s.a1 * zinv)
        return h

    def as_sos(self) -> np.ndarray:
        """The same filter in scipy's second-order-section layout (one row per section)."""
        return np.array([[s.b0, s.b1, 0.0, 1.0, s.a1, 0.0] for s in self.sections]) \
            if self.sections else np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def discretise(tf: TF, fs_hz: float) -> DiscreteFilter:
    """Tustin (bilinear) discretisation with scipy, as first-order sections.

    Each real pole is paired with its nearest zero (zeros at infinity map
    to z = -1 under Tustin, so the counts match).  All the design's poles
    are real; a complex pole is refused rather than mishandled.
    """
    if tf.is_zero:
        return DiscreteFilter((Section(0.0, 0.0, 0.0),))
    if tf.zpk is not None:
        z, p, k = (np.asarray(tf.zpk[0], float), np.asarray(tf.zpk[1], float), tf.zpk[2])
    else:
        z, p, k = signal.tf2zpk(tf.num, tf.den)
    zd, pd, kd = signal.bilinear_zpk(z, p, k, fs_hz)
    if np.any(np.abs(np.imag(pd)) > 0) or np.any(np.abs(np.imag(zd)) > 0):
        raise ValueError("discretise() handles real poles and zeros only")
    zeros = sorted(np.real(zd).tolist())
    poles = sorted(np.real(pd).tolist())
    if len(poles) == 0:
        return DiscreteFilter((Section(float(np.real(kd)), 0.0, 0.0),))
    sections = []
    gain = float(np.real(kd))
    for i, pole in enumerate(poles):
        j = min(range(len(zeros)), key=lambda j: abs(zeros[j] - pole))
        zero = zeros.pop(j)
        b0 = gain if i == 0 else 1.0
        sections.append(Section(b0, -zero * b0, -pole))
    return DiscreteFilter(tuple(sections))


@dataclass(frozen=True)
class DiscreteDesign:
    design: Design
    fs_hz: float
    A: DiscreteFilter
    B: DiscreteFilter
    P1: DiscreteFilter
    P2: DiscreteFilter
    complementary_residual: float = field(default=0.0)


RATE_RANGE_HZ = (1.0, 1000.0)


def make_discrete(params: ControllerParams, tol: float = 1e-9) -> DiscreteDesign:
    """Design, check the complementary condition, and discretise at params.rate_hz."""
    lo, hi = RATE_RANGE_HZ
    if not lo <= params.rate_hz <= hi:
        raise ValueError(f"control rate {params.rate_hz} Hz is outside [{lo:g}, {hi:g}] Hz")
    d = design(params)
    res = check_complementary(d, tol=tol)
    fs = params.rate_hz
    A, B = discretise(d.A, fs), discretise(d.B, fs)
    if len(A.sections) != 1 or len(B.sections) != 1:
        raise ValueError("A(s) and B(s) must be first order (eq. 26)")
    if not B.sections[0].b0 < 1.0:
        raise ValueError("B's direct feedthrough must be below 1 for the loop to be solvable")
    return DiscreteDesign(d, fs, A, B, discretise(d.P1, fs), discretise(d.P2, fs), res)


def sections_of(seq: Sequence[Section]) -> list[list[float]]:
    return [[s.b0, s.b1, s.a1] for s in seq]
