"""Online identification of the heave model (M, beta, buoyancy force) from what was applied.

Newton along the heave axis, integrated over a window of W seconds
(ticks k0 .. k0 + N - 1, commands held over each tick):

    M (w1 - w0) + beta (z1 - z0) = J + b W,    J = sum of F_k T

where F_k is the force the controller applied over tick k (thrust
alpha2 * pwm plus the ballast force of its tank model) and b the
unknown constant force (weight minus buoyancy, positive down).  With
theta = (M, beta, b) and the regressor phi = (dw, dz, -W) this is the
linear regression J = phi . theta.  It is solved by recursive least squares
with exponential forgetting (memory_s), started from the design's prior
(nominal M and beta, b = 0, prior standard deviations prior_sd) with an
equation noise of noise_n_s (the velocity estimate's error times M and the
depth noise times beta: about 0.2 N s).  Forgetting with no excitation (a
long hold) would blow the covariance up; it is capped at the prior's, so
the estimate can never become more uncertain than it started.

Integrated windows need no differentiation of the depth: dz comes from
two depth samples, dw from the depth-only Kalman filter's velocity (its
error enters through M dw, small at hover), J is known exactly.

Estimates are clamped to plausible ranges (M in [m_lo, m_hi], beta in
[b_lo, b_hi]).  Work per tick: two additions; per window: a 3 x 3 RLS
update in plain floats, in place (no allocation).
"""
from __future__ import annotations


class HeaveIdentifier:
    def __init__(self, rate_hz: float, mass_kg: float, damping_n_s_m: float, window_s: float = 2.0,
                 memory_s: float = 300.0, prior_sd=(30.0, 15.0, 0.5), noise_n_s: float = 0.2,
                 mass_range=(20.0, 300.0), damping_range=(1.0, 300.0)):
        self.T = 1.0 / rate_hz
        self.n = max(1, int(round(window_s * rate_hz)))
        self.W = self.n * self.T
        self.lam = 1.0 - self.W / memory_s if memory_s > self.W else 0.5
        self.theta0 = (float(mass_kg), float(damping_n_s_m), 0.0)
        self.p0 = tuple(sd * sd for sd in prior_sd)
        self.r = noise_n_s * noise_n_s
        self.m_lo, self.m_hi = mass_range
        self.b_lo, self.b_hi = damping_range
        self.reset()

    def reset(self) -> None:
        self.theta = list(self.theta0)
        p = self.p0
        self.P = [[p[0], 0.0, 0.0], [0.0, p[1], 0.0], [0.0, 0.0, p[2]]]
        self.count = 0
        self.J = 0.0
        self.z0 = self.w0 = 0.0
        self.started = False
        self.windows = 0

    @property
    def mass_kg(self) -> float:
        return min(max(self.theta[0], self.m_lo), self.m_hi)

    @property
    def damping_n_s_m(self) -> float:
        return min(max(self.theta[1], self.b_lo), self.b_hi)

    @property
    def offset_n(self) -> float:
        return self.theta[2]

    def update(self, z_m: float, w_m_s: float, applied_n: float) -> bool:
        """Call once per tick with this tick's depth, velocity estimate and the force about to be applied.

        Returns True when a window closed and the estimate moved.
        """
        if not self.started:
            self.z0, self.w0, self.J, self.count, self.started = z_m, w_m_s, 0.0, 0, True
        elif self.count == self.n:
            self._rls(w_m_s - self.w0, z_m - self.z0, -self.W, self.J)
            self.z0, self.w0, self.J, self.count = z_m, w_m_s, 0.0, 0
            self.J += applied_n * self.T
            self.count += 1
            return True
        self.J += applied_n * self.T
        self.count += 1
        return False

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
