"""Heave rate and acceleration from depth alone: a steady-state Kalman filter.

There is no IMU in this project's vehicle model, only a depth sensor, so
the ArduSub-style baseline (and the damping option of the complementary
controller, controller/parts/damping.py) estimate w = z' and a = z'' with the standard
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


def kalman_gains(rate_hz: float, noise_m: float, jerk: float) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """Steady-state Kalman gain of the constant-acceleration (white-jerk) model from depth alone.

    Continuous model x = (z, w, a), x' = A x + [0, 0, 1] j with j white of
    intensity q = jerk^2 (m^2/s^5); measured y = z + v, v of variance
    noise_m^2.  Over a tick T the zero-order-hold step of this chain of
    integrators is exact and closed form, F = [[1, T, T^2/2], [0, 1, T],
    [0, 0, 1]], and so is the process noise (Van Loan),
    Q = q [[T^5/20, T^4/8, T^3/6], [T^4/8, T^3/3, T^2/2], [T^3/6, T^2/2, T]].
    The a priori covariance P solves the discrete Riccati equation
    P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q (H = [1, 0, 0], R =
    noise_m^2), here by the structure-preserving doubling algorithm in
    plain floats (``_dare_doubling``), and K = P H' / (H P H' + R).
    Returns (F entries T, T^2/2) and the gain (k_z, k_w, k_a).
    """
    T = 1.0 / rate_hz
    q = jerk * jerk
    F = ((1.0, T, T * T / 2), (0.0, 1.0, T), (0.0, 0.0, 1.0))
    Q = ((q * T ** 5 / 20, q * T ** 4 / 8, q * T ** 3 / 6),
         (q * T ** 4 / 8, q * T ** 3 / 3, q * T ** 2 / 2),
         (q * T ** 3 / 6, q * T ** 2 / 2, q * T))
    r = noise_m * noise_m
    P = _dare_doubling(F, Q, r)
    s = P[0][0] + r
    return (F[0][1], F[0][2]), (P[0][0] / s, P[1][0] / s, P[2][0] / s)


def _matmul3(a, b):
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)] for i in range(3)]


def _solve3(w, b):
    """w^-1 b for 3 x 3 matrices: Gaussian elimination with partial pivoting."""
    m = [list(w[i]) + list(b[i]) for i in range(3)]
    for c in range(3):
        p = max(range(c, 3), key=lambda i: abs(m[i][c]))
        m[c], m[p] = m[p], m[c]
        for i in range(c + 1, 3):
            f = m[i][c] / m[c][c]
            for k in range(c, 6):
                m[i][k] -= f * m[c][k]
    x = [[0.0] * 3 for _ in range(3)]
    for j in range(3):
        for i in (2, 1, 0):
            v = m[i][3 + j]
            for k in range(i + 1, 3):
                v -= m[i][k] * x[k][j]
            x[i][j] = v / m[i][i]
    return x


def _dare_doubling(F, Q, r: float, max_doublings: int = 100) -> list[list[float]]:
    """Stabilising solution of P = F P F' - F P H'(H P H' + r)^-1 H P F' + Q, H = [1, 0, 0], r > 0.

    The structure-preserving doubling algorithm (Chu, Fan and Lin 2005) for
    X = A' X (I + G X)^-1 A + Q with A = F', G = H' H / r:

        W = I + G_k H_k,
        A_k+1 = A_k W^-1 A_k,  G_k+1 = G_k + A_k W^-1 G_k A_k',  H_k+1 = H_k + A_k' H_k W^-1 A_k,

    from A_0 = A, G_0 = G, H_0 = Q; H_k -> P quadratically (the k-th step
    covers 2^k steps of the Riccati recursion), so a filter whose poles sit
    close to z = 1 (a high rate, little jerk) needs tens of doublings where
    the recursion would need thousands of steps.  Stops when a doubling no
    longer moves any entry of H by more than 1e-15 of its scale
    sqrt(H_ii H_jj).  It is the equation scipy.linalg.solve_discrete_are
    (F', H', Q, r) solves; on this one, whose entries span q T^5 to 1/r,
    the doubling is the more accurate of the two (tests/controller/test_design.py
    compares both with a 50-digit solution where they differ).
    """
    a = [[F[j][i] for j in range(3)] for i in range(3)]          # A = F'
    g = [[1.0 / r, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    h = [list(row) for row in Q]
    for _ in range(max_doublings):
        w = [[(1.0 if i == j else 0.0) + g[i][0] * h[0][j] + g[i][1] * h[1][j] + g[i][2] * h[2][j]
              for j in range(3)] for i in range(3)]
        wa = _solve3(w, a)
        wg = _solve3(w, g)
        at = [[a[j][i] for j in range(3)] for i in range(3)]
        dh = _matmul3(_matmul3(at, h), wa)
        dg = _matmul3(_matmul3(a, wg), at)
        a = _matmul3(a, wa)
        h_new = [[h[i][j] + dh[i][j] for j in range(3)] for i in range(3)]
        g = [[g[i][j] + dg[i][j] for j in range(3)] for i in range(3)]
        moved = any(abs(h_new[i][j] - h[i][j]) > 1e-15 * math.sqrt(abs(h_new[i][i] * h_new[j][j]))
                    for i in range(3) for j in range(3))
        h = h_new
        if not moved:
            break
    return h


class DepthKalman:
    """z, w, a (SI, down positive) from depth samples; fixed gains, a few multiply-adds per tick.

    One ``update`` per tick.  When the depth message comes slower than the
    loop runs, most ticks carry no new sample (``fresh`` False): they only
    predict, and the sample that does come is folded in with the steady-state
    gain for the period it really came after (n ticks: the gain of the same
    model sampled at rate_hz / n, exact since n steps of F are F over n T).
    Correcting every tick with the every-tick gain instead would fold one
    sample in n times, and predicting with it between samples can diverge.
    The gains for each n seen are computed once and kept (``MAX_TICKS`` at most).
    """

    MAX_TICKS = 100            # a sample after more ticks than this takes this many's gain

    def __init__(self, rate_hz: float, noise_m: float, jerk: float):
        self.rate_hz, self.noise_m, self.jerk = rate_hz, noise_m, jerk
        (self.T, self.T2), gains = kalman_gains(rate_hz, noise_m, jerk)
        self.kz, self.kw, self.ka = gains
        self._gains = {1: gains}
        self.reset()

    def reset(self) -> None:
        self.z = self.w = self.a = 0.0
        self.started = False
        self.ticks_since_sample = 0

    def take_over(self, other: "DepthKalman") -> None:
        """Carry on from another filter's estimate (a retune)."""
        self.z, self.w, self.a, self.started = other.z, other.w, other.a, other.started
        self.ticks_since_sample = other.ticks_since_sample

    def gains(self, n: int) -> tuple[float, float, float]:
        """The gain for a sample that comes n ticks after the last."""
        n = min(max(n, 1), self.MAX_TICKS)
        g = self._gains.get(n)
        if g is None:
            g = self._gains[n] = kalman_gains(self.rate_hz / n, self.noise_m, self.jerk)[1]
        return g

    def update(self, z_meas: float, fresh: bool = True) -> None:
        """One tick.  ``fresh`` False: z_meas is the sample already folded in on an earlier
        tick (the depth message comes slower than the loop runs), so the tick only predicts."""
        if not self.started:
            self.z, self.w, self.a = z_meas, 0.0, 0.0
            self.started = True
            return
        a = self.a
        w = self.w + self.T * a
        z = self.z + self.T * self.w + self.T2 * a
        n = self.ticks_since_sample + 1
        if not fresh:
            self.z, self.w = z, w
            self.ticks_since_sample = n
            return
        kz, kw, ka = (self.kz, self.kw, self.ka) if n == 1 else self.gains(n)
        self.ticks_since_sample = 0
        r = z_meas - z
        self.z = z + kz * r
        self.w = w + kw * r
        self.a = a + ka * r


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

    Per tick: correct(y) with the measurement (skipped on a tick with no new
    sample), then predict(u) with the force applied over the coming tick;
    plain floats, about 50 multiply-adds.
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
