"""depth-sim compare: every controller over a grid of vehicles, tanks, buoyancy offsets and sensors.

Two scenarios per cell:

* ``profile``: the paper's reference (5 m, a 0.04 m/s climb to 1 m, 1 m),
  300 s, neutral vehicle, empty tank, at rest at 5 m: the paper-neutral run.
* ``trim``: a long hold, 2400 s at 5 m from rest at the surface, with the
  vehicle off neutral: ``trim_kg`` of water makes it neutral and the tank
  starts with ``trim_kg - offset_kg`` (offset > 0: light at the start, as
  in the paper's trim run; offset < 0: heavy, the tank must eject).

Grid axes: M = M_I + M_A (M_I 31 kg, the rest added mass), beta, tank
model (leaky eq. 15 or integrating), offsets within what the tank holds
(the paper's 5 g, +- 5 g, for both tanks: the leaky tank can hold at most
alpha1/k = 12.5 g; and for the integrating one, which holds 0..350 g,
100 g +- 50 g), and the depth sensor (ideal, or 2 mm noise and 0.2 s delay).  Every controller is built with
the nominal design (Table 1, model M 66 kg, beta 15.8): the grid asks how
each copes with a vehicle it was not tuned for.

Figures per cell (error = setpoint - depth; "steady window": the last 50 s
of the profile, the second half of the trim run):

    rms_error_m, max_abs_error_m, final_error_m
    settle_time_s      time from the last setpoint change (profile: 200 s, trim: 0 s) after which
                       |error| stays within 2 cm to the end; None if it never does
    thruster_impulse_n_s            sum of |alpha2 pwm| T over the run
    steady_mean_abs_pwm_pct         mean |PWM| over the steady window
    steady_mean_abs_thrust_n        the same in newtons
    ballast_switch_per_h            command changes per hour over the run, and over the steady window
    steady_valve_rest_fraction      share of the steady window with the ballast command 0
    tank_error_kg                   mean tank water over the steady window minus trim_kg
    steady_depth_p2p_m              peak-to-peak depth over the steady window

The goal (issue 7): on the profile RMS <= 0.5 x the paper's and thruster
impulse <= thrusters-only's, in the same cell; on the trim run settled
within 2 cm, steady thrust near zero (mean |thrust| <= 5 mN, a 10 % PWM
pulse of one tick every 69 s), valve at rest at least half of the steady
window; over every cell where the paper's controller is stable: its design
loop is (Routh: beta tau_pi > M, true in the whole grid) and its quantised
run in that cell holds the vehicle (over the steady window mean |error|
< 0.5 m and max |error| < 1.5 m: a bounded limit cycle counts as stable,
losing the vehicle to a tank limit does not).
"""
from __future__ import annotations

import json
import math
import time
import zlib
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from controller import make_controller
from controller.design import ControllerParams
from controller.profiles import paper_profile
from .plant import HeavePlant, PlantState, VehicleParams

BAND_M = 0.02
NEAR_ZERO_THRUST_N = 0.005
REST_FRACTION_MIN = 0.5
M_INERTIAL_KG = 31.0

# --- the controllers ----------------------------------------------------------------------
# Each is a set of [controller] keys over the paper's defaults.  "tank" means: the tank design
# matches the plant's tank model (the option a user sets for their vehicle), and with it the
# valve's dwell times (a leaky tank needs continuous flow to hold water: without dwell the
# valve would switch at the control rate; an integrating one holds it with no dwell needed).

SD = dict(pwm_quantiser="sigma-delta", pwm_sd_leak_s=3.0, ballast_quantiser="sigma-delta")
DWELL_LEAKY = dict(ballast_min_on_s=2.0, ballast_min_off_s=2.0)

SENSOR = object()          # a [controller] value that is the cell's sensor's (see controller_keys)
CONTROLLERS: dict[str, tuple[str, dict, bool | dict]] = {
    # name: (description, [controller] keys, tank-matched: False, True (DWELL_LEAKY on a leaky
    # tank), or the keys a leaky tank gets instead of DWELL_LEAKY)
    "paper": ("the paper's controller (Table 1, eqs. 31-32)", {}, False),
    "thrusters-only": ("the paper's comparison: all force on the thrusters", {"allocation": "thrusters-only"}, False),
    "ardusub": ("ArduSub ALT_HOLD-style cascade, thrusters only", {"law": "ardusub"}, False),
    "applied": ("(a) applied allocation", {"allocation": "applied"}, False),
    "applied+sd": ("(a) + (b) sigma-delta PWM (leak 3 s) and ballast, dwell 2 s",
                   {"allocation": "applied", **SD, **DWELL_LEAKY}, False),
    "applied+sd+tank": ("(a) + (b) + (c) tank design = plant's", {"allocation": "applied", **SD}, True),
    "fast-split": ("(a)-(c) + tau_f 2 s", {"allocation": "applied", **SD, "tau_f_s": 2.0}, True),
    "model-ff": ("(a)-(c) + tau_f 2 s + model reference/feedforward",
                 {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "model", "ff_filter_s": 0.5}, True),
    "adaptive": ("(a)-(c) + tau_f 2 s + adaptive reference/feedforward (M, beta identified online)",
                 {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "adaptive", "ff_filter_s": 0.5},
                 True),
    # Dwell on a leaky tank: 1 s here, since with the damping scheduled a 2 s dwell
    # keeps a 2-3 cm limit cycle at beta 5 (the valve chases it); 2 s elsewhere.
    "matched": ("(a)-(c) + tau_f 2 s + adaptive feedforward + damping scheduled to the design's M/beta, 1 s dwell",
                {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "adaptive", "ff_filter_s": 0.5,
                 "damping_schedule": "match"}, dict(ballast_min_on_s=1.0, ballast_min_off_s=1.0)),
}
# The loop on depth filtered through the (identified) heave model and the force applied: the
# sensor's noise inside the loop's bandwidth no longer drives the valve (controller/estimator.py).
CONTROLLERS["filtered"] = (
    "matched + the loop on depth filtered through the identified heave model (Kalman, force walk 1e-4 N/sqrt(s))",
    {**CONTROLLERS["matched"][1], "depth_filter": "model"},       # force walk: the default, 1e-4
    CONTROLLERS["matched"][2])
# And the PI slowed to the identified vehicle's M/beta: the scheduled D acts only above the
# thrusters' smallest pulse, so for a trim's small motions the PI must suit the bare vehicle.
CONTROLLERS["scheduled"] = (
    "filtered + the PI slowed to the identified vehicle's M/beta (tau_pi x r, k_pi / r^2)",
    {**CONTROLLERS["filtered"][1], "pi_schedule": "match"},
    CONTROLLERS["filtered"][2])
# And the reference led along the planned profile by its own lag (controller/beyond.py): no lag
# on a ramp, and a reference that coasts like the vehicle into the end of it, so no braking.
# The depth sensor's own delay is told to the model filter and the identifier (SENSOR: the
# cell's, as the integrator would configure their sensor's).
CONTROLLERS["preview"] = (
    "scheduled + the reference driven by the planned setpoint its lag (M/beta + 0.55 s) ahead, "
    "and the sensor's delay compensated",
    {**CONTROLLERS["scheduled"][1], "preview": "setpoint", "depth_delay_s": SENSOR},
    CONTROLLERS["scheduled"][2])
RECOMMENDED = "preview"
GOAL_CANDIDATES = ("model-ff", "adaptive", "matched", "filtered", "scheduled", "preview")


def controller_keys(name: str, tank_model: str, sensor_delay_s: float = 0.0) -> dict:
    """The [controller] keys of a named option set for a plant with this tank model and sensor.

    A key given as SENSOR takes the sensor's value: the integrator knows the
    depth sensor's own delay as they know the tank (``depth_delay_s``).
    """
    _, keys, matched = CONTROLLERS[name]
    keys = {k: (sensor_delay_s if v is SENSOR else v) for k, v in keys.items()}
    if matched:
        keys["tank_design"] = tank_model
        if tank_model == "leaky":
            keys.update(DWELL_LEAKY if matched is True else matched)
    return keys


def controller_params(name: str, tank_model: str, tank_initial_kg: float = 0.0,
                      base: ControllerParams | None = None, sensor_delay_s: float = 0.0) -> ControllerParams:
    base = base or ControllerParams()
    p = base.with_(**controller_keys(name, tank_model, sensor_delay_s))
    if not p.is_paper:
        p = p.with_(tank_initial_kg=tank_initial_kg)
    return p


# --- cells ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Cell:
    scenario: str                 # "profile" | "trim"
    mass_kg: float                # M = M_I + M_A
    damping_n_s_m: float
    tank_model: str               # "leaky" | "integrating"
    trim_kg: float = 0.0          # water that makes the vehicle neutral (= net buoyancy)
    offset_kg: float = 0.0        # net buoyancy at the start: trim_kg - initial tank (> 0: light)
    noise_m: float = 0.0
    delay_s: float = 0.0

    @property
    def initial_tank_kg(self) -> float:
        return round(self.trim_kg - self.offset_kg, 9)

    @property
    def duration_s(self) -> float:
        return 300.0 if self.scenario == "profile" else 2400.0

    @property
    def initial_depth_m(self) -> float:
        return 5.0 if self.scenario == "profile" else 0.0

    @property
    def last_change_s(self) -> float:
        return 200.0 if self.scenario == "profile" else 0.0

    @property
    def steady_from_s(self) -> float:
        return 250.0 if self.scenario == "profile" else 0.5 * self.duration_s

    @property
    def sensor(self) -> str:
        return "ideal" if self.noise_m == 0.0 and self.delay_s == 0.0 else \
            f"noise {self.noise_m * 1000:g} mm, delay {self.delay_s:g} s"

    @property
    def key(self) -> str:
        return (f"{self.scenario}/{self.tank_model}/M{self.mass_kg:g}/b{self.damping_n_s_m:g}/"
                f"trim{self.trim_kg * 1000:g}g/off{self.offset_kg * 1000:+g}g/n{self.noise_m * 1000:g}mm/"
                f"d{self.delay_s:g}s")

    def vehicle(self) -> VehicleParams:
        return VehicleParams(mass_inertial_kg=M_INERTIAL_KG, mass_added_kg=self.mass_kg - M_INERTIAL_KG,
                             damping_n_s_m=self.damping_n_s_m, net_buoyancy_kg=self.trim_kg,
                             tank_model=self.tank_model)

    def setpoint(self, t_s: float) -> float:
        return paper_profile(t_s) if self.scenario == "profile" else 5.0


DEFAULT_VEHICLE = (66.0, 15.8)
NOISY = (0.002, 0.2)
SMALL_TRIM = (0.005, (-0.005, 0.005))          # the paper's 5 g, light or heavy by 5 g at the start
LARGE_TRIM = (0.1, (-0.05, 0.05))              # integrating tank only (the leaky one holds 12.5 g at most)
FULL_TRIMS = {"leaky": [(0.005, (-0.005, -0.0025, 0.0, 0.0025, 0.005))],
              "integrating": [(0.005, (-0.005, -0.0025, 0.0, 0.0025, 0.005)), (0.1, (-0.1, -0.05, 0.05, 0.1))]}


def make_grid(full: bool = False) -> list[Cell]:
    """The default grid (about two minutes on two cores) or the full one (--full, about 30 minutes)."""
    masses = (50.0, 66.0, 75.0, 87.5, 100.0) if full else (50.0, 66.0, 100.0)
    betas = (5.0, 10.0, 15.8, 25.0, 35.0, 50.0) if full else (5.0, 15.8, 50.0)   # both hold the default vehicle
    cells: list[Cell] = []
    for tank in ("leaky", "integrating"):
        for m in masses:
            for b in betas:
                for noise, delay in ((0.0, 0.0), NOISY):
                    noisy = bool(noise or delay)
                    if noisy and not full and m != DEFAULT_VEHICLE[0]:
                        continue              # default grid: the noisy sensor on the default mass only
                    cells.append(Cell("profile", m, b, tank, noise_m=noise, delay_s=delay))
                    trims = FULL_TRIMS[tank] if full else [SMALL_TRIM] + (
                        [LARGE_TRIM] if tank == "integrating" and m == DEFAULT_VEHICLE[0] and not noisy else [])
                    for trim_kg, offsets in trims:
                        for off in offsets:
                            cells.append(Cell("trim", m, b, tank, trim_kg, off, noise, delay))
    return cells


# --- one run --------------------------------------------------------------------------------

def simulate(name: str, cell: Cell, keep_trace: bool = False, rate_hz: float = 10.0, substeps: int = 5):
    """Fly one controller in one cell; returns (figures, trace or None)."""
    cp = controller_params(name, cell.tank_model, cell.initial_tank_kg, ControllerParams(rate_hz=rate_hz),
                           cell.delay_s)
    ctrl = make_controller(cp)
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=cell.initial_depth_m, tank_kg=cell.initial_tank_kg),
                       substeps=substeps)
    dt = 1.0 / rate_hz
    n = int(round(cell.duration_s * rate_hz))
    lag = int(round(cell.delay_s * rate_hz))
    rng = np.random.default_rng(zlib.crc32(cell.key.encode()))
    noise = (cell.noise_m * rng.standard_normal(n)).tolist() if cell.noise_m > 0.0 else None
    past = [cell.initial_depth_m] * (lag + 1)          # ring of true depths for the delay
    zd_l, z_l, m_l, pwm_l, bal_l = [0.0] * n, [0.0] * n, [0.0] * n, [0] * n, [0] * n
    st = plant.state
    step, advance, sp = ctrl.step, plant.advance, cell.setpoint
    for i in range(n):
        z = st.depth_m
        if lag:
            past[i % (lag + 1)] = z
            zm = past[(i + 1) % (lag + 1)] if i >= lag else cell.initial_depth_m
        else:
            zm = z
        if noise is not None:
            zm += noise[i]
        zd = sp(i * dt)
        lead = ctrl.preview_s
        out = step(zd, zm, sp(i * dt + lead)) if lead else step(zd, zm)
        zd_l[i], z_l[i], m_l[i], pwm_l[i], bal_l[i] = zd, z, st.tank_kg, out.pwm_cmd, out.ballast_cmd
        advance(dt, out.ballast_cmd, out.pwm_cmd)
    trace = {"t_s": np.arange(n) * dt, "setpoint_m": np.asarray(zd_l), "depth_m": np.asarray(z_l),
             "tank_kg": np.asarray(m_l), "pwm_cmd": np.asarray(pwm_l), "ballast_cmd": np.asarray(bal_l)}
    figs = figures(trace, cell, dt, cp.alpha2_n)
    return figs, (trace if keep_trace else None)


def figures(tr: dict, cell: Cell, dt: float, alpha2_n: float) -> dict:
    err = tr["setpoint_m"] - tr["depth_m"]
    t = tr["t_s"]
    pwm = tr["pwm_cmd"].astype(float)
    ball = tr["ballast_cmd"]
    steady = t >= cell.steady_from_s
    after = t >= cell.last_change_s
    out_band = np.nonzero(after & (np.abs(err) > BAND_M))[0]
    if len(out_band) == 0:
        settle = 0.0
    elif out_band[-1] == len(err) - 1:
        settle = None
    else:
        settle = float(t[out_band[-1] + 1] - cell.last_change_s)
    n_steady = int(np.count_nonzero(steady))
    hours = cell.duration_s / 3600.0
    steady_hours = n_steady * dt / 3600.0
    return {
        "rms_error_m": float(np.sqrt(np.mean(err ** 2))),
        "max_abs_error_m": float(np.max(np.abs(err))),
        "final_error_m": float(err[-1]),
        "settle_time_s": settle,
        "thruster_impulse_n_s": float(np.sum(np.abs(pwm)) * alpha2_n * dt),
        "steady_mean_abs_pwm_pct": float(np.mean(np.abs(pwm[steady]))),
        "steady_mean_abs_thrust_n": float(np.mean(np.abs(pwm[steady])) * alpha2_n),
        "ballast_switch_per_h": float(np.count_nonzero(np.diff(ball)) / hours),
        "steady_ballast_switch_per_h": float(np.count_nonzero(np.diff(ball[steady])) / steady_hours),
        "steady_valve_rest_fraction": float(np.mean(ball[steady] == 0)),
        "tank_error_kg": float(np.mean(tr["tank_kg"][steady]) - cell.trim_kg),
        "steady_depth_p2p_m": float(np.ptp(tr["depth_m"][steady])),
        "late_mean_abs_error_m": float(abs(np.mean(err[steady]))),
        "late_max_abs_error_m": float(np.max(np.abs(err[steady]))),
    }


def _job(args):
    name, cell, keep = args
    t0 = time.perf_counter()
    figs, trace = simulate(name, cell, keep_trace=keep)
    figs["wall_s"] = time.perf_counter() - t0
    return name, cell, figs, trace


# --- the grid -------------------------------------------------------------------------------

def is_default_vehicle(cell: Cell) -> bool:
    return (cell.mass_kg, cell.damping_n_s_m) == DEFAULT_VEHICLE and cell.noise_m == 0.0 and cell.delay_s == 0.0


def run_grid(cells: list[Cell], controllers: list[str], workers: int = 2, keep_traces=is_default_vehicle,
             progress=None, needs=None) -> dict:
    """Every controller in every cell (or, with ``needs(name, cell)``, where it says so).
    Returns {"results": [...], "traces": {(name, key): trace}}."""
    jobs = [(name, cell, bool(keep_traces(cell))) for cell in cells for name in controllers
            if needs is None or needs(name, cell)]
    # long runs first, so the two workers finish together
    jobs.sort(key=lambda j: -j[1].duration_s)
    results, traces = [], {}
    if workers <= 1:
        it = map(_job, jobs)
        pool = None
    else:
        pool = get_context("fork").Pool(workers)
        it = pool.imap_unordered(_job, jobs, chunksize=2)
    try:
        for i, (name, cell, figs, trace) in enumerate(it):
            results.append({"controller": name, "cell": asdict(cell) | {"key": cell.key,
                            "initial_tank_kg": cell.initial_tank_kg, "sensor": cell.sensor}, "figures": figs})
            if trace is not None:
                traces[(name, cell.key)] = trace
            if progress:
                progress(i + 1, len(jobs))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    results.sort(key=lambda r: (r["cell"]["key"], list(controllers).index(r["controller"])))
    return {"results": results, "traces": traces}


def _index(results):
    return {(r["controller"], r["cell"]["key"]): r for r in results}


def paper_stability(results) -> dict[str, bool]:
    """Per cell: is the paper's controller stable there?

    Linear design loop M s^3 + beta s^2 + K tau s + K: Routh needs beta tau > M.
    Quantised: its run in that cell keeps, over the steady window, the mean
    |error| under 0.5 m and the max |error| under 1.5 m (a bounded limit
    cycle about the setpoint counts as stable; losing the vehicle to the
    surface or the depths, as the paper's leaky design does on an
    integrating tank with a large offset, does not).
    """
    p = ControllerParams()
    out: dict[str, bool] = {}
    for r in results:
        if r["controller"] != "paper":
            continue
        c, f = r["cell"], r["figures"]
        out[c["key"]] = bool(c["damping_n_s_m"] * p.tau_pi_s > c["mass_kg"]
                             and f["late_mean_abs_error_m"] < 0.5 and f["late_max_abs_error_m"] < 1.5)
    return out


def goal_checks(results, candidate: str) -> list[dict]:
    """The issue's goal, cell by cell, for one option set; cells where the paper is unstable are marked."""
    idx = _index(results)
    stable = paper_stability(results)
    rows = []
    for r in results:
        if r["controller"] != candidate:
            continue
        c, f = r["cell"], r["figures"]
        row = {"key": c["key"], "scenario": c["scenario"], "tank_model": c["tank_model"],
               "paper_stable": stable.get(c["key"], True)}
        if c["scenario"] == "profile":
            paper = idx[("paper", c["key"])]["figures"]
            thr = idx[("thrusters-only", c["key"])]["figures"]
            row["rms_ratio"] = f["rms_error_m"] / paper["rms_error_m"]
            row["impulse_ratio"] = f["thruster_impulse_n_s"] / thr["thruster_impulse_n_s"]
            row["checks"] = {"rms <= 0.5 paper": row["rms_ratio"] <= 0.5,
                             "impulse <= thrusters-only": row["impulse_ratio"] <= 1.0}
        else:
            row["settle_time_s"] = f["settle_time_s"]
            row["steady_mean_abs_thrust_n"] = f["steady_mean_abs_thrust_n"]
            row["steady_valve_rest_fraction"] = f["steady_valve_rest_fraction"]
            row["checks"] = {"settles within 2 cm": f["settle_time_s"] is not None,
                             "steady thrust <= 5 mN": f["steady_mean_abs_thrust_n"] <= NEAR_ZERO_THRUST_N,
                             "valve at rest >= 50 %": f["steady_valve_rest_fraction"] >= REST_FRACTION_MIN}
        row["pass"] = all(row["checks"].values())
        rows.append(row)
    return rows


# --- the report -----------------------------------------------------------------------------

def _fmt(v, nd=3):
    if v is None:
        return "never"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if v != 0.0 and (abs(v) >= 1e4 or abs(v) < 10 ** -nd):
            return f"{v:.2g}"
        return f"{v:.{nd}g}" if abs(v) >= 1 else f"{v:.{nd}f}".rstrip("0").rstrip(".") if v else "0"
    return str(v)


PROFILE_COLS = [("rms_error_m", "RMS err m"), ("max_abs_error_m", "max err m"), ("settle_time_s", "settle s"),
                ("thruster_impulse_n_s", "impulse N s"), ("steady_mean_abs_pwm_pct", "late mean abs PWM %"),
                ("ballast_switch_per_h", "switch/h")]
TRIM_COLS = [("rms_error_m", "RMS err m"), ("settle_time_s", "settle s"), ("thruster_impulse_n_s", "impulse N s"),
             ("steady_mean_abs_pwm_pct", "steady mean abs PWM %"), ("steady_ballast_switch_per_h", "steady switch/h"),
             ("steady_valve_rest_fraction", "valve rest"), ("tank_error_kg", "tank err g"),
             ("steady_depth_p2p_m", "steady p2p m")]


def _cell_value(f, col):
    v = f[col]
    if col == "tank_error_kg" and v is not None:
        return v * 1000.0
    return v


def headline_table(results, scenario: str, cell_filter) -> str:
    """Rows: controllers; columns: figures; one column group per tank model (the default vehicle)."""
    cols = PROFILE_COLS if scenario == "profile" else TRIM_COLS
    out = []
    for tank in ("leaky", "integrating"):
        sel = [r for r in results if r["cell"]["scenario"] == scenario and r["cell"]["tank_model"] == tank
               and cell_filter(r["cell"])]
        if not sel:
            continue
        cells = sorted({r["cell"]["key"] for r in sel})
        for key in cells:
            out.append(f"\n**{key}**\n")
            out.append("| controller | " + " | ".join(h for _, h in cols) + " |")
            out.append("|---|" + "---|" * len(cols))
            for r in [r for r in sel if r["cell"]["key"] == key]:
                out.append(f"| {r['controller']} | " + " | ".join(_fmt(_cell_value(r["figures"], c)) for c, _ in cols)
                           + " |")
    return "\n".join(out) + "\n"


def summary_table(results, scenario: str, controllers) -> str:
    """Rows: controllers; columns: median (worst) of each figure over the grid's cells of the scenario."""
    cols = PROFILE_COLS if scenario == "profile" else TRIM_COLS
    worst_is_min = {"steady_valve_rest_fraction"}
    lines = ["| controller | cells | " + " | ".join(f"{h} median (worst)" for _, h in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for name in controllers:
        sel = [r["figures"] for r in results if r["controller"] == name and r["cell"]["scenario"] == scenario]
        if not sel:
            continue
        cells_txt = []
        for c, _ in cols:
            vals = [_cell_value(f, c) for f in sel]
            if c == "settle_time_s":
                never = sum(v is None for v in vals)
                fin = [v for v in vals if v is not None]
                med = float(np.median(fin)) if fin else None
                cells_txt.append(f"{_fmt(med)} ({never} never)")
                continue
            arr = np.asarray(vals, dtype=float)
            worst = arr.min() if c in worst_is_min else (arr[np.argmax(np.abs(arr))])
            cells_txt.append(f"{_fmt(float(np.median(arr)))} ({_fmt(float(worst))})")
        lines.append(f"| {name} | {len(sel)} | " + " | ".join(cells_txt) + " |")
    return "\n".join(lines) + "\n"


def goal_table(results, candidates) -> str:
    lines = ["| option set | profile cells passed | trim cells passed | cells outside the paper's stable region |",
             "|---|---|---|---|"]
    for cand in candidates:
        rows = goal_checks(results, cand)
        if not rows:
            continue
        st = [r for r in rows if r["paper_stable"]]
        pp = [r for r in st if r["scenario"] == "profile"]
        tt = [r for r in st if r["scenario"] == "trim"]
        lines.append(f"| {cand} | {sum(r['pass'] for r in pp)}/{len(pp)} | {sum(r['pass'] for r in tt)}/{len(tt)} | "
                     f"{len(rows) - len(st)} |")
    return "\n".join(lines) + "\n"


def failures_text(results, cand: str, limit: int = 60) -> str:
    rows = [r for r in goal_checks(results, cand) if r["paper_stable"] and not r["pass"]]
    if not rows:
        return f"`{cand}` meets every criterion in every cell where the paper's controller is stable.\n"
    out = [f"`{cand}` fails {len(rows)} cell(s):\n"]
    for r in rows[:limit]:
        failed = [k for k, ok in r["checks"].items() if not ok]
        if r["scenario"] == "profile":
            detail = f"RMS ratio {r['rms_ratio']:.2f}, impulse ratio {r['impulse_ratio']:.3f}"
        else:
            detail = (f"settle {_fmt(r['settle_time_s'])} s, steady thrust {r['steady_mean_abs_thrust_n'] * 1000:.1f} mN, "
                      f"valve rest {r['steady_valve_rest_fraction']:.2f}")
        out.append(f"- {r['key']}: fails {', '.join(failed)} ({detail})")
    if len(rows) > limit:
        out.append(f"- ... and {len(rows) - limit} more (cells.json)")
    return "\n".join(out) + "\n"


def write_report(out: Path, grid: dict, controllers, cells: list[Cell], wall_s: float, full: bool,
                 plots: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = grid["results"]
    stable = paper_stability(results)
    doc = {
        "grid": "full" if full else "default",
        "wall_s": wall_s,
        "controllers": {n: {"description": CONTROLLERS[n][0],
                            "keys": {k: ("the sensor's" if v is SENSOR else v) for k, v in CONTROLLERS[n][1].items()},
                            "tank_matched": CONTROLLERS[n][2]} for n in controllers},
        "criteria": {"band_m": BAND_M, "near_zero_thrust_n": NEAR_ZERO_THRUST_N,
                     "valve_rest_fraction_min": REST_FRACTION_MIN},
        "paper_stable": stable,
        "goal": {c: goal_checks(results, c) for c in GOAL_CANDIDATES if c in controllers},
        "results": results,
    }
    (out / "cells.json").write_text(json.dumps(doc, indent=1, default=float))
    n_unstable = sum(not v for v in stable.values())
    md = [f"# depth-sim compare ({doc['grid']} grid)\n",
          f"{len(cells)} cells x {len(controllers)} controllers, {len(results)} runs, {wall_s:.0f} s wall.\n",
          "Controllers:\n"] + [f"- `{n}`: {CONTROLLERS[n][0]}" for n in controllers] + [
          "\nThe paper's controller is stable (its design loop by Routh, and its quantised run holds the "
          f"vehicle) in {len(stable) - n_unstable} of {len(stable)} cells; unstable in: "
          + (", ".join(k for k, v in sorted(stable.items()) if not v) or "none") + ".\n",
          "## Goal\n", goal_table(results, [c for c in GOAL_CANDIDATES if c in controllers])]
    for c in GOAL_CANDIDATES:
        if c in controllers:
            md.append(failures_text(results, c))
    for scenario in ("profile", "trim"):
        md.append(f"## {scenario}: median (worst) over the grid\n")
        md.append(summary_table(results, scenario, controllers))
        md.append(f"## {scenario}: the default vehicle (M 66 kg, beta 15.8 N s/m, ideal sensor)\n")
        md.append(headline_table(results, scenario, lambda c: is_default_vehicle(Cell(**{
            k: c[k] for k in ("scenario", "mass_kg", "damping_n_s_m", "tank_model", "trim_kg", "offset_kg",
                              "noise_m", "delay_s")}))))
        (out / f"{scenario}.md").write_text(f"# {scenario}\n\n" + md[-3] + "\n" + md[-1])
    if plots:
        files = plot_all(out, grid, controllers)
        md.append("## Figures\n")
        md += [f"![{f}]({f})" for f in files]
        doc["figures"] = files
    (out / "report.md").write_text("\n".join(md) + "\n")
    return doc


# --- plots ----------------------------------------------------------------------------------

TRACE_SET = ("paper", "thrusters-only", "ardusub", "scheduled", "preview")


def plot_all(out: Path, grid: dict, controllers) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    results, traces = grid["results"], grid["traces"]
    shown = [c for c in TRACE_SET if c in controllers] or list(controllers)[:5]
    # traces side by side, default vehicle
    for scenario in ("profile", "trim"):
        for tank in ("leaky", "integrating"):
            keys = sorted({k for (n, k) in traces if k.startswith(f"{scenario}/{tank}/")})
            if scenario == "trim":
                keys = [k for k in keys if "/off+" in k] or keys     # light at the start, as in the paper
            if not keys:
                continue
            key = keys[0]
            fig, axes = plt.subplots(4, len(shown), figsize=(3.6 * len(shown), 8.5), sharex=True, squeeze=False)
            for j, name in enumerate(shown):
                tr = traces.get((name, key))
                if tr is None:
                    continue
                t = tr["t_s"]
                ax = axes[0][j]
                ax.plot(t, tr["setpoint_m"], "k--", lw=0.8)
                ax.plot(t, tr["depth_m"], "C0", lw=1.2)
                ax.invert_yaxis()
                ax.set_title(name, fontsize=10)
                axes[1][j].plot(t, tr["tank_kg"] * 1000.0, "C2")
                axes[2][j].step(t, tr["pwm_cmd"], "C3", where="post", lw=0.6)
                axes[2][j].set_ylim(-105, 105)
                axes[3][j].step(t, tr["ballast_cmd"], "C4", where="post", lw=0.6)
                axes[3][j].set_yticks([-1, 0, 1], ["eject", "stop", "inject"])
                axes[3][j].set_xlabel("time [s]")
                for a in axes[:, j]:
                    a.grid(True, alpha=0.3)
            for a, lab in zip(axes[:, 0], ("depth [m]", "tank water [g]", "PWM [%]", "ballast")):
                a.set_ylabel(lab)
            fig.suptitle(f"{scenario}, {tank} tank, default vehicle ({key})", fontsize=10)
            fig.tight_layout()
            name = f"traces_{scenario}_{tank}.png"
            fig.savefig(out / name, dpi=80)
            plt.close(fig)
            files.append(name)
    # maps over M x beta (ideal sensor)
    rec = RECOMMENDED if RECOMMENDED in controllers else list(controllers)[-1]
    idx = _index(results)

    def grid_of(scenario, tank, value):
        cells = [r["cell"] for r in results if r["controller"] == rec and r["cell"]["scenario"] == scenario
                 and r["cell"]["tank_model"] == tank and r["cell"]["noise_m"] == 0.0 and r["cell"]["delay_s"] == 0.0]
        ms = sorted({c["mass_kg"] for c in cells})
        bs = sorted({c["damping_n_s_m"] for c in cells})
        a = np.full((len(ms), len(bs)), np.nan)
        for c in cells:
            v = value(c)
            i, j = ms.index(c["mass_kg"]), bs.index(c["damping_n_s_m"])
            a[i, j] = v if np.isnan(a[i, j]) else max(a[i, j], v)     # worst over offsets
        return ms, bs, a

    def fig_of(panels, title, fname):
        fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 7.2), squeeze=False)
        for i, tank in enumerate(("leaky", "integrating")):
            for j, (label, scenario, value, vmin, vmax, cmap) in enumerate(panels):
                ms, bs, a = grid_of(scenario, tank, value)
                ax = axes[i][j]
                if a.size == 0:
                    ax.axis("off")
                    continue
                im = ax.imshow(a, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
                ax.set_xticks(range(len(bs)), [f"{b:g}" for b in bs])
                ax.set_yticks(range(len(ms)), [f"{m:g}" for m in ms])
                ax.set_xlabel("beta [N s/m]")
                ax.set_ylabel("M [kg]")
                ax.set_title(f"{label}\n{tank} tank", fontsize=9)
                for (ii, jj), v in np.ndenumerate(a):
                    txt = "-" if np.isnan(v) else (f"{v:.3f}" if abs(v) < 10 else f"{v:.0f}")
                    shade = im.cmap(im.norm(v)) if not np.isnan(v) else (1, 1, 1, 1)
                    dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                    ax.text(jj, ii, txt, ha="center", va="center", fontsize=8, color="white" if dark else "black")
                fig.colorbar(im, ax=ax, shrink=0.8)
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=80)
        plt.close(fig)
        files.append(fname)

    def ratio(ref, fig_key):
        return lambda c: idx[(rec, c["key"])]["figures"][fig_key] / idx[(ref, c["key"])]["figures"][fig_key]

    def fig_val(name, fig_key, scale=1.0, none=np.nan):
        def f(c):
            v = idx[(name, c["key"])]["figures"][fig_key]
            return none if v is None else v * scale
        return f

    fig_of([("RMS error / paper's", "profile", ratio("paper", "rms_error_m"), 0.0, 1.0, "viridis"),
            ("thruster impulse / thrusters-only's", "profile", ratio("thrusters-only", "thruster_impulse_n_s"),
             0.8, 1.2, "coolwarm"),
            ("paper: RMS error [m]", "profile", fig_val("paper", "rms_error_m"), 0.0, 0.5, "magma_r")],
           f"paper's profile: `{rec}` against the paper and thrusters-only", "map_profile.png")
    fig_of([("settle time [s] (2400: never)", "trim", fig_val(rec, "settle_time_s", none=2400.0), 0, 1000, "magma_r"),
            ("steady mean |thrust| [mN]", "trim", fig_val(rec, "steady_mean_abs_thrust_n", 1000.0), 0, 20, "magma_r"),
            ("1 - valve rest fraction", "trim", lambda c: 1.0 - idx[(rec, c["key"])]["figures"][
                "steady_valve_rest_fraction"], 0.0, 1.0, "magma_r"),
            ("paper: steady depth p2p [m]", "trim", fig_val("paper", "steady_depth_p2p_m"), 0.0, 1.0, "magma_r")],
           f"trim (40 min hold): `{rec}`, worst over the offsets, and the paper's limit cycle", "map_trim.png")
    return files
