"""The depth the loop runs on, and the heave rate it damps: as measured, or filtered through the model.

Both parts have ``measure(depth_m, fresh) -> depth for the loop`` (once a
tick, before the law), ``rate_m_s`` (the heave-rate estimate after it),
``held_m`` (the estimate a held sample stands for: what the identifier is
given when no new sample came), ``reset`` and ``take_over(old)``.

MeasuredDepth (damping or identification without depth_filter)
    The loop runs on the depth as measured; the heave rate comes from the
    depth-only Kalman filter of controller/estimator.DepthKalman.

ModelFilteredDepth, depth_filter = "model"
    The loop (PI, reference, D) runs on depth filtered by the Kalman filter
    of controller/estimator.ModelKalman: the heave model (M, beta: the
    identified ones with feedforward = "adaptive", ``follow``, else the
    model's) driven by the force the controller applied (thrust plus its
    tank model's force: ``predict``), with an unknown steady force d that
    may wander at depth_filter_force_walk_n N/sqrt(s).  With 1e-4 it
    corrects the model at about 0.03 Hz, so the sensor's noise between 0.03
    and 0.1 Hz, which the split sends to the tank, is cut by more than half,
    and the noise above by a factor of 5-100.  The identifier keeps the raw
    depth (its data must not come from the model it estimates); D uses the
    filter's heave rate.  Cost: a wrong model is believed for about 30 s,
    so the filter is only as good as the identification.  ``error_m`` in
    the controller's output stays z_d - z as measured.

depth_delay_s (with depth_filter = "model")
    A sensor that reports depth L = round(depth_delay_s x rate) ticks late
    puts that lag inside the loop and skews the identification (each depth
    paired with a force L ticks younger reads M as M + beta tau).  The
    model filter then runs L ticks behind, where the sample is, predicting
    with the force of that tick; its estimate is brought to now through the
    L forces applied since (ModelKalman.ahead), and that is the depth and
    heave rate the loop uses.  The identifier gets the same delayed force
    (``predict`` returns it).
"""
from __future__ import annotations

from collections import deque

from ..design import ControllerParams
from ..estimator import DepthKalman, ModelKalman


class MeasuredDepth:
    """Depth as measured; heave rate from the depth-only Kalman filter."""

    def __init__(self, p: ControllerParams):
        self.estimator = DepthKalman(p.rate_hz, p.estimator_noise_m, p.estimator_jerk_m_s3)
        self.rate_m_s = 0.0

    def reset(self, force_n: float = 0.0) -> None:
        self.estimator.reset()
        self.rate_m_s = 0.0

    def take_over(self, old) -> None:
        if isinstance(old, MeasuredDepth):
            self.estimator.take_over(old.estimator)
            self.rate_m_s = old.rate_m_s

    @property
    def held_m(self) -> float:
        return self.estimator.z

    def measure(self, depth_m: float, fresh: bool) -> float:
        est = self.estimator
        est.update(depth_m, fresh)
        self.rate_m_s = est.w
        return depth_m


class ModelFilteredDepth:
    """Depth and heave rate from the model filter, run depth_delay_s behind and brought to now."""

    def __init__(self, p: ControllerParams):
        self.filter = ModelKalman(p.rate_hz, p.model_mass_kg, p.model_damping_n_s_m, p.estimator_noise_m,
                                  p.depth_filter_force_walk_n)
        self.lag_ticks = int(round(p.depth_delay_s * p.rate_hz))
        # the forces of the last lag ticks, oldest first (a full queue drops its oldest on append)
        self.past_n = deque([0.0] * self.lag_ticks, maxlen=self.lag_ticks)
        self.rate_m_s = 0.0

    def reset(self, force_n: float = 0.0) -> None:
        """At rest: the filter starts afresh, the forces of the last lag ticks were force_n."""
        self.filter.reset()
        self.past_n.extend([force_n] * self.lag_ticks)
        self.rate_m_s = 0.0

    def take_over(self, old) -> None:
        """Keep what the old filter knows; its queue of forces if the delay is the same."""
        if isinstance(old, ModelFilteredDepth):
            self.filter.carry_state(old.filter)
            if old.lag_ticks == self.lag_ticks:
                self.past_n.extend(old.past_n)
            self.rate_m_s = old.rate_m_s

    def follow(self, mass_kg: float, damping_n_s_m: float) -> None:
        self.filter.set_model(mass_kg, damping_n_s_m)

    @property
    def held_m(self) -> float:
        return self.filter.z

    def measure(self, depth_m: float, fresh: bool) -> float:
        kf = self.filter
        # a held sample is not folded in twice
        z = kf.correct(depth_m) if fresh or not kf.started else kf.z
        if self.lag_ticks:
            # the sample measured the vehicle lag ticks ago: bring it to now
            z, self.rate_m_s = kf.ahead(self.past_n)
        else:
            self.rate_m_s = kf.w
        return z

    def predict(self, force_n: float) -> float:
        """Step the filter with the force of its own tick (lag ticks ago); returns that force."""
        if self.lag_ticks:
            past = self.past_n
            then = past[0]
            past.append(force_n)
            force_n = then
        self.filter.predict(force_n)
        return force_n
