"""The paper's three simulations (sim.scenarios) and the depth-sim CLI.

Bounds are argued from the physics and the design, not fitted to a run.
Two numbers recur:

* The PWM dead zone.  A PWM level is alpha2 * 10 = 3.43 N; the quantiser
  gives 0 below half a level, 1.715 N.  The PI's proportional gain is
  K_PI * tau_PI = 3.603 N/m, so an error up to 1.715 / 3.603 = 0.48 m
  can sit without the thrusters acting on it.
* Momentum.  For a neutral vehicle with an empty tank eq. (14) is
  M z'' = u2 - beta z', so the signed thrust impulse equals
  beta (z_end - z_0) + M (w_end - w_0) exactly (RK4 integrates z and w
  with the same stage weights, so it holds to rounding).
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main as cli_main
from sim.metrics import TRACE_FIELDS
from sim.scenarios import SCENARIOS, run
from sim.vehicle_config import load_vehicle

REPO = Path(__file__).resolve().parents[2]
DEAD_ZONE_M = (0.343 * 10 / 2) / (0.1201 * 30.0)        # 0.476 m
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def runs(vehicle):
    vp, cp = vehicle
    return {name: run(scn, vp, cp) for name, scn in SCENARIOS.items()}


def _err(r):
    return r.trace["setpoint_m"] - r.trace["depth_m"]


# --- every scenario ---------------------------------------------------------------

def test_the_paper_scenarios_are_there():
    assert set(SCENARIOS) == {"paper-neutral", "paper-thrusters-only", "paper-trim"}
    assert SCENARIOS["paper-trim"].net_buoyancy_kg > 0.0          # positively buoyant
    assert SCENARIOS["paper-neutral"].net_buoyancy_kg == 0.0


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_trace_shape_and_command_sets(runs, name):
    r = runs[name]
    scn = SCENARIOS[name]
    n = int(round(scn.duration_s * 10))
    tr = r.trace
    assert set(tr) == set(TRACE_FIELDS)
    assert all(len(v) == n for v in tr.values())
    assert np.allclose(np.diff(tr["t_s"]), 0.1)
    pwm, ball = tr["pwm_cmd"], tr["ballast_cmd"]
    assert np.all(pwm % 10 == 0) and np.all(np.abs(pwm) <= 100)      # eq. (28)
    assert set(np.unique(ball)) <= {-1, 0, 1}                          # eq. (27)
    assert np.all(tr["tank_kg"] >= 0.0) and np.all(tr["tank_kg"] <= 0.35)
    assert np.all(tr["depth_m"] >= 0.0)                                 # the surface
    assert np.all(np.isfinite(tr["u_c_n"]))
    assert np.all(np.abs(tr["u_c_n"]) <= r.controller.effective_force_limit_n)
    f = r.figures
    assert f["duration_s"] == pytest.approx(scn.duration_s)
    # the figures are what the trace says
    assert f["thruster_impulse_n_s"] == pytest.approx(np.sum(np.abs(0.343 * pwm)) * 0.1)
    assert f["pwm_changes"] == np.count_nonzero(np.diff(pwm))
    assert f["ballast_changes"] == np.count_nonzero(np.diff(ball))
    assert f["final_tank_kg"] == tr["tank_kg"][-1]
    assert f["max_abs_error_m"] == pytest.approx(np.max(np.abs(_err(r))))
    assert f["rms_error_m"] <= f["max_abs_error_m"]


@pytest.mark.parametrize("name", ["paper-neutral", "paper-thrusters-only"])
def test_neutral_runs(runs, name):
    r = runs[name]
    tr, f, e = r.trace, r.figures, _err(r)
    # At rest on the setpoint with a neutral vehicle nothing moves until the ramp.
    hold = tr["t_s"] <= 100.0
    assert np.all(e[hold] == 0.0) and np.all(tr["pwm_cmd"][hold] == 0)
    # The ramp is 4 m; a loss of control could reach it.  The quantised
    # thrusters tolerate 0.48 m (the dead zone) and the ramp adds a lag
    # (0.04 m/s is 0.63 N of drag, below half a PWM level, so the thrust
    # is pulsed): bounded at twice the dead zone, well inside the ramp.
    assert f["max_abs_error_m"] < 2 * DEAD_ZONE_M < 4.0
    # At the end (100 s at 1 m) the error is inside about one dead zone.
    assert abs(f["final_error_m"]) < 0.5
    # The profile only rises, so the ballast never injects; ejecting from
    # the empty tank does nothing: the tank stays empty.
    assert np.all(tr["ballast_cmd"] <= 0) and np.all(tr["tank_kg"] == 0.0)
    assert tr["depth_m"].min() > 0.0                     # never at the surface
    # Momentum: signed thrust impulse over ticks 0..n-2 (the last tick's
    # effect is not in the trace) = beta dz + M dw.
    z, w = tr["depth_m"], tr["heave_m_s"]
    vp = r.vehicle
    signed = np.sum(vp.alpha2_n * tr["pwm_cmd"][:-1]) * 0.1
    rhs = vp.damping_n_s_m * (z[-1] - z[0]) + (vp.mass_inertial_kg + vp.mass_added_kg) * (w[-1] - w[0])
    assert signed == pytest.approx(rhs, abs=1e-6)
    assert f["thruster_impulse_n_s"] >= abs(signed) - 1e-9
    # With |final error| < 0.5 m the vehicle rose at least 3.5 m against
    # beta and ends nearly at rest: at least beta * 3.5 m = 55 N s of thrust.
    assert z[0] - z[-1] > 3.5 and abs(w[-1]) < 0.05
    assert f["thruster_impulse_n_s"] > vp.damping_n_s_m * 3.5 - 66.0 * 0.05


def test_complementary_neutral_tracks_worse_than_thrusters_only(runs):
    """The physics of the paper-neutral case: the tank starts empty and the ramp goes up.

    The complementary split sends the low-frequency part of the upward
    force to the ballast, which cannot eject from an empty tank, and the
    thrusters see only P2 u_c (DC gain 0).  Thrusters-only keeps all of
    the PI's integral action.  So the thrusters-only run must track
    better (measured rms 0.13 m vs 0.33 m) and the complementary one
    lags (ends deeper than the setpoint: negative error).
    """
    comp, thr = runs["paper-neutral"].figures, runs["paper-thrusters-only"].figures
    assert thr["rms_error_m"] < comp["rms_error_m"]
    assert comp["final_error_m"] < 0.0


def test_thrusters_only_never_uses_the_ballast(runs):
    tr = runs["paper-thrusters-only"].trace
    assert np.all(tr["ballast_cmd"] == 0) and np.all(tr["u1_kg_s"] == 0.0)
    assert runs["paper-thrusters-only"].figures["ballast_changes"] == 0


def test_trim_run(runs):
    r = runs["paper-trim"]
    tr, f = r.trace, r.figures
    vp = r.vehicle
    nb = vp.net_buoyancy_kg
    n = len(tr["t_s"])
    half = slice(n // 2, None)
    z, m, w = tr["depth_m"], tr["tank_kg"], tr["heave_m_s"]
    # Starts at the surface with the setpoint 5 m below: the initial error is the largest.
    assert f["max_abs_error_m"] == pytest.approx(5.0)
    # The vehicle is positively buoyant, so holding depth needs water in
    # the tank: positive, inside the tank's limits.
    assert 0.0 < f["final_tank_kg"] <= vp.tank_max_kg
    # Integral action (carried by the ballast) removes a mean offset; what
    # is left is the quantised actuators' limit cycle, which must stay
    # within the thrusters' dead zone or they would act on it.
    assert abs(z[half].mean() - 5.0) < 0.5
    assert np.all(np.abs(z[half] - 5.0) < 2 * DEAD_ZONE_M)
    # The paper: the thruster effort goes to zero once the tank has trimmed
    # the vehicle.  Quantised: on average less than half a PWM level.
    assert f["mean_abs_pwm_last10pct"] < 5.0
    # The tank compensates the buoyancy.  Momentum over the last half:
    # g * integral(m - nb) = integral((M + m) z'') + beta dz - integral(u2),
    # so |mean(m) - nb| <= (beta range(z) + 2 (M + m_max) max|w| + integral|u2|) / (g T).
    t_win = (n - n // 2) * 0.1
    m_tot = vp.mass_inertial_kg + vp.mass_added_kg + vp.tank_max_kg
    bound = (vp.damping_n_s_m * np.ptp(z[half]) + 2 * m_tot * np.max(np.abs(w[half]))
             + np.sum(np.abs(vp.alpha2_n * tr["pwm_cmd"][half])) * 0.1) / (vp.g_m_s2 * t_win)
    assert abs(m[half].mean() - nb) <= bound + 1e-5
    assert bound < nb               # the bound is informative: mean tank is within a 5 g offset of 5 g


def test_duration_override(vehicle):
    vp, cp = vehicle
    r = run(SCENARIOS["paper-neutral"], vp, cp, duration_s=10.0)
    assert len(r.trace["t_s"]) == 100 and r.figures["duration_s"] == pytest.approx(10.0)


# --- the CLI -------------------------------------------------------------------

def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_scenario_writes_json_csv_png(tmp_path, runs):
    j, c, p = tmp_path / "f.json", tmp_path / "t.csv", tmp_path / "p.png"
    res = _cli("scenario", "paper-neutral", "--json", str(j), "--csv", str(c), "--plot", str(p))
    assert res.returncode == 0, res.stderr
    assert "paper-neutral" in res.stdout
    doc = json.loads(j.read_text())
    figs = doc["scenarios"]["paper-neutral"]
    for k, v in runs["paper-neutral"].figures.items():
        assert figs[k] == pytest.approx(v), k          # the same deterministic run
    assert figs["real_time_factor"] > 0 and figs["wall_s"] > 0
    assert doc["vehicle"]["mass_inertial_kg"] == 31.0 and doc["controller"]["k_pi"] == 0.1201
    with c.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRACE_FIELDS
    assert len(rows) - 1 == 3000                        # 300 s at 10 Hz, one row per tick
    assert float(rows[1][0]) == 0.0 and float(rows[-1][0]) == pytest.approx(299.9)
    assert all(len(r) == len(TRACE_FIELDS) for r in rows)
    assert int(rows[-1][TRACE_FIELDS.index("pwm_cmd")]) % 10 == 0
    assert p.read_bytes()[:8] == PNG_SIGNATURE


def test_cli_unknown_scenario_exits_2():
    res = _cli("scenario", "paper-nonsense")
    assert res.returncode == 2
    assert "unknown scenario" in res.stderr and "paper-neutral" in res.stderr


def test_cli_all(tmp_path, capsys):
    out = tmp_path / "out"
    j = tmp_path / "all.json"
    c = tmp_path / "trace.csv"
    assert cli_main(["scenario", "--all", "--out", str(out), "--json", str(j), "--csv", str(c)]) == 0
    doc = json.loads(j.read_text())
    assert set(doc["scenarios"]) == set(SCENARIOS)
    for name in SCENARIOS:
        assert (out / f"{name}.csv").exists()
        assert (tmp_path / f"trace-{name}.csv").exists()     # one CSV per run with --all
    assert json.loads((out / "scenarios.json").read_text())["scenarios"].keys() == doc["scenarios"].keys()
    md = (out / "scenarios.md").read_text()
    assert md.startswith("| figure | paper-neutral | paper-thrusters-only | paper-trim |")
    assert (out / "scenarios.png").read_bytes()[:8] == PNG_SIGNATURE
    with (out / "paper-trim.csv").open() as fh:
        assert sum(1 for _ in fh) == 20000 + 1
    printed = capsys.readouterr().out
    assert all(name in printed for name in SCENARIOS)
