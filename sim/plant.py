"""The heave plant of the paper, eqs. (14)-(15), with the actuators of eqs. (27)-(30).

    (M_I + M_A + m) z'' = -D(z') + (M_I + m) g - nabla rho g + u2      (14)
    m' = -k m + u1      (paper, "leaky")   or   m' = u1   ("integrating")  (15)
    u1 = alpha1 * ballast_cmd,  u2 = alpha2 * pwm_cmd                    (27)-(28)

D(w) = beta w, plus optionally a quadratic term 0.5 rho Cd D L |w| w.
m(t) stays in the inertia (eq. 14, not the linearised eq. 16).  The tank
holds water in [tank_min, tank_max]; the vehicle cannot rise above the
surface (z >= 0).  Integrated by fixed-step RK4 with several substeps per
control period, commands held over the period.

SI units, depth and force positive down.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

TANK_MODELS = ("leaky", "integrating")


@dataclass(frozen=True)
class VehicleParams:
    mass_inertial_kg: float = 31.0
    mass_added_kg: float = 35.0
    damping_n_s_m: float = 15.8
    net_buoyancy_kg: float = 0.0        # nabla rho - M_I: positive floats up
    g_m_s2: float = 9.81
    rho_kg_m3: float = 1025.0
    tank_min_kg: float = 0.0
    tank_max_kg: float = 0.35
    tank_model: str = "leaky"
    tank_leak_1_s: float = 8e-3
    quadratic_drag: bool = False
    drag_cd: float = 1.05
    hull_diameter_m: float = 0.155
    hull_length_m: float = 2.0
    alpha1_kg_s: float = 1e-4
    alpha2_n: float = 0.343

    @property
    def displaced_mass_kg(self) -> float:
        return self.mass_inertial_kg + self.net_buoyancy_kg

    @property
    def quad_coeff_kg_m(self) -> float:
        if not self.quadratic_drag:
            return 0.0
        return 0.5 * self.rho_kg_m3 * self.drag_cd * self.hull_diameter_m * self.hull_length_m

    def with_(self, **changes) -> "VehicleParams":
        return replace(self, **changes)


@dataclass
class PlantState:
    t_s: float = 0.0
    depth_m: float = 0.0
    heave_m_s: float = 0.0
    tank_kg: float = 0.0


class HeavePlant:
    """Eq. (14)-(15) integrated with RK4; ``advance`` holds the commands over dt."""

    def __init__(self, vp: VehicleParams, state: PlantState | None = None, substeps: int = 5):
        if vp.tank_model not in TANK_MODELS:
            raise ValueError(f"tank_model {vp.tank_model!r} is not one of {TANK_MODELS}")
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.vp = vp
        self.state = state or PlantState()
        self.substeps = substeps
        self._mi = vp.mass_inertial_kg
        self._ma = vp.mass_added_kg
        self._beta = vp.damping_n_s_m
        self._b2 = vp.quad_coeff_kg_m
        self._g = vp.g_m_s2
        self._wg = vp.displaced_mass_kg * vp.g_m_s2        # nabla rho g
        self._leak = vp.tank_leak_1_s if vp.tank_model == "leaky" else 0.0
        self._mmin = vp.tank_min_kg
        self._mmax = vp.tank_max_kg

    def _deriv(self, z, w, m, u1, u2):
        if m <= self._mmin:
            m = self._mmin
        elif m >= self._mmax:
            m = self._mmax
        dm = u1 - self._leak * m
        if (m <= self._mmin and dm < 0.0) or (m >= self._mmax and dm > 0.0):
            dm = 0.0
        drag = self._beta * w + self._b2 * abs(w) * w
        acc = (-drag + (self._mi + m) * self._g - self._wg + u2) / (self._mi + self._ma + m)
        if z <= 0.0 and w <= 0.0 and acc < 0.0:
            acc = 0.0                      # resting at the surface
        return w, acc, dm

    def advance(self, dt_s: float, ballast_cmd: int, pwm_cmd: int) -> PlantState:
        """Advance by dt with the quantised commands held (eqs. 27-28 give the inputs)."""
        u1 = self.vp.alpha1_kg_s * ballast_cmd
        u2 = self.vp.alpha2_n * pwm_cmd
        return self.advance_inputs(dt_s, u1, u2)

    def advance_inputs(self, dt_s: float, u1_kg_s: float, u2_n: float) -> PlantState:
        s = self.state
        z, w, m = s.depth_m, s.heave_m_s, s.tank_kg
        h = dt_s / self.substeps
        f = self._deriv
        for _ in range(self.substeps):
            k1z, k1w, k1m = f(z, w, m, u1_kg_s, u2_n)
            k2z, k2w, k2m = f(z + 0.5 * h * k1z, w + 0.5 * h * k1w, m + 0.5 * h * k1m, u1_kg_s, u2_n)
            k3z, k3w, k3m = f(z + 0.5 * h * k2z, w + 0.5 * h * k2w, m + 0.5 * h * k2m, u1_kg_s, u2_n)
            k4z, k4w, k4m = f(z + h * k3z, w + h * k3w, m + h * k3m, u1_kg_s, u2_n)
            z += h / 6.0 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
            w += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
            m += h / 6.0 * (k1m + 2.0 * k2m + 2.0 * k3m + k4m)
            if z < 0.0:                    # the surface: no higher, no upward speed
                z = 0.0
                if w < 0.0:
                    w = 0.0
            if m < self._mmin:
                m = self._mmin
            elif m > self._mmax:
                m = self._mmax
        s.t_s += dt_s
        s.depth_m, s.heave_m_s, s.tank_kg = z, w, m
        return s
