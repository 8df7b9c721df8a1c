"""depth-sim identify (sim/fit.py): the model against the plant, the fit against known vehicles,
the readers on logs written by the real writers."""
import json
import math

import numpy as np
import pytest

from bridge.common import mavlink_codec as mc
from bridge.common.errors import FlightLogError
from bridge.daemon import TRACE_COLUMNS
from bridge.flightlog import FlightLog
from bridge.trace import TraceWriter
from bridge.transports import TickRecord
from sim.fit import (NAMES, FlightData, Fixed, identify, predict, read_csv, read_jsonl, read_log,
                     read_tlog, vehicle_values)
from sim.plant import HeavePlant, PlantState, VehicleParams
from sim.vehicle_config import load_vehicle
from sim.vehicle_trace import VehicleTrace

RATE_HZ = 10.0
Z0_M = 5.0

# Three vehicles unlike the default (M 66 kg, beta 15.8, alpha2 0.343, ideal actuators), each
# with imperfect actuators.
VEHICLES = {
    "light-underdamped": VehicleParams(
        mass_inertial_kg=20.0, mass_added_kg=20.0, damping_n_s_m=5.0, alpha2_n=0.2, net_buoyancy_kg=-0.003,
        thruster_dead_band_pct=10.0, thrust_up_n_per_pct=0.15, thruster_lag_s=0.2, tank_leak_1_s=0.004,
        ballast_outflow_kg_s=1.5e-4, pump_delay_s=3.0),
    "medium-asymmetric": VehicleParams(
        mass_inertial_kg=40.0, mass_added_kg=80.0, damping_n_s_m=40.0, alpha2_n=0.6, net_buoyancy_kg=0.004,
        thruster_dead_band_pct=15.0, thrust_up_n_per_pct=0.45, thrust_down_n_per_pct=0.6, thruster_lag_s=0.3,
        ballast_inflow_kg_s=1.2e-4, inflow_gain_1_m=0.05, ballast_outflow_kg_s=0.8e-4, outflow_loss_1_m=0.03,
        pump_delay_s=2.0),
    "heavy": VehicleParams(
        mass_inertial_kg=120.0, mass_added_kg=130.0, damping_n_s_m=40.0, alpha2_n=0.6, net_buoyancy_kg=0.008,
        thruster_dead_band_pct=20.0, thrust_up_n_per_pct=0.5, thruster_lag_s=0.4, ballast_inflow_kg_s=2e-4,
        pump_delay_s=1.0),
}


def excitation(rate_hz=RATE_HZ, seed=3, ballast=True, up=True):
    """(pwm offset, ballast command) per tick: thrust doublets, a PRBS, an inject/eject cycle."""
    r = int(rate_hz)
    seq = []
    for a in (20, 40, 60):
        seq += [(a, 0)] * (3 * r) + [(-a if up else 0, 0)] * (3 * r) + [(0, 0)] * (4 * r)
    for bit in np.random.default_rng(seed).integers(0, 2, 40):
        seq += [(30 if bit else (-30 if up else 0), 0)] * r
    seq += [(0, 0)] * (5 * r)
    if ballast:
        seq += [(0, 1)] * (80 * r) + [(0, 0)] * (10 * r) + [(0, -1)] * (80 * r) + [(0, 0)] * (20 * r)
    return seq


def fly(vp, noise_m=0.002, delay_s=0.2, seed=1, ballast=True, up=True, late_s=0.0):
    """A flight of the plant: the excitation on top of a proportional depth keeper (as the
    commissioning manoeuvre's hold keeps the vehicle in its band), quantised to PWM steps of 10,
    the sensor delay_s late with white noise; each tick's commands taken U(0, late_s) after the
    tick, as an autopilot takes them at its next loop.  Returns (t, measured depth, pwm,
    ballast, true depth)."""
    plant = HeavePlant(vp, PlantState(depth_m=Z0_M))
    rng = np.random.default_rng(seed)
    lag = int(round(delay_s * RATE_HZ))
    hist = [Z0_M] * (lag + 1)
    kp = 40.0 * vp.thrust_down_gain_n_per_pct / 0.6       # PWM % per m
    t, zm, pw, bl, zt = [], [], [], [], []
    prev = (0, 0)
    for i, (exc, bal) in enumerate(excitation(ballast=ballast, up=up)):
        z = plant.state.depth_m
        hist.append(z)
        meas = hist[-1 - lag] + noise_m * rng.standard_normal()
        u = exc + kp * (Z0_M - meas)
        if not up:
            u = max(u, 0.0)
        p = int(max(-100, min(100, 10 * round(u / 10))))
        t.append(i / RATE_HZ)
        zm.append(meas)
        pw.append(p)
        bl.append(bal)
        zt.append(z)
        wait = rng.uniform(0.0, late_s) if late_s else 0.0
        if wait:
            plant.advance(wait, prev[1], prev[0])
        plant.advance(1.0 / RATE_HZ - wait, bal, p)
        prev = (p, bal)
    return np.array(t), np.array(zm), np.array(pw), np.array(bl), np.array(zt)


def data_of(t, z, p, b, kind="jsonl"):
    return FlightData(t, z, p, b, np.zeros(len(t)), kind, "test")


def truth(vp, name, est):
    """The true value of an estimate (a flow identified at one depth: the true flow there)."""
    if name == "thruster_dead_band_pct":
        return vp.thruster_dead_band_pct
    if name == "noise_m":
        return 0.002
    if est.at_depth_m is not None:
        cmd = 1 if name == "ballast_inflow_kg_s" else -1
        return abs(vp.ballast_flow_kg_s(cmd, est.at_depth_m))
    v = vehicle_values(vp, 0.2)
    v["z0_m"] = Z0_M
    return v[name]


# --- the model -----------------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ["rk4", "linear"])
def test_the_fit_model_is_the_heave_plant(engine):
    """With every imperfection on, both simulators of the fit give HeavePlant's depth (5 RK4
    substeps a tick) to a micrometre over a whole excitation."""
    vp = VEHICLES["medium-asymmetric"]
    t, _, p, b, zt = fly(vp, noise_m=0.0, delay_s=0.0)
    v = vehicle_values(vp)
    v["z0_m"] = Z0_M
    P = {k: np.array([v[k]]) for k in NAMES}
    y = predict(data_of(t, zt, p, b), P, Fixed(dead_band_pct=vp.thruster_dead_band_pct), engine=engine)[0]
    assert np.ptp(zt) > 0.5                       # the excitation moved it
    assert np.max(np.abs(y - zt)) < 1e-6


def test_the_model_follows_the_sensor_delay():
    """The predicted measurement is the simulated depth delay_s before the sample."""
    vp = VEHICLES["heavy"]
    t, _, p, b, zt = fly(vp, noise_m=0.0, delay_s=0.0)
    v = vehicle_values(vp, delay_s=0.3)
    v["z0_m"] = Z0_M
    P = {k: np.array([v[k]]) for k in NAMES}
    y = predict(data_of(t, zt, p, b), P, Fixed(dead_band_pct=vp.thruster_dead_band_pct))[0]
    assert np.max(np.abs(y[3:] - zt[:-3])) < 1e-6


# --- the fit ---------------------------------------------------------------------------------------

def zscores(vp, res, skip=("thruster_dead_band_pct",)):
    """(name, (estimate - truth) / its stated standard error) for every fitted value."""
    out = []
    for k, e in res.estimates.items():
        if e.status != "fitted" or k in skip:
            continue
        se = (e.hi - e.lo) / (2 * 1.959963984540054)
        if e.lo <= 0.0 and e.value - se * 1.96 < 0.0:       # an interval cut at a bound of 0
            se = (e.hi - e.value) / 1.96
        assert se > 0.0, k
        out.append((k, (e.value - truth(vp, k, e)) / se))
    return out


@pytest.mark.parametrize("name", list(VEHICLES))
def test_fit_recovers_a_known_vehicle_within_its_intervals(name):
    """Noisy (2 mm), delayed (0.2 s) depth from imperfect actuators: every identified value is
    the truth within its stated interval.  The intervals are 95 % ones, so about one in twenty
    misses by chance; each is held to 99.9 % (|error| < 3.29 standard errors) and the 95 %
    interval to hold for at least 80 % of them."""
    vp = VEHICLES[name]
    t, z, p, b, _ = fly(vp)
    res = identify(data_of(t, z, p, b), VehicleParams(), anchor_value=vp.thrust_down_gain_n_per_pct)
    checked = zscores(vp, res)
    for k, zscore in checked:
        assert abs(zscore) < 3.29, (k, res.estimates[k], truth(vp, k, res.estimates[k]))
    inside = sum(res.estimates[k].lo <= truth(vp, k, res.estimates[k]) <= res.estimates[k].hi for k, _ in checked)
    assert len(checked) >= 9, checked
    assert inside >= 0.8 * len(checked), checked
    db = res.estimates["thruster_dead_band_pct"]
    assert db.lo <= vp.thruster_dead_band_pct < db.hi
    # the main figures, plainly
    assert res.estimates["mass_kg"].value == pytest.approx(vp.mass_inertial_kg + vp.mass_added_kg, rel=0.02)
    assert res.estimates["damping_n_s_m"].value == pytest.approx(vp.damping_n_s_m, rel=0.02)
    assert res.estimates["thrust_up_n_per_pct"].value == pytest.approx(vp.thrust_up_gain_n_per_pct, rel=0.02)
    assert res.estimates["delay_s"].value == pytest.approx(0.2, abs=0.03)
    assert res.residual_rms_m == pytest.approx(0.002, rel=0.1)


@pytest.mark.parametrize("name", list(VEHICLES))
def test_the_intervals_hold_when_the_autopilot_takes_commands_up_to_a_loop_late(name):
    """Commands taken U(0, 2.5 ms) after they were sent (ArduSub's 400 Hz loop): the intervals,
    which count that uncertainty by default, still hold the truth; counted as exact, they do not.
    (noise_m is left out: it is the residual's spread, a bound that model error adds to.)"""
    vp = VEHICLES[name]
    t, z, p, b, _ = fly(vp, late_s=0.0025)
    data = data_of(t, z, p, b)
    skip = ("thruster_dead_band_pct", "noise_m")
    res = identify(data, VehicleParams(), anchor_value=vp.thrust_down_gain_n_per_pct)
    checked = zscores(vp, res, skip)
    assert len(checked) >= 9 and all(abs(zs) < 3.29 for _, zs in checked), checked
    exact = zscores(vp, identify(data, VehicleParams(), anchor_value=vp.thrust_down_gain_n_per_pct,
                                 command_timing_s=0.0), skip)
    assert max(abs(zs) for _, zs in exact) > 3.29, exact


def test_what_the_log_does_not_excite_is_reported_not_made_up():
    """No ballast command and no upward thrust: those parameters are 'not identifiable' with the
    reason, and the vehicle file keeps the template's values for them."""
    vp = VEHICLES["heavy"]
    t, z, p, b, _ = fly(vp, ballast=False, up=False)
    assert not np.any(p < 0) and not np.any(b != 0)
    res = identify(data_of(t, z, p, b), VehicleParams(), anchor_value=vp.thrust_down_gain_n_per_pct)
    e = res.estimates
    assert e["ballast_inflow_kg_s"].status == "not identifiable"
    assert "no ballast inject" in e["ballast_inflow_kg_s"].reason
    assert e["ballast_outflow_kg_s"].status == "not identifiable"
    assert "never holds water" in e["tank_leak_1_s"].reason
    assert e["thrust_up_n_per_pct"].status == "not identifiable"
    assert "upward" in e["thrust_up_n_per_pct"].reason
    assert e["mass_kg"].status == "fitted"
    assert "not identifiable from this log: no ballast inject command" in res.report()


def test_depth_dependence_needs_a_depth_span():
    """Ballast used at one depth: its depth dependence is not identifiable, and the flow is the
    flow at that depth (said so)."""
    vp = VEHICLES["medium-asymmetric"]
    t, z, p, b, _ = fly(vp)
    res = identify(data_of(t, z, p, b), VehicleParams(), anchor_value=0.6)
    e = res.estimates
    assert e["inflow_gain_1_m"].status == "not identifiable"
    assert "m of depth only" in e["inflow_gain_1_m"].reason
    assert e["ballast_inflow_kg_s"].at_depth_m == pytest.approx(Z0_M, abs=0.5)
    assert "mean depth it was used at" in e["ballast_inflow_kg_s"].reason


def test_the_anchor_can_be_the_mass():
    """Heave scales every force with the mass: with M given, the thrust gains are fitted."""
    vp = VEHICLES["heavy"]
    t, z, p, b, _ = fly(vp)
    res = identify(data_of(t, z, p, b), VehicleParams(), anchor="mass_kg", anchor_value=250.0)
    e = res.estimates
    assert e["mass_kg"].status == "anchor"
    assert e["thrust_down_n_per_pct"].lo <= 0.6 <= e["thrust_down_n_per_pct"].hi
    assert e["thrust_up_n_per_pct"].value == pytest.approx(0.5, rel=0.01)


# --- the readers, on logs the real writers wrote ----------------------------------------------------

def _small_log():
    t, z, p, b, zt = fly(VEHICLES["heavy"])
    n = 600
    return t[:n], z[:n], p[:n], b[:n], zt[:n]


def test_jsonl_reader_reads_the_flight_logs_ticks(tmp_path):
    t, z, p, b, _ = _small_log()
    fl = FlightLog(tmp_path, flush_s=0.01)
    fl.start()
    fl.on_event("started", "a run")
    for i in range(len(t)):
        depth = None if i == 7 else float(z[i])             # a tick without a usable sample
        fl.on_tick(TickRecord(float(t[i]), Z0_M, depth, None, int(b[i]), int(p[i]), None, 0.03, 0.001))
    fl.close()
    (path,) = tmp_path.glob("*.jsonl")
    d = read_log(path)
    assert d.kind == "jsonl"
    assert np.array_equal(d.pwm_cmd, p) and np.array_equal(d.ballast_cmd, b)
    assert math.isnan(d.depth_m[7]) and np.allclose(np.delete(d.depth_m, 7), np.delete(z, 7))
    assert np.allclose(d.t_s, t + 0.001)                   # the tick ran at its deadline plus its lateness
    assert np.allclose(d.sample_age_s, 0.03)


def test_jsonl_reader_follows_the_rotated_files(tmp_path):
    t, z, p, b, _ = _small_log()
    fl = FlightLog(tmp_path, max_bytes=20_000, flush_s=0.01)
    fl.start()
    for i in range(len(t)):
        fl.on_tick(TickRecord(float(t[i]), Z0_M, float(z[i]), None, int(b[i]), int(p[i]), None, 0.0, 0.0))
    fl.close()
    files = sorted(tmp_path.glob("*.jsonl"))
    assert len(files) > 3                                  # rotated
    first = min(files, key=lambda f: len(f.name))
    d = read_log(first)
    assert np.array_equal(d.pwm_cmd, p) and np.allclose(d.t_s, t)


def test_tlog_reader_reads_the_daemons_commands_and_the_depth(tmp_path):
    t, z, p, b, _ = _small_log()
    daemon = mc.mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    ap = mc.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    fl = FlightLog(tmp_path, flush_s=0.01)
    fl.start()
    t0 = 1.8e9
    ballast = 0
    for i in range(len(t)):
        ts = t0 + t[i]
        hpa = mc.depth_to_pressure_hpa(z[i], 1013.25, 1025.0, 9.81)
        fl.frame(ap.scaled_pressure2_encode(int(t[i] * 1000), hpa, 0.0, 1500).pack(ap), ts - 0.02)
        if b[i] != ballast:
            ballast = int(b[i])
            for inst, state in zip((0, 1), mc.ballast_to_relays(ballast)):
                fl.frame(daemon.command_long_encode(1, 1, mc.mavlink.MAV_CMD_DO_SET_RELAY, 0, inst, state,
                                                    0, 0, 0, 0, 0).pack(daemon), ts)
        ch = mc.override_channels([3], mc.pwm_pct_to_us(-int(p[i])))      # above 1500 us is up
        fl.frame(daemon.rc_channels_override_encode(1, 1, *ch).pack(daemon), ts + 0.001)
    fl.close()
    (path,) = tmp_path.glob("*.tlog")
    d = read_tlog(path)
    assert d.kind == "tlog" and len(d.t_s) == len(t)
    assert np.array_equal(d.pwm_cmd, p) and np.array_equal(d.ballast_cmd, b)
    assert np.allclose(d.depth_m, z, atol=1e-4)            # float32 hPa
    assert np.allclose(np.diff(d.t_s), 0.1, atol=1e-5)
    assert np.allclose(d.sample_age_s, 0.021, atol=1e-5)


def test_csv_readers_read_the_daemon_and_the_vehicle_traces(tmp_path):
    t, z, p, b, zt = _small_log()
    tw = TraceWriter(tmp_path / "daemon.csv", ",".join(TRACE_COLUMNS) + "\n", flush_s=0.01)
    tw.start()
    for i in range(len(t)):
        row = {c: "nan" for c in TRACE_COLUMNS}
        row.update(t_s=repr(float(t[i])), setpoint_m="5.0", depth_m=repr(float(z[i])), ballast_cmd=str(b[i]),
                   pwm_cmd=str(p[i]), sample_age_s="0.04", lateness_s="0.0", failsafe="0", saturated="0")
        tw.write(",".join(row[c] for c in TRACE_COLUMNS) + "\n")
    tw.close()
    d = read_log(tmp_path / "daemon.csv")
    assert d.kind == "daemon-trace" and not d.true_depth
    assert np.array_equal(d.pwm_cmd, p) and np.allclose(d.depth_m, z) and np.allclose(d.sample_age_s, 0.04)

    vt = VehicleTrace(str(tmp_path / "vehicle.csv"))
    plant = HeavePlant(VEHICLES["heavy"], PlantState(depth_m=Z0_M))
    for i in range(len(t)):                  # 100 Hz physics, commands held over each 0.1 s tick
        for j in range(10):
            vt.row(float(t[i]) + j * 0.01, plant.state, int(p[i]), int(b[i]))
            plant.advance(0.01, int(b[i]), int(p[i]))
    vt.close()
    v = read_csv(tmp_path / "vehicle.csv")
    assert v.kind == "vehicle-trace" and v.true_depth
    assert np.all(np.diff(v.t_s) <= 0.05 + 1e-9)             # thinned to 20 Hz
    assert set(np.round(t[np.diff(p, prepend=p[0]) != 0], 6)) <= set(np.round(v.t_s, 6))   # every change kept


def test_bad_logs_are_refused_by_name(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("t_s,depth_m\n0,1\n")
    with pytest.raises(FlightLogError, match="missing pwm_cmd, ballast_cmd"):
        read_csv(bad)
    other = tmp_path / "x.bin"
    other.write_text("")
    with pytest.raises(FlightLogError, match="unknown log type"):
        read_log(other)
    empty = tmp_path / "x.jsonl"
    empty.write_text('{"type": "event"}\n')
    with pytest.raises(FlightLogError, match="no tick records"):
        read_jsonl(empty)


def test_identify_command_writes_a_vehicle_file_that_loads(tmp_path):
    """depth-sim identify LOG: the vehicle file loads with the simulator's loader and holds the
    identified values; the JSON, the Markdown table and the PNG are written."""
    from sim.cli import main
    vp = VEHICLES["heavy"]
    t, z, p, b, _ = fly(vp)
    fl = FlightLog(tmp_path / "log", flush_s=0.01)
    fl.start()
    for i in range(len(t)):
        fl.on_tick(TickRecord(float(t[i]), Z0_M, float(z[i]), None, int(b[i]), int(p[i]), None, 0.0, 0.0))
    fl.close()
    (log,) = (tmp_path / "log").glob("*.jsonl")
    out = tmp_path / "out"
    assert main(["identify", str(log), "--out", str(out), "--anchor-value", "0.6"]) == 0
    got, _ = load_vehicle(out / "vehicle.toml")
    doc = json.loads((out / "identify.json").read_text())
    m = doc["parameters"]["mass_kg"]
    assert m["lo"] <= got.mass_inertial_kg + got.mass_added_kg <= m["hi"]
    assert got.thruster_dead_band_pct == 20.0 and got.thruster_lag_s == pytest.approx(0.4, abs=0.03)
    assert got.thrust_up_n_per_pct == pytest.approx(0.5, rel=0.01)
    assert (out / "fit.png").stat().st_size > 10_000
    assert "| mass_kg |" in (out / "identify.md").read_text()
    # and the next command takes it: gains for the identified vehicle
    assert main(["design", "--vehicle", str(out / "vehicle.toml"), "--out", str(tmp_path / "design"),
                 "--no-fly"]) == 0
    assert "[controller]" in (tmp_path / "design" / "controller.toml").read_text()


def test_the_tlog_mapping_is_read_from_the_daemon_config_it_was_flown_with(tmp_path):
    from sim.fit import TlogMap
    cfg = tmp_path / "bridge.toml"
    cfg.write_text('[depth]\nsource = "GLOBAL_POSITION_INT"\n[thrusters]\nchannels = [5, 6]\nabove_neutral = "down"\n'
                   '[ballast]\nmethod = "servo"\nservo = 11\n')
    m = TlogMap.from_daemon_config(cfg)
    assert (m.depth_source, m.thruster_channel, m.above_neutral, m.ballast_method, m.servo) == \
        ("GLOBAL_POSITION_INT", 5, "down", "servo", 11)
    assert m.valve_relay == TlogMap().valve_relay and m.surface_pressure_hpa == TlogMap().surface_pressure_hpa


def test_the_timing_term_comes_in_blocks_that_add_up_to_the_whole():
    """A long log has thousands of thrust changes: the (samples x changes) sensitivity is built a
    block at a time, and any blocking gives the same columns."""
    from sim.fit import _Grid, _timing_sensitivity, thrust_n
    vp = VEHICLES["medium-asymmetric"]
    t, z, p, b, _ = fly(vp, ballast=False)
    data = data_of(t, z, p, b)
    res = identify(data, VehicleParams(), anchor_value=vp.thrust_down_gain_n_per_pct)
    ok = np.isfinite(data.depth_m)
    whole = list(_timing_sensitivity(data, res.values, res.fixed, _Grid(data), ok, 1e-3, block_elements=10**9))
    small = list(_timing_sensitivity(data, res.values, res.fixed, _Grid(data), ok, 1e-3, block_elements=5000))
    assert len(whole) == 1 and len(small) > 10
    assert np.array_equal(np.hstack(small), whole[0])
    v = res.values                                   # one column per change of the thrust force
    force = thrust_n(p, res.fixed.dead_band_pct, v["thrust_up_n_per_pct"], v["thrust_down_n_per_pct"])
    assert whole[0].shape == (int(ok.sum()), int(np.count_nonzero(np.diff(force) != 0)))
    assert np.abs(whole[0]).max() > 0.0
