"""Commission, identify and design, end to end: issue 18's "your vehicle", as a user runs it.

For vehicles unlike the default, each with imperfect actuators (a dead band, up and down thrust
unlike, a thrust lag, a pump start delay, flows that change with depth, a leaky tank) and a noisy
(2 mm), delayed (0.2 s) depth sensor:

1. `depth-sim vehicle --config V.toml` plays the vehicle and `depth-bridge commission` flies the
   commissioning manoeuvre through it, on loopback, with a shorter plan: in lockstep, and on the
   vehicle's own clock at a speedup (CLOCKS);
2. `depth-sim identify` fits the flight log; every value it identifies is the truth (the vehicle
   file the simulator was given) within its stated interval, by the criterion of
   tests/sim/test_fit.py; what it reports as not identifiable is only what this log cannot show;
3. `depth-sim design` designs gains for the identified vehicle and flies them against Table 1's
   (design.json); on the vehicle of tests/sim/test_tuning.py the designed gains meet the study's
   goals (sim/study_goal.py) on the profile where Table 1's do not, and they do so on the true
   vehicle too, not only on its identified model.

The sensor's delay the fit sees is not the vehicle file's 0.2 s alone: the model's time is the
daemon's (it sent the commands, it received the depth), so the delay it identifies is the whole
loop outside the daemon's tick: the command's way to the vehicle (the link, the autopilot's next
physics step), the sensor's delay, the reading's wait for the next depth message, and its way
back; at a speedup every wall-clock millisecond of the link is `speedup` milliseconds of the
vehicle's time.  The test measures that loop from the vehicle's true-state trace (`--trace`,
the commands applied and the true depth per physics step, in the vehicle's time) against the
daemon's flight log (the commands sent and the depth received, in the daemon's time): the
commands give the vehicle's time of each daemon command (the clock offset plus the command's
latency), the depth gives the vehicle's time of each reading received (the clock offset less the
reading's age); their difference, without the offset, is the delay's truth.  The same alignment
gives the truth of the state at the log's start (z0_m, w0_m_s) and of what the fit calls noise.

The command timing.  The fit puts every command at the time the daemon sent it.  In lockstep
that is when the vehicle applies it.  On the vehicle's own clock its autopilot applies it at its
next physics step, as ArduSub does at its next 400 Hz loop (the vehicles here run their physics
at 400 Hz for that), after the link's latency, and at a speedup every wall-clock millisecond of
the link is `speedup` milliseconds of the vehicle's.  A command applied late is an impulse the
model does not know of; identify's intervals count a standard deviation of 0.72 ms of it (a
2.5 ms loop), which covers SPEEDUP = 2 on a quiet machine (that flight is marked timing and e2e:
make test-e2e runs it alone).  The three flights of a clock fly at once.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bridge.common.config import CONFIG_DIR
from sim import harness
from sim.fit import Z95, vehicle_values
from sim.study_grid import Cell
from sim.tuning import compare
from sim.vehicle_config import load_vehicle
from tests.support.daemon import wait_exit

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SPEEDUP = 2.0
SENSOR = {"noise_m": 0.002, "delay_s": 0.2}
SITL = {**SENSOR, "physics_rate_hz": 400.0}     # ArduSub's loop rate (SCHED_LOOP_RATE): its motor outputs update at 400 Hz
START_M = 6.0                     # the default band's middle (2..10 m): the vehicle starts there

# The vehicles: [vehicle] / [tank] / [actuators] keys of the simulator's vehicle file, and the
# amplitudes of their plan (each step moves the vehicle about amplitude x thrust x step_s /
# damping: at most about 2 m here, inside the band's 4 m either side).
VEHICLES = {
    # tests/sim/test_tuning.py's vehicle (M 120 kg, beta 40, 0.6 N/%), imperfect; a dead band
    # under the first PWM step, so the first level still pushes
    "medium-asymmetric": dict(
        vehicle={"mass_inertial_kg": 40.0, "mass_added_kg": 80.0, "damping_n_s_m": 40.0, "net_buoyancy_kg": 0.004},
        tank={"leak_1_s": 0.008},
        actuators={"alpha2_n": 0.6, "thruster_dead_band_pct": 5.0, "thrust_up_n_per_pct": 0.45,
                   "thrust_down_n_per_pct": 0.6, "thruster_lag_s": 0.3, "ballast_inflow_kg_s": 1.2e-4,
                   "inflow_gain_1_m": 0.05, "ballast_outflow_kg_s": 0.8e-4, "outflow_loss_1_m": 0.03,
                   "pump_delay_s": 2.0},
        plan={"step_pwm_pct": [10, 20, 40], "prbs_pwm_pct": [40]}, design_meets_goals=True),
    # light and lightly damped (M 40 kg, beta 5): a slow pole, weak thrusters, a 10 % dead band (the
    # PWM quantisation and the dead band then decide the loop more than the gains: design's own report
    # is read only where they do not)
    "light-underdamped": dict(
        vehicle={"mass_inertial_kg": 20.0, "mass_added_kg": 20.0, "damping_n_s_m": 5.0, "net_buoyancy_kg": 0.003},
        tank={"leak_1_s": 0.004},
        actuators={"alpha2_n": 0.2, "thruster_dead_band_pct": 10.0, "thrust_up_n_per_pct": 0.15,
                   "thrust_down_n_per_pct": 0.2, "thruster_lag_s": 0.2, "ballast_inflow_kg_s": 1.5e-4,
                   "inflow_gain_1_m": 0.04, "ballast_outflow_kg_s": 1.5e-4, "outflow_loss_1_m": 0.02,
                   "pump_delay_s": 3.0},
        plan={"step_pwm_pct": [10, 20, 30], "step_s": 1.5, "prbs_pwm_pct": [20]}),
    # heavy (M 250 kg, beta 40) with weak thrusters (0.2 N/%) and a 15 % dead band
    "heavy-weak": dict(
        vehicle={"mass_inertial_kg": 120.0, "mass_added_kg": 130.0, "damping_n_s_m": 40.0, "net_buoyancy_kg": 0.008},
        tank={"leak_1_s": 0.006},
        actuators={"alpha2_n": 0.2, "thruster_dead_band_pct": 15.0, "thrust_up_n_per_pct": 0.16,
                   "thrust_down_n_per_pct": 0.2, "thruster_lag_s": 0.4, "ballast_inflow_kg_s": 2e-4,
                   "inflow_gain_1_m": 0.03, "ballast_outflow_kg_s": 1.5e-4, "outflow_loss_1_m": 0.02,
                   "pump_delay_s": 1.0},
        plan={"step_pwm_pct": [10, 30, 60], "prbs_pwm_pct": [60]}),
}

# The plan: the default's phases, shorter (655.5 s of mission time -> about 215 s).  The ballast
# cycle keeps half its length: a few grams of water move the vehicle by centimetres only.
PLAN = {"quiet_s": 5.0, "step_s": 2.0, "step_rest_s": 6.0, "prbs_order": 5, "prbs_bit_s": 0.5,
        "ballast_inject_s": 45.0, "ballast_hold_s": 15.0, "ballast_eject_s": 55.0, "hold_s": 10.0,
        "settle_dwell_s": 2.0, "max_interruptions": 3}

# What a commissioning log may leave open (the fit then says why): the flows' depth dependence
# (the manoeuvre holds the depth while the ballast works) and the pump's start delay (a missed
# impulse of g x outflow x delay: a fraction of a millimetre of depth on these vehicles).
MAY_BE_OPEN = {"inflow_gain_1_m", "outflow_loss_1_m", "pump_delay_s"}


def run_cli(args: list[str], timeout_s: float) -> str:
    """A command as a user runs it (a subprocess); its output, asserted to have exited 0."""
    p = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    assert p.returncode == 0, (args, p.stdout[-3000:], p.stderr[-3000:])
    return p.stdout


# --- aligning the vehicle's time with the daemon's ------------------------------------------------

def _changes(t, x):
    i = np.flatnonzero(np.diff(x) != 0) + 1
    return t[i], x[i]


def _held(t, x, grid):
    return x[np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(x) - 1)]


def command_latency_s(td, xd, tv, xv, coarse_s=None):
    """The vehicle's time of a daemon command less the daemon's: the mean over every change of the
    command (the clock offset plus the command's latency), and the count matched.  Coarse first, by
    cross-correlating the two commands on a 10 ms grid; then each change the daemon made is
    matched with the vehicle's first change to the same value within 0.3 s after that."""
    from scipy.signal import correlate
    if coarse_s is None:
        dt = 0.01
        gd = np.arange(td[0], td[-1], dt)
        gv = np.arange(tv[0], tv[-1], dt)
        yd, yv = _held(td, xd, gd).astype(float), _held(tv, xv, gv).astype(float)
        c = correlate(yv - yv.mean(), yd - yd.mean(), mode="full", method="fft")
        lag = int(np.argmax(c)) - (len(yd) - 1)
        coarse_s = gv[0] - gd[0] + lag * dt
    cd_t, cd_x = _changes(td, xd)
    cv_t, cv_x = _changes(tv, xv)
    diffs = []
    for t, x in zip(cd_t, cd_x):
        lo = np.searchsorted(cv_t, t + coarse_s - 0.1)
        hi = np.searchsorted(cv_t, t + coarse_s + 0.3)
        hit = [j for j in range(lo, hi) if cv_x[j] == x]
        if hit:
            diffs.append(cv_t[hit[0]] - t)
    diffs = np.array(diffs)
    return float(np.mean(diffs)), len(diffs), len(cd_t), coarse_s


class Alignment:
    """The daemon's flight log against the vehicle's true-state trace (module docstring)."""

    def __init__(self, log: Path, trace: Path):
        recs = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        ticks = [r for r in recs if r["type"] == "tick"]
        late = np.array([r.get("lateness_s") or 0.0 for r in ticks])
        self.t = np.array([r["t_s"] for r in ticks]) + late          # when the tick sent its commands
        self.pwm = np.array([r["pwm_cmd"] for r in ticks])
        self.ballast = np.array([r["ballast_cmd"] for r in ticks])
        z = np.array([np.nan if r["depth_m"] is None else r["depth_m"] for r in ticks])
        age = np.array([np.nan if r.get("sample_age_s") is None else r["sample_age_s"] for r in ticks])
        v = harness.read_trace(trace)
        self.tv, self.zv, self.wv = v["t_s"], v["depth_m"], v["heave_m_s"]
        self.pwm_v, self.ballast_v = v["pwm_cmd"], v["ballast_cmd"]
        # the commands: the daemon's time -> the vehicle's, plus the command's way there
        self.cmd_s, self.cmd_matched, self.cmd_changes, coarse = command_latency_s(
            self.t, self.pwm, self.tv, self.pwm_v)
        self.ballast_s, self.ballast_matched, self.ballast_changes, _ = command_latency_s(
            self.t, self.ballast, self.tv, self.ballast_v, coarse)
        # the depth: each reading's receipt (tick time less its age) -> the vehicle's time it was true
        ok = np.isfinite(z) & np.isfinite(age)
        rx, zm = self.t[ok] - age[ok], z[ok]
        rx, first = np.unique(rx, return_index=True)                 # a reading used by two ticks: once
        zm = zm[first]
        keep = (rx + coarse > self.tv[0] + 2.0) & (rx + coarse < self.tv[-1] - 1.0)
        rx, zm = rx[keep], zm[keep]

        def sse(s):
            return float(np.sum((zm - np.interp(rx + s, self.tv, self.zv)) ** 2))

        grid = coarse + np.arange(-1.5, 0.2, 0.002)
        s0 = grid[int(np.argmin([sse(s) for s in grid]))]
        fine = s0 + np.arange(-0.002, 0.002, 0.0001)
        self.depth_s = float(fine[int(np.argmin([sse(s) for s in fine]))])
        self.readings = len(rx)
        self.seen_noise_m = math.sqrt(sse(self.depth_s) / len(rx))

    @property
    def delay_s(self) -> float:
        """The delay the fit sees: the command's way to the vehicle plus the reading's age there."""
        return self.cmd_s - self.depth_s

    def state_at_log_start(self, vp) -> tuple[float, float]:
        """The true depth and heave speed at the log's first tick.  A daemon that started before the
        vehicle (its first ticks without a depth, its commands neutral) starts its log before the
        vehicle's first state: the truth there is the state the vehicle's own start is reached from,
        neutral, the heave equation with the net buoyancy alone run backwards."""
        t = self.t[0] + self.cmd_s
        if t >= self.tv[0]:
            return float(np.interp(t, self.tv, self.zv)), float(np.interp(t, self.tv, self.wv))
        M, beta = vp.mass_inertial_kg + vp.mass_added_kg, vp.damping_n_s_m
        tau, w_inf = M / beta, -vp.g_m_s2 * vp.net_buoyancy_kg / beta
        dt, z1, w1 = t - self.tv[0], self.zv[0], self.wv[0]
        w = w_inf + (w1 - w_inf) * math.exp(-dt / tau)
        z = z1 + w_inf * dt + (w1 - w_inf) * tau * (1.0 - math.exp(-dt / tau))
        return float(z), float(w)


# --- the truth of each estimate -------------------------------------------------------------------

def truth_of(vp, name: str, est: dict, al: Alignment) -> float:
    if est.get("at_depth_m") is not None:           # a flow identified at one depth: the true flow there
        cmd = 1 if name == "ballast_inflow_kg_s" else -1
        return abs(vp.ballast_flow_kg_s(cmd, est["at_depth_m"]))
    if name == "noise_m":
        return al.seen_noise_m
    if name == "pump_delay_s":                      # counted from the ballast command, as the model does
        return vp.pump_delay_s + (al.ballast_s - al.cmd_s)
    z0, w0 = al.state_at_log_start(vp)
    v = vehicle_values(vp, al.delay_s)
    v["z0_m"], v["w0_m_s"] = z0, w0
    return v[name]


def standard_error(e: dict) -> float:
    """The standard error the 95 % interval states (tests/sim/test_fit.py: one cut at 0 is one-sided)."""
    se = (e["hi"] - e["lo"]) / (2 * Z95)
    if e["lo"] <= 0.0 and e["value"] - se * 1.96 < 0.0:
        se = (e["hi"] - e["value"]) / 1.96
    return se



# --- the flights: the three at once -------------------------------------------------------------

def vehicle_file(d: Path, name: str) -> Path:
    spec = VEHICLES[name]
    return harness.write_config(d / "vehicle.toml", base=CONFIG_DIR / "vehicle.toml", vehicle=spec["vehicle"],
                                tank=spec["tank"], actuators=spec["actuators"], sitl=dict(SITL))


def bridge_file(d: Path, name: str, port: int) -> Path:
    # The daemon knows the thrusters' datasheet figure (the anchor), not the vehicle: Table 1's gains fly
    # the settle and the hold.
    spec = VEHICLES[name]
    return harness.write_config(d / "bridge.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                                log={"summary_period_s": 30.0}, failsafe={"startup_timeout_s": 60.0},
                                actuators={"alpha2_n": spec["actuators"]["thrust_down_n_per_pct"]},
                                commission={**PLAN, **spec["plan"]})


# How the vehicle's time runs (the module docstring's "The command timing"):
# - lockstep: one command tick of the daemon, one tick of the vehicle, whose sensor measures at
#   each tick and delivers delay_s later; exact command times, so the machine's load does not
#   matter (make test);
# - free: the vehicle's own clock at SPEEDUP, commands taken at its next 400 Hz physics step after
#   they arrive; the machine's scheduling is in the command times (make test-e2e, alone on a quiet
#   machine: at 2x a loaded machine's jitter is more than identify's default allows for).
CLOCKS = {"lockstep": (["--lockstep", "10"], ["--lockstep"]),
          "free": (["--speedup", str(SPEEDUP)], ["--speedup", str(SPEEDUP)])}


@pytest.fixture(scope="module", params=["lockstep", pytest.param("free", marks=[pytest.mark.timing, pytest.mark.e2e])])
def flights(request, tmp_path_factory):
    """Every vehicle's commissioning flight, flown at the same time (each a vehicle and a daemon):
    {name: (directory, vehicle file, daemon's exit code, its log)}."""
    vehicle_clock, daemon_clock = CLOCKS[request.param]
    tmp = tmp_path_factory.mktemp(f"commissioning-{request.param}")
    ps = harness.Procs(tmp)
    try:
        daemons = {}
        for name in VEHICLES:
            d = tmp / name
            d.mkdir()
            port = harness.free_udp_port()
            ps.start(["-m", "sim.cli", "vehicle", "--config", str(vehicle_file(d, name)), "--endpoint",
                      f"udpin:127.0.0.1:{port}", "--json", str(d / "vehicle.json"), "--trace", str(d / "vehicle.csv"),
                      "--initial-depth", str(START_M), *vehicle_clock], f"vehicle-{name}")
            daemons[name] = ps.start(["-m", "bridge.cli", "commission", "--config", str(bridge_file(d, name, port)),
                                      *daemon_clock, "--log-dir", str(d / "flight")], f"bridge-{name}")
        codes = {name: wait_exit(b, 400) for name, b in daemons.items()}
        ps.stop_all()                              # the vehicles: their traces are then whole
        yield {name: (tmp / name, tmp / name / "vehicle.toml", codes[name], ps.log(f"bridge-{name}"))
               for name in VEHICLES}
    finally:
        ps.stop_all()


# --- one vehicle, end to end ----------------------------------------------------------------------

def designed_params(vehicle_toml: Path, controller_toml: Path):
    """The controller a user gets: the identified vehicle's, with design's [controller] and [actuators]."""
    _, cp = load_vehicle(vehicle_toml)
    doc = tomllib.loads(controller_toml.read_text())
    ctl, act = doc["controller"], doc["actuators"]
    return cp.with_(**{k: ctl[k] for k in ("k_pi", "tau_pi_s", "tau_f_s", "aw_pole_1_s", "k_tank_1_s")},
                    alpha1_kg_s=act["alpha1_kg_s"], alpha2_n=act["alpha2_n"])


@pytest.mark.parametrize("name", list(VEHICLES))
def test_commission_identify_design(flights, name):
    d, vfile, code, blog = flights[name]
    # 1. the manoeuvre, flown whole
    assert code == 0, blog[-3000:]
    last = blog.strip().splitlines()[-1]
    assert "commissioning complete" in last and "0 interruptions" in last, last
    (log,) = sorted((d / "flight").glob("flight-*.jsonl"))
    vp, _ = load_vehicle(vfile)
    al = Alignment(log, d / "vehicle.csv")
    # the vehicle applied what the daemon sent, every change of it; the loop's delay is the sensor's, the
    # reading's wait for the next depth message (up to its 50 ms period) and the link's few milliseconds,
    # measured to a few milliseconds (a slow vehicle's depth changes little in that time)
    assert al.cmd_matched >= 0.95 * al.cmd_changes and al.ballast_matched == al.ballast_changes, vars(al)
    assert SENSOR["delay_s"] - 0.01 < al.delay_s < SENSOR["delay_s"] + 0.06, al.delay_s

    # 2. identify, the down thrust given (the anchor: the thrusters' datasheet)
    out = d / "identify"
    report = run_cli(["sim.cli", "identify", str(log), "--out", str(out),
                      "--anchor-value", str(vp.thrust_down_gain_n_per_pct)], 240)
    est = json.loads((out / "identify.json").read_text())["parameters"]
    assert est["thrust_down_n_per_pct"]["status"] == "anchor"
    open_ = {k for k, e in est.items() if e["status"] == "not identifiable"}
    assert open_ <= MAY_BE_OPEN, {k: est[k]["reason"] for k in open_ - MAY_BE_OPEN}
    for k in open_:
        assert est[k]["reason"] and f"{k}" in report, k
    # every value it identifies is the truth within its interval: each within 3.29 standard errors
    # (99.9 %), the 95 % interval holding for at least 80 % of them (tests/sim/test_fit.py)
    checked, inside = [], 0
    for k, e in est.items():
        if e["status"] != "fitted" or k == "thruster_dead_band_pct":
            continue
        true = truth_of(vp, k, e, al)
        se = standard_error(e)
        assert se > 0.0, k
        z = (e["value"] - true) / se
        checked.append((k, round(z, 2)))
        inside += e["lo"] <= true <= e["hi"]
        assert abs(z) < 3.29, (name, k, e["value"], true, e["lo"], e["hi"], checked)
    assert len(checked) >= 11, checked
    assert inside >= 0.8 * len(checked), checked
    db = est["thruster_dead_band_pct"]
    assert db["status"] == "fitted" and db["lo"] <= vp.thruster_dead_band_pct < db["hi"], db
    assert est["noise_m"]["hi"] >= SENSOR["noise_m"], est["noise_m"]     # it bounds the sensor's from above
    # the vehicle file written holds the identified values, and what was not identified stays off
    got, _, sitl = load_vehicle(out / "vehicle.toml", with_sitl=True)
    assert got.mass_inertial_kg + got.mass_added_kg == pytest.approx(est["mass_kg"]["value"], rel=1e-5)
    assert got.damping_n_s_m == pytest.approx(est["damping_n_s_m"]["value"], rel=1e-5)
    assert sitl["delay_s"] == pytest.approx(est["delay_s"]["value"], rel=1e-5)
    for k in open_:
        assert getattr(got, k) == 0.0, k

    # 3. design for the identified vehicle; on the vehicle the goals are asserted for, flown there
    # against Table 1's gains (the others: the rules and the margins only, to keep the wall time short)
    dout = d / "design"
    goal = VEHICLES[name].get("design_meets_goals", False)
    text = run_cli(["sim.cli", "design", "--vehicle", str(out / "vehicle.toml"), "--out", str(dout),
                    *([] if goal else ["--no-fly"])], 300)
    assert "margins: phase 45.00 deg" in text, text
    ctl = tomllib.loads((dout / "controller.toml").read_text())["controller"]
    assert ctl["k_pi"] > 0 and ctl["tau_pi_s"] > 0 and ctl["tau_f_s"] > 0, ctl
    if not goal:
        return
    des = json.loads((dout / "design.json").read_text())
    assert des["margins"]["phase_margin_deg"] == pytest.approx(45.0, abs=1e-3)
    rows = {r["name"]: r for r in des["runs"] if r["kind"] == "cell"}
    profiles = [r for n, r in rows.items() if n.startswith("profile")]
    assert len(profiles) == 2 and all(set(r["checks"]) == {"table1", "designed"} for r in rows.values()), rows
    # where Table 1's gains miss the study's goals on the profile, the designed ones meet them all ...
    for r in profiles:
        assert all(r["checks"]["designed"].values()) and not all(r["checks"]["table1"].values()), r
    # ... and on the true vehicle too (the same cell, flown on the vehicle file the simulator was given)
    cp = designed_params(out / "vehicle.toml", dout / "controller.toml")
    (row,) = compare(vp, cp, cells=[Cell("profile", 66.0, 15.8, "leaky")], scenarios=[])["rows"]
    assert all(row["checks"]["designed"].values()) and not all(row["checks"]["table1"].values()), row["checks"]
