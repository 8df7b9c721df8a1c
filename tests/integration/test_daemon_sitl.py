"""The daemon against the simulated vehicle: real processes, MAVLink over UDP on 127.0.0.1."""
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.common.mavlink_codec import depth_to_pressure_hpa, mavlink
from bridge.params import PARAMS
from sim import harness
from sim.demo import fly, live_figures
from sim.scenarios import SCENARIOS, run
from sim.vehicle_config import load_vehicle
from tests.support.daemon import bridge_cfg, wait_daemon, wait_exit
from tests.support.mavlink import recv_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def offline_neutral():
    vp, cp = load_vehicle()
    return run(SCENARIOS["paper-neutral"], vp, cp)


def test_lockstep_over_udp_reproduces_the_offline_trace(tmp_path, offline_neutral):
    """Lockstep: same plant, same controller, same ticks: the same trace, over real UDP."""
    trace, summary, (brc, vrc) = fly(tmp_path, "paper-neutral", lockstep=True, quiet=True)
    assert (brc, vrc) == (0, 0)
    off = offline_neutral.trace
    n = len(off["t_s"])
    assert len(trace["t_s"]) == n
    # Depth crosses the link as float32 hPa (about 1 um of water at 5 m), so the
    # depths agree to that, and the quantised commands are the same at every tick.
    assert np.max(np.abs(trace["depth_m"] - off["depth_m"])) < 1e-4
    assert np.array_equal(trace["pwm_cmd"], off["pwm_cmd"])
    assert np.array_equal(trace["ballast_cmd"], off["ballast_cmd"])
    np.testing.assert_allclose(trace["u_c_n"], off["u_c_n"], rtol=1e-3, atol=1e-3)


def test_lockstep_with_the_preview_the_daemon_looks_ahead_along_the_planned_profile(tmp_path):
    """preview = "setpoint": the daemon passes the paper's profile its lead ahead to the controller,
    as the offline run does: the same trace tick for tick over real UDP, and not the trace of the
    same controller given no future (which is the controller without the preview)."""
    keys = {"feedforward": "model", "ff_filter_s": 0.5, "preview": "setpoint"}
    trace, summary, (brc, vrc) = fly(tmp_path, "paper-neutral", lockstep=True, quiet=True,
                                     extra_bridge={"controller": keys})
    assert (brc, vrc) == (0, 0)
    vp, cp = load_vehicle()
    off = run(SCENARIOS["paper-neutral"], vp, cp.with_(**keys)).trace
    n = len(off["t_s"])
    assert len(trace["t_s"]) == n
    assert np.max(np.abs(trace["depth_m"] - off["depth_m"])) < 1e-4
    assert np.array_equal(trace["pwm_cmd"], off["pwm_cmd"])
    causal = run(SCENARIOS["paper-neutral"], vp, cp.with_(**{**keys, "preview": "none"})).trace
    assert np.max(np.abs(causal["u_c_n"] - trace["u_c_n"])) > 0.1


@pytest.mark.timing
def test_free_running_paper_neutral_matches_offline_figures(tmp_path, offline_neutral):
    """On the clock at speedup 20: the same figures within what sampling can change.

    Free-running, the daemon reads a 20 Hz sensor asynchronously (up to one
    sensor period, 50 ms, of extra delay) and its commands reach the plant up
    to one physics step (10 ms) late.  Against a closed loop whose crossover
    is ~0.18 rad/s that is a phase change under 1 degree, so while the loop
    works (the ramp, 100-200 s) the error follows the offline run closely:
    ramp RMS within 10 %.  After the ramp the vehicle coasts to rest wherever
    the thruster demand falls below half a PWM step (a 0.48 m dead zone), and
    where exactly depends on those milliseconds: whole-run RMS at most 20 % over
    the offline run's (resting nearer the setpoint makes it smaller), thruster impulse within 25 % (it counts PWM steps, which can shift by one),
    and the final error inside the dead zone.
    """
    vp, cp = load_vehicle()
    trace, summary, (brc, vrc) = fly(tmp_path, "paper-neutral", speedup=20.0, quiet=True)
    assert (brc, vrc) == (0, 0)
    live = live_figures(trace, summary, 0.1, vp.alpha2_n)
    off = offline_neutral.figures
    assert len(trace["t_s"]) >= 0.95 * 3000
    assert live["ticks_without_depth"] <= 30          # a stale sample now and then on a loaded machine

    def ramp_rms(tr, t0):
        t = tr["t_s"] - t0
        m = (t >= 100.0) & (t <= 200.0) & np.isfinite(tr["depth_m"])
        return float(np.sqrt(np.mean((tr["setpoint_m"][m] - tr["depth_m"][m]) ** 2)))
    assert ramp_rms(trace, trace["t_s"][0]) == pytest.approx(ramp_rms(offline_neutral.trace, 0.0), rel=0.10)
    assert live["rms_error_m"] <= 1.20 * off["rms_error_m"]
    assert live["max_abs_error_m"] == pytest.approx(off["max_abs_error_m"], rel=0.15)
    assert live["thruster_impulse_n_s"] == pytest.approx(off["thruster_impulse_n_s"], rel=0.25)
    assert abs(live["final_error_m"]) < 0.48
    assert np.all(np.abs(trace["pwm_cmd"]) <= 100) and np.all(trace["pwm_cmd"] % 10 == 0)


def _first(arr, pred):
    idx = np.flatnonzero(pred(arr))
    return int(idx[0]) if idx.size else None


def test_depth_dropout_enters_failsafe_within_timeout_and_recovers(procs, tmp_path, mav_client):
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    # The window is in the vehicle's time, so the vehicle starts once the daemon ticks (see
    # test_heartbeat_loss_failsafe): the daemon is flying when the dropout comes.
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"},
                     failsafe={"recovery_s": 2.0, "startup_timeout_s": 60.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "40")
    procs.wait_running()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "5", "--fault", "depth-dropout:10:15")
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    texts = []
    end = time.monotonic() + 25
    while b.poll() is None and time.monotonic() < end:
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if m is not None:
            texts.append(m.text)
    assert wait_exit(b, 10) == 0, procs.log("bridge")
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    fs = tr["failsafe"]
    enter = _first(fs, lambda a: a == 3)
    assert enter is not None, "no failsafe during the dropout"
    # flying until the dropout (at 10 s of the vehicle's time; the daemon is in control about a
    # second after the vehicle starts: its heartbeat, arming, the depth-source check)
    assert tr["t_s"][enter] - tr["t_s"][0] > 8.0 and not fs[:enter].any()
    # Entered on the first tick whose sample is older than the 1 s timeout.
    assert 1.0 < tr["sample_age_s"][enter] <= 1.0 + 0.25
    assert tr["sample_age_s"][enter - 1] <= 1.0
    # While in failsafe: thrusters neutral, ballast eject (the default action).
    seg = slice(enter, enter + 20)
    assert np.all(tr["pwm_cmd"][seg] == 0) and np.all(tr["ballast_cmd"][seg] == -1)
    # It lasted about the 5 s dropout (minus the timeout, plus the recovery time) and then cleared.
    leave = enter + _first(fs[enter:], lambda a: a == 0)
    dur = tr["t_s"][leave] - tr["t_s"][enter]
    assert 5.0 - 1.0 + 2.0 - 1.0 <= dur <= 5.0 - 1.0 + 2.0 + 1.5
    assert np.all(fs[leave:] == 0)
    assert any("FAILSAFE depth_stale" in t for t in texts), texts
    assert any("depth_stale cleared" in t for t in texts), texts
    assert "failsafe entered: depth_stale" in procs.log("bridge")


def _runs(mask):
    """(start, length) of each run of True in a boolean array."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), (ends - starts).tolist()))


def test_heartbeat_loss_failsafe(procs, tmp_path):
    """Heartbeats stop for 10 s of vehicle time: neutral commands from timeout to recovery.

    The fault window counts from the vehicle's start, so the daemon is started first
    and the vehicle only once the daemon is ticking: the daemon then hears the vehicle's
    first heartbeats (at 1, 2, ... 9 s) before the loss wherever the machine's load puts
    the vehicle's start.  The start-up grace is long enough that waiting for the vehicle
    is never a failsafe of its own.
    """
    port = harness.free_udp_port()
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 6.0},
                     failsafe={"heartbeat_action": "neutral", "recovery_s": 1.0, "startup_timeout_s": 60.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "45")
    procs.wait_running()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "5", "--fault", "heartbeat-loss:10:20")
    assert wait_exit(b, 30) == 0, procs.log("bridge")
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    assert len(tr["t_s"]) > 250, "the vehicle started too late to see the loss and the recovery"
    on = tr["failsafe"] == 2
    runs = _runs(on)
    assert len(runs) == 1, (runs, procs.log("bridge"))
    start, n = runs[0]
    # In control before the loss: at least the 9 s of heartbeats before it, less the 3 s timeout ahead.
    assert start * 0.1 >= 8.0 and not tr["failsafe"][:start].any()
    assert np.all(tr["pwm_cmd"][on] == 0) and np.all(tr["ballast_cmd"][on] == 0)
    # The last heartbeat is at 9 s: entered past the 3 s timeout (12 s); the next is at 20 s
    # and the failsafe clears after 1 s of recovery (21 s): 9 s, within a tick or two of
    # sample and heartbeat timing either end.
    assert 8.5 <= n * 0.1 <= 9.5, n
    assert tr["failsafe"][-1] == 0
    log = procs.log("bridge")
    assert "failsafe entered: heartbeat_lost" in log and "failsafe cleared: heartbeat_lost" in log


def test_max_depth_failsafe_surfaces_and_recovers_with_hysteresis(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "7", "--speedup", "10")
    # The vehicle starts deeper (7 m) than the limit (6 m); the setpoint range stays inside the limit
    # (a [setpoint] max_m deeper than [failsafe] max_depth_m is refused at load).
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0, "max_m": 6.0},
                     failsafe={"max_depth_m": 6.0, "max_depth_hysteresis_m": 0.5, "recovery_s": 1.0,
                               "surface_pwm_pct": -50})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "40")
    assert wait_exit(b, 60) == 0, procs.log("bridge")
    trace = harness.read_trace(tmp_path / "bridge.csv")
    heard = int(np.flatnonzero(np.isfinite(trace["depth_m"]))[0])
    tr = {k: v[heard:] for k, v in trace.items()}              # never in control before the failsafe
    on = tr["failsafe"] == 3
    first = _first(on, lambda a: a)
    assert first == 0                                          # at 7 m from the first sample on
    assert np.all(tr["pwm_cmd"][on] == -50) and np.all(tr["ballast_cmd"][on] == -1)
    leave = first + _first(on[first:], lambda a: ~a)
    # Cleared only once the vehicle was above 6 - 0.5 m for the recovery time.
    assert tr["depth_m"][leave] < 5.5
    assert "failsafe cleared: depth_over_max" in procs.log("bridge")


def test_param_list_and_set_round_trip(procs, tmp_path, mav_client):
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "5")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    procs.bridge(cfg)
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    hb = wait_daemon(gcs)
    assert hb is not None and hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and hb.get_srcSystem() == 255
    gcs.mav.param_request_list_send(255, 191)
    got = {}
    end = time.monotonic() + 5
    while time.monotonic() < end and len(got) < len(PARAMS):
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m:
            got[m.param_id] = m
    assert set(got) == {p.name for p in PARAMS}
    assert all(m.param_count == len(PARAMS) for m in got.values())
    assert got["CTL_K_PI"].param_value == pytest.approx(0.1201, rel=1e-6)
    assert got["CTL_RATE_HZ"].param_value == 10.0
    # MAVLink's routing: a broadcast (what MAVProxy sends without a target) and one to our
    # system's component 0 are for us too; one to another system is not.
    for ts, tc, answered in ((0, 0, True), (255, 0, True), (7, 0, False), (255, 42, False)):
        gcs.mav.param_request_read_send(ts, tc, b"CTL_TAU_PI", -1)
        m = recv_until(gcs, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "CTL_TAU_PI", 1.5)
        assert (m is not None) == answered, (ts, tc)

    def set_and_read(name, value):
        gcs.mav.param_set_send(255, 191, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
        m = recv_until(gcs, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 3)
        assert m is not None, f"no PARAM_VALUE after setting {name}"
        return m.param_value

    assert set_and_read("CTL_K_PI", 0.2) == pytest.approx(0.2)
    assert set_and_read("CTL_K_PI", 5000.0) == pytest.approx(0.2)          # refused: old value
    assert set_and_read("CTL_RATE_HZ", 50.0) == 10.0                        # read-only
    assert set_and_read("CTL_ALLOC", 1.0) == 1.0
    gcs.mav.param_request_read_send(255, 191, b"CTL_K_PI", -1)
    m = recv_until(gcs, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "CTL_K_PI", 3)
    assert m.param_value == pytest.approx(0.2)
    # A command the daemon does not do gets an ACK, UNSUPPORTED.
    gcs.mav.command_long_send(255, 191, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = recv_until(gcs, lambda m: m.get_type() == "COMMAND_ACK", 3)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    assert harness.wait_for(lambda: "param CTL_K_PI" in procs.log("bridge") and "refused" in procs.log("bridge"),
                         5), procs.log("bridge")


def test_mavlink_setpoint_is_used_and_refused_out_of_range_or_from_a_stranger(procs, tmp_path, mav_client):
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "2", "--speedup", "5")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "mavlink", "depth_m": 2.0, "max_m": 8.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "12")
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")                 # 255/190: the setpoints' named sender
    stranger = mav_client(f"udpout:127.0.0.1:{gport}", sysid=42, compid=190)
    assert wait_daemon(gcs) is not None

    def send(c, z):
        c.mav.set_position_target_local_ned_send(0, 255, 191, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111011,
                                                 0, 0, z, 0, 0, 0, 0, 0, 0, 0, 0)
    send(gcs, 4.0)
    assert harness.wait_for(lambda: "setpoint from mavlink: 4.00 m" in procs.log("bridge"), 20), procs.log("bridge")
    for z in (30.0, 1e38, -1.0):
        send(gcs, z)
    assert harness.wait_for(lambda: "refused: outside [setpoint] min_m..max_m = 0..8 m" in procs.log("bridge"), 20)
    send(stranger, 6.0)
    assert harness.wait_for(lambda: "ignored a setpoint from 42/190" in procs.log("bridge"), 20), procs.log("bridge")
    assert wait_exit(b, 15) == 0
    sp = harness.read_trace(tmp_path / "bridge.csv")["setpoint_m"]
    assert sp[0] == 2.0 and sp[-1] == 4.0 and sp.max() == 4.0


def test_sigterm_sends_neutral_and_exits_zero(procs, tmp_path, mav_client):
    """The test plays the autopilot, so it sees exactly what goes on the wire."""
    port = harness.free_udp_port()
    ap = mav_client(f"udpin:127.0.0.1:{port}", sysid=1, compid=1)
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 8.0})
    b = procs.bridge(cfg)
    p = depth_to_pressure_hpa(2.0, 1013.25, 1025.0, 9.81)       # 6 m too shallow: full effort down
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    overrides = []
    t0 = time.monotonic()
    # Until the daemon pushes down hard (ArduSub's channel 3: below 1500 us is down), however
    # long its start takes on a loaded machine.
    while time.monotonic() - t0 < 60.0 and not (overrides and min(overrides[-3:]) < 1400):
        ap.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, 19, 4)
        ap.mav.scaled_pressure2_send(int((time.monotonic() - t0) * 1000), p, 0, 1500)
        m = ap.recv_match(blocking=True, timeout=0.05)
        while m is not None:
            if m.get_type() == "RC_CHANNELS_OVERRIDE":
                overrides.append(m.chan3_raw)
            elif m.get_type() == "COMMAND_LONG":
                ap.mav.command_ack_send(m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 191)
            m = ap.recv_match(blocking=False)
    assert overrides and min(overrides[-3:]) < 1400, overrides[-20:]
    b.send_signal(signal.SIGTERM)
    after, relays = [], {}
    end = time.monotonic() + 10
    while time.monotonic() < end:
        m = ap.recv_match(blocking=True, timeout=0.1)
        if m is None:
            if b.poll() is not None:
                break
            continue
        if m.get_type() == "RC_CHANNELS_OVERRIDE":
            after.append(m.chan3_raw)
        elif m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_RELAY:
            relays[int(m.param1)] = m.param2
    assert wait_exit(b, 5) == 0
    # neutral (three times), then channel 3 released (0) so the autopilot's own inputs count again
    assert after[-4:] == [1500, 1500, 1500, 0], after[-10:]
    assert relays == {0: 0.0, 1: 0.0}                          # valve closed, pump off


def test_sigint_also_exits_zero_with_neutral(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "5")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 9.0})
    b = procs.bridge(cfg, "--speedup", "5")
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    b.send_signal(signal.SIGINT)
    assert wait_exit(b, 10) == 0
    v = procs.procs[0]
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    summary = json.loads((tmp_path / "vehicle.json").read_text())
    assert summary["applied"]["pwm_cmd"] == 0 and summary["applied"]["ballast_cmd"] == 0


@pytest.mark.parametrize("source", ["GLOBAL_POSITION_INT", "SCALED_PRESSURE2"])
def test_depth_sources_and_servo_ballast(procs, tmp_path, source):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "10")
    # The start-up grace is simulated time: the default 10 s is 1 s of wall time at 10x, and the
    # vehicle, started at the same moment, once took longer than that to import on a loaded
    # machine (its first sample came after the grace, so the trace began in failsafe).  30 s
    # (3 s of wall time) waits for it; from its first sample on, no failsafe is allowed.
    cfg = bridge_cfg(tmp_path, port, depth={"source": source}, ballast={"method": "servo"},
                     setpoint={"source": "fixed", "depth_m": 4.0}, failsafe={"startup_timeout_s": 30.0})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "60")
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    assert np.all(tr["failsafe"] == 0)
    assert tr["depth_m"][0] == pytest.approx(3.0, abs=2e-3)
    assert abs(tr["depth_m"][-1] - 4.0) < 0.6            # it went down towards 4 m
    log = procs.log("bridge")
    told = log.split("INFO    stopped (")[0]          # the log before the final statistics' counter names
    assert "no COMMAND_ACK" not in told and "refused:" not in told and "frames refused 0" in told


def test_denied_ballast_commands_are_reported(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "5")
    # Relay 5 does not exist on the vehicle: every DO_SET_RELAY to it is denied.
    cfg = bridge_cfg(tmp_path, port, ballast={"valve_relay": 5}, setpoint={"source": "fixed", "depth_m": 3.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "5")
    assert wait_exit(b, 10) == 0
    assert "relay 5=0 refused: MAV_RESULT_FAILED" in procs.log("bridge")      # ArduSub: relay not configured


def _run_cli(*args, timeout=20):
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_bad_config_gives_one_line_error_and_exit_2(tmp_path):
    f = harness.write_config(tmp_path / "bad.toml", controller={"k_pi": -3.0})
    r = _run_cli("run", "--config", str(f))
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and "k_pi = -3.0" in err[0] and "allowed" in err[0]
    r = _run_cli("run", "--config", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "no such config file" in r.stderr


def test_busy_port_gives_exit_3_and_malformed_endpoint_exit_2(tmp_path):
    """A port taken is the machine's state (exit 3); an endpoint of no known form is the file's (exit 2)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        f = harness.write_config(tmp_path / "a.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{s.getsockname()[1]}"})
        r = _run_cli("run", "--config", str(f))
        assert r.returncode == 3 and "already in use" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    finally:
        s.close()
    f = harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": "udpout:127.0.0.1"})
    r = _run_cli("run", "--config", str(f))
    assert r.returncode == 2 and "[mavlink] endpoint = 'udpout:127.0.0.1': expected udpout:HOST:PORT" in r.stderr
    r = _run_cli("check", "--config", str(harness.DEFAULT_BRIDGE_FILE))
    assert r.returncode == 0 and "ok" in r.stdout


linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIOCGSTAMPNS is Linux's")


def main_thread_wakeups(pid: int) -> int:
    """Voluntary context switches of a process's main thread: how often it slept and woke."""
    for line in Path(f"/proc/{pid}/task/{pid}/status").read_text().splitlines():
        if line.startswith("voluntary_ctxt_switches:"):
            return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches in /proc")


@linux_only
@pytest.mark.integration
@pytest.mark.timing
def test_the_loop_wakes_once_per_tick_not_per_datagram(tmp_path):
    """At 10 Hz against a 20 Hz sensor (about 60 datagrams a second), counted over 4 s."""
    rate_hz, window_s = 10.0, 4.0
    woke = {}
    for receive in ("per_tick", "on_arrival"):
        port = harness.free_udp_port()
        vcfg = harness.write_config(tmp_path / "v.toml", base=harness.CONFIG_DIR / "vehicle.toml",
                                 sitl={"sensor_rate_hz": 20.0})
        bcfg = harness.write_config(tmp_path / f"{receive}.toml",
                                 mavlink={"endpoint": f"udpout:127.0.0.1:{port}", "receive": receive},
                                 setpoint={"source": "fixed", "depth_m": 5.0}, controller={"rate_hz": rate_hz},
                                 log={"summary_period_s": 3600.0})
        vehicle = harness.start(["-m", "sim.cli", "vehicle", "--config", str(vcfg), "--endpoint",
                              f"udpin:127.0.0.1:{port}", "--initial-depth", "5"], log_path=tmp_path / "v.log")
        bridge = harness.start(["-m", "bridge.cli", "run", "--config", str(bcfg), "--duration", "30",
                             "--stats", str(tmp_path / f"{receive}.json")], log_path=tmp_path / f"{receive}.log")
        try:
            blog = tmp_path / f"{receive}.log"
            # in control: imports, design and the vehicle's first samples are behind it
            assert harness.wait_for(lambda: blog.exists() and "in control at" in blog.read_text(), 30), \
                blog.read_text()[-2000:] if blog.exists() else "no log"
            assert bridge.poll() is None, blog.read_text()[-2000:]
            a = main_thread_wakeups(bridge.pid)
            time.sleep(window_s)
            woke[receive] = (main_thread_wakeups(bridge.pid) - a) / window_s
        finally:
            harness.stop(bridge)
            harness.stop(vehicle)
    # One sleep per tick, plus the odd wait for the GIL or a log write; on arrival, a
    # wake per burst of datagrams (36 a second on a quiet machine, 23 under the suite).
    assert woke["per_tick"] <= 1.5 * rate_hz, woke
    assert woke["on_arrival"] > 1.5 * rate_hz, woke
