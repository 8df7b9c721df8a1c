"""Processes that die: the vehicle's override timeout, a restarted daemon, a restarted simulator."""
import signal
import time

import numpy as np
import pytest

from sim import sitl
from tests.test_daemon_sitl import bridge_cfg, wait_exit

pytestmark = pytest.mark.integration


def test_sigkilled_daemon_vehicle_goes_neutral_and_a_new_daemon_takes_over(procs, tmp_path):
    port = sitl.free_udp_port()
    v = procs.vehicle(port, "--initial-depth", "2", "--speedup", "5")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 8.0})   # far: thrusters busy
    b1 = procs.bridge(cfg, "--speedup", "5", name="bridge1")
    time.sleep(2.5)
    b1.send_signal(signal.SIGKILL)                  # no chance to send neutral
    b1.wait(5)
    t_kill = time.monotonic()
    time.sleep(2.0)                                 # 10 s of vehicle time: past its 3 s override timeout
    b2 = procs.bridge(cfg, "--speedup", "5", "--duration", "20", name="bridge2")
    assert wait_exit(b2, 15) == 0, procs.log("bridge2")
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    vt = sitl.read_trace(tmp_path / "vehicle.csv")
    vlog = procs.log("vehicle")
    assert "no RC override for 3.0 s" in vlog and "RC override resumed" in vlog
    # The vehicle's own timeline: thrust before the kill, neutral during the gap, thrust again.
    pwm = vt["pwm_cmd"]
    busy = np.flatnonzero(pwm != 0)
    assert busy.size, "the first daemon never drove the thrusters"
    gaps = np.flatnonzero((pwm[:-1] != 0) & (pwm[1:] == 0))
    assert gaps.size >= 1
    after = busy[busy > gaps[0]]
    assert after.size, "the second daemon did not take over"
    # The neutral spell began only when the vehicle's 3 s override timeout ran out: the kill sent no neutral.
    t = vt["t_s"]
    zero_spell = t[after[0]] - t[gaps[0]]
    assert zero_spell >= 3.0
    tr2 = sitl.from_first_sample(sitl.read_trace(tmp_path / "bridge2.csv"))
    assert np.all(tr2["failsafe"] == 0) and np.any(tr2["pwm_cmd"] != 0)


def test_restarted_simulator_daemon_resumes_without_restart(procs, tmp_path):
    port = sitl.free_udp_port()
    v1 = procs.vehicle(port, "--initial-depth", "4", "--speedup", "5", name="vehicle1")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 4.0}, failsafe={"recovery_s": 1.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "40")
    time.sleep(2.0)
    v1.send_signal(signal.SIGKILL)
    v1.wait(5)
    time.sleep(1.5)                                 # 7.5 s of mission without a vehicle
    procs.vehicle(port, "--initial-depth", "4", "--speedup", "5", name="vehicle2")
    assert wait_exit(b, 20) == 0, procs.log("bridge")
    tr = sitl.from_first_sample(sitl.read_trace(tmp_path / "bridge.csv"))
    fs = tr["failsafe"]
    assert np.any(fs == 3)                          # the gap was noticed (depth stale: surface)...
    last_fs = np.flatnonzero(fs != 0)[-1]
    assert last_fs < len(fs) - 50 and np.all(fs[last_fs + 1:] == 0)   # ...and left for good
    assert np.all(np.isfinite(tr["depth_m"][last_fs + 1:]))
    log = procs.log("bridge")
    assert "failsafe cleared: depth_stale" in log
