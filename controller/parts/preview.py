"""preview = "setpoint": the reference driven by the planned setpoint its own lag ahead.

On a planned profile the caller knows the setpoint ahead; the step is
given z_d(t + L), L = T1 + T2 + T/2 (``horizon_s``, the controller's
``preview_s``; T/2 for the hold of z_d over the tick), and the reference
(controller/parts/reference.py) is driven by it instead of z_d(t).  Along
a ramp of speed v the reference then has no lag (the filter's
v (T1 + T2 + T/2) is taken back by the lead); at the ramp's end it starts
to coast T1 + T2 early and glides in along exp(-t/T1).  Since T1 = M/beta,
the feedforward along it is beta times the (led) setpoint's rate, so it
never brakes and its impulse is beta times the distance.  So the cap on
T1 that ``adaptive`` needs without a preview (it pays for the tracking
with a braking thrust) is lifted to PREVIEW_T1_MAX_S.  A live setpoint
(from MAVLink or Zenoh) has no future: the caller passes nothing and the
step uses z_d(t), which for a constant setpoint is the same thing.
"""
from __future__ import annotations

PREVIEW_T1_MAX_S = 30.0  # the reference's coasting time constant at most this (the preview horizon)


class SetpointPreview:
    """How far ahead the reference looks, and how slow it may then coast."""

    def __init__(self, rate_hz: float):
        self.half_tick_s = 0.5 * (1.0 / rate_hz)   # the hold of z_d lags it half a tick more
        self.horizon_s = 0.0

    def coasting_time_s(self, mass_kg: float, damping_n_s_m: float, model_time_s: float) -> float:
        """T1 for an identified vehicle: its own M/beta, at least the model's, at most PREVIEW_T1_MAX_S."""
        return min(max(mass_kg / damping_n_s_m, model_time_s), PREVIEW_T1_MAX_S)

    def set_lag(self, t1_s: float, t2_s: float) -> None:
        """The reference's lag for these time constants: the horizon of the setpoint it is given."""
        self.horizon_s = t1_s + t2_s + self.half_tick_s
