"""The continuous design objects of the paper's section 4, as data.

Everything here is a transfer function in the Laplace variable ``s``,
stored as numerator and denominator coefficients in descending powers
(scipy.signal's convention).  Nothing in this module does I/O.

What a controller needs at construction (the design, the complementary
check, the Tustin discretisation) is plain Python floats, in closed form:
this module imports neither numpy nor scipy, so a daemon that builds a
controller loads neither for it.  numpy is imported inside the functions
that only analysis uses (frequency responses on arrays, TF products and
sums, ``as_sos``), scipy only to factor a TF given without its zeros and
poles.  tests/controller/test_design.py checks the closed forms against scipy.signal.

Units: depth error in m, forces in N, ballast flow in kg/s, time in s.
Force and depth are positive down.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

from .options import declared, option

RATE_RANGE_HZ = (1.0, 1000.0)    # the control rates a design is made for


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
        """num = gain * prod(s - z), den = prod(s - p): scipy.signal.zpk2tf for real roots, in floats."""
        zeros, poles = tuple(float(z) for z in zeros), tuple(float(p) for p in poles)
        gain = float(gain)
        num = tuple(gain * c for c in _poly(zeros))
        return cls(num, _poly(poles), (zeros, poles, gain))

    def __mul__(self, other: "TF") -> "TF":
        import numpy as np
        return TF(tuple(np.polymul(self.num, other.num)), tuple(np.polymul(self.den, other.den)))

    def __add__(self, other: "TF") -> "TF":
        import numpy as np
        num = np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den))
        return TF(tuple(num), tuple(np.polymul(self.den, other.den)))

    def freq(self, w_rad_s):
        """Complex frequency response at the angular frequencies given (an array, as scipy.signal.freqs)."""
        import numpy as np
        s = 1j * np.atleast_1d(np.asarray(w_rad_s, dtype=float))
        return _horner(self.num, s, np.zeros_like(s)) / _horner(self.den, s, np.zeros_like(s))

    def freq_list(self, w_rad_s: Sequence[float]) -> list[complex]:
        """The same response as ``freq``, in plain complex floats (no numpy: the load-time check)."""
        num, den = self.num, self.den
        return [_horner(num, 1j * w, 0j) / _horner(den, 1j * w, 0j) for w in w_rad_s]

    @property
    def is_zero(self) -> bool:
        return not any(c != 0.0 for c in self.num)


def _poly(roots: Sequence[float]) -> tuple[float, ...]:
    """Coefficients (descending powers) of prod(s - r): numpy.poly's convolution, term by term."""
    a = [1.0]
    for r in roots:
        # a * (s - r): the same products and sums numpy.convolve forms, so the same floats
        a = [a[0]] + [a[i] + a[i - 1] * -r for i in range(1, len(a))] + [a[-1] * -r]
    return tuple(a)


def _horner(coef, s, y):
    """Polynomial (descending coefficients) at s by Horner's rule from y = 0: scipy.signal.freqs's polyval."""
    for c in coef:
        y = y * s + c
    return y


@dataclass(frozen=True)
class ControllerParams:
    """Parameters of the complementary controller (paper Table 1 and eqs. 26-30) and its options.

    ``force_limit_n`` is the saturation of the anti-windup PI (Fig. 5).
    ``None`` means: take it from the actuators' force authority, that is
    the thrusters' full force plus the steady force the ballast model can
    hold (alpha1 * g / k for the leaky tank, g * (tank_max - tank_min) for
    the integrating one), or the thrusters alone when they take all of
    the force.

    Each field is declared once, with ``option``: default, doc, allowed
    values, config section, and (``paper=``) the values that leave the
    paper's controller as it is.  The defaults are the paper's controller,
    exactly.  The checks (``check_options``), ``is_paper`` and the config
    keys of ``[controller]`` and ``[actuators]`` (bridge/common/config.py) are made
    from these declarations (``OPTIONS``).  What each option beyond the
    paper does is said by the part that implements it (controller/parts/).
    """

    # --- the paper's design, Table 1 ------------------------------------------------------
    g_m_s2: float = option(9.81, "gravity in the design (Table 1)", min=9.0, max=10.0)
    k_tank_1_s: float = option(8e-3, "inverse time constant of the tank model C1 (Table 1)", min=1e-5, max=1.0)
    tau_f_s: float = option(80.8725, "complementary split time constant (Table 1)", min=0.1, max=1e5)
    k_pi: float = option(0.1201, "PI gain K_PI, N per (m s) (Table 1)", min=1e-6, max=1e3)
    tau_pi_s: float = option(30.0, "PI zero time constant (Table 1)", min=0.01, max=1e5)
    aw_pole_1_s: float = option(0.3, "pole of A(s) and B(s), eq. (26)", min=1e-3, max=100.0)
    alpha1_kg_s: float = option(1e-4, "ballast flow per command unit, eq. (29)", section="actuators",
                                min=1e-7, max=1.0)
    alpha2_n: float = option(0.343, "thrust per PWM percent, eq. (30)", section="actuators", min=1e-4, max=100.0)
    pwm_step_pct: int = option(10, "PWM quantisation step, percent, eq. (32)", section="actuators", min=1, max=100)
    pwm_max_pct: int = option(100, "PWM command at full thrust, percent (a multiple of pwm_step_pct)",
                              section="actuators", min=1, max=100)
    force_limit_n: float | None = option(None, "PI saturation; omitted or \"auto\": the actuators' force authority",
                                         min=0.01, max=1e4)
    rate_hz: float = option(10.0, "control rate", min=RATE_RANGE_HZ[0], max=RATE_RANGE_HZ[1])
    allocation: str = option(
        "complementary", "complementary: the paper's split; thrusters-only: P1 = 0, P2 = 1; applied: the "
        "thrusters take u_c minus what the applied ballast makes through C1 (controller/parts/allocation.py)",
        choices=("complementary", "thrusters-only", "applied"), paper=("complementary", "thrusters-only"))
    # --- beyond the paper (defaults: the paper's controller) ---------------------------------
    law: str = option("complementary", "complementary: the paper's PI and split; ardusub: thrusters-only "
                      "ALT_HOLD-style cascade (controller/ardusub.py)",
                      choices=("complementary", "ardusub"), paper=("complementary",))
    pwm_quantiser: str = option("nearest", "nearest: eq. (32); sigma-delta: error feedback, the mean thrust "
                                "follows the demand (controller/parts/quantisers.py)",
                                choices=("nearest", "sigma-delta"), paper=("nearest",))
    pwm_sd_leak_s: float = option(0.0, "sigma-delta memory time constant (0: no leak)", min=0.0, max=1e4)
    ballast_quantiser: str = option("nearest", "nearest: eq. (31); sigma-delta: error feedback through the "
                                    "tank model C1", choices=("nearest", "sigma-delta"), paper=("nearest",))
    ballast_min_on_s: float = option(0.0, "valve/pump minimum on time (0: one tick)", min=0.0, max=3600.0,
                                     paper=(0.0,))
    ballast_min_off_s: float = option(0.0, "valve/pump minimum off time (0: one tick)", min=0.0, max=3600.0,
                                      paper=(0.0,))
    tank_design: str = option("leaky", "C1 = g/(s + k) (eq. 15) or g/s (a tank that holds its water); P1 is "
                              "designed to match", choices=("leaky", "integrating"), paper=("leaky",))
    tank_min_kg: float = option(0.0, "the tank as the controller's model knows it: empty", section="actuators",
                                min=0.0, max=100.0)
    tank_max_kg: float = option(0.35, "... full", section="actuators", min=0.0, max=100.0)
    tank_initial_kg: float = option(0.0, "... the water in it at start", section="actuators", min=0.0, max=100.0)
    feedforward: str = option("none", "model: reference filter with T = M/beta and model feedforward; adaptive: "
                              "M, beta identified online (controller/parts/reference.py)",
                              choices=("none", "model", "adaptive"), paper=("none",))
    model_mass_kg: float = option(66.0, "M = M_I + M_A of the feedforward model (prior if adaptive)",
                                  min=1.0, max=1e4)
    model_damping_n_s_m: float = option(15.8, "beta of the feedforward model (prior if adaptive)",
                                        min=0.01, max=1e4)
    ff_filter_s: float = option(1.0, "second time constant of the reference filter", min=0.01, max=1e3)
    damping_n_s_m: float = option(0.0, "extra damping on the heave-rate error (0: none; "
                                  "controller/parts/damping.py)", min=0.0, max=1e4, paper=(0.0,))
    damping_schedule: str = option(
        "fixed", "match (needs feedforward = adaptive): add the damping that gives the identified vehicle the "
        "design model's M/beta, at least damping_n_s_m", choices=("fixed", "match"), paper=("fixed",),
        needs=("feedforward", ("adaptive",)))
    depth_filter: str = option(
        "none", "model: the loop runs on depth filtered through the heave model and the force applied "
        "(a Kalman filter that also estimates the unknown steady force; controller/parts/depth.py)",
        choices=("none", "model"), paper=("none",))
    depth_filter_force_walk_n: float = option(1e-4, "how fast the depth filter lets the unknown force wander, "
                                              "N/sqrt(s)", min=1e-9, max=100.0)
    depth_delay_s: float = option(
        0.0, "the depth sensor's own delay, s (needs depth_filter = model): the filter runs that far behind and "
        "predicts to now with the forces applied since; the identifier pairs each depth with the force of its "
        "time", min=0.0, max=2.0, paper=(0.0,), needs=("depth_filter", ("model",)))
    pi_schedule: str = option(
        "fixed", "match (needs feedforward = adaptive): slow the PI to the identified vehicle's M/beta "
        "(tau_pi x r, k_pi / r^2, r = (M/beta) / (model M/beta) in [1, 3]; controller/parts/pi_schedule.py)",
        choices=("fixed", "match"), paper=("fixed",), needs=("feedforward", ("adaptive",)))
    preview: str = option(
        "none", "setpoint (needs feedforward = model or adaptive): drive the reference by the planned setpoint "
        "(source = profile or paper) its own lag ahead; a live setpoint has no future and is used as is",
        choices=("none", "setpoint"), paper=("none",), needs=("feedforward", ("model", "adaptive")))
    # ArduSub ALT_HOLD defaults (Sub 4.x, AC_PosControl); SI here, cm inside the law.
    ardusub_pos_p: float = option(3.0, "PSC_POSZ_P, 1/s", min=0.0, max=100.0)
    ardusub_accel_max_m_s2: float = option(1.0, "PILOT_ACCEL_Z (100 cm/s^2)", min=0.0, max=100.0)
    ardusub_speed_max_m_s: float = option(5.0, "PILOT_SPEED_UP/DN (500 cm/s)", min=0.01, max=100.0)
    ardusub_vel_p: float = option(8.0, "PSC_VELZ_P", min=0.0, max=1000.0)
    ardusub_vel_i: float = option(0.0, "PSC_VELZ_I", min=0.0, max=1000.0)
    ardusub_vel_imax: float = option(1000.0, "PSC_VELZ_IMAX, cm/s^2", min=0.0, max=1e5)
    ardusub_vel_filt_hz: float = option(5.0, "PSC_VELZ_FLTE (0: no filter)", min=0.0, max=1000.0)
    ardusub_acc_p: float = option(0.5, "PSC_ACCZ_P", min=0.0, max=100.0)
    ardusub_acc_i: float = option(0.1, "PSC_ACCZ_I", min=0.0, max=100.0)
    ardusub_acc_d: float = option(0.0, "PSC_ACCZ_D", min=0.0, max=100.0)
    ardusub_acc_imax: float = option(100.0, "PSC_ACCZ_IMAX (raised to 500 to overpower hover)", min=0.0, max=1e4)
    ardusub_acc_filt_hz: float = option(20.0, "PSC_ACCZ_FLTE (0: no filter)", min=0.0, max=1000.0)
    ardusub_thr_filt_hz: float = option(2.0, "throttle low-pass (POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ)",
                                        min=0.0, max=1000.0)
    estimator_noise_m: float = option(0.002, "depth noise the heave-rate Kalman filter assumes", min=1e-6, max=10.0)
    estimator_jerk_m_s3: float = option(0.5, "white-jerk intensity of the Kalman filter's model, "
                                        "m/s^3/sqrt(Hz)", min=1e-6, max=1e3)

    @property
    def thruster_force_max_n(self) -> float:
        return self.alpha2_n * self.pwm_max_pct

    @property
    def ballast_force_max_n(self) -> float:
        """Steady force the tank model can hold: at full flow (leaky, the paper) or full (integrating)."""
        if self.tank_design == "integrating":
            return self.g_m_s2 * (self.tank_max_kg - self.tank_min_kg)
        return self.alpha1_kg_s * self.g_m_s2 / self.k_tank_1_s

    @property
    def is_paper(self) -> bool:
        """True when every option beyond the paper is at a paper value (the paper's controller)."""
        for o in _SELECTING:
            if getattr(self, o.name) not in o.paper:
                return False
        return True

    @property
    def effective_force_limit_n(self) -> float:
        if self.force_limit_n is not None:
            return float(self.force_limit_n)
        if self.allocation == "thrusters-only" or self.law == "ardusub":
            return self.thruster_force_max_n
        return self.thruster_force_max_n + self.ballast_force_max_n

    def with_(self, **changes) -> "ControllerParams":
        return replace(self, **changes)


OPTIONS = declared(ControllerParams)          # every parameter, in field order
OPTION = {o.name: o for o in OPTIONS}
_SELECTING = tuple(o for o in OPTIONS if o.paper is not None)
ALLOCATIONS = OPTION["allocation"].choices     # the MAVLink parameter CTL_ALLOC is an index into these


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


def check_options(p: ControllerParams) -> None:
    """Refuse a value its declaration does not allow, or an option without the option it needs."""
    for o in OPTIONS:
        v = getattr(p, o.name)
        why = o.problem(v)
        if why is not None:
            raise ValueError(f"{o.name} = {v!r} {why}")
    for o in OPTIONS:
        if o.needs is not None and getattr(p, o.name) != o.default:
            other, allowed = o.needs
            if getattr(p, other) not in allowed:
                raise ValueError(f"{o.name} = {getattr(p, o.name)!r} needs {other} = "
                                 + " or ".join(repr(a) for a in allowed))
    if not p.tank_min_kg <= p.tank_initial_kg <= p.tank_max_kg or not p.tank_min_kg < p.tank_max_kg:
        raise ValueError(f"tank limits: need tank_min_kg ({p.tank_min_kg}) <= tank_initial_kg "
                         f"({p.tank_initial_kg}) <= tank_max_kg ({p.tank_max_kg}), min < max")


def split_weights(tau_f_s: float, k_tank_1_s: float, g_m_s2: float, tank_design: str = "leaky"):
    """C1, P1, P2 of the complementary split, for the leaky tank (the paper) or an integrating one.

    P2 = (tau s/(1 + tau s))^2 (eq. 24) in both cases; P1 follows from
    C1 P1 + C2 P2 = 1, i.e. C1 P1 = (2 tau s + 1)/(1 + tau s)^2, the same
    low-pass whatever the tank:

    * leaky, C1 = g/(s + k):  P1 = (2 tau s + 1)(s + k) / (g (1 + tau s)^2)   (eq. 25)
    * integrating, C1 = g/s:  P1 = (2 tau s + 1) s / (g (1 + tau s)^2)

    (the leaky formula with k = 0).  The integrating P1 has a zero at the
    origin: a constant force command asks for no flow once the tank holds it,
    where the leaky one keeps asking for k m to replace the leak.
    """
    tau, g = tau_f_s, g_m_s2
    k = 0.0 if tank_design == "integrating" else k_tank_1_s
    pf = -1.0 / tau                                             # double pole of the split
    C1 = TF.from_zpk((), (-k,), g)
    P2 = TF.from_zpk((0.0, 0.0), (pf, pf), 1.0)                 # eq. (24)
    P1 = TF.from_zpk((-0.5 / tau, -k), (pf, pf), 2.0 / (g * tau))  # eq. (25), k = 0 if integrating
    return C1, P1, P2


def design(params: ControllerParams) -> Design:
    p = params
    check_options(p)
    tau, k, g = p.tau_f_s, p.k_tank_1_s, p.g_m_s2
    C1, P1, P2 = split_weights(tau, k, g, p.tank_design)
    C2 = TF.from_zpk((), (), 1.0)
    if p.allocation == "thrusters-only":                      # "applied" keeps the paper's P1 and P2
        P2 = TF.from_zpk((), (), 1.0)
        P1 = TF.from_zpk((), (), 0.0)
    K, tpi, a = p.k_pi, p.tau_pi_s, p.aw_pole_1_s
    PI = TF.from_zpk((-1.0 / tpi,), (0.0,), K * tpi)            # eq. (23)
    A = TF.from_zpk((-1.0 / tpi,), (-a,), K * tpi)              # eq. (26)
    B = TF.from_zpk((), (-a,), a)
    return Design(p, C1, C2, P1, P2, PI, A, B)


def _log_grid(params: ControllerParams, n: int = 400) -> list[float]:
    """n angular frequencies, evenly spaced in log, from well below the split to the Nyquist frequency."""
    lo = math.log10(1e-3 / params.tau_f_s)
    hi = math.log10(math.pi * params.rate_hz)
    if n == 1:
        return [10.0 ** lo]
    step = (hi - lo) / (n - 1)
    return [10.0 ** (lo + i * step) for i in range(n - 1)] + [10.0 ** hi]


def default_grid(params: ControllerParams, n: int = 400):
    """Angular frequencies from well below the split to the Nyquist frequency (an array)."""
    import numpy as np
    return np.array(_log_grid(params, n))


def complementary_residual(d: Design, w_rad_s=None) -> tuple[float, float]:
    """Largest |C1 P1 + C2 P2 - 1| over the grid, and the frequency where it is.

    Plain floats (it runs at every controller's construction); ``w_rad_s``
    may be any sequence of angular frequencies, default ``default_grid``.
    """
    w = _log_grid(d.params) if w_rad_s is None else [float(x) for x in w_rad_s]
    c1, p1, c2, p2 = (d.C1.freq_list(w), d.P1.freq_list(w), d.C2.freq_list(w), d.P2.freq_list(w))
    worst, i_worst = -1.0, 0
    for i in range(len(w)):
        err = abs(c1[i] * p1[i] + c2[i] * p2[i] - 1.0)
        if err > worst or err != err:            # the first largest, as numpy.argmax; NaN wins
            worst, i_worst = err, i
            if err != err:
                break
    return float(worst), float(w[i_worst])


def check_complementary(d: Design, w_rad_s=None, tol: float = 1e-9) -> float:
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
class FilterSection:
    """First-order discrete section (b0 + b1 z^-1) / (1 + a1 z^-1)."""

    b0: float
    b1: float
    a1: float


@dataclass(frozen=True)
class DiscreteFilter:
    """A cascade of first-order sections: well conditioned even with poles near z = 1."""

    sections: tuple[FilterSection, ...]

    def freq(self, w_rad_s, fs_hz: float):
        import numpy as np
        zinv = np.exp(-1j * np.asarray(w_rad_s, dtype=float) / fs_hz)
        h = np.ones_like(zinv)
        for s in self.sections:
            h = h * (s.b0 + s.b1 * zinv) / (1.0 + s.a1 * zinv)
        return h

    def as_sos(self):
        """The same filter in scipy's second-order-section layout (one row per section)."""
        import numpy as np
        return np.array([[s.b0, s.b1, 0.0, 1.0, s.a1, 0.0] for s in self.sections]) \
            if self.sections else np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def bilinear_zpk(zeros: Sequence[float], poles: Sequence[float], gain: float,
                 fs_hz: float) -> tuple[list[float], list[float], float]:
    """Tustin of real zeros, poles and gain, s = 2 fs (z - 1)/(z + 1): scipy.signal.bilinear_zpk in floats.

    Each root r maps to (2 fs + r)/(2 fs - r), the zeros at infinity (one
    for each pole beyond the zeros) to z = -1, and the gain becomes
    k prod(2 fs - z) / prod(2 fs - p), so that the response at s = 0 and at
    z = 1 agree.  The same operations in the same order as scipy, so the
    same floats (tests/controller/test_design.py compares them).
    """
    fs = float(fs_hz)
    if not fs > 0.0 or math.isinf(fs):
        raise ValueError(f"sampling frequency {fs_hz!r} must be a positive number")
    degree = len(poles) - len(zeros)
    if degree < 0:
        raise ValueError("improper transfer function: more zeros than poles")
    fs2 = 2.0 * fs
    zd = [(fs2 + z) / (fs2 - z) for z in zeros] + [-1.0] * degree
    pd = [(fs2 + p) / (fs2 - p) for p in poles]
    return zd, pd, gain * (math.prod(fs2 - z for z in zeros) / math.prod(fs2 - p for p in poles))


def discretise(tf: TF, fs_hz: float) -> DiscreteFilter:
    """Tustin (bilinear) discretisation, as first-order sections, in closed form.

    Each real pole is paired with its nearest zero (zeros at infinity map
    to z = -1 under Tustin, so the counts match).  All the design's poles
    are real; a complex pole is refused rather than mishandled.  A TF built
    from zeros and poles (all of the design's) is discretised in plain
    floats; one given only as polynomials is factored by scipy first.
    """
    if tf.is_zero:
        return DiscreteFilter((FilterSection(0.0, 0.0, 0.0),))
    if tf.zpk is not None:
        z, p, k = tf.zpk
    else:
        z, p, k = _roots_of(tf)
    zd, pd, kd = bilinear_zpk(z, p, k, fs_hz)
    zeros = sorted(zd)
    poles = sorted(pd)
    if len(poles) == 0:
        return DiscreteFilter((FilterSection(kd, 0.0, 0.0),))
    sections = []
    gain = kd
    for i, pole in enumerate(poles):
        j = min(range(len(zeros)), key=lambda j: abs(zeros[j] - pole))
        zero = zeros.pop(j)
        b0 = gain if i == 0 else 1.0
        sections.append(FilterSection(b0, -zero * b0, -pole))
    return DiscreteFilter(tuple(sections))


def _roots_of(tf: TF) -> tuple[list[float], list[float], float]:
    """Zeros, poles and gain of a TF given as polynomials (analysis only: scipy), refused if complex."""
    import numpy as np
    from scipy import signal
    z, p, k = signal.tf2zpk(tf.num, tf.den)
    if np.any(np.imag(z) != 0) or np.any(np.imag(p) != 0):
        raise ValueError("discretise() handles real poles and zeros only")
    return np.real(z).tolist(), np.real(p).tolist(), float(np.real(k))


@dataclass(frozen=True)
class DiscreteDesign:
    design: Design
    fs_hz: float
    A: DiscreteFilter
    B: DiscreteFilter
    P1: DiscreteFilter
    P2: DiscreteFilter
    complementary_residual: float = field(default=0.0)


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

