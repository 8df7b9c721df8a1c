"""The study's grid: its cells, one controller's run in one cell, and every run of the grid."""
from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context

import numpy as np

from controller import make_controller
from controller.design import ControllerParams
from controller.presets import preset_params
from controller.profiles import paper_profile
from .metrics import Window, figures
from .plant import HeavePlant, PlantState, VehicleParams
from .scenarios import closed_loop

BAND_M = 0.02                 # settled: |error| within 2 cm to the end
M_INERTIAL_KG = 31.0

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
    actuators: str = "ideal"      # a name of ACTUATOR_SETS: the plant's actuator imperfections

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
        # ideal actuators: no suffix, so the cells of the ideal grid keep their keys (and their noise seeds)
        return (f"{self.scenario}/{self.tank_model}/M{self.mass_kg:g}/b{self.damping_n_s_m:g}/"
                f"trim{self.trim_kg * 1000:g}g/off{self.offset_kg * 1000:+g}g/n{self.noise_m * 1000:g}mm/"
                f"d{self.delay_s:g}s" + ("" if self.actuators == "ideal" else f"/a-{self.actuators}"))

    def vehicle(self) -> VehicleParams:
        return VehicleParams(mass_inertial_kg=M_INERTIAL_KG, mass_added_kg=self.mass_kg - M_INERTIAL_KG,
                             damping_n_s_m=self.damping_n_s_m, net_buoyancy_kg=self.trim_kg,
                             tank_model=self.tank_model, **ACTUATOR_SETS[self.actuators])

    @property
    def ideal_counterpart(self) -> "Cell":
        """The same cell with ideal actuators (in the grid whenever this one is in imperfect_cells)."""
        return replace(self, actuators="ideal")

    def setpoint(self, t_s: float) -> float:
        return paper_profile(t_s) if self.scenario == "profile" else 5.0


# Named "imperfect actuator" vehicles: VehicleParams fields over the ideal actuators of eqs.
# (27)-(30) (sim/plant.py says what each does).  One imperfection at a time, then all together.
_ALPHA2_N = VehicleParams().alpha2_n
ACTUATOR_SETS: dict[str, dict] = {
    "ideal": {},
    "dead-band": {"thruster_dead_band_pct": 15.0},                     # a PWM of 10 % gives no force
    "asymmetric": {"thrust_up_n_per_pct": 0.7 * _ALPHA2_N},            # up (reverse) at 70 % of down
    "lag": {"thruster_lag_s": 0.3},
    "ballast": {"inflow_gain_1_m": 0.1, "outflow_loss_1_m": 0.06, "pump_delay_s": 2.0},
}
ACTUATOR_SETS["all"] = {k: v for name in ("dead-band", "asymmetric", "lag", "ballast")
                        for k, v in ACTUATOR_SETS[name].items()}
ACTUATOR_SET_DESCRIPTIONS = {
    "ideal": "eqs. (27)-(30): force alpha2 pwm at once, flow alpha1 at any depth",
    "dead-band": "thruster dead band 15 %: the 10 % PWM step gives no force, 20 % gives alpha2 x 20",
    "asymmetric": "upward thrust 0.7 x alpha2 per percent (a propeller in reverse), downward alpha2",
    "lag": "the thrust follows the command through a 0.3 s first-order lag",
    "ballast": "valve inflow alpha1 (1 + 0.1/m z), pump outflow alpha1 (1 - 0.06/m z), "
               "and the pump starts 2 s after each eject command (at 5 m: 1.5 and 0.7 x alpha1)",
    "all": "all four together",
}

# Why each set costs what it does: what the controller's model of the actuators (alpha2 per PWM
# percent at once, alpha1 per ballast command at any depth) does not know.
ACTUATOR_SET_WHY = {
    "dead-band": "the controller's PWM quantiser emits 10 % steps, which the dead band turns into no force: "
                 "the small demands that the sigma-delta quantiser averages out of 10 % pulses vanish, the loop "
                 "waits for a 20 % pulse, and the thrusters chatter (the commanded impulse grows) or the hold "
                 "limit-cycles; the identifier and the model filter read the missing force as a wandering offset. "
                 "The study's thrust figures are the commanded PWM x alpha2, so a steady command inside the dead "
                 "band counts as thrust though it gives none. A PWM step above the dead band, "
                 "`[actuators] pwm_step_pct = 20`, makes every command the controller emits give force: that is "
                 "the row `+configured`",
    "asymmetric": "upward thrust is weaker than the controller's alpha2: a climb is asked for more PWM; the PI "
                  "and the identifier take up the gain error",
    "lag": "the lag is three control ticks: it costs the loop phase, and the thrust arrives late at a ramp's ends",
    "ballast": "the controller's tank model moves alpha1 per command in either direction, at any depth and at "
               "once, and the applied allocation credits the tank with what that model says it moved; with the "
               "inflow growing with depth, the outflow falling and a pump that moves nothing in its first 2 s "
               "(the quantiser's eject pulses are shorter), the tank settles off the trim by what the model got "
               "wrong: on an integrating tank the thrusters hold the difference for ever, on a leaky one the "
               "valve's duty changes. No [controller] key describes these flows: the controller's tank model "
               "would need the valve's and the pump's rates at depth and the pump's delay",
    "all": "the dead band's and the ballast's costs together",
}
CONFIGURED = "+configured"     # a preset with the [actuators] keys an integrator sets for the cell's actuators


def actuator_keys(cell: "Cell") -> dict:
    """The controller's [actuators] keys an integrator sets for the cell's actuators, as far as the
    controller has keys for them: a PWM step above the thrusters' dead band (a divisor of the
    100 % full scale), so that every nonzero command gives force.  {} for the ideal actuators."""
    dead_band = ACTUATOR_SETS[cell.actuators].get("thruster_dead_band_pct", 0.0)
    if dead_band <= 0.0:
        return {}
    return {"pwm_step_pct": next(step for step in (10, 20, 50, 100) if step > dead_band)}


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


def imperfect_cells() -> list[Cell]:
    """The default vehicle (M 66 kg, beta 15.8) with each set of ACTUATOR_SETS but the ideal one,
    both tanks, the paper's profile and the 5 g trim light and heavy, the ideal sensor; and with
    every imperfection at once, also the noisy sensor.  Each cell's ideal counterpart is in
    make_grid(), default or full, so what an imperfection costs is read against it."""
    m, b = DEFAULT_VEHICLE
    trim_kg, offsets = SMALL_TRIM
    cells: list[Cell] = []
    for name in ACTUATOR_SETS:
        if name == "ideal":
            continue
        sensors = ((0.0, 0.0), NOISY) if name == "all" else ((0.0, 0.0),)
        for tank in ("leaky", "integrating"):
            for noise, delay in sensors:
                cells.append(Cell("profile", m, b, tank, noise_m=noise, delay_s=delay, actuators=name))
                for off in offsets:
                    cells.append(Cell("trim", m, b, tank, trim_kg, off, noise, delay, actuators=name))
    return cells


# --- one run --------------------------------------------------------------------------------

def cell_sensor(cell: Cell, n_ticks: int, rate_hz: float):
    """The depth the controller reads in this cell: the true depth ``delay_s`` old (the initial
    depth until then) plus white noise of ``noise_m`` (seeded by the cell, so every controller
    reads the same noise, and a cell with imperfect actuators the noise of its ideal counterpart);
    None for the ideal sensor."""
    lag = int(round(cell.delay_s * rate_hz))
    if lag == 0 and cell.noise_m <= 0.0:
        return None
    rng = np.random.default_rng(zlib.crc32(cell.ideal_counterpart.key.encode()))
    noise = (cell.noise_m * rng.standard_normal(n_ticks)).tolist() if cell.noise_m > 0.0 else None
    z0 = cell.initial_depth_m
    past = [z0] * (lag + 1)          # ring of true depths for the delay

    def read(i: int, z: float) -> float:
        if lag:
            past[i % (lag + 1)] = z
            zm = past[(i + 1) % (lag + 1)] if i >= lag else z0
        else:
            zm = z
        if noise is not None:
            zm += noise[i]
        return zm
    return read


def window(cell: Cell) -> Window:
    return Window(settle_from_s=cell.last_change_s, steady_from_s=cell.steady_from_s, trim_kg=cell.trim_kg,
                  band_m=BAND_M)


def simulate(name: str, cell: Cell, keep_trace: bool = False, rate_hz: float = 10.0, substeps: int = 5):
    """Fly one preset in one cell; returns (figures, trace or None).

    The controller is built with the nominal design (the vehicle it was not
    tuned for is the cell's), told the tank model and the sensor's delay as
    an integrator would configure them; a name ending in CONFIGURED is the
    preset also told the cell's actuators (``actuator_keys``).
    """
    configured = name.endswith(CONFIGURED)
    preset = name[:-len(CONFIGURED)] if configured else name
    cp = preset_params(preset, cell.tank_model, cell.initial_tank_kg, ControllerParams(rate_hz=rate_hz),
                       cell.delay_s)
    if configured:
        cp = cp.with_(**actuator_keys(cell))
    ctrl = make_controller(cp)
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=cell.initial_depth_m, tank_kg=cell.initial_tank_kg),
                       substeps=substeps)
    dt = 1.0 / rate_hz
    n = int(round(cell.duration_s * rate_hz))
    trace = closed_loop(ctrl, plant, cell.setpoint, n, dt, cell_sensor(cell, n, rate_hz))
    figs = figures(trace, dt, cp.alpha2_n, window(cell))
    return figs, (trace if keep_trace else None)


def _job(args):
    name, cell, keep = args
    figs, trace = simulate(name, cell, keep_trace=keep)
    return name, cell, figs, trace


# --- the grid -------------------------------------------------------------------------------

def is_default_vehicle(cell: Cell) -> bool:
    return ((cell.mass_kg, cell.damping_n_s_m) == DEFAULT_VEHICLE and cell.noise_m == 0.0 and cell.delay_s == 0.0
            and cell.actuators == "ideal")


def keep_default_traces(cell: Cell) -> bool:
    """The traces the report's figures draw: the default vehicle's, and its cells with every imperfection."""
    return is_default_vehicle(cell) or (cell.actuators == "all" and cell.noise_m == 0.0)


def cell_of(row_cell: dict) -> Cell:
    """The Cell of a result row's ``cell`` (which also holds derived fields)."""
    return Cell(**{k: row_cell[k] for k in Cell.__dataclass_fields__})


def run_grid(cells: list[Cell], controllers: list[str], workers: int = 2, keep_traces=keep_default_traces,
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

