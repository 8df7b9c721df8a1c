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
