"""Processes that die: the vehicle's override timeout, a restarted daemon, a restarted simulator."""
import re
import signal

import numpy as np
import pytest

from sim import harness
from tests.support.daemon import bridge_cfg, wait_exit

pytestmark = pytest.mark.integration


def test_sigkilled_daemon_thrust_holds_until_fs_pilot_input_and_a_new_daemon_takes_over(procs, tmp_path):
    """As ArduSub does: the killed daemon's last thrust holds (RC_OVERRIDE_TIME expires the
    override, but with no RC receiver its value stays) until FS_PILOT_INPUT (3 s) sets neutral and
    disarms; a new daemon (arm = true in config/bridge.toml) arms again and takes over."""
    port = harness.free_udp_port()
    v = procs.vehicle(port, "--initial-depth", "2", "--speedup", "5")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 8.0})   # far: thrusters busy
    b1 = procs.bridge(cfg, "--speedup", "5", name="bridge1")
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge1"), 60), procs.log("bridge1")
    assert harness.wait_for(lambda: re.search(r"pwm [+-][1-9]", procs.log("bridge1")), 60), procs.log("bridge1")
    b1.send_signal(signal.SIGKILL)                  # no chance to send neutral
    b1.wait(5)
    assert harness.wait_for(lambda: "Lost manual control" in procs.log("vehicle"), 30), procs.log("vehicle")
    b2 = procs.bridge(cfg, "--speedup", "5", "--duration", "20", name="bridge2")
    assert wait_exit(b2, 60) == 0, procs.log("bridge2")
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    vt = harness.read_trace(tmp_path / "vehicle.csv")
    vlog = procs.log("vehicle")
    assert "RC override expired after 3.0 s" in vlog and "Disarming motors" in vlog
    assert vlog.count("Arming motors") == 2, vlog
    # The vehicle's own timeline: thrust before the kill, held, neutral, thrust again.
    pwm = vt["pwm_cmd"]
    busy = np.flatnonzero(pwm != 0)
    assert busy.size, "the first daemon never drove the thrusters"
    gaps = np.flatnonzero((pwm[:-1] != 0) & (pwm[1:] == 0))
    assert gaps.size >= 1
    after = busy[busy > gaps[0]]
    assert after.size, "the second daemon did not take over"
    tr2 = harness.from_first_control(harness.read_trace(tmp_path / "bridge2.csv"))
    assert np.all(tr2["failsafe"] == 0) and np.any(tr2["pwm_cmd"] != 0)
    assert "failsafe entered: vehicle_disarmed" in procs.log("bridge2")   # what it found


def test_restarted_simulator_daemon_resumes_without_restart(procs, tmp_path):
    port = harness.free_udp_port()
    v1 = procs.vehicle(port, "--initial-depth", "4", "--speedup", "5", name="vehicle1")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 4.0}, failsafe={"recovery_s": 1.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "60")
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    v1.send_signal(signal.SIGKILL)
    v1.wait(5)
    # without a vehicle until the daemon has noticed (depth stale: surface)
    assert harness.wait_for(lambda: "failsafe entered: depth_stale" in procs.log("bridge"), 30), procs.log("bridge")
    # The autopilot reboots disarmed; the daemon arms only at its own start, so here the pilot
    # has armed it again (armed_at_boot) and the daemon must take over by itself.
    procs.vehicle(port, "--initial-depth", "4", "--speedup", "5", "--sitl", "armed_at_boot=true", name="vehicle2")
    assert wait_exit(b, 60) == 0, procs.log("bridge")
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    fs = tr["failsafe"]
    assert np.any(fs == 3)                          # the gap was noticed (depth stale: surface)...
    last_fs = np.flatnonzero(fs != 0)[-1]
    assert last_fs < len(fs) - 50 and np.all(fs[last_fs + 1:] == 0)   # ...and left for good
    assert np.all(np.isfinite(tr["depth_m"][last_fs + 1:]))
    log = procs.log("bridge")
    assert "failsafe cleared: depth_stale" in log
