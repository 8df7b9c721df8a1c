"""The complementary controller with the options beyond the paper.

Same PI (Fig. 5, solved exactly), same split weights, same interface as
controller.complementary.ComplementaryController; what changes, each
selected by a ControllerParams field (defaults: the paper's controller):

allocation = "applied"
    The ballast gets u1 = P1 u_c, as in the paper.  The thrusters get
        u2 = u_c - g m_hat
    where m_hat is the model C1/g run on the flow *actually commanded*
    (after quantisation, dwell times and the tank limits known to the
    model: an empty tank cannot eject, a full one cannot take more).  In
    the linear, unquantised case m_hat = C1 P1 u_c / g and u2 = P2 u_c:
    the paper's controller.  When the ballast cannot deliver (empty tank,
    rate saturation, a flow under half a level rounded to "stop") the
    thrusters take what it did not deliver, so C1 u1_applied + u2 = u_c
    holds for what was applied, not only for what was asked.

pwm_quantiser = "sigma-delta", ballast_quantiser = "sigma-delta",
ballast_min_on_s, ballast_min_off_s
    Quantisers with memory (controller/quantise_memory.py).

tank_design = "integrating"
    C1 = g/s and P1 = (2 tau s + 1) s / (g (1 + tau s)^2)
    (controller.design.split_weights); C1 P1 + C2 P2 = 1 is checked at
    load time as for the paper's weights.

tank_initial_kg
    The water in the tank at start.  The controller starts at rest with
    it: the PI's output is g m0 (the force that water makes) and every
    filter is at its steady state for that input, so a vehicle trimmed
    with m0 is held without a bump and nothing is pumped out for nothing.
    0 (the default) is the paper's controller at rest.

feedforward = "model"
    The PI tracks z_r = z_d / ((T s + 1)(T2 s + 1)) with T = M/beta of the
    model (model_mass_kg / model_damping_n_s_m) and T2 = ff_filter_s, and
    the model's force along it, u_ff = M z_r'' + beta z_r', is added:
        u_c = sat(PI(z_r - z) + u_ff + D (z_r' - w_hat)).
    Why T = M/beta: a vehicle that stops pushing coasts to rest along
    exp(-t beta/M); a reference that decelerates no faster than that never
    asks for a braking thrust, so along a climb the thrust stays one-signed
    and its impulse is the minimum, beta times the distance (the paper's
    profile: 63.2 N s for 4 m at beta 15.8), at the price of a lag of
    v (T + T2) on a ramp of speed v (0.19 m at 0.04 m/s).  A controller that
    tracks the ramp exactly must brake at its end (M v = 2.6 N s more) or
    overshoot and come back, since it cannot see the end coming.  The
    Fig. 5 feedback B sees only the PI's share of the saturated output, so
    the PI stays exact while unsaturated and still cannot wind up.  The
    reference starts at the measured depth (it glides from where the
    vehicle is).  ``error_m`` in the output stays z_d - z.

feedforward = "adaptive"
    The same, with M and beta identified online from what was applied
    (controller/identify.py: recursive least squares on Newton's law
    integrated over 2 s windows, from the model values as prior).  The
    reference's time constant M/beta and the feedforward follow the
    estimate, recomputed in closed form when a window closes; the
    reference's lag M/beta is capped at the nominal model's.

damping_n_s_m = D > 0
    Adds D (z_r' - w_hat), w_hat from the depth-only Kalman filter of
    controller/estimator.py: the loop's characteristic polynomial becomes
    M s^3 + (beta + D) s^2 + K tau s + K, so a lightly damped vehicle
    (beta = 5: phase margin 5-14 degrees with Table 1's PI) gets the margin
    of a beta + D one.

damping_schedule = "match" (with feedforward = "adaptive")
    Gain scheduling on the identified vehicle: D = M_hat beta_m / M_m -
    beta_hat, at least damping_n_s_m and at most MATCH_MAX x beta_m, set
    each time an identification window closes.  The vehicle plus D then has
    the design model's M/beta, so the PI (designed for it) gets back about
    the design's phase margin: 42 degrees at Table 1, 38-47 over masses of
    50-100 kg, where beta = 5 alone leaves 5-14.  A vehicle more damped
    than the model gets nothing added (D never goes negative: no damping is
    taken away).  Cost: D acts on w_hat, so a noisy sensor's noise reaches
    the thrusters times D.

pi_schedule = "match" (with feedforward = "adaptive")
    Table 1's PI slowed to the identified vehicle: for r = (M_hat/beta_hat)
    / (M_m/beta_m) in [1, PI_SLOW_MAX], tau' = r tau_pi and K' = K_pi / r^2,
    re-designed in closed form when a window moves either by more than
    5 % (``_schedule_pi`` says why the scheduled D is not enough alone).

preview = "setpoint" (with feedforward = "model" or "adaptive")
    On a planned profile the caller knows the setpoint ahead; the step is
    given z_d(t + L), L = T1 + T2 + T/2 (``preview_s``; T/2 for the hold
    of z_d over the tick), and the reference is driven by it instead of
    z_d(t).  Along a ramp of speed v the reference then has no lag (the
    filter's v (T1 + T2 + T/2) is taken back by the lead);
    at the ramp's end it starts to coast T1 + T2 early and glides in along
    exp(-t/T1).  Since T1 = M/beta, the feedforward along it is beta times
    the (led) setpoint's rate, so it never brakes and its impulse is beta
    times the distance.  So the cap on T1 that ``adaptive`` needs without a
    preview (it pays for the tracking with a braking thrust) is lifted to
    PREVIEW_T1_MAX_S.  A live setpoint (from MAVLink or Zenoh) has no
    future: the caller passes nothing and the step uses z_d(t), which for a
    constant setpoint is the same thing.

depth_delay_s (with depth_filter = "model")
    A sensor that reports depth L = round(depth_delay_s x rate) ticks late
    (the study's noisy sensor: 0.2 s) puts that lag inside the loop and
    skews the identification (each depth paired with a force L ticks
    younger reads M as M + beta tau).  It was what still cost the noisy
    profiles their impulse: the 10 of the full grid that failed all passed
    with the noise alone, and 6 with the delay alone.  The
    model filter then runs L ticks behind, where the sample is, predicting
    with the force of that tick; its estimate is brought to now through the
    L forces applied since (ModelKalman.ahead), and that is the depth and
    heave rate the loop uses.  The identifier gets the same delayed force.

depth_filter = "model"
    The loop (PI, reference, D) runs on depth filtered by the Kalman filter
    of controller/estimator.ModelKalman: the heave model (M, beta: the
    identified ones with feedforward = "adaptive", else the model's) driven
    by the force the controller applied (thrust plus its tank model's
    force), with an unknown steady force d that may wander at
    depth_filter_force_walk_n N/sqrt(s).  With 1e-4 it corrects the model at
    about 0.03 Hz, so the sensor's noise between 0.03 and 0.1 Hz, which the
    split sends to the tank (its target moved 0.2-0.3 g and kept the valve
    working 86-89 % of the time with 2 mm of noise), is cut by more than
    half, and the noise above by a factor of 5-100.  The identifier keeps
    the raw depth (its data must not come from the model it estimates); D
    uses the filter's heave rate.  Cost: a wrong model is believed for
    about 30 s, so the filter is only as good as the identification (with
    the model's nominal values at beta 5 the loop lost every trim).
    ``error_m`` stays z_d - z as measured.

The step is plain floats and allocates only its result (~3-5 us; the depth filter adds about 1 us).
"""
from __future__ import annotations

import math

from .complementary import ComplementaryController, ControlOutput, _unpack, cascade
from .design import TF, ControllerParams, DiscreteDesign, discretise, make_discrete
from .estimator import DepthKalman, ModelKalman
from .identify import HeaveIdentifier
from .quantise import quantise_pwm
from .quantise_memory import BallastQuantiser, SigmaDeltaPWM

MATCH_MAX = 3.0          # damping_schedule = "match" adds at most this many times the model's beta
PI_SLOW_MAX = 3.0        # pi_schedule = "match" slows the PI by at most this factor
PI_RETUNE_REL = 0.05     # ... and re-designs it when the factor or the gain moves by more than 5 %
PREVIEW_T1_MAX_S = 30.0  # preview = "setpoint": the reference's coasting time constant at most this


def _dc_states(coef: tuple[float, ...], x: float) -> list[float]:
    """States of a cascade of first-order sections at rest with the constant input x."""
    states = [0.0, 0.0]
    for i in range(len(coef) // 3):
        b0, b1, a1 = coef[3 * i: 3 * i + 3]
        y = (b0 + b1) / (1.0 + a1) * x
        states[i] = y - b0 * x
        x = y
    return states


class AugmentedController(ComplementaryController):
    """The paper's PI and split with the options of ControllerParams beyond the paper."""

    _paper_only = False

    def __init__(self, params: ControllerParams | None = None):
        p = params or ControllerParams()
        if p.law != "complementary":
            raise ValueError(f"law {p.law!r}: use controller.make_controller()")
        super().__init__(p)

    # -- set-up ----------------------------------------------------------------
    def _load(self, dd: DiscreteDesign) -> None:
        super()._load(dd)
        p = self.params
        self._applied = p.allocation == "applied"
        self._thr_only = p.allocation == "thrusters-only"
        self._sd_pwm = p.pwm_quantiser == "sigma-delta"
        k_model = 0.0 if p.tank_design == "integrating" else p.k_tank_1_s
        old = getattr(self, "_ballast", None)
        self._ballast = BallastQuantiser(p.alpha1_kg_s, p.rate_hz, p.ballast_quantiser, p.ballast_min_on_s,
                                         p.ballast_min_off_s, k_model, p.tank_min_kg, p.tank_max_kg,
                                         p.tank_initial_kg, p.g_m_s2)
        old_pwm = getattr(self, "_pwm", None)
        self._pwm = SigmaDeltaPWM(p.alpha2_n, p.pwm_step_pct, p.pwm_max_pct, p.pwm_sd_leak_s, p.rate_hz)
        # C1 P1 = (2 tau s + 1)/(tau s + 1)^2 whatever the tank: the ballast's share of u_c, as force
        lp = TF.from_zpk((-0.5 / p.tau_f_s,), (-1.0 / p.tau_f_s, -1.0 / p.tau_f_s), 2.0 / p.tau_f_s)
        if self._thr_only:
            lp = TF.from_zpk((), (), 0.0)
        self._lp = _unpack(discretise(lp, p.rate_hz))
        self._inv_g = 1.0 / p.g_m_s2
        if old is not None:                      # retune: keep what the quantisers remember
            b = self._ballast
            b.m, b.md, b.cmd, b.age, b.force_n = (min(max(old.m, b.lo), b.hi), min(max(old.md, b.lo), b.hi),
                                                  old.cmd, old.age, old.force_n)
            self._pwm.e = max(-self._pwm.half_step_n, min(self._pwm.half_step_n, old_pwm.e))
        self._damp = p.damping_n_s_m
        self._match = p.damping_schedule == "match"
        self._pi_match = p.pi_schedule == "match"
        self._pi_k, self._pi_tau = p.k_pi, p.tau_pi_s
        est = getattr(self, "_est", None)
        self._est = DepthKalman(p.rate_hz, p.estimator_noise_m, p.estimator_jerk_m_s3)
        if est is not None:
            self._est.z, self._est.w, self._est.a, self._est.started = est.z, est.w, est.a, est.started
            self._est.ticks_since_sample = est.ticks_since_sample
        mkf = getattr(self, "_mkf", None)
        self._mkf = None
        self._lag = int(round(p.depth_delay_s * p.rate_hz))
        old_past = getattr(self, "_past", None)
        self._past = [0.0] * self._lag                      # the forces of the last lag ticks, oldest first
        if old_past is not None and len(old_past) == self._lag:
            self._past[:] = old_past
        if p.depth_filter == "model":
            self._mkf = ModelKalman(p.rate_hz, p.model_mass_kg, p.model_damping_n_s_m, p.estimator_noise_m,
                                    p.depth_filter_force_walk_n)
            if mkf is not None:                              # retune: keep what it knows
                self._mkf.carry_state(mkf)
        self._rf = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
        self._rate = p.rate_hz
        self._preview = p.preview == "setpoint"
        self.preview_s = 0.0
        self._ff = p.feedforward in ("model", "adaptive")
        self._adapt = p.feedforward == "adaptive"
        self._ff_m, self._ff_b = p.model_mass_kg, p.model_damping_n_s_m
        if self._ff:
            if not (p.ff_filter_s > 0.0 and p.model_mass_kg > 0.0 and p.model_damping_n_s_m > 0.0):
                raise ValueError(f"feedforward = {p.feedforward!r} needs ff_filter_s, model_mass_kg and "
                                 "model_damping_n_s_m > 0")
            self._set_reference(p.model_mass_kg, p.model_damping_n_s_m)
        idf = getattr(self, "_idf", None)
        self._idf = HeaveIdentifier(p.rate_hz, p.model_mass_kg, p.model_damping_n_s_m,
                                    depth_noise_m=p.estimator_noise_m)
        if idf is not None and self._adapt:                 # retune: keep what was learnt
            n = self._idf
            n.theta, n.P, n.n_used, n.noise_var, n.z1, n.z2 = idf.theta, idf.P, idf.n_used, idf.noise_var, idf.z1, idf.z2
            n._compensate()
            self._adapt_reference()

    def _adapt_reference(self) -> None:
        """Feedforward with the identified M and beta; the reference's lag never above the design's.

        T1 = M/beta is the coasting time constant.  A lightly damped vehicle
        coasts far (beta 5, M 100: T1 = 20 s, a 0.8 m lag on the paper's
        ramp); capping T1 at the nominal model's M/beta keeps the tracking of
        the design and pays for it with a braking thrust at the end of a climb.
        With a preview the lag is led away, so T1 is capped only at
        PREVIEW_T1_MAX_S (the preview horizon).
        """
        idf = self._idf
        m, b = idf.mass_kg, idf.damping_n_s_m
        t_model = self.params.model_mass_kg / self.params.model_damping_n_s_m
        self._ff_m, self._ff_b = m, b
        if self._mkf is not None:
            self._mkf.set_model(m, b)
        if self._preview:
            t1 = min(max(m / b, t_model), PREVIEW_T1_MAX_S)
        else:
            t1 = min(m / b, t_model)
        self._set_reference(t1 * b, b)
        if self._match:
            p = self.params
            want = m * p.model_damping_n_s_m / p.model_mass_kg - b
            self._damp = min(max(p.damping_n_s_m, want), MATCH_MAX * p.model_damping_n_s_m)
        if self._pi_match:
            self._schedule_pi(m, b)

    def _schedule_pi(self, m: float, b: float) -> None:
        """The PI for the identified vehicle: Table 1's, slowed to its time constant.

        r = (M/beta) / (M_m/beta_m), at least 1 (a vehicle that coasts no
        longer than the model keeps Table 1's PI) and at most PI_SLOW_MAX:
        the PI's zero moves down by r (tau' = r tau_m) and its gain by r^2
        (K' = K_m / r^2: the proportional gain K tau falls by r, the integral
        gain K by r^2), so the loop's crossover follows the vehicle's own
        pole down.  Why: the scheduled D restores the design's M/beta only
        for motions large enough for the thrusters to act on (below one PWM
        pulse, about 5 mm/s on 66 kg, the leaky sigma-delta delivers
        nothing), so for the small motions of a trim the ballast and the PI
        see the bare vehicle, which at beta 5 left Table 1's PI a limit
        cycle.  A(s) of eq. (26) is re-discretised in closed form (Tustin, as
        controller.design.discretise does: checked in the tests)
        and re-seated so its next output is unchanged: no bump.  Re-designed
        only when K or tau moves by more than PI_RETUNE_REL.
        """
        p = self.params
        r = min(max(1.0, (m / b) / (p.model_mass_kg / p.model_damping_n_s_m)), PI_SLOW_MAX)
        k, tau = p.k_pi / (r * r), p.tau_pi_s * r
        k0, tau0 = self._pi_k, self._pi_tau
        if abs(k - k0) <= PI_RETUNE_REL * k0 and abs(tau - tau0) <= PI_RETUNE_REL * tau0:
            return
        c, w, a = k * tau, 2.0 * p.rate_hz, p.aw_pole_1_s       # A = K tau (s + 1/tau) / (s + a)
        b0 = c * (w + 1.0 / tau) / (w + a)
        b1 = c * (1.0 / tau - w) / (w + a)
        a1 = (a - w) / (w + a)
        e = self._last_e
        a_next = self._a_b0 * e + self._sa
        self._a_b0, self._a_b1, self._a_a1 = b0, b1, a1
        self._sa = a_next - b0 * e
        self._pi_k, self._pi_tau = k, tau

    def _set_reference(self, mass_kg: float, damping_n_s_m: float) -> None:
        """Exact (zero-order hold) discretisation of 1/((T1 s + 1)(T2 s + 1)), T1 = M/beta, in floats.

        States r1' = (z_d - r1)/T1, r2' = (r1 - r2)/T2: a lower-triangular
        system whose matrix exponential is closed form (no allocation, so the
        adaptive feedforward may call it from the step).
        """
        p = self.params
        T = 1.0 / p.rate_hz
        a, c = damping_n_s_m / mass_kg, 1.0 / p.ff_filter_s
        ea, ec = math.exp(-a * T), math.exp(-c * T)
        if abs(c - a) > 1e-9 * max(a, c):
            a21 = c * (ea - ec) / (c - a)
            b2 = 1.0 - (c * ea - a * ec) / (c - a)
        else:
            a21 = c * T * ea
            b2 = 1.0 - ea - c * T * ea
        rf = self._rf                    # in place: called from the step when the estimate moves
        rf[0], rf[1], rf[2], rf[3], rf[4], rf[5], rf[6], rf[7] = ea, 0.0, a21, ec, 1.0 - ea, b2, a, c
        if self._preview:
            self.preview_s = 1.0 / a + 1.0 / c + 0.5 * T     # the hold of z_d lags it half a tick more

    def reset(self) -> None:
        """At rest with the tank holding tank_initial_kg (all zeros for an empty tank)."""
        super().reset()
        self._est.reset()
        if self._mkf is not None:
            self._mkf.reset()
        p = self.params
        uc0 = p.g_m_s2 * p.tank_initial_kg if not self._thr_only else 0.0
        self._slp = [0.0, 0.0]
        if uc0 != 0.0:
            # Fig. 5 at rest: A e = 0, B's output = uc0, so v = uc0.
            self._sb = (1.0 - self._b_b0) * uc0
            self._s1 = _dc_states(self._p1, uc0)
            self._s2 = _dc_states(self._p2, uc0)
            self._slp = _dc_states(self._lp, uc0)
            self._last_uc = uc0
        self._ballast.reset()
        self._pwm.reset()
        self._past[:] = [0.0 if self._thr_only else self._ballast.force_n] * self._lag   # at rest until now
        self._r1 = self._r2 = 0.0
        self._idf.reset()
        if self._adapt:
            self._adapt_reference()
        self._ff_seeded = False
        self._u_ff = 0.0

    def set_tank_estimate(self, tank_kg: float) -> None:
        """Re-seat the model's tank water on a measurement (not on the hot path)."""
        b = self._ballast
        b.m = min(max(float(tank_kg), b.lo), b.hi)

    def state(self) -> dict:
        st = super().state()
        b = self._ballast
        st.update({
            "law": "complementary",
            "tank_model_kg": b.m,
            "tank_demand_kg": b.md,
            "ballast_cmd": b.cmd,
            "ballast_age_ticks": b.age,
            "pwm_error_n": self._pwm.e,
            "feedforward_n": self._u_ff,
            "reference_m": self._r2,
            "model_mass_kg": self._ff_m,
            "model_damping_n_s_m": self._ff_b,
            "model_offset_n": self._idf.offset_n,
            "damping_n_s_m": self._damp,
            "pi_k_n_m_s": self._pi_k,
            "pi_tau_s": self._pi_tau,
            "pwm_quantiser": self.params.pwm_quantiser,
            "ballast_quantiser": self.params.ballast_quantiser,
            "tank_design": self.params.tank_design,
        })
        return st

    def retune(self, params: ControllerParams) -> None:
        if params.law != self.params.law:
            raise ValueError("the control law cannot be changed while running")
        make_discrete(params)                # refuse before anything changes (also re-done below)
        uc = self._last_uc
        lp_next = self._next_outputs(self._lp, self._slp, uc)
        super().retune(params)
        if len(self._lp) == 3 * len(lp_next):
            self._slp = self._reseat(self._lp, lp_next, uc)   # the ballast's target continues without a bump
        else:
            self._slp = _dc_states(self._lp, uc)

    # -- the hot path -------------------------------------------------------------
    def step(self, depth_setpoint_m: float, depth_m: float, setpoint_ahead_m: float | None = None,
             fresh: bool = True) -> ControlOutput:
        e = depth_setpoint_m - depth_m
        if e - e != 0.0:
            return ControlOutput(e, 0.0, 0.0, 0.0, 0, 0, True)
        z_raw = depth_m
        mkf = self._mkf
        lag = self._lag
        if mkf is not None:
            # the loop runs on the model-filtered depth; a held sample is not folded in twice
            depth_m = mkf.correct(depth_m) if fresh or not mkf.started else mkf.z
            if lag:
                # the sample measured the vehicle lag ticks ago: bring it to now
                depth_m, w_now = mkf.ahead(self._past)
            else:
                w_now = mkf.w
            e = depth_setpoint_m - depth_m
        uff = 0.0
        if self._ff:
            # reference z_r = z_d / ((T1 s + 1)(T2 s + 1)), exact (ZOH) states r1, r2 = z_r;
            # started at the measured depth, so it glides from where the vehicle is.
            zd = depth_setpoint_m
            if self._preview and setpoint_ahead_m is not None and setpoint_ahead_m - setpoint_ahead_m == 0.0:
                zd = setpoint_ahead_m                # the reference led by its own lag
            if not self._ff_seeded:
                self._r1 = self._r2 = depth_m
                self._ff_seeded = True
            a11, a12, a21, a22, b1, b2, i1, i2 = self._rf
            r1, r2 = self._r1, self._r2
            r1n = a11 * r1 + a12 * r2 + b1 * zd
            r2n = a21 * r1 + a22 * r2 + b2 * zd
            dr = (r1 - r2) * i2                      # z_r' at this tick (it does not depend on z_d)
            # The force held over this tick that takes the model from (z_r, z_r') now to the
            # reference at the next tick: M z'' + beta z' = F integrated over T is
            # M dv + beta dz = F T, exactly.  (The instantaneous M z_r'' + beta z_r', taken
            # just after the new z_d, runs ahead by half a tick: 10 % too much force on a
            # ramp at T1 = 1 s, which the PI then has to take back.)
            uff = (self._ff_m * ((r1n - r2n) * i2 - dr) + self._ff_b * (r2n - r2)) * self._rate
            e = r2 - depth_m                         # the PI tracks the reference
            self._r1, self._r2 = r1n, r2n
        else:
            dr = 0.0
        if mkf is None and (self._damp != 0.0 or self._match or self._adapt):
            self._est.update(z_raw, fresh)           # kept warm while D may be scheduled on later
        if self._damp != 0.0:
            uff += self._damp * (dr - (self._est.w if mkf is None else w_now))
        self._u_ff = uff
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

        if self._thr_only:
            u1 = 0.0
            u2 = uc
            bcmd = 0
        else:
            u1 = cascade(self._p1, self._s1, uc)
            y = cascade(self._lp, self._slp, uc)
            bq = self._ballast
            bcmd = bq.step(u1, y * self._inv_g)
            if self._applied:
                u2 = uc - bq.force_n
            else:
                u2 = cascade(self._p2, self._s2, uc)
        if self._sd_pwm:
            pwm = self._pwm.step(u2)
        else:
            pwm = quantise_pwm(u2, self._alpha2, self._pwm_step, self._pwm_max)
        if self._adapt or mkf is not None:
            applied = self._alpha2 * pwm + (0.0 if self._thr_only else self._ballast.force_n)
            if lag:
                # filter and identifier live lag ticks behind, where the sample is: the force
                # of that tick, and this one's joins the queue
                past = self._past
                then = past[0]
                del past[0]
                past.append(applied)
                applied = then
            # the identifier wants this tick's depth: a held sample is the estimate's
            z_id = z_raw if fresh else (self._est.z if mkf is None else mkf.z)
            if mkf is not None:
                mkf.predict(applied)
            if self._adapt and self._idf.update(z_id, applied):
                self._adapt_reference()
        self._last_e = e
        self._last_uc = uc
        return ControlOutput(depth_setpoint_m - z_raw, uc, u1, u2, bcmd, pwm, sat)
