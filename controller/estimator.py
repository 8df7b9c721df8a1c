"""Heave rate and acceleration from depth alone: a steady-state Kalman filter.

There is no IMU in this project's vehicle model, only a depth sensor, so
the ArduSub-style baseline (and the damping option of the augmented
complementary controller) estimate w = z' and a = z'' with the standard
constant-acceleration ("white-jerk") Kalman filter:

    x = (z, w, a),  x' = A x + (0, 0, 1) j,  j white with intensity q = jerk^2,
    y = z + v,      v white with variance noise_m^2 (a Bar30 is about 2 mm).

The gain is the steady-state one, computed once: the filter is then a
fixed third-order observer (an alpha-beta-gamma filter) whose bandwidth is
set by (q / noise^2)^(1/6), about 6 rad/s for the defaults (jerk 0.5 m/s^3
per sqrt(Hz), noise 2 mm).  Per tick: predict, then correct by the gain
times the innovation; a few multiply-adds.  It starts at the first sample
with w = a = 0.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import linalg, signal


def kalman_gains(rate_hz: float, noise_m: float, jerk: float) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """Steady-state Kalman gain of the constant-acceleration (white-jerk) model from depth alone.

    Continuous model x = (z, w, a), x' = A x + [0, 0, 1] j with j white of
    intensity q = jerk^2 (m^2/s^5); measured y = z + v, v of variance
    noise_m^2.  A and the input are discretised with scipy.signal.cont2discrete
    (zero-order hold: exact for this chain of integrators), the process noise
    in closed form (Van Loan), and the gain from the discrete Riccati
    equation.  Returns (F entries T, T^2/2) and the gain (k_z, k_w, k_a).
    """
    T = 1.0 / rate_hz
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    Bc = np.array([[0.0], [0.0], [1.0]])
    F, _, _, _, _ = signal.cont2discrete((A, Bc, np.eye(3), np.zeros((3, 1))), T, method="zoh")
    q = jerk * jerk
    Q = q * np.array([[T ** 5 / 20, T ** 4 / 8, T ** 3 / 6],
                      [T ** 4 / 8, T ** 3 / 3, T ** 2 / 2],
                      [T ** 3 / 6, T ** 2 / 2, T]])
    H = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[noise_m * noise_m]])
    P = linalg.solve_discrete_are(F.T, H.T, Q, R)          # a priori covariance
    K = P @ H.T / (H @ P @ H.T + R)
    return (float(F[0, 1]), float(F[0, 2])), tuple(float(x) for x in K[:, 0])


class DepthKalman:
    """z, w, a (SI, down positive) from depth samples; fixed gains, a few multiply-adds per tick."""

    def __init__(self, rate_hz: float, noise_m: float, jerk: float):
        (self.T, self.T2), (self.kz, self.kw, self.ka) = kalman_gains(rate_hz, noise_m, jerk)
        self.reset()

    def reset(self) -> None:
        self.z = self.w = self.a = 0.0
        self.started = False

    def update(self, z_meas: float) -> None:
        if not self.started:
            self.z, self.w, self.a = z_meas, 0.0, 0.0
            self.started = True
            return
        a = self.a
        w = self.w + self.T * a
        z = self.z + self.T * self.w + self.T2 * a
        r = z_meas - z
        self.z = z + self.kz * r
        self.w = w + self.kw * r
        self.a = a + self.ka * r


class ModelKalman:
    """Depth, heave rate and an unknown steady force from depth *and* the force applied.

    The depth-only filter above knows nothing of the vehicle: any depth
    wiggle inside its bandwidth could be real.  This one knows the heave
    model and what was commanded, so a 0.3 mm wiggle at 0.05 Hz that no
    applied force explains is taken for what it is, sensor noise:

        x = (z, w, d),  z' = w,  M w' = -beta w + u + d,  d' = white (force walk),
        y = z + v,      v white with variance noise_m^2,

    u the force the controller applied (thrust plus the ballast's force
    through the controller's tank model), d whatever else acts: the
    buoyancy offset, model error.  The step is the exact (zero-order hold)
    discretisation, in closed form so the model can follow an online
    identification (``set_model``) without scipy on the hot path; the
    covariance is propagated each tick (the time-varying Kalman filter, so
    d is learnt fast at the start, from a prior of ``force_sd_n``, and then
    held).  ``force_walk_n`` (N/sqrt(s)) is how fast d may wander: small
    means little of the sensor's noise gets through, and a slow correction
    of a model that is wrong.

    A model that is wrong (a mis-identified vehicle: a noisy, lightly
    damped one on a short climb) would be believed for tens of seconds.
    The filter watches its own consistency: the normalised innovation
    squared r^2 / S, averaged over nis_tau_s, is 1 when the model explains
    the depth; above nis_max the unknown force's variance is doubled each
    tick (up to its prior), so d absorbs what the model misses within a
    few ticks instead of a minute.  With it the worst noisy beta-5 profile
    of the full study grid went from 2.9 times the paper's RMS to 0.8
    (``scheduled``; its default-grid counts are unchanged).  Doubling a
    diagonal variance adds a positive semi-definite matrix, so P stays a
    covariance.  nis_max = 0 turns it off.

    Per tick: correct(y) with the measurement, then predict(u) with the
    force applied over the coming tick; plain floats, about 50 multiply-adds.
    """

    def __init__(self, rate_hz: float, mass_kg: float, damping_n_s_m: float, noise_m: float,
                 force_walk_n: float, force_sd_n: float = 1.0, nis_max: float = 4.0, nis_tau_s: float = 5.0):
        self.T = 1.0 / rate_hz
        self.R = noise_m * noise_m
        self.qd = force_walk_n * force_walk_n * self.T
        self.force_sd_n = force_sd_n
        self.nis_max = nis_max
        self.nis_lam = math.exp(-self.T / nis_tau_s)
        self.set_model(mass_kg, damping_n_s_m)
        self.reset()

    def set_model(self, mass_kg: float, damping_n_s_m: float) -> None:
        """Closed-form ZOH step of z' = w, M w' = -beta w + u + d (beta > 0)."""
        T, b = self.T, damping_n_s_m
        a = b / mass_kg
        e = math.exp(-a * T)
        s = (1.0 - e) / a                              # integral of exp(-a t) over the tick
        self.f_zw, self.f_ww = s, e
        self.g_z, self.g_w = (T - s) / b, (1.0 - e) / b  # of a held force, on z and on w

    def reset(self) -> None:
        self.z = self.w = self.d = 0.0
        self.p00 = self.p01 = self.p02 = self.p11 = self.p12 = self.p22 = 0.0
        self.nis = 1.0
        self.started = False

    def carry_state(self, other: "ModelKalman") -> None:
        """Take over another filter's estimate, covariance and consistency average (a retune)."""
        for k in ("z", "w", "d", "p00", "p01", "p02", "p11", "p12", "p22", "nis", "started"):
            setattr(self, k, getattr(other, k))

    def correct(self, z_meas: float) -> float:
        """Fold in one depth sample; returns the filtered depth."""
        if not self.started:
            self.z, self.w, self.d = z_meas, 0.0, 0.0
            self.p00, self.p01, self.p02 = self.R, 0.0, 0.0
            self.p11, self.p12, self.p22 = 0.0, 0.0, self.force_sd_n * self.force_sd_n
            self.started = True
            return z_meas
        r = z_meas - self.z
        p00, p01, p02 = self.p00, self.p01, self.p02
        inv = 1.0 / (p00 + self.R)
        if self.nis_max > 0.0:
            self.nis = self.nis_lam * self.nis + (1.0 - self.nis_lam) * r * r * inv
            if self.nis > self.nis_max and self.p22 < self.force_sd_n * self.force_sd_n:
                self.p22 *= 2.0                  # the model does not explain the depth: let d move
        k0, k1, k2 = p00 * inv, p01 * inv, p02 * inv
        self.z += k0 * r
        self.w += k1 * r
        self.d += k2 * r
        # P <- (I - K H) P, H = (1, 0, 0)
        self.p11 -= k1 * p01
        self.p12 -= k1 * p02
        self.p22 -= k2 * p02
        self.p00, self.p01, self.p02 = p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02
        return self.z

    def ahead(self, forces_n) -> tuple[float, float]:
        """(z, w) after the held forces given, one a tick, from the estimate (it is not changed).

        With a sensor that reports depth lag ticks late, the filter runs lag
        ticks behind (a sample corrects the state it measured) and this
        brings its estimate to now through the forces applied since.
        """
        a, c, gz, gw, d = self.f_zw, self.f_ww, self.g_z, self.g_w, self.d
        z, w = self.z, self.w
        for f in forces_n:
            u = f + d
            z += a * w + gz * u
            w = c * w + gw * u
        return z, w

    def predict(self, force_n: float) -> None:
        """Step over one tick with force_n held (positive down)."""
        a, c, gz, gw = self.f_zw, self.f_ww, self.g_z, self.g_w
        d = self.d
        u = force_n + d
        self.z += a * self.w + gz * u
        self.w = c * self.w + gw * u
        # P <- F P F' + Q, F = [[1, a, gz], [0, c, gw], [0, 0, 1]]
        p00, p01, p02, p11, p12, p22 = self.p00, self.p01, self.p02, self.p11, self.p12, self.p22
        r00 = p00 + a * p01 + gz * p02
        r01 = p01 + a * p11 + gz * p12
        r02 = p02 + a * p12 + gz * p22
        r11 = c * p11 + gw * p12
        r12 = c * p12 + gw * p22
        self.p00 = r00 + a * r01 + gz * r02
        self.p01 = c * r01 + gw * r02
        self.p02 = r02
        self.p11 = c * r11 + gw * r12
        self.p12 = r12
        self.p22 = p22 + self.qd
