"""The complementary law composed with the options beyond the paper (controller/parts/).

Same PI (Fig. 5, solved exactly), same split weights and the same
interface as controller.complementary.ComplementaryController.  Per tick:

    z        = depth.measure(z_meas)            the depth the loop runs on (parts/depth.py)
    e, u_ff  = reference.step(z_d, z)           z_r - z and the model's force (parts/reference.py),
                                                or z_d - z and 0 without a feedforward
    u_ff    += D (z_r' - w_hat)                 parts/damping.py
    u_c      = sat(PI(e) + u_ff)                Fig. 5; B sees only the PI's share u_c - u_ff
    u1, u2   = allocation.step(u_c)             parts/allocation.py (and the ballast quantiser)
    pwm      = pwm.step(u2)                     parts/quantisers.py
    F        = alpha2 pwm + the ballast's force the force applied: the model filter's
                                                prediction and the identifier's data

When the identifier (controller/identify.py, feedforward = "adaptive")
closes a window that moves its estimate, the parts that follow it are
told the new M and beta, and the PI schedule (parts/pi_schedule.py) may
ask for a re-designed PI, which this class owns and re-seats.

The controller owns the PI; each part owns its own state, and a retune
builds the new parts first (a refused parameter set changes nothing),
then lets each take over from its predecessor.  The step is plain floats
and allocates only its result and a few tuples.
"""
from __future__ import annotations

from .cascade import unpack
from .complementary import ControlOutput
from .design import ControllerParams
from .parts import Parts, build
from .parts.depth import ModelFilteredDepth


class ComposedController:
    """The paper's PI and split with the parts a ControllerParams selects (``controller.parts.build``)."""

    def __init__(self, params: ControllerParams | None = None):
        self._install(build(params or ControllerParams()))
        self.reset()

    # -- set-up (not on the hot path) -------------------------------------------------
    def _install(self, parts: Parts) -> None:
        dd = parts.discrete
        self.parts = parts
        self.discrete = dd
        self.params = p = dd.design.params
        (self._a_b0, self._a_b1, self._a_a1) = unpack(dd.A)
        (self._b_b0, self._b_b1, self._b_a1) = unpack(dd.B)
        self._inv_1mb0 = 1.0 / (1.0 - self._b_b0)
        self._limit = p.effective_force_limit_n
        self._alpha2 = p.alpha2_n
        self._allocation = parts.allocation
        self._pwm = parts.pwm
        self._depth = parts.depth
        self._filter = parts.depth if isinstance(parts.depth, ModelFilteredDepth) else None
        self._reference = parts.reference
        self._damping = parts.damping
        self._identifier = parts.identifier
        self._followers = parts.followers

    @property
    def preview_s(self) -> float:
        """How far ahead the step wants the setpoint (0: it does not look ahead)."""
        ref = self._reference
        return ref.preview.horizon_s if ref is not None and ref.preview is not None else 0.0

    def _follow_identification(self) -> None:
        """Tell the parts that follow it the identifier's estimate; re-design the PI if its schedule asks."""
        idf = self._identifier
        m, b = idf.mass_kg, idf.damping_n_s_m
        for part in self._followers:
            part.follow(m, b)
        schedule = self.parts.pi_schedule
        if schedule is not None:
            gains = schedule.follow(m, b)
            if gains is not None:
                self.redesign_pi(*gains)

    def redesign_pi(self, k_pi: float, tau_pi_s: float) -> None:
        """A(s) = K tau (s + 1/tau) / (s + a) of eq. (26) for a new K and tau, without a bump.

        Tustin in closed form (as controller.design.discretise does: checked
        in the tests), re-seated so that for the last error its next output
        is the old one's.
        """
        c, w, a = k_pi * tau_pi_s, 2.0 * self.params.rate_hz, self.params.aw_pole_1_s
        b0 = c * (w + 1.0 / tau_pi_s) / (w + a)
        b1 = c * (1.0 / tau_pi_s - w) / (w + a)
        a1 = (a - w) / (w + a)
        e = self._last_e
        a_next = self._a_b0 * e + self._sa
        self._a_b0, self._a_b1, self._a_a1 = b0, b1, a1
        self._sa = a_next - b0 * e

    def reset(self) -> None:
        """At rest with the tank holding tank_initial_kg (all zeros for an empty tank)."""
        p = self.params
        self._sa = self._sb = 0.0
        self._last_e = self._last_uc = 0.0
        self._u_ff = 0.0
        uc0 = p.g_m_s2 * p.tank_initial_kg if p.allocation != "thrusters-only" else 0.0
        if uc0 != 0.0:
            # Fig. 5 at rest: A e = 0, B's output = uc0, so v = uc0.
            self._sb = (1.0 - self._b_b0) * uc0
            self._last_uc = uc0
        alloc = self._allocation
        alloc.reset(uc0)
        self._pwm.reset()
        if self._depth is not None:
            self._depth.reset(0.0 if p.allocation == "thrusters-only" else alloc.ballast.force_n)
        if self._reference is not None:
            self._reference.reset()
        if self._identifier is not None:
            self._identifier.reset()
            self._follow_identification()

    def retune(self, params: ControllerParams) -> None:
        """New parameters live, without a bump; a refused parameter set changes nothing.

        A and B are re-seated so that, for the inputs they saw last, their
        next outputs are the old ones (as ComplementaryController.retune);
        each new part takes over from the old part of its kind.
        """
        if params.law != self.params.law:
            raise ValueError("the control law cannot be changed while running")
        new = build(params)                          # raises before anything changes
        if new.discrete.fs_hz != self.discrete.fs_hz:
            raise ValueError("the control rate cannot be changed while running")
        old = self.parts
        e, uc = self._last_e, self._last_uc
        a_next = self._a_b0 * e + self._sa
        b_next = self._b_b0 * uc + self._sb
        new.allocation.take_over(old.allocation, uc)
        new.pwm.take_over(old.pwm)
        if new.depth is not None and old.depth is not None:
            new.depth.take_over(old.depth)
        if new.reference is not None and old.reference is not None:
            new.reference.take_over(old.reference)
        if new.identifier is not None and old.identifier is not None:
            new.identifier.take_over(old.identifier)
        self._install(new)
        if new.identifier is not None:
            self._follow_identification()
        self._sa = a_next - self._a_b0 * e
        self._sb = b_next - self._b_b0 * uc

    def state(self) -> dict:
        """The controller's internal state, for inspection and telemetry."""
        p, parts = self.params, self.parts
        b = parts.allocation.ballast
        p1_states, p2_states = parts.allocation.states()
        ref, idf, damping, schedule = parts.reference, parts.identifier, parts.damping, parts.pi_schedule
        return {
            "a_state": self._sa,
            "b_state": self._sb,
            "p1_states": p1_states,
            "p2_states": p2_states,
            "last_error_m": self._last_e,
            "last_u_c_n": self._last_uc,
            "force_limit_n": self._limit,
            "rate_hz": self.discrete.fs_hz,
            "allocation": p.allocation,
            "law": "complementary",
            "tank_model_kg": b.m,
            "tank_demand_kg": b.md,
            "ballast_cmd": b.cmd,
            "ballast_age_ticks": b.age,
            "pwm_error_n": parts.pwm.e,
            "feedforward_n": self._u_ff,
            "reference_m": ref.r2 if ref is not None else 0.0,
            "model_mass_kg": ref.mass_kg if ref is not None else p.model_mass_kg,
            "model_damping_n_s_m": ref.damping_n_s_m if ref is not None else p.model_damping_n_s_m,
            "model_offset_n": idf.offset_n if idf is not None else 0.0,
            "damping_n_s_m": damping.gain_n_s_m if damping is not None else p.damping_n_s_m,
            "pi_k_n_m_s": schedule.k if schedule is not None else p.k_pi,
            "pi_tau_s": schedule.tau_s if schedule is not None else p.tau_pi_s,
            "pwm_quantiser": p.pwm_quantiser,
            "ballast_quantiser": p.ballast_quantiser,
            "tank_design": p.tank_design,
        }

    # -- the hot path -------------------------------------------------------------------
    def step(self, depth_setpoint_m: float, depth_m: float, setpoint_ahead_m: float | None = None,
             fresh: bool = True) -> ControlOutput:
        """One tick, as ComplementaryController.step (``setpoint_ahead_m``: see preview_s)."""
        e = depth_setpoint_m - depth_m
        if e - e != 0.0:
            return ControlOutput(e, 0.0, 0.0, 0.0, 0, 0, True)
        depth = self._depth
        z = depth_m if depth is None else depth.measure(depth_m, fresh)
        ref = self._reference
        if ref is None:
            e = depth_setpoint_m - z
            uff = dr = 0.0
        else:
            e, uff, dr = ref.step(depth_setpoint_m, setpoint_ahead_m, z)    # the PI tracks the reference
        damping = self._damping
        if damping is not None:
            d = damping.gain_n_s_m
            if d != 0.0:
                uff += d * (dr - depth.rate_m_s)
        self._u_ff = uff
        # Fig. 5 anti-windup PI with the feedforward inside the saturation
        sa, sb = self._sa, self._sb
        a_out = self._a_b0 * e + sa
        v = (a_out + sb) * self._inv_1mb0
        lim = self._limit
        total = v + uff
        if total > lim:
            uc, sat = lim, True
        elif total < -lim:
            uc, sat = -lim, True
        else:
            uc, sat = total, False
        own = uc - uff                           # the PI's share of what was applied
        b_out = self._b_b0 * own + sb
        self._sa = self._a_b1 * e - self._a_a1 * a_out
        self._sb = self._b_b1 * own - self._b_a1 * b_out

        u1, u2, bcmd, ballast_n = self._allocation.step(uc)
        pwm = self._pwm.step(u2)
        filt, idf = self._filter, self._identifier
        if filt is not None or idf is not None:
            applied = self._alpha2 * pwm + ballast_n
            # the identifier wants this tick's depth: a held sample is the estimate's
            z_id = depth_m if fresh or idf is None else depth.held_m
            if filt is not None:
                applied = filt.predict(applied)          # the force of the filter's tick (lag ticks ago)
            if idf is not None and idf.update(z_id, applied):
                self._follow_identification()
        self._last_e = e
        self._last_uc = uc
        return ControlOutput(depth_setpoint_m - depth_m, uc, u1, u2, bcmd, pwm, sat)

