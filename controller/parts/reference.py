"""feedforward = "model" or "adaptive": a reference the vehicle can follow, and the force along it.

feedforward = "model"
    The PI tracks z_r = z_d / ((T1 s + 1)(T2 s + 1)) with T1 = M/beta of the
    model (model_mass_kg / model_damping_n_s_m) and T2 = ff_filter_s, and
    the model's force along it, u_ff = M z_r'' + beta z_r', is added:
        u_c = sat(PI(z_r - z) + u_ff + D (z_r' - w_hat)).
    Why T1 = M/beta: a vehicle that stops pushing coasts to rest along
    exp(-t beta/M); a reference that decelerates no faster than that never
    asks for a braking thrust, so along a climb the thrust stays one-signed
    and its impulse is the minimum, beta times the distance (the paper's
    profile: 63.2 N s for 4 m at beta 15.8), at the price of a lag of
    v (T1 + T2) on a ramp of speed v (0.19 m at 0.04 m/s).  A controller
    that tracks the ramp exactly must brake at its end (M v = 2.6 N s more)
    or overshoot and come back, since it cannot see the end coming.  The
    Fig. 5 feedback B sees only the PI's share of the saturated output, so
    the PI stays exact while unsaturated and still cannot wind up.  The
    reference starts at the measured depth (it glides from where the
    vehicle is).  ``error_m`` in the output stays z_d - z.

feedforward = "adaptive"
    The same, with M and beta identified online (controller/identify.py,
    from the model values as prior): ``follow`` is called with each new
    estimate.  The reference's coasting time T1 = M/beta is capped at the
    nominal model's: a lightly damped vehicle coasts far (beta 5, M 100:
    T1 = 20 s, a 0.8 m lag on the paper's ramp), and the cap keeps the
    tracking of the design and pays for it with a braking thrust at the
    end of a climb.  With a preview (controller/parts/preview.py) the lag
    is led away, so T1 is capped only at the preview's horizon.
"""
from __future__ import annotations

import math

from ..design import ControllerParams
from .preview import SetpointPreview


class ModelReference:
    """The reference filter's states (r1, r2 = z_r), its exact step, and the model's force along it."""

    def __init__(self, p: ControllerParams, preview: SetpointPreview | None = None):
        self.rate_hz = p.rate_hz
        self.tick_s = 1.0 / p.rate_hz
        self.ff_filter_s = p.ff_filter_s
        self.model_time_s = p.model_mass_kg / p.model_damping_n_s_m
        self.preview = preview
        self.mass_kg, self.damping_n_s_m = p.model_mass_kg, p.model_damping_n_s_m   # of the feedforward
        self.set_time_constants(p.model_mass_kg, p.model_damping_n_s_m)
        self.reset()

    def reset(self) -> None:
        self.r1 = self.r2 = 0.0
        self.seeded = False              # the first step starts the reference at the measured depth

    def take_over(self, old: "ModelReference") -> None:
        """A retune: the reference carries on from where it is."""
        self.r1, self.r2, self.seeded = old.r1, old.r2, old.seeded

    def _pack(self) -> None:
        # the step's constants in one tuple: one load instead of eight on the hot path
        self._step_constants = (self.a11, self.a21, self.a22, self.b1, self.b2, self.inv_t2_1_s,
                                self.mass_kg, self.damping_n_s_m)

    def follow(self, mass_kg: float, damping_n_s_m: float) -> None:
        """The feedforward with an identified M and beta; T1 capped (see the module's doc)."""
        self.mass_kg, self.damping_n_s_m = mass_kg, damping_n_s_m
        if self.preview is not None:
            t1 = self.preview.coasting_time_s(mass_kg, damping_n_s_m, self.model_time_s)
        else:
            t1 = min(mass_kg / damping_n_s_m, self.model_time_s)
        self.set_time_constants(t1 * damping_n_s_m, damping_n_s_m)

    def set_time_constants(self, mass_kg: float, damping_n_s_m: float) -> None:
        """Exact (zero-order hold) discretisation of 1/((T1 s + 1)(T2 s + 1)), T1 = M/beta, in floats.

        States r1' = (z_d - r1)/T1, r2' = (r1 - r2)/T2: a lower-triangular
        system whose matrix exponential is closed form (no allocation, so the
        adaptive feedforward may call it from the step):
            r1+ = a11 r1 + b1 z_d,    r2+ = a21 r1 + a22 r2 + b2 z_d.
        """
        T = self.tick_s
        a, c = damping_n_s_m / mass_kg, 1.0 / self.ff_filter_s
        ea, ec = math.exp(-a * T), math.exp(-c * T)
        if abs(c - a) > 1e-9 * max(a, c):
            a21 = c * (ea - ec) / (c - a)
            b2 = 1.0 - (c * ea - a * ec) / (c - a)
        else:
            a21 = c * T * ea
            b2 = 1.0 - ea - c * T * ea
        self.a11, self.a21, self.a22, self.b1, self.b2 = ea, a21, ec, 1.0 - ea, b2
        self.inv_t1_1_s, self.inv_t2_1_s = a, c
        self._pack()
        if self.preview is not None:
            self.preview.set_lag(1.0 / a, 1.0 / c)

    def step(self, depth_setpoint_m: float, setpoint_ahead_m: float | None, depth_m: float):
        """One tick: (the PI's error z_r - z, the feedforward force held over the tick, z_r')."""
        zd = depth_setpoint_m
        if self.preview is not None and setpoint_ahead_m is not None and setpoint_ahead_m - setpoint_ahead_m == 0.0:
            zd = setpoint_ahead_m                # the reference led by its own lag
        if not self.seeded:
            self.r1 = self.r2 = depth_m
            self.seeded = True
        a11, a21, a22, b1, b2, i2, m, beta = self._step_constants
        r1, r2 = self.r1, self.r2
        r1n = a11 * r1 + b1 * zd
        r2n = a21 * r1 + a22 * r2 + b2 * zd
        dr = (r1 - r2) * i2                      # z_r' at this tick (it does not depend on z_d)
        # The force held over this tick that takes the model from (z_r, z_r') now to the
        # reference at the next tick: M z'' + beta z' = F integrated over T is
        # M dv + beta dz = F T, exactly.  (The instantaneous M z_r'' + beta z_r', taken
        # just after the new z_d, runs ahead by half a tick: 10 % too much force on a
        # ramp at T1 = 1 s, which the PI then has to take back.)
        uff = (m * ((r1n - r2n) * i2 - dr) + beta * (r2n - r2)) * self.rate_hz
        self.r1, self.r2 = r1n, r2n
        return r2 - depth_m, uff, dr
