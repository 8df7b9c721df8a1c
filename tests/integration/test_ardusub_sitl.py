"""The daemon beside an ArduSub-faithful simulated autopilot: real processes on 127.0.0.1.

The simulated vehicle behaves as ArduSub does by default (boots disarmed,
2 Hz SCALED_PRESSURE2, overrides held when they stop, FS_PILOT_INPUT,
MANUAL_CONTROL rewriting channel 3, ...; see sim/autopilot.py).  Each test
drives the daemon into one of those situations and checks what it does.
"""
import re
import signal
import time

import numpy as np
import pytest

from bridge.common.ardusub import SUB_MODES
from bridge.common.config import CONFIG_DIR
from bridge.daemon_config import DaemonConfig
from controller import make_controller
from bridge.common.mavlink_codec import mavlink
from sim import harness
from sim.demo import live_figures
from sim.scenarios import SCENARIOS, run
from sim.vehicle_config import load_vehicle
from tests.support.mavlink import recv_until
from tests.support.daemon import bridge_cfg, wait_exit

pytestmark = pytest.mark.integration

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def vehicle_cfg(tmp_path, name="vehicle.toml", **sitl_keys):
    return harness.write_config(tmp_path / name, base=CONFIG_DIR / "vehicle.toml", sitl=sitl_keys)


def gcs(mav_client, port, sysid=255, compid=190):
    """A ground station (or an observer, with another sysid) on the vehicle's link: it speaks
    first so the vehicle's udpin learns its address, then hears the vehicle's telemetry."""
    c = mav_client(f"udpout:127.0.0.1:{port}", sysid, compid)
    end = time.monotonic() + 60
    while time.monotonic() < end:           # until the vehicle, however late it starts, has heard us
        c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if recv_until(c, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 1.5):
            return c
    raise AssertionError("the vehicle never answered")


def command(c, cmd, *params, timeout_s=10.0):
    p = list(params) + [0.0] * (7 - len(params))
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        c.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = recv_until(c, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 1.0)
        if ack is not None:
            return ack.result
    return None


def log_has(procs, name, pattern, timeout_s=60.0):
    rx = re.compile(pattern)
    return harness.wait_for(lambda: rx.search(procs.log(name)) is not None, timeout_s, 0.1)


def control_trace(trace):
    """The daemon's trace from its first tick in control on, and that tick's index."""
    flying = harness.from_first_control(trace)
    return flying, len(trace["t_s"]) - len(flying["t_s"])


def test_starts_disarmed_without_thrust_or_windup_then_arms_and_flies_the_paper_profile(procs, tmp_path,
                                                                                       mav_client):
    port = harness.free_udp_port()
    procs.vehicle(port, "--scenario", "paper-neutral", "--speedup", "10")
    cfg = bridge_cfg(tmp_path, port, mavlink={"arm": False, "mode": ""}, setpoint={"source": "paper"},
                     log={"summary_period_s": 5.0})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "360")
    assert log_has(procs, "bridge", r"failsafe entered: vehicle_disarmed"), procs.log("bridge")
    # Three summary lines in hold with depth: the vehicle stays disarmed, with depth, for 10 s
    # of mission or more (however late the vehicle's first sample came on a busy machine).
    held_with_depth = re.compile(r"\| depth [0-9.]+ m sp [^|]*\|[^|]*\|[^|]*\| frames refused \d+ \| failsafe hold")
    assert harness.wait_for(lambda: len(held_with_depth.findall(procs.log("bridge"))) >= 3, 60)
    pilot = gcs(mav_client, port)
    assert command(pilot, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert log_has(procs, "bridge", r"failsafe cleared: vehicle_disarmed"), procs.log("bridge")
    assert wait_exit(b, 120) == 0, procs.log("bridge")
    trace = harness.read_trace(tmp_path / "bridge.csv")
    flying, i0 = control_trace(trace)
    held = {k: v[:i0] for k, v in trace.items()}
    heard = np.isfinite(held["depth_m"])
    assert heard.sum() >= 100                                 # 10 s of mission with depth, disarmed
    assert np.all(held["pwm_cmd"] == 0) and np.all(held["ballast_cmd"] == 0)
    assert np.all(np.isnan(held["u_c_n"]))                    # the controller not stepped
    # hold from the autopilot's first heartbeat on (a sample may come a few ticks before it)
    first_hold = int(np.flatnonzero(held["failsafe"] == 4)[0])
    assert np.all(held["failsafe"][first_hold:] == 4) and first_hold < 50
    # No windup: the controller was not stepped while held; its first output is a fresh
    # controller's for an error of about zero (5 m hold at 5 m).
    assert abs(flying["u_c_n"][0]) < 0.05
    vp, cp = load_vehicle()
    off = run(SCENARIOS["paper-neutral"], vp, cp)
    live = live_figures(flying, {}, 0.1, vp.alpha2_n)
    assert live["rms_error_m"] == pytest.approx(off.figures["rms_error_m"], rel=0.20)
    assert live["max_abs_error_m"] == pytest.approx(off.figures["max_abs_error_m"], rel=0.15)
    assert live["thruster_impulse_n_s"] == pytest.approx(off.figures["thruster_impulse_n_s"], rel=0.25)
    assert np.all(flying["failsafe"] == 0)


def test_alt_hold_is_seen_and_no_thrust_is_commanded(procs, tmp_path, mav_client):
    port = harness.free_udp_port()
    vcfg = vehicle_cfg(tmp_path, armed_at_boot=True, mode_at_boot="ALT_HOLD")
    procs.vehicle(port, "--config", str(vcfg), "--initial-depth", "4", "--speedup", "5")
    cfg = bridge_cfg(tmp_path, port, mavlink={"arm": False, "mode": ""},
                     setpoint={"source": "fixed", "depth_m": 8.0})
    procs.bridge(cfg, "--speedup", "5")
    assert log_has(procs, "bridge", r"failsafe entered: vehicle_mode, action hold \(autopilot armed ALT_HOLD\)"), \
        procs.log("bridge")
    watcher = gcs(mav_client, port, sysid=200)
    # The daemon leaves channel 3 to ArduSub's own depth hold: the autopilot's channel 3 is
    # neutral (no climb) while the daemon's setpoint is 4 m deeper.
    rc = [recv_until(watcher, lambda m: m.get_type() == "RC_CHANNELS", 10) for _ in range(5)]
    assert all(m is not None and m.chan3_raw == 1500 for m in rc), rc
    assert log_has(procs, "bridge", r"failsafe hold.*vehicle armed ALT_HOLD"), procs.log("bridge")
    pilot = gcs(mav_client, port)
    assert command(pilot, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   SUB_MODES["MANUAL"]) == mavlink.MAV_RESULT_ACCEPTED
    assert log_has(procs, "bridge", r"failsafe cleared: vehicle_mode"), procs.log("bridge")
    # now the daemon flies: pushing down, below 1500 us in ArduSub's convention
    assert recv_until(watcher, lambda m: m.get_type() == "RC_CHANNELS" and m.chan3_raw < 1460, 20)


def _rate_lines(log):
    return [float(x) for x in re.findall(r"depth at ([0-9.]+) Hz", log)]


def test_the_2_hz_default_is_raised_and_raised_again_after_a_ground_station_resets_it(procs, tmp_path,
                                                                                       mav_client):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0}, depth={"rate_hz": 20.0},
                     log={"summary_period_s": 2.0})
    procs.bridge(cfg, "--speedup", "2", "--stats", str(tmp_path / "stats.json"))
    assert harness.wait_for(lambda: any(r >= 18 for r in _rate_lines(procs.log("bridge"))), 60), procs.log("bridge")
    gs = gcs(mav_client, port)
    # What a ground station does on connecting: the raw-sensor group back to 2 Hz.
    for _ in range(3):
        gs.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_RAW_SENSORS, 2, 1)
    assert log_has(procs, "bridge", r"SCALED_PRESSURE2 arrives at [0-9.]+ Hz, asked for 20 Hz: asking again"), \
        procs.log("bridge")
    assert harness.wait_for(lambda: _rate_lines(procs.log("bridge"))[-1] >= 18, 60), procs.log("bridge")
    assert "failsafe entered: depth_stale" not in procs.log("bridge")


def test_without_asking_the_daemon_measures_2_hz_and_its_timeout_follows(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0}, depth={"rate_hz": 0.0},
                     log={"summary_period_s": 2.0})
    procs.bridge(cfg, "--speedup", "2")
    assert log_has(procs, "bridge", r"depth message at (1\.[89]|2\.[01]) Hz: stale timeout 1\.(19|2[0-9]|3[0-2]) s"), procs.log("bridge")
    assert harness.wait_for(lambda: any(abs(r - 2.0) < 0.3 for r in _rate_lines(procs.log("bridge"))), 60)
    assert "failsafe entered: depth_stale" not in procs.log("bridge")


def test_sigkill_leaves_the_last_thrust_until_fs_pilot_input_disarms_and_a_restart_says_so(procs, tmp_path,
                                                                                            mav_client):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "2", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 30.0})
    b = procs.bridge(cfg, "--speedup", "2")
    watcher = gcs(mav_client, port, sysid=200)                # not the GCS: no failsafe sees it
    # Full effort down: channel 3 at 1100 us (ArduSub: below 1500 is down).
    assert recv_until(watcher, lambda m: m.get_type() == "RC_CHANNELS" and m.chan3_raw == 1100, 90), \
        procs.log("bridge")
    b.send_signal(signal.SIGKILL)
    b.wait(5)
    seen = []                                                  # (wall time, channel 3, armed)
    t_kill = time.monotonic()
    lost = None
    while time.monotonic() - t_kill < 20:
        m = watcher.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        if m.get_type() == "RC_CHANNELS" and m.get_srcSystem() == 1:
            seen.append((time.monotonic() - t_kill, m.chan3_raw))
        elif m.get_type() == "STATUSTEXT" and "Lost manual control" in m.text:
            lost = time.monotonic() - t_kill
        elif m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and not m.base_mode & ARMED and lost:
            break
    assert lost is not None, seen
    # FS_PILOT_TIMEOUT is 3 s of vehicle time: 1.5 s of wall at speedup 2; the thrust held until then
    held = [us for t, us in seen if t < lost - 0.3]
    assert held and all(us == 1100 for us in held), seen
    assert 1.0 < lost < 6.0
    hb = recv_until(watcher, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 5)
    assert hb is not None and not hb.base_mode & ARMED
    # A daemon restarted after the crash finds the vehicle disarmed and says so.
    cfg2 = bridge_cfg(tmp_path, port, name="bridge2.toml", mavlink={"arm": False, "mode": ""},
                      setpoint={"source": "fixed", "depth_m": 30.0})
    procs.bridge(cfg2, "--speedup", "2", name="bridge2")
    assert log_has(procs, "bridge2", r"failsafe entered: vehicle_disarmed"), procs.log("bridge2")


def test_a_topside_joystick_on_channel_3_is_seen_and_not_fought(procs, tmp_path, mav_client):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0},
                     mavlink={"pilot_release_s": 2.0})
    procs.bridge(cfg, "--speedup", "2")
    assert log_has(procs, "bridge", r"in control at"), procs.log("bridge")
    topside = gcs(mav_client, port)
    end = time.monotonic() + 30
    while time.monotonic() < end and "failsafe entered: pilot_override" not in procs.log("bridge"):
        topside.mav.manual_control_send(1, 0, 0, 800, 0, 0)   # stick up: z 0..1000, 500 neutral
        time.sleep(0.04)                                       # a joystick's period (25 Hz)
    assert "failsafe entered: pilot_override" in procs.log("bridge"), procs.log("bridge")
    end = time.monotonic() + 30
    while time.monotonic() < end and "failsafe cleared: pilot_override" not in procs.log("bridge"):
        topside.mav.manual_control_send(1, 0, 0, 500, 0, 0)   # the stick at rest
        time.sleep(0.04)
    assert "failsafe cleared: pilot_override" in procs.log("bridge"), procs.log("bridge")


@pytest.mark.parametrize("fault, source, words", [
    ("sp2_dry_baro", "SCALED_PRESSURE2", r"depth source refused: .*(dry internal barometer|BARO_PRIMARY)"),
    ("no_depth_sensor", "GLOBAL_POSITION_INT", r"depth source refused: .*no depth sensor"),
])
def test_a_depth_source_that_is_not_the_depth_sensor_is_refused(procs, tmp_path, fault, source, words):
    port = harness.free_udp_port()
    vcfg = vehicle_cfg(tmp_path, **{fault: True})
    procs.vehicle(port, "--config", str(vcfg), "--initial-depth", "5", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0}, depth={"source": source})
    b = procs.bridge(cfg, "--speedup", "2")
    assert wait_exit(b, 90) == 2, procs.log("bridge")
    assert re.search(words, procs.log("bridge")), procs.log("bridge")
    assert "in control at" not in procs.log("bridge")


def test_bridge_ardusub_toml_flies_against_the_simulator_in_its_ardusub_default(procs, tmp_path, mav_client):
    """The real-vehicle config, unchanged but for its port.  The vehicle sends to the daemon as
    mavlink-router would; the pilot armed it before the daemon started (arm = false there); a
    mission computer on the daemon's port sends the setpoint, and the daemon dives to it."""
    dport = harness.free_udp_port()
    # Beside a real ArduSub, mavlink-router forwards the mission computer's setpoints from its
    # own address, the one the daemon's udpin link listens to.  The simulator is no router:
    # the mission computer here has the daemon's ground-station port instead.
    gport = harness.free_udp_port()
    cfg = harness.write_config(tmp_path / "ardusub.toml", base=CONFIG_DIR / "bridge-ardusub.toml",
                            mavlink={"endpoint": f"udpin:127.0.0.1:{dport}", "gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    b = procs.bridge(cfg, "--speedup", "10")
    procs.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpout:127.0.0.1:{dport}", "--speedup", "10",
                 "--sitl", "armed_at_boot=true", "--json", str(tmp_path / "vehicle.json")], "vehicle")
    assert log_has(procs, "bridge", r"autopilot: armed, mode MANUAL"), procs.log("bridge")
    assert log_has(procs, "bridge", r"surface pressure from the autopilot's BARO2_GND_PRESS"), procs.log("bridge")
    assert log_has(procs, "bridge", r"in control at"), procs.log("bridge")
    pilot = mav_client(f"udpout:127.0.0.1:{gport}", 255, 190)  # the mission computer
    end = time.monotonic() + 90
    target = 3.0
    depth = None
    while time.monotonic() < end:
        pilot.mav.set_position_target_local_ned_send(0, 255, 191, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111011,
                                                     0, 0, target, 0, 0, 0, 0, 0, 0, 0, 0)
        depth = [float(x) for x in re.findall(r"\| depth ([0-9.]+) m sp", procs.log("bridge"))]
        if depth and abs(depth[-1] - target) < 0.3:
            break
        time.sleep(0.5)
    assert depth and abs(depth[-1] - target) < 0.3, procs.log("bridge")
    # Not one stale sample once in control (before it, a vehicle slow to start on a busy
    # machine is seconds of mission at 10x, really without depth).
    flying = procs.log("bridge").split("in control at", 1)[1]
    assert "failsafe entered: depth_stale" not in flying, procs.log("bridge")
    b.send_signal(signal.SIGTERM)
    assert wait_exit(b, 10) == 0


@pytest.mark.parametrize("reset_after_s, words", [
    (30.0, r"control resumes from the frozen controller after [0-9.]+ s"),
    (1.0, r"control resumes with the controller reset \(held [0-9.]+ s, over reset_after_s 1 s\)"),
])
def test_a_depth_gap_holds_the_controller_and_resumes_it_or_resets_it_after_a_long_one(procs, tmp_path,
                                                                                      reset_after_s, words):
    """A gap in the depth stream (3 s here: the 1 s timeout, then 2 s of recovery) freezes the
    controller; it resumes from its state, or from rest when the hold was longer than reset_after_s."""
    port = harness.free_udp_port()
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 7.0},
                     failsafe={"depth_action": "neutral", "recovery_s": 1.0, "startup_timeout_s": 60.0,
                               "reset_after_s": reset_after_s})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "40")
    procs.wait_running()
    procs.vehicle(port, "--initial-depth", "5", "--speedup", "5", "--fault", "depth-dropout:15:18")
    assert wait_exit(b, 90) == 0, procs.log("bridge")
    log = procs.log("bridge")
    assert "failsafe entered: depth_stale" in log and re.search(words, log), log
    trace = harness.read_trace(tmp_path / "bridge.csv")
    flying, _ = control_trace(trace)
    stepped = np.isfinite(flying["u_c_n"])
    held = np.flatnonzero(~stepped)
    assert held.size >= 20                                  # the controller not stepped during the gap
    resume = int(held[-1]) + 1
    # Replayed offline on the ticks it was stepped (the gap skipped, a reset where the daemon said
    # so), a fresh controller gives the daemon's force command at every tick: frozen, not stepped.
    ctrl = make_controller(DaemonConfig(cfg).controller)
    for i in np.flatnonzero(stepped):
        if i == resume and reset_after_s < 10:
            ctrl.reset()
        u = ctrl.step(float(flying["setpoint_m"][i]), float(flying["depth_m"][i])).u_c_n
        assert u == pytest.approx(flying["u_c_n"][i], abs=1e-9), (i, resume)
    # The other choice (reset when the daemon resumed, or resumed when it reset) does not match.
    other = make_controller(DaemonConfig(cfg).controller)
    for i in np.flatnonzero(stepped):
        if i == resume and reset_after_s > 10:
            other.reset()
        u = other.step(float(flying["setpoint_m"][i]), float(flying["depth_m"][i])).u_c_n
        if i == resume:
            assert abs(u - flying["u_c_n"][i]) > 1e-3
            break


def test_a_refused_arming_is_reported_with_the_autopilots_words(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "2", "--speedup", "2", "--sitl", "prearm_failure=Leak detected")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0})
    procs.bridge(cfg, "--speedup", "2")
    assert log_has(procs, "bridge", r"arming refused by the autopilot: FAILED \(PreArm: Leak detected\)"), \
        procs.log("bridge")
    assert log_has(procs, "bridge", r"failsafe hold .*vehicle disarmed MANUAL"), procs.log("bridge")
