"""damping_n_s_m and damping_schedule: damping added on the heave-rate error.

damping_n_s_m = D > 0
    Adds D (z_r' - w_hat) to the force command, w_hat the heave rate of the
    depth part (controller/parts/depth.py: the depth-only Kalman filter of
    controller/estimator.py, or the model filter's): the loop's
    characteristic polynomial becomes M s^3 + (beta + D) s^2 + K tau s + K,
    so a lightly damped vehicle (beta = 5: phase margin 5-14 degrees with
    Table 1's PI) gets the margin of a beta + D one.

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
"""
from __future__ import annotations

from ..design import ControllerParams

MATCH_MAX = 3.0          # damping_schedule = "match" adds at most this many times the model's beta


class Damping:
    """A fixed gain D, N s/m, on z_r' - w_hat."""

    def __init__(self, p: ControllerParams):
        self.gain_n_s_m = p.damping_n_s_m


class MatchedDamping(Damping):
    """D scheduled from the identified vehicle to give it the design model's M/beta."""

    def __init__(self, p: ControllerParams):
        super().__init__(p)
        self.floor_n_s_m = p.damping_n_s_m
        self.model_mass_kg, self.model_damping_n_s_m = p.model_mass_kg, p.model_damping_n_s_m

    def follow(self, mass_kg: float, damping_n_s_m: float) -> None:
        want = mass_kg * self.model_damping_n_s_m / self.model_mass_kg - damping_n_s_m
        self.gain_n_s_m = min(max(self.floor_n_s_m, want), MATCH_MAX * self.model_damping_n_s_m)
