"""Online identification of the heave model (M, beta, buoyancy force) from what was applied.

Newton along the heave axis, M w' + beta w = F + b, integrated from 0 to t:

    M w(t) + beta z(t) = C + I(t) + b t,      I(t) = integral of F

where F is the force the controller applied (thrust alpha2 * pwm plus the
ballast force of its tank model, held over each tick) and b the unknown
constant force (weight minus buoyancy, positive down).  Averaged over a
window of W seconds, w becomes v_bar = (z_end - z_start) / W and z its
window mean z_bar; the difference of two consecutive windows removes C:

    M dv + beta dz - b W = dI,   dv = v_bar2 - v_bar1,  dz = z_bar2 - z_bar1,
                                 dI = mean of I over window 2 - mean over window 1

(dI = J1 + A2 - A1: the first window's impulse and the windows' mean
impulse since their start, all known exactly).  No velocity estimate
enters: dv = (z2 - 2 z1 + z0) / W is made of three depth samples, its
noise sqrt(6) sigma / W (2.4 mm/s for 2 mm and 2 s, against 24 mm/s for
the depth-only Kalman filter's rate), and dz averages 2 n samples.  With
theta = (M, beta, b) and phi = (dv, dz, -W) this is the linear regression
dI = phi . theta, solved by recursive least squares with exponential
forgetting (memory_s), started from the design's prior (nominal M and
beta, b = 0, prior standard deviations prior_sd), equation noise noise_n_s.

Two guards against a long hold, where there is nothing to learn:

* a window pair whose dv and dz are both within excite_sigmas of their
  noise (from the sensor's depth_noise_m) is not used: least squares on
  regressors that are only noise reads the vehicle as lighter and less
  damped than it is (the mass ran to its 20 kg bound in 40 minutes of a
  noisy hold before this gate);
* forgetting with no excitation would blow the covariance up; it is
  capped at the prior's, so the estimate never becomes more uncertain
  than it started.

The regressors are made of noisy depths, and least squares on noisy
regressors reads their noise as part of the signal (errors in variables):
with 2 mm of noise the paper's profile, which excites dv only at the ramp's
two ends, read the 66 kg vehicle as 40-47 kg.  The sensor's noise is measured
from the depth's second differences, sigma^2 = E[(z_k - 2 z_k-1 + z_k-2)^2] / 6
for white noise (a motion's own second difference, a T^2, is 0.1 mm at
0.01 m/s^2 and 10 Hz), averaged over NOISE_MEMORY_S; from it follows the
regressors' noise covariance per window pair, Sigma = diag(6 sigma^2 / W^2,
(2 n - 1.5) sigma^2 / n^2, 0) (dv and dz share no sample with a non-zero
weight in both: uncorrelated).  Measured, not configured: a sensor quieter
than depth_noise_m is not over-corrected (with 2 mm assumed on a perfect
sensor the 66 kg vehicle read as 100-140 kg).
The estimate reported is the bias-compensated one (Zheng's bias-eliminated
least squares): with P the least-squares covariance for equation noise r
and N the forgetting-weighted count of windows used,

    (I - (N / r) P Sigma) theta = theta_LS,

solved in closed form when a window closes; where that matrix is nearly
singular (a correction of more than BC_MAX_GAIN times) the plain
least-squares estimate is kept.

Estimates are clamped to plausible ranges (M in [m_lo, m_hi], beta in
[b_lo, b_hi]).  Work per tick: four additions and the noise's running
mean; per window: a 3 x 3 RLS update and the 2 x 2 compensation solve in
plain floats, in place (no allocation).
"""
from __future__ import annotations

BC_MAX_GAIN = 3.0     # the bias compensation may scale an estimate by at most this much
NOISE_MEMORY_S = 60.0  # the sensor noise's running mean (of squared second differences) remembers this long


class HeaveIdentifier:
    def __init__(self, rate_hz: float, mass_kg: float, damping_n_s_m: float, window_s: float = 2.0,
                 memory_s: float = 300.0, prior_sd=(30.0, 15.0, 0.5), noise_n_s: float = 0.2,
                 mass_range=(20.0, 300.0), damping_range=(1.0, 300.0), depth_noise_m: float = 0.002,
                 excite_sigmas: float = 3.0, compensate: bool = True):
        self.T = 1.0 / rate_hz
        self.n = max(1, int(round(window_s * rate_hz)))
        self.W = self.n * self.T
        self.lam = 1.0 - self.W / memory_s if memory_s > self.W else 0.5
        self.theta0 = (float(mass_kg), float(damping_n_s_m), 0.0)
        self.p0 = tuple(sd * sd for sd in prior_sd)
        self.r = noise_n_s * noise_n_s
        # the regressors' own noise: dv = (z2 - 2 z1 + z0) / W; dz, the difference of two n-sample means
        self.dv_min = excite_sigmas * 6.0 ** 0.5 * depth_noise_m / self.W
        self.dz_min = excite_sigmas * (2.0 / self.n) ** 0.5 * depth_noise_m
        self.k_dv = 6.0 / self.W ** 2                       # var(dv) per sigma^2
        self.k_dz = (2.0 * self.n - 1.5) / self.n ** 2      # var(dz) per sigma^2
        self.noise_a = min(1.0, self.T / NOISE_MEMORY_S)
        self.compensate = compensate
        self.m_lo, self.m_hi = mass_range
        self.b_lo, self.b_hi = damping_range
        self.reset()

    def reset(self) -> None:
        self.theta = list(self.theta0)       # least squares
        self.est = list(self.theta0)         # ... bias-compensated: what is reported
        self.n_used = 0.0                    # forgetting-weighted count of windows used
        self.noise_var = 0.0                 # the sensor's noise variance as measured (m^2)
        self.z1 = self.z2 = None             # the last two depths, for the second difference
        p = self.p0
        self.P = [[p[0], 0.0, 0.0], [0.0, p[1], 0.0], [0.0, 0.0, p[2]]]
        self.count = 0
        self.z0 = 0.0
        self.sz = self.si = self.il = 0.0     # this window: sum of depths, of mean impulse, impulse so far
        self.pv = self.pz = self.pa = self.pj = 0.0   # the last closed window: v_bar, z_bar, A, J
        self.have_prev = False
        self.started = False
        self.windows = 0

    def take_over(self, old: "HeaveIdentifier") -> None:
        """Keep what the old identifier learnt and measured (a retune); the next window starts afresh.

        The least-squares estimate, its covariance, the count of windows used
        and the measured sensor noise carry over, and the bias compensation is
        done again with them.
        """
        self.theta, self.P, self.n_used, self.noise_var = old.theta, old.P, old.n_used, old.noise_var
        self.z1, self.z2 = old.z1, old.z2
        self._compensate()

    @property
    def mass_kg(self) -> float:
        return min(max(self.est[0], self.m_lo), self.m_hi)

    @property
    def damping_n_s_m(self) -> float:
        return min(max(self.est[1], self.b_lo), self.b_hi)

    @property
    def offset_n(self) -> float:
        return self.est[2]

    def update(self, z_m: float, applied_n: float) -> bool:
        """Call once per tick with this tick's depth and the force about to be applied over the tick.

        Returns True when a window closed and the estimate moved.
        """
        moved = False
        z1 = self.z1
        if z1 is not None and self.z2 is not None:
            d2 = z_m - 2.0 * z1 + self.z2
            self.noise_var += self.noise_a * (d2 * d2 / 6.0 - self.noise_var)
        self.z2, self.z1 = z1, z_m
        if not self.started:
            self.z0, self.count, self.started = z_m, 0, True
        elif self.count == self.n:
            n, W = self.n, self.W
            v_bar = (z_m - self.z0) / W
            z_bar = (self.sz - 0.5 * self.z0 + 0.5 * z_m) / n          # trapezoid: z is sampled at ticks
            a = self.si / n
            if self.have_prev:
                dv, dz = v_bar - self.pv, z_bar - self.pz
                if abs(dv) > self.dv_min or abs(dz) > self.dz_min:
                    self._rls(dv, dz, -W, self.pj + a - self.pa)
                    moved = True
            self.pv, self.pz, self.pa, self.pj, self.have_prev = v_bar, z_bar, a, self.il, True
            self.z0, self.count = z_m, 0
            self.sz = self.si = self.il = 0.0
        self.sz += z_m
        i0 = self.il
        self.il = i0 + applied_n * self.T
        self.si += 0.5 * (i0 + self.il)         # the impulse's mean over the tick (it grows linearly)
        self.count += 1
        return moved

    def _cap(self, i: int) -> None:
        P = self.P
        if P[i][i] > self.p0[i]:
            scale = (self.p0[i] / P[i][i]) ** 0.5
            P[i][0] *= scale
            P[i][1] *= scale
            P[i][2] *= scale
            P[0][i] *= scale
            P[1][i] *= scale
            P[2][i] *= scale

    def _rls(self, x0: float, x1: float, x2: float, y: float) -> None:
        P, th, lam = self.P, self.theta, self.lam
        # P phi
        p0 = P[0][0] * x0 + P[0][1] * x1 + P[0][2] * x2
        p1 = P[1][0] * x0 + P[1][1] * x1 + P[1][2] * x2
        p2 = P[2][0] * x0 + P[2][1] * x1 + P[2][2] * x2
        denom = lam * self.r + x0 * p0 + x1 * p1 + x2 * p2
        k0, k1, k2 = p0 / denom, p1 / denom, p2 / denom
        err = y - (x0 * th[0] + x1 * th[1] + x2 * th[2])
        th[0] += k0 * err
        th[1] += k1 * err
        th[2] += k2 * err
        r0, r1, r2 = P
        r0[0] = (r0[0] - k0 * p0) / lam
        r0[1] = (r0[1] - k0 * p1) / lam
        r0[2] = (r0[2] - k0 * p2) / lam
        r1[0] = (r1[0] - k1 * p0) / lam
        r1[1] = (r1[1] - k1 * p1) / lam
        r1[2] = (r1[2] - k1 * p2) / lam
        r2[0] = (r2[0] - k2 * p0) / lam
        r2[1] = (r2[1] - k2 * p1) / lam
        r2[2] = (r2[2] - k2 * p2) / lam
        self._cap(0)                        # never more uncertain than the prior
        self._cap(1)
        self._cap(2)
        if th[0] < self.m_lo:
            th[0] = self.m_lo
        elif th[0] > self.m_hi:
            th[0] = self.m_hi
        if th[1] < self.b_lo:
            th[1] = self.b_lo
        elif th[1] > self.b_hi:
            th[1] = self.b_hi
        self.windows += 1
        self.n_used = lam * self.n_used + 1.0
        self._compensate()

    def _compensate(self) -> None:
        """est from (I - (N/r) P Sigma) est = theta; Sigma has only its first two diagonal terms."""
        th, est = self.theta, self.est
        est[0], est[1], est[2] = th                # plain least squares unless compensated below
        if not self.compensate:
            return
        P = self.P
        q = self.n_used * self.noise_var / self.r
        cv, cz = q * self.k_dv, q * self.k_dz
        a, b = 1.0 - cv * P[0][0], -cz * P[0][1]
        c, d = -cv * P[1][0], 1.0 - cz * P[1][1]
        det = a * d - b * c
        if det <= 1.0 / BC_MAX_GAIN:
            return
        m = (d * th[0] - b * th[1]) / det
        k = (a * th[1] - c * th[0]) / det
        g = BC_MAX_GAIN
        if th[0] / g <= m <= th[0] * g and th[1] / g <= k <= th[1] * g:
            est[0], est[1], est[2] = m, k, th[2] + cv * P[2][0] * m + cz * P[2][1] * k
