"""depth-sim compare: every controller preset over a grid of vehicles, tanks, buoyancy offsets and sensors.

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

Beside that grid, whose plants have the paper's ideal actuators, the
default vehicle flies with imperfect ones (``imperfect_cells``: a thruster
dead band, weaker upward thrust, a thrust lag, depth-dependent ballast
flows with a pump start delay, and all of them, also with the noisy
sensor); the report judges those cells apart and reads what each
imperfection costs against the same cell with ideal actuators.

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

The study's parts:

* sim/study_grid.py: the cells, one run (``simulate``: sim/scenarios.py's
  flight loop with the cell's vehicle and sensor) and every run of the grid
  (``run_grid``);
* sim/study_goal.py: the criteria above, cell by cell (``goal_checks``);
* sim/study_report.py: cells.json and the Markdown tables (report.md,
  profile.md, trim.md), the same bytes for the same code and options, so
  ``--out docs/study`` writes files the docs can include;
* sim/study_plots.py: the PNG figures.

The presets flown are controller/presets.py's.  This module is the entry
sim/cli.py's ``compare`` calls.
"""
from __future__ import annotations

from pathlib import Path

from controller.presets import PRESETS as CONTROLLERS      # the names --controllers accepts
from controller.presets import RECOMMENDED
from . import study_report
from .study_grid import CONFIGURED, Cell, actuator_keys, imperfect_cells, make_grid, run_grid

__all__ = ["CONFIGURED", "CONTROLLERS", "RECOMMENDED", "actuator_keys", "imperfect_cells", "make_grid", "run_grid",
           "write_report"]


def write_report(out: Path, grid: dict, controllers, cells: list[Cell], wall_s: float, full: bool,
                 plots: bool = True) -> dict:
    """study_report.write_report.  The CLI's wall time stays out of the files, which hold only what
    the code and the options decide; the CLI's progress line shows it."""
    return study_report.write_report(out, grid, controllers, cells, full, plots)
