"""Gains for a vehicle, by stated rules: ``depth-sim design --vehicle V.toml``.

The loop the rules shape is the paper's (section 4): the PI of eq. (23),
K (tau s + 1)/s, on the heave model G(s) = 1/(s (M s + beta)) of eq. (20),
with what the vehicle file says lies in between: the thrusters' lag
1/(lag s + 1), the depth sensor's delay and half a control period for the
zero-order hold (both as e^(-s d)).  The complementary split makes the two
actuators together deliver the PI's force at every frequency (C1 P1 + C2 P2
= 1), so it does not enter the loop; the anti-windup parts A and B equal
the PI while unsaturated (controller/design.py builds and discretises all
of them; nothing is re-derived here).

The rules:

1. **Phase margin and crossover.**  The PI's zero sits a factor
   ``zero_ratio`` (5) below the crossover, tau_pi = zero_ratio / w_c, which
   costs atan(1/5) = 11 degrees of phase there.  The crossover w_c is then
   the frequency where the loop's phase leaves the requested margin
   (``phase_margin_deg``, 45): atan(zero_ratio) - atan(w_c M/beta) -
   atan(w_c lag) - w_c d = margin.  A crossover given (``crossover_rad_s``)
   replaces this rule: tau_pi is then what gives the margin at it.  K_PI
   makes |L(j w_c)| = 1.
2. **Split frequency.**  1/tau_f is the lower of two: w_c / ``split_ratio``
   (10), a decade below the crossover, where the thrusters take
   |C2 P2| = 99 % of the force, so that the loop's dynamics are the
   thrusters' and the slow, three-level ballast only takes over what
   persists; and alpha1 / (2 m_step), so that the ballast's flow follows
   the force of a buoyancy step of m_step (``ballast_step_kg``, 5 g, the
   paper's trim offset, or the vehicle's own offset if larger) without
   saturating: P1's first flow for a force step F is 2 F / (g tau_f), and
   a split the ballast cannot follow hands the thrusters' share back to a
   tank that is not there yet.
3. **Anti-windup pole.**  aw_pole_1_s = the closed loop's -3 dB bandwidth:
   after a saturation the PI's state comes back at the loop's own speed.

Every figure printed is measured on the loop as built (scipy.signal.freqresp
on the rational part, the delay as a phase), not taken from the rules'
formulas: the phase margin and crossover equal the requested ones, which
tests/sim/test_tuning.py checks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.design import ControllerParams, complementary_residual, design
from .plant import VehicleParams

TABLE1 = {"k_pi": 0.1201, "tau_pi_s": 30.0, "tau_f_s": 80.8725, "aw_pole_1_s": 0.3}


@dataclass(frozen=True)
class Rules:
    phase_margin_deg: float = 45.0
    zero_ratio: float = 5.0            # crossover / PI zero frequency (1/tau_pi)
    split_ratio: float = 10.0          # crossover / split frequency (1/tau_f), at least
    crossover_rad_s: float | None = None   # given: replaces the zero-ratio rule
    ballast_step_kg: float = 0.005     # the offset the ballast takes over without saturating its flow

    def check(self) -> None:
        if not 5.0 <= self.phase_margin_deg <= 85.0:
            raise ValueError(f"phase margin {self.phase_margin_deg} deg is outside [5, 85] deg")
        if not self.zero_ratio > 1.0:
            raise ValueError(f"zero ratio {self.zero_ratio} must be above 1 (the PI's zero below the crossover)")
        if not self.split_ratio >= 1.0:
            raise ValueError(f"split ratio {self.split_ratio} must be at least 1")
        if not self.ballast_step_kg > 0.0:
            raise ValueError(f"ballast step {self.ballast_step_kg} kg must be positive")
        if self.crossover_rad_s is not None and not self.crossover_rad_s > 0:
            raise ValueError(f"crossover {self.crossover_rad_s} rad/s must be positive")


@dataclass(frozen=True)
class LoopModel:
    """What the loop's shape depends on: the heave model, the thrusters' lag and the delays."""

    mass_kg: float
    damping_n_s_m: float
    lag_s: float = 0.0
    delay_s: float = 0.0               # the sensor's delay plus half a control period

    @classmethod
    def of(cls, vp: VehicleParams, sensor_delay_s: float, rate_hz: float) -> "LoopModel":
        return cls(vp.mass_inertial_kg + vp.mass_added_kg, vp.damping_n_s_m,
                   float(getattr(vp, "thruster_lag_s", 0.0) or 0.0), sensor_delay_s + 0.5 / rate_hz)

    def plant_phase_lag(self, w: float) -> float:
        """Phase lag (rad) beyond -180 deg of the plant and the delays at w."""
        return math.atan(w * self.mass_kg / self.damping_n_s_m) + math.atan(w * self.lag_s) + w * self.delay_s


def loop_response(model: LoopModel, k_pi: float, tau_pi_s: float, w):
    """L(j w) = PI G lag e^(-j w d), as scipy.signal.freqresp gives the rational part."""
    from scipy import signal
    M, b, lag = model.mass_kg, model.damping_n_s_m, model.lag_s
    num = np.polymul([k_pi * tau_pi_s, k_pi], [1.0])
    den = np.polymul(np.polymul([1.0, 0.0], [M, b, 0.0]), [lag, 1.0] if lag > 0 else [1.0])
    _, h = signal.freqresp((num, den), w=np.asarray(w, float))
    return h * np.exp(-1j * np.asarray(w, float) * model.delay_s)


@dataclass
class Margins:
    crossover_rad_s: float
    phase_margin_deg: float
    gain_margin_db: float              # inf: the phase never reaches -180 deg
    phase_crossover_rad_s: float | None
    bandwidth_rad_s: float             # closed loop |T| = -3 dB
    peak_sensitivity: float            # max |1/(1 + L)|


def margins(model: LoopModel, k_pi: float, tau_pi_s: float) -> Margins:
    """The loop's margins and closed-loop bandwidth, found on its frequency response."""
    from scipy.optimize import brentq
    w = np.logspace(-5, 2, 4000)
    L = loop_response(model, k_pi, tau_pi_s, w)
    mag = np.abs(L)
    i = np.flatnonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))
    if len(i) == 0:
        raise ValueError("the loop gain never crosses 1")
    f = lambda x: abs(loop_response(model, k_pi, tau_pi_s, [x])[0]) - 1.0  # noqa: E731
    wc = brentq(f, w[i[0]], w[i[0] + 1], xtol=1e-14, rtol=1e-13)
    Lc = loop_response(model, k_pi, tau_pi_s, [wc])[0]
    ph = np.unwrap(np.angle(L))
    pm = 180.0 + math.degrees(np.angle(Lc))
    # the phase crossing -180 deg (unwrapped along w), above the crossover
    j = np.flatnonzero((ph[:-1] > -math.pi) & (ph[1:] <= -math.pi) & (w[:-1] > wc * 0.5))
    if len(j):
        g = lambda x: np.interp(x, w, ph) + math.pi  # noqa: E731
        wp = brentq(g, w[j[0]], w[j[0] + 1])
        gm = -20.0 * math.log10(abs(loop_response(model, k_pi, tau_pi_s, [wp])[0]))
    else:
        wp, gm = None, math.inf
    T = np.abs(L / (1.0 + L))
    above = np.flatnonzero(T >= 1.0 / math.sqrt(2.0))
    k = int(above[-1]) if len(above) else 0
    bw = float(np.exp(np.interp(1.0 / math.sqrt(2.0), [T[k + 1], T[k]], [math.log(w[k + 1]), math.log(w[k])])))
    return Margins(wc, pm, gm, wp, bw, float(np.max(np.abs(1.0 / (1.0 + L)))))


@dataclass
class Tuning:
    params: ControllerParams
    model: LoopModel
    rules: Rules
    margins: Margins
    complementary_residual: float
    ballast_step_n: float              # force step the ballast follows without saturating its flow
    thruster_share_at_crossover: float
    thrust_threshold_n: float
    lines: list[str] = field(default_factory=list)

    def report(self) -> str:
        p, m = self.params, self.margins
        out = [f"heave model: M {self.model.mass_kg:.4g} kg, beta {self.model.damping_n_s_m:.4g} N s/m "
               f"(pole {self.model.damping_n_s_m / self.model.mass_kg:.4g} rad/s), thruster lag "
               f"{self.model.lag_s:.3g} s, delay {self.model.delay_s:.3g} s (sensor + half a period)"]
        out += self.lines
        out.append(f"k_pi = {p.k_pi:.4g} N/(m s), tau_pi_s = {p.tau_pi_s:.4g} s, tau_f_s = {p.tau_f_s:.4g} s, "
                   f"aw_pole_1_s = {p.aw_pole_1_s:.4g} 1/s")
        gm = ("inf" if math.isinf(m.gain_margin_db)
              else f"{m.gain_margin_db:.1f} dB at {m.phase_crossover_rad_s:.3g} rad/s")
        out.append(f"margins: phase {m.phase_margin_deg:.2f} deg at crossover {m.crossover_rad_s:.4g} rad/s, "
                   f"gain {gm}; peak |S| {m.peak_sensitivity:.2f}")
        out.append(f"closed-loop bandwidth (-3 dB): {m.bandwidth_rad_s:.4g} rad/s")
        out.append(f"complementary residual |C1 P1 + C2 P2 - 1|: {self.complementary_residual:.2e}")
        out.append(f"thrusters' share at the crossover |C2 P2|: {self.thruster_share_at_crossover:.3f}; the ballast "
                   f"follows force steps up to {self.ballast_step_n:.3g} N without saturating its flow")
        out.append(f"quantisation: the thrusters move once the demand passes {self.thrust_threshold_n:.3g} N (the "
                   f"quantiser's half step to the first level beyond the dead band), which the PI's proportional part K tau = {p.k_pi * p.tau_pi_s:.3g} "
                   f"N/m asks for at a depth error of {self.thrust_threshold_n / (p.k_pi * p.tau_pi_s):.3g} m")
        return "\n".join(out) + "\n"


def tune(vp: VehicleParams, base: ControllerParams | None = None, rules: Rules = Rules(),
         sensor_delay_s: float = 0.0) -> Tuning:
    """The rules (module docstring) on this vehicle; ``base`` gives everything else of the controller."""
    from scipy.optimize import brentq
    rules.check()
    base = base or ControllerParams()
    model = LoopModel.of(vp, sensor_delay_s, base.rate_hz)
    phi = math.radians(rules.phase_margin_deg)
    lines = []
    if rules.crossover_rad_s is None:
        N = rules.zero_ratio
        pm_at = lambda w: math.atan(N) - model.plant_phase_lag(w) - phi  # noqa: E731
        if pm_at(1e-9) <= 0:
            raise ValueError(f"a PI zero {N:g}x below the crossover cannot give {rules.phase_margin_deg:g} deg")
        hi = 1.0
        while pm_at(hi) > 0:
            hi *= 2.0
        wc = brentq(pm_at, 1e-9, hi, xtol=1e-15, rtol=1e-14)
        tau = N / wc
        lines.append(f"rule 1: PI zero {N:g}x below the crossover, phase margin {rules.phase_margin_deg:g} deg "
                     f"-> crossover {wc:.4g} rad/s")
    else:
        wc = rules.crossover_rad_s
        need = phi + model.plant_phase_lag(wc)
        if need >= math.pi / 2:
            raise ValueError(f"no PI gives {rules.phase_margin_deg:g} deg at {wc:g} rad/s: the plant and delays "
                             f"already take {math.degrees(model.plant_phase_lag(wc)):.1f} deg there")
        tau = math.tan(need) / wc
        lines.append(f"rule 1: crossover {wc:.4g} rad/s given, phase margin {rules.phase_margin_deg:g} deg "
                     f"-> PI zero at {1 / tau:.4g} rad/s")
    M, b, lag = model.mass_kg, model.damping_n_s_m, model.lag_s
    K = wc ** 2 * math.hypot(b, M * wc) * math.hypot(1.0, lag * wc) / math.hypot(1.0, tau * wc)
    tank_k = vp.tank_leak_1_s if vp.tank_model == "leaky" else 0.0
    step_kg = max(rules.ballast_step_kg, abs(vp.net_buoyancy_kg))
    w_loop = wc / rules.split_ratio
    w_flow = vp.alpha1_kg_s / (2.0 * step_kg)          # P1's first flow for a step F is 2 F/(g tau_f)
    w_split = min(w_loop, w_flow)
    why = (f"crossover / {rules.split_ratio:g}" if w_loop <= w_flow else
           f"the ballast's flow {vp.alpha1_kg_s:.3g} kg/s follows a {step_kg * 1000:g} g step unsaturated")
    lines.append(f"rule 2: split at {w_split:.4g} rad/s, the lower of crossover / {rules.split_ratio:g} "
                 f"({w_loop:.4g}) and alpha1 / (2 x {step_kg * 1000:g} g) ({w_flow:.4g}): {why}")
    if vp.tank_model == "leaky" and step_kg * tank_k > vp.alpha1_kg_s:
        lines.append(f"  note: the leaky tank holds {vp.alpha1_kg_s / tank_k * 1000:.3g} g at most, less than "
                     f"the {step_kg * 1000:g} g offset: the thrusters must carry the rest")
    tau_f = 1.0 / w_split
    m = margins(model, K, tau)
    lines.append(f"rule 3: anti-windup pole at the closed-loop bandwidth, {m.bandwidth_rad_s:.4g} rad/s")
    p = base.with_(k_pi=K, tau_pi_s=tau, tau_f_s=tau_f, aw_pole_1_s=m.bandwidth_rad_s,
                   k_tank_1_s=tank_k if tank_k > 0 else base.k_tank_1_s,
                   tank_design="leaky" if vp.tank_model == "leaky" else "integrating",
                   alpha1_kg_s=vp.alpha1_kg_s, alpha2_n=vp.alpha2_n)
    d = design(p)
    res, _ = complementary_residual(d)
    share = abs(d.C2.freq_list([wc])[0] * d.P2.freq_list([wc])[0])
    # the first PWM level beyond the dead band, and the demand the quantiser rounds up to it
    step = p.pwm_step_pct
    first_level = step * (math.floor(float(getattr(vp, "thruster_dead_band_pct", 0.0) or 0.0) / step) + 1)
    threshold = vp.alpha2_n * (first_level - 0.5 * step)
    return Tuning(p, model, rules, m, res, vp.alpha1_kg_s * p.g_m_s2 * tau_f / 2.0, share, threshold, lines)


def controller_toml(t: Tuning, source: str = "") -> str:
    """The [controller] section (and the [actuators] gains the controller uses) as TOML."""
    from .fit import dump_toml
    p = t.params
    ctl = {"g_m_s2": p.g_m_s2, "k_tank_1_s": p.k_tank_1_s, "tau_f_s": p.tau_f_s, "k_pi": p.k_pi,
           "tau_pi_s": p.tau_pi_s, "aw_pole_1_s": p.aw_pole_1_s, "force_limit_n": None, "rate_hz": p.rate_hz,
           "allocation": p.allocation}
    if p.tank_design != "leaky":
        ctl["tank_design"] = p.tank_design
    m = t.margins
    comments = {("controller", "k_pi"): f"|L| = 1 at the crossover {m.crossover_rad_s:.4g} rad/s",
                ("controller", "tau_pi_s"): f"phase margin {m.phase_margin_deg:.1f} deg",
                ("controller", "tau_f_s"): "split: rule 2",
                ("controller", "aw_pole_1_s"): "closed-loop bandwidth",
                ("controller", "force_limit_n"): "the actuators' force authority",
                ("controller", "k_tank_1_s"): "the vehicle's tank leak"}
    doc = {"controller": ctl, "actuators": {"alpha1_kg_s": p.alpha1_kg_s, "alpha2_n": p.alpha2_n}}
    header = f"Designed by depth-sim design{(' for ' + source) if source else ''} (sim/tuning.py states the rules)."
    return dump_toml(doc, comments, header)


# --- flying it -----------------------------------------------------------------------------


def table1_params(designed: ControllerParams) -> ControllerParams:
    """The same controller with Table 1's gains (the vehicle's actuators and tank as designed)."""
    return designed.with_(**TABLE1)


def study_cells(vp: VehicleParams):
    """The study's default-grid cells at its default vehicle, for this vehicle's tank (sim/study_grid.py)."""
    from .study_grid import DEFAULT_VEHICLE, make_grid
    return [c for c in make_grid() if (c.mass_kg, c.damping_n_s_m) == DEFAULT_VEHICLE
            and c.tank_model == vp.tank_model]


def cell_label(cell) -> str:
    """A study cell's name without the grid's vehicle (this vehicle flies it)."""
    trim = f", trim {cell.trim_kg * 1000:g} g, start {cell.offset_kg * 1000:+g} g" if cell.scenario == "trim" else ""
    return f"{cell.scenario}, {cell.tank_model} tank{trim}, sensor {cell.sensor}"


def fly_cell(cell, vp: VehicleParams, cp: ControllerParams, duration_s: float | None = None):
    """One study cell flown by the paper's controller with cp on this vehicle (its M, beta and
    actuators; the cell's trim, initial tank, start and sensor)."""
    from controller import make_controller
    from .metrics import Window, figures
    from .plant import HeavePlant, PlantState
    from .scenarios import closed_loop
    from .study_grid import BAND_M, cell_sensor
    v = vp.with_(net_buoyancy_kg=cell.trim_kg)
    plant = HeavePlant(v, PlantState(depth_m=cell.initial_depth_m, tank_kg=cell.initial_tank_kg))
    dur = duration_s or cell.duration_s
    n = int(round(dur * cp.rate_hz))
    dt = 1.0 / cp.rate_hz
    trace = closed_loop(make_controller(cp), plant, cell.setpoint, n, dt, cell_sensor(cell, n, cp.rate_hz))
    steady_from = cell.steady_from_s if duration_s is None else min(cell.steady_from_s, 0.5 * dur)
    win = Window(cell.last_change_s, steady_from, cell.trim_kg, BAND_M)
    return figures(trace, dt, cp.alpha2_n, win), trace


def cell_checks(cell, f: dict, table1_f: dict | None = None, thr_f: dict | None = None) -> dict[str, bool]:
    """The study's goals (sim/study_goal.py) for one run: bounded in the steady window (its
    stability rule) and, by scenario, its profile criteria (against Table 1's run and the
    thrusters-only run) or its trim criteria."""
    from .study_goal import NEAR_ZERO_THRUST_N, REST_FRACTION_MIN
    checks = {"stable": bool(f["late_mean_abs_error_m"] < 0.5 and f["late_max_abs_error_m"] < 1.5)}
    if cell.scenario == "profile":
        if table1_f is not None:
            checks["rms <= 0.5 Table 1"] = f["rms_error_m"] <= 0.5 * table1_f["rms_error_m"]
        if thr_f is not None:
            checks["impulse <= thrusters-only"] = f["thruster_impulse_n_s"] <= thr_f["thruster_impulse_n_s"]
    else:
        checks["settles within 2 cm"] = f["settle_time_s"] is not None
        checks["steady thrust <= 5 mN"] = f["steady_mean_abs_thrust_n"] <= NEAR_ZERO_THRUST_N
        checks["valve at rest >= 50 %"] = f["steady_valve_rest_fraction"] >= REST_FRACTION_MIN
    return checks


def compare(vp: VehicleParams, designed: ControllerParams, cells=None, scenarios=None,
            duration_s: float | None = None) -> dict:
    """The paper's scenarios and the study's cells with the designed gains and Table 1's, side by side."""
    from .scenarios import SCENARIOS, run
    t1 = table1_params(designed)
    rows, traces = [], {}
    for name in (scenarios if scenarios is not None else list(SCENARIOS)):
        scn = SCENARIOS[name]
        pair = {}
        for label, cp in (("table1", t1), ("designed", designed)):
            r = run(scn, vp, cp, duration_s=duration_s)
            pair[label] = r.figures
            traces[(name, label)] = r.trace
        # the scenario flies its own offset (the paper's), which the row says
        shown = (f"{name} (offset {r.vehicle.net_buoyancy_kg * 1000:+g} g, "
                 f"{getattr(r, 'net_buoyancy_source', 'scenario')})")
        for label in ("table1", "designed"):
            traces[(shown, label)] = traces.pop((name, label))
        rows.append({"name": shown, "kind": "scenario", **pair})
    for cell in (cells if cells is not None else study_cells(vp)):
        pair = {}
        name = cell_label(cell)
        for label, cp in (("table1", t1), ("designed", designed)):
            f, tr = fly_cell(cell, vp, cp, duration_s)
            pair[label] = f
            traces[(name, label)] = tr
        checks = {}
        for label, cp in (("table1", t1), ("designed", designed)):
            thr = None
            if cell.scenario == "profile":            # the same gains with all the force on the thrusters
                thr, _ = fly_cell(cell, vp, cp.with_(allocation="thrusters-only"), duration_s)
            # Table 1's run is the baseline the designed one is measured against (as the paper's
            # controller is the study's): its own rms ratio is not a goal it could meet.
            checks[label] = cell_checks(cell, pair[label], pair["table1"] if label == "designed" else None, thr)
        rows.append({"name": name, "kind": "cell", "cell": cell, **pair, "checks": checks})
    return {"rows": rows, "traces": traces}


def markdown(result: dict, tuning: Tuning) -> str:
    p = tuning.params
    head = ("| gains | k_pi | tau_pi_s | tau_f_s | aw_pole_1_s |\n|---|---|---|---|---|\n"
            f"| Table 1 | {TABLE1['k_pi']:g} | {TABLE1['tau_pi_s']:g} | {TABLE1['tau_f_s']:g} | "
            f"{TABLE1['aw_pole_1_s']:g} |\n"
            f"| designed | {p.k_pi:.4g} | {p.tau_pi_s:.4g} | {p.tau_f_s:.4g} | {p.aw_pole_1_s:.4g} |\n\n")
    out = ["| run | rms error m (T1 / designed) | max error m | thruster impulse N s | ballast changes | "
           "goals met (T1 / designed) |", "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        a, b = r["table1"], r["designed"]
        goals = ""
        if "checks" in r:
            c1, c2 = r["checks"]["table1"], r["checks"]["designed"]
            fails = lambda c: ", ".join(k for k, v in c.items() if not v) or "all"  # noqa: E731
            goals = (f"{'yes' if all(c1.values()) else 'no'} / {'yes' if all(c2.values()) else 'no'}"
                     f" (T1 misses: {fails(c1) if not all(c1.values()) else '-'}; designed misses: "
                     f"{fails(c2) if not all(c2.values()) else '-'})")
        out.append(f"| {r['name']} | {a['rms_error_m']:.4g} / {b['rms_error_m']:.4g} | "
                   f"{a['max_abs_error_m']:.4g} / {b['max_abs_error_m']:.4g} | "
                   f"{a['thruster_impulse_n_s']:.4g} / {b['thruster_impulse_n_s']:.4g} | "
                   f"{a['ballast_changes']} / {b['ballast_changes']} | {goals} |")
    return head + "\n".join(out) + "\n"


def plot(result: dict, path: str | Path) -> None:
    """Depth against setpoint for every run, Table 1's gains and the designed ones (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = result["rows"]
    n = len(rows)
    cols = min(n, 4)
    nr = int(math.ceil(n / cols))
    fig, axes = plt.subplots(nr, cols, figsize=(4.4 * cols, 3.0 * nr), squeeze=False)
    for i, r in enumerate(rows):
        ax = axes[i // cols][i % cols]
        t1 = result["traces"][(r["name"], "table1")]
        de = result["traces"][(r["name"], "designed")]
        ax.plot(t1["t_s"], t1["setpoint_m"], "k--", lw=0.8, label="setpoint")
        ax.plot(t1["t_s"], t1["depth_m"], "C1", lw=1.0, label="Table 1")
        ax.plot(de["t_s"], de["depth_m"], "C0", lw=1.0, label="designed")
        ax.invert_yaxis()
        ax.set_title(r["name"], fontsize=7)
        ax.grid(True, alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
            ax.set_ylabel("depth [m]")
    for j in range(n, nr * cols):
        axes[j // cols][j % cols].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def cmd_design(args) -> int:
    """depth-sim design --vehicle V.toml: the rules, the margins, the [controller] section, the runs."""
    import json
    import sys
    from .vehicle_config import load_vehicle
    vp, cp, sitl = load_vehicle(args.vehicle, with_sitl=True)
    rules = Rules(args.phase_margin, args.zero_ratio, args.split_ratio, args.crossover, args.ballast_step_kg)
    try:
        t = tune(vp, cp, rules, sensor_delay_s=sitl["delay_s"])
    except ValueError as e:
        print(f"depth-sim design: {e}", file=sys.stderr)
        return 2
    print(t.report(), end="")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    toml_path = out / "controller.toml"
    toml_path.write_text(controller_toml(t, str(args.vehicle or "config/vehicle.toml")))
    print(f"wrote {toml_path}")
    if args.no_fly:
        return 0
    res = compare(vp, t.params)
    md = markdown(res, t)
    (out / "design.md").write_text(md)
    plot(res, out / "design.png")
    doc = {"rules": vars(rules), "params": {k: getattr(t.params, k) for k in TABLE1},
           "margins": vars(t.margins), "complementary_residual": t.complementary_residual,
           "runs": [{k: v for k, v in r.items() if k != "cell"} for r in res["rows"]]}
    (out / "design.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    print(md, end="")
    print(f"wrote {out / 'design.md'}, {out / 'design.png'}, {out / 'design.json'}")
    return 0


def add_arguments(ap) -> None:
    ap.add_argument("--vehicle", help="vehicle file, e.g. what depth-sim identify wrote (default config/vehicle.toml)")
    ap.add_argument("--out", default="out/design", help="directory for controller.toml, design.md/.png/.json")
    ap.add_argument("--phase-margin", type=float, default=Rules.phase_margin_deg, help="deg (default 45)")
    ap.add_argument("--zero-ratio", type=float, default=Rules.zero_ratio,
                    help="crossover / PI zero frequency (default 5)")
    ap.add_argument("--split-ratio", type=float, default=Rules.split_ratio,
                    help="crossover / split frequency 1/tau_f (default 10)")
    ap.add_argument("--crossover", type=float, help="rad/s: give the crossover instead of the zero-ratio rule")
    ap.add_argument("--ballast-step-kg", type=float, default=Rules.ballast_step_kg,
                    help="buoyancy step the ballast takes over without saturating its flow (default 0.005)")
    ap.add_argument("--no-fly", action="store_true", help="design only: skip the scenarios and the study cells")
