"""pi_schedule = "match" (with feedforward = "adaptive"): Table 1's PI slowed to the identified vehicle.

r = (M_hat/beta_hat) / (M_m/beta_m), at least 1 (a vehicle that coasts no
longer than the model keeps Table 1's PI) and at most PI_SLOW_MAX: the
PI's zero moves down by r (tau' = r tau_pi) and its gain by r^2
(K' = K_pi / r^2: the proportional gain K tau falls by r, the integral
gain K by r^2), so the loop's crossover follows the vehicle's own pole
down.  Why: the scheduled damping (controller/parts/damping.py) restores
the design's M/beta only for motions large enough for the thrusters to
act on (below one PWM pulse, about 5 mm/s on 66 kg, the leaky sigma-delta
delivers nothing), so for the small motions of a trim the ballast and the
PI see the bare vehicle, which at beta 5 left Table 1's PI a limit cycle.

The schedule says when and to what the PI is re-designed (only when K or
tau moves by more than PI_RETUNE_REL); the controller, which owns the PI,
re-discretises A(s) of eq. (26) in closed form and re-seats it so its
next output is unchanged (``ComposedController.redesign_pi``).
"""
from __future__ import annotations

from ..design import ControllerParams

PI_SLOW_MAX = 3.0        # the PI is slowed by at most this factor
PI_RETUNE_REL = 0.05     # ... and re-designed when the factor or the gain moves by more than 5 %


class PISchedule:
    """The PI's gain and zero for the identified vehicle; ``follow`` returns new ones or None."""

    def __init__(self, p: ControllerParams):
        self.base_k, self.base_tau_s = p.k_pi, p.tau_pi_s
        self.model_time_s = p.model_mass_kg / p.model_damping_n_s_m
        self.k, self.tau_s = p.k_pi, p.tau_pi_s          # the PI as designed now

    def follow(self, mass_kg: float, damping_n_s_m: float) -> tuple[float, float] | None:
        """(K, tau) to re-design the PI with, or None when they are within PI_RETUNE_REL of the present."""
        r = min(max(1.0, (mass_kg / damping_n_s_m) / self.model_time_s), PI_SLOW_MAX)
        k, tau = self.base_k / (r * r), self.base_tau_s * r
        k0, tau0 = self.k, self.tau_s
        if abs(k - k0) <= PI_RETUNE_REL * k0 and abs(tau - tau0) <= PI_RETUNE_REL * tau0:
            return None
        self.k, self.tau_s = k, tau
        return k, tau
