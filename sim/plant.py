"""The heave plant of the paper, eqs. (14)-(15), with the actuators of eqs. (27)-(30).

    (M_I + M_A + m) z'' = -D(z') + (M_I + m) g - nabla rho g + u2      (14)
    m' = -k m + u1      (paper, "leaky")   or   m' = u1   ("integrating")  (15)
    u1 = alpha1 * ballast_cmd,  u2 = alpha2 * pwm_cmd                    (27)-(28)

D(w) = beta w, plus optionally a quadratic term 0.5 rho Cd D L |w| w.
m(t) stays in the inertia (eq. 14, not the linearised eq. 16).  The tank
holds water in [tank_min, tank_max]; the vehicle cannot rise above the
surface (z >= 0).  Integrated by fixed-step RK4 with several substeps per
control period, commands held over the period.

Real actuators are less ideal than eqs. (27)-(28) (the paper, section 3,
below eq. 15).  Each imperfection below is a VehicleParams field (the
[actuators] section of vehicle.toml), off by default; with all of them off
the plant is the paper's, computed by the same code as before they existed.

* thrust map: a dead band (|pwm| <= thruster_dead_band_pct gives no force),
  different newtons per percent up (pwm < 0) and down (pwm > 0), or instead
  a table of the force at each 10 % PWM step, linear between steps;
* thruster lag: the force follows the map through a first-order lag
  (f' = (F(pwm) - f) / thruster_lag_s), f a state integrated with the rest;
* ballast flows: command +1 lets in ballast_inflow_kg_s (1 + inflow_gain_1_m z)
  (the valve's pressure difference grows with depth), command -1 pumps out
  ballast_outflow_kg_s max(0, 1 - outflow_loss_1_m z) (the pump works
  against it), and after the command changes to -1 the pump moves no water
  for pump_delay_s.

SI units, depth and force positive down.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

TANK_MODELS = ("leaky", "integrating")
# The PWM steps of thrust_table_n, in order: -100, -90, ..., +100 percent.
THRUST_TABLE_PWM_PCT = tuple(range(-100, 101, 10))
# The fields of the actuator imperfections, with their "off" value.
ACTUATOR_IMPERFECTIONS = ("thruster_dead_band_pct", "thrust_up_n_per_pct", "thrust_down_n_per_pct",
                          "thrust_table_n", "thruster_lag_s", "ballast_inflow_kg_s", "inflow_gain_1_m",
                          "ballast_outflow_kg_s", "outflow_loss_1_m", "pump_delay_s")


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
    # actuator imperfections (the module's docstring); 0 / empty: off, the paper's eqs. (27)-(28)
    thruster_dead_band_pct: float = 0.0     # |pwm| <= this: no force (ignored with a table)
    thrust_up_n_per_pct: float = 0.0        # N per % for pwm < 0; 0: alpha2_n
    thrust_down_n_per_pct: float = 0.0      # N per % for pwm > 0; 0: alpha2_n
    thrust_table_n: tuple[float, ...] = ()  # force at THRUST_TABLE_PWM_PCT; replaces gains and dead band
    thruster_lag_s: float = 0.0             # first-order lag of the force
    ballast_inflow_kg_s: float = 0.0        # valve inflow at the surface, command +1; 0: alpha1_kg_s
    inflow_gain_1_m: float = 0.0            # inflow(z) = ballast_inflow_kg_s (1 + inflow_gain_1_m z)
    ballast_outflow_kg_s: float = 0.0       # pump outflow at the surface, command -1; 0: alpha1_kg_s
    outflow_loss_1_m: float = 0.0           # outflow(z) = ballast_outflow_kg_s max(0, 1 - outflow_loss_1_m z)
    pump_delay_s: float = 0.0               # after the command changes to -1, no water for this long

    def __post_init__(self):
        table = tuple(float(f) for f in self.thrust_table_n)
        if table and len(table) != len(THRUST_TABLE_PWM_PCT):
            raise ValueError(f"thrust_table_n has {len(table)} values; it needs {len(THRUST_TABLE_PWM_PCT)}, "
                             f"one per PWM step {THRUST_TABLE_PWM_PCT[0]}..{THRUST_TABLE_PWM_PCT[-1]} % by 10")
        object.__setattr__(self, "thrust_table_n", table)       # a list given: stored as a tuple
        for name in ACTUATOR_IMPERFECTIONS:
            if name != "thrust_table_n" and getattr(self, name) < 0.0:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be >= 0")

    @property
    def ideal_actuators(self) -> bool:
        """True when every actuator imperfection is off: the paper's eqs. (27)-(28)."""
        default = _DEFAULTS
        return all(getattr(self, n) == default[n] for n in ACTUATOR_IMPERFECTIONS)

    @property
    def thrust_up_gain_n_per_pct(self) -> float:
        """Newtons per PWM percent for pwm < 0 (alpha2_n unless set)."""
        return self.thrust_up_n_per_pct or self.alpha2_n

    @property
    def thrust_down_gain_n_per_pct(self) -> float:
        """Newtons per PWM percent for pwm > 0 (alpha2_n unless set)."""
        return self.thrust_down_n_per_pct or self.alpha2_n

    @property
    def inflow_kg_s(self) -> float:
        """Valve inflow at the surface for command +1 (alpha1_kg_s unless set)."""
        return self.ballast_inflow_kg_s or self.alpha1_kg_s

    @property
    def outflow_kg_s(self) -> float:
        """Pump outflow at the surface for command -1 (alpha1_kg_s unless set)."""
        return self.ballast_outflow_kg_s or self.alpha1_kg_s

    def thrust_n(self, pwm_pct: float) -> float:
        """The steady force of the thrusters at a PWM command (before the lag), positive down.

        With a table: linear between its steps, its end values beyond +-100 %.
        Else zero inside the dead band, and the up or down gain times pwm outside it.
        """
        table = self.thrust_table_n
        if table:
            x = (pwm_pct + 100.0) / 10.0
            if x <= 0.0:
                return table[0]
            if x >= 20.0:
                return table[20]
            i = int(x)
            if i == 20:
                return table[20]
            return table[i] + (x - i) * (table[i + 1] - table[i])
        if abs(pwm_pct) <= self.thruster_dead_band_pct:
            return 0.0
        gain = self.thrust_up_gain_n_per_pct if pwm_pct < 0 else self.thrust_down_gain_n_per_pct
        return gain * pwm_pct

    def ballast_flow_kg_s(self, ballast_cmd: float, depth_m: float, pump_running: bool = True) -> float:
        """Water into the tank (kg/s, negative out) at a ballast command and depth.

        Command > 0: the valve, inflow_kg_s (1 + inflow_gain_1_m z) per unit of command;
        command < 0: the pump, outflow_kg_s max(0, 1 - outflow_loss_1_m z), nothing while
        it has not started (``pump_running`` false: inside pump_delay_s).
        """
        if ballast_cmd > 0:
            return self.inflow_kg_s * ballast_cmd * (1.0 + self.inflow_gain_1_m * depth_m)
        if ballast_cmd < 0 and pump_running:
            loss = 1.0 - self.outflow_loss_1_m * depth_m
            return self.outflow_kg_s * ballast_cmd * loss if loss > 0.0 else 0.0
        return 0.0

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


_DEFAULTS = {f.name: f.default for f in fields(VehicleParams)}


@dataclass
class PlantState:
    t_s: float = 0.0
    depth_m: float = 0.0
    heave_m_s: float = 0.0
    tank_kg: float = 0.0
    thrust_n: float = 0.0          # the force the thrusters apply (with a lag: its state)


class HeavePlant:
    """Eq. (14)-(15) integrated with RK4; ``advance`` holds the commands over dt.

    With every actuator imperfection off (``vp.ideal_actuators``) ``advance``
    is eqs. (27)-(28) and the RK4 of eqs. (14)-(15), unchanged; else it runs
    the actuator models of the module's docstring, with the thrust lag's
    force a fourth state.
    """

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
        self._ideal = vp.ideal_actuators
        # actuator models (used only when not ideal)
        self._inv_lag = 1.0 / vp.thruster_lag_s if vp.thruster_lag_s > 0.0 else 0.0
        self._q_in = vp.inflow_kg_s
        self._gain_in = vp.inflow_gain_1_m
        self._q_out = vp.outflow_kg_s
        self._loss_out = vp.outflow_loss_1_m
        self._pump_delay = vp.pump_delay_s
        self._pump_wait_s = 0.0            # time left before the pump moves water
        self._last_ballast = 0
        if not self._ideal:
            # bound once here, so the ideal plant's advance (the study's hot path) checks nothing per call
            self.advance = self._advance_actuated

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
        """Advance by dt with the quantised commands held (eqs. 27-28 give the inputs; with an
        imperfection on, the instance's advance is _advance_actuated, the actuator models)."""
        u1 = self.vp.alpha1_kg_s * ballast_cmd
        u2 = self.vp.alpha2_n * pwm_cmd
        return self.advance_inputs(dt_s, u1, u2)

    def advance_inputs(self, dt_s: float, u1_kg_s: float, u2_n: float) -> PlantState:
        """Advance by dt with the tank's inflow u1 and the thrust u2 applied as given: no actuator model."""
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
        s.thrust_n = u2_n
        return s

    # --- the actuator models ------------------------------------------------------------

    def _advance_actuated(self, dt_s: float, ballast_cmd, pwm_cmd) -> PlantState:
        if ballast_cmd < 0 and self._last_ballast >= 0:
            self._pump_wait_s = self._pump_delay      # the pump starts only after its delay
        self._last_ballast = ballast_cmd
        f_cmd = self.vp.thrust_n(pwm_cmd)
        idle = 0.0
        if ballast_cmd < 0 and self._pump_wait_s > 0.0:
            idle = min(self._pump_wait_s, dt_s)
            self._pump_wait_s -= idle
            if self._pump_wait_s < 1e-12:
                self._pump_wait_s = 0.0
            self._integrate(idle, ballast_cmd, f_cmd, False)
        if dt_s - idle > 0.0:
            self._integrate(dt_s - idle, ballast_cmd, f_cmd, True)
        s = self.state
        s.t_s += dt_s
        return s

    def _deriv_actuated(self, z, w, m, f, ballast_cmd, f_cmd, pump_running):
        if ballast_cmd > 0:
            u1 = self._q_in * ballast_cmd * (1.0 + self._gain_in * z)
        elif ballast_cmd < 0 and pump_running:
            loss = 1.0 - self._loss_out * z
            u1 = self._q_out * ballast_cmd * loss if loss > 0.0 else 0.0
        else:
            u1 = 0.0
        dz, dw, dm = self._deriv(z, w, m, u1, f)
        return dz, dw, dm, (f_cmd - f) * self._inv_lag

    def _integrate(self, dt_s: float, ballast_cmd, f_cmd: float, pump_running: bool) -> None:
        s = self.state
        z, w, m = s.depth_m, s.heave_m_s, s.tank_kg
        th = s.thrust_n if self._inv_lag else f_cmd         # no lag: the force is the map's at once
        h = dt_s / self.substeps
        d = self._deriv_actuated
        b, fc, on = ballast_cmd, f_cmd, pump_running
        for _ in range(self.substeps):
            k1z, k1w, k1m, k1f = d(z, w, m, th, b, fc, on)
            k2z, k2w, k2m, k2f = d(z + 0.5 * h * k1z, w + 0.5 * h * k1w, m + 0.5 * h * k1m, th + 0.5 * h * k1f,
                                   b, fc, on)
            k3z, k3w, k3m, k3f = d(z + 0.5 * h * k2z, w + 0.5 * h * k2w, m + 0.5 * h * k2m, th + 0.5 * h * k2f,
                                   b, fc, on)
            k4z, k4w, k4m, k4f = d(z + h * k3z, w + h * k3w, m + h * k3m, th + h * k3f, b, fc, on)
            z += h / 6.0 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
            w += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
            m += h / 6.0 * (k1m + 2.0 * k2m + 2.0 * k3m + k4m)
            th += h / 6.0 * (k1f + 2.0 * k2f + 2.0 * k3f + k4f)
            if z < 0.0:
                z = 0.0
                if w < 0.0:
                    w = 0.0
            if m < self._mmin:
                m = self._mmin
            elif m > self._mmax:
                m = self._mmax
        s.depth_m, s.heave_m_s, s.tank_kg, s.thrust_n = z, w, m, th
