"""The discrete complementary depth controller: one anti-windup PI, one split.

Per tick (``step``):

    e    = z_d - z                               depth error, m (positive: go deeper)
    v    = A(z) e + B(z) sat(v)                  Fig. 5, solved exactly (no algebraic loop)
    u_c  = sat(v)                                force command, N
    u1   = P1(z) u_c                             ballast flow demand, kg/s
    u2   = P2(z) u_c                             thruster force demand, N
    ballast_cmd = Q1(u1), pwm_cmd = Q2(u2)       eqs. (31)-(32)

A and B are discretised with the same method (Tustin).  B then has a
direct feedthrough b0, so v depends on sat(v) in the same tick.  Between
the saturation limits the relation is linear and is solved in closed
form; beyond them sat(v) is the limit.  Unsaturated, the loop is then
exactly the Tustin discretisation of the PI R(s), because Tustin maps
A/(1-B) to A_d/(1-B_d).

The step uses plain floats and allocates only its result.
"""
from __future__ import annotations

from typing import NamedTuple

from .cascade import cascade, next_outputs, reseat, unpack
from .design import ControllerParams, DiscreteDesign, make_discrete
from .quantise import quantise_ballast, quantise_pwm


class ControlOutput(NamedTuple):
    """The whole story of one tick."""

    error_m: float
    u_c_n: float           # PI force command after saturation
    u1_kg_s: float         # ballast flow demand
    u2_n: float            # thruster force demand
    ballast_cmd: int       # -1 eject, 0 stop, +1 inject
    pwm_cmd: int           # -100..100, step 10
    saturated: bool        # the PI's output hit the force limit


class ComplementaryController:
    """Owns its state; stepped once per control period; can be reset and retuned.

    This class is the paper's controller and nothing else: a parameter set
    that selects an option beyond the paper (``ControllerParams.is_paper``
    false) is refused rather than silently ignored; ``controller.make_controller``
    builds those (controller/composed.py).
    """

    preview_s = 0.0          # how far ahead the step wants the setpoint (0: it does not look ahead)

    def __init__(self, params: ControllerParams | None = None):
        params = params or ControllerParams()
        self._refuse_options(params)
        self._load(make_discrete(params))
        self.reset()

    def _refuse_options(self, params: ControllerParams) -> None:
        if not params.is_paper:
            raise ValueError("these parameters select options beyond the paper (law, allocation 'applied', "
                             "quantisers, dwell, tank design, feedforward, ...): use controller.make_controller()")

    # -- set-up (not on the hot path) -----------------------------------------
    def _load(self, dd: DiscreteDesign) -> None:
        self.discrete = dd
        self.params = dd.design.params
        p = self.params
        (self._a_b0, self._a_b1, self._a_a1) = unpack(dd.A)
        (self._b_b0, self._b_b1, self._b_a1) = unpack(dd.B)
        self._inv_1mb0 = 1.0 / (1.0 - self._b_b0)
        self._p1 = unpack(dd.P1)
        self._p2 = unpack(dd.P2)
        if len(self._p1) not in (3, 6) or len(self._p2) not in (3, 6):
            raise ValueError("P1 and P2 must be of order 1 or 2")
        self._limit = p.effective_force_limit_n
        self._alpha1 = p.alpha1_kg_s
        self._alpha2 = p.alpha2_n
        self._pwm_step = p.pwm_step_pct
        self._pwm_max = p.pwm_max_pct

    def reset(self) -> None:
        """Zero every filter state (the controller at rest)."""
        self._sa = 0.0          # A section state
        self._sb = 0.0          # B section state
        self._s1 = [0.0, 0.0]   # P1 section states
        self._s2 = [0.0, 0.0]   # P2 section states
        self._last_e = 0.0
        self._last_uc = 0.0

    def state(self) -> dict:
        """The controller's internal state, for inspection and telemetry."""
        return {
            "a_state": self._sa,
            "b_state": self._sb,
            "p1_states": list(self._s1[: len(self._p1) // 3]),
            "p2_states": list(self._s2[: len(self._p2) // 3]),
            "last_error_m": self._last_e,
            "last_u_c_n": self._last_uc,
            "force_limit_n": self._limit,
            "rate_hz": self.discrete.fs_hz,
            "allocation": self.params.allocation,
        }

    def retune(self, params: ControllerParams) -> None:
        """Apply new parameters live without a bump.

        Every first-order section y = b0 x + s is re-seated so that, for
        the input it saw last, its next output is the one the old section
        would have given: s_new = b0_old x_last + s_old - b0_new x_last.
        The command continues from where it was; the new dynamics take over
        from there.  A refused parameter set changes nothing.
        """
        self._refuse_options(params)
        dd = make_discrete(params)         # raises before anything changes
        if dd.fs_hz != self.discrete.fs_hz:
            raise ValueError("the control rate cannot be changed while running")
        e, uc = self._last_e, self._last_uc
        a_next = self._a_b0 * e + self._sa
        b_next = self._b_b0 * uc + self._sb
        same_split = (params.allocation == self.params.allocation
                      and len(dd.P1.sections) * 3 == len(self._p1) and len(dd.P2.sections) * 3 == len(self._p2))
        p1_next = next_outputs(self._p1, self._s1, uc)
        p2_next = next_outputs(self._p2, self._s2, uc)
        self._load(dd)
        self._sa = a_next - self._a_b0 * e
        self._sb = b_next - self._b_b0 * uc
        if same_split:
            self._s1 = reseat(self._p1, p1_next, uc)
            self._s2 = reseat(self._p2, p2_next, uc)
        else:
            # A new allocation has no old output to continue: its split starts at
            # rest.  The force command u_c itself still continues without a bump
            # (and to complementary, a high-pass at rest passes all of it at once).
            self._s1 = [0.0, 0.0]
            self._s2 = [0.0, 0.0]

    # -- the hot path ---------------------------------------------------------
    def step(self, depth_setpoint_m: float, depth_m: float, setpoint_ahead_m: float | None = None,
             fresh: bool = True) -> ControlOutput:
        """One tick: the setpoint and the measured depth (m, down) -> forces and commands.

        ``setpoint_ahead_m``, the planned setpoint preview_s seconds ahead, is
        used only by a controller that looks ahead (preview_s > 0).  ``fresh``
        False says depth_m is the sample of an earlier tick, held because the
        depth message comes slower than the loop runs: a controller with an
        estimator then predicts instead of folding the same sample in again.
        The paper's PI has no estimator; it acts on the held sample.
        """
        e = depth_setpoint_m - depth_m
        if e - e != 0.0:
            # NaN or infinite error: no force, nothing commanded, and no state
            # touched, so the next good sample carries on where this left off.
            return ControlOutput(e, 0.0, 0.0, 0.0, 0, 0, True)
        # Fig. 5 anti-windup PI, the loop through B's feedthrough solved exactly.
        sa, sb = self._sa, self._sb
        a_out = self._a_b0 * e + sa
        w = a_out + sb
        lim = self._limit
        v = w * self._inv_1mb0
        if v > lim:
            uc = lim
            sat = True
        elif v < -lim:
            uc = -lim
            sat = True
        else:
            uc = v
            sat = False
        b_out = self._b_b0 * uc + sb
        self._sa = self._a_b1 * e - self._a_a1 * a_out
        self._sb = self._b_b1 * uc - self._b_a1 * b_out

        # Split: cascades of first-order sections (at most two each).
        u1 = cascade(self._p1, self._s1, uc)
        u2 = cascade(self._p2, self._s2, uc)
        self._last_e = e
        self._last_uc = uc
        return ControlOutput(
            e, uc, u1, u2,
            quantise_ballast(u1, self._alpha1),
            quantise_pwm(u2, self._alpha2, self._pwm_step, self._pwm_max),
            sat,
        )
