"""The daemon against the simulated vehicle over CAN: real processes, the socketcand hub on 127.0.0.1."""
import ast
import json
import re
import signal
import socket
import subprocess
import sys
import time

import can
import numpy as np
import pytest

import bridge.common.can_bus  # noqa: F401  (quiets python-can's socketcand split-read warnings)
from bridge.common.config import validate
from bridge.common.dbc import CAN, CanMap, Encoder
from sim import harness
from sim.demo import fly, live_figures
from sim.scenarios import SCENARIOS, run
from sim.vehicle_config import load_vehicle

pytestmark = pytest.mark.integration


def can_cfg(tmp_path, can_port, name="bridge.toml", **over):
    over.setdefault("mavlink", {}).setdefault("endpoint", "")
    over.setdefault("depth", {}).setdefault("source", "CAN")
    over.setdefault("outputs", {}).setdefault("actuators", "can")
    over.setdefault("can", {}).setdefault("port", can_port)
    over.setdefault("log", {}).setdefault("summary_period_s", 5.0)
    return harness.write_config(tmp_path / name, **over)


def listening(port):
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2) as s:
            s.settimeout(0.5)
            return s.recv(16).startswith(b"< hi >")
    except OSError:
        return False


def wait_exit(p, timeout_s):
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        return None


def start_vehicle(procs, *extra, name="vehicle"):
    p = procs.vehicle(harness.free_udp_port(), *extra, name=name)
    return p


def daemon_counters(log_text):
    """The CAN counters from the daemon's final 'stopped (...)' line."""
    line = [ln for ln in log_text.splitlines() if "stopped (" in ln][-1]
    return ast.literal_eval(line[line.index("{"):])["transports"]["can"]


def _first(arr, pred):
    idx = np.flatnonzero(pred(arr))
    return int(idx[0]) if idx.size else None


def test_flies_to_a_fixed_depth_with_depth_and_commands_on_can(procs, tmp_path):
    port = harness.free_tcp_port()
    v = start_vehicle(procs, "--initial-depth", "3", "--speedup", "10", "--can", "--can-hub", str(port))
    assert harness.wait_for(lambda: listening(port), 10), procs.log("vehicle")
    cfg = can_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "60")
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    assert len(tr["t_s"]) > 550
    assert np.all(np.isfinite(tr["depth_m"])) and np.all(tr["failsafe"] == 0)
    assert tr["depth_m"][0] == pytest.approx(3.0, abs=1e-3)
    err = np.abs(tr["depth_m"] - 5.0)
    assert err.min() < 0.2 and err[-1] < 0.6                   # it went to 5 m and stayed near
    assert np.all(tr["pwm_cmd"] % 10 == 0) and np.all(np.abs(tr["pwm_cmd"]) <= 100)
    assert tr["pwm_cmd"].max() > 0 and set(np.unique(tr["ballast_cmd"])) <= {-1, 0, 1}
    c = daemon_counters(procs.log("bridge"))
    assert c["rx_depth"] > 1000 and c["rx_status"] > 1000 and c["connected"]
    assert not [k for k in c if k.startswith("bad_")], c
    s = json.loads((tmp_path / "vehicle.json").read_text())
    vc = s["can"]
    assert vc["thruster_received"] > 550 and vc["ballast_received"] > 550 and vc["heartbeats_received"] >= 55
    assert not [k for k in vc if k.startswith("bad_")], vc
    assert s["counters"]["overrides_received"] == 0 and s["counters"]["commands_acked"] == 0
    assert s["applied"]["ballast_source"] == "can"
    # the vehicle applied what the daemon sent: its final state is the daemon's neutral stop
    assert s["applied"]["pwm_cmd"] == 0 and s["applied"]["ballast_cmd"] == 0



def test_a_second_sender_on_the_depth_id_is_caught_and_never_steers(procs, tmp_path):
    """A rogue node floods 3.0 m on the DEPTH frame's ID with its own counter while the
    vehicle sits at 1.37 m: the interleaved counters put the ID in conflict, the daemon drops
    its sample and enters the depth failsafe at once, says so (log, event), counts every
    refused frame in its summary line, and takes the vehicle's frames again once the rogue
    has been gone for the clear time."""
    port = harness.free_tcp_port()
    start_vehicle(procs, "--initial-depth", "1.37", "--speedup", "5", "--can", "--can-hub", str(port))
    assert harness.wait_for(lambda: listening(port), 10), procs.log("vehicle")
    cfg = can_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 1.37}, failsafe={"recovery_s": 2.0},
                  log={"summary_period_s": 2.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "40")
    assert harness.wait_for(lambda: (tmp_path / "bridge.csv").exists()
                         and len((tmp_path / "bridge.csv").read_text().splitlines()) > 20, 20), procs.log("bridge")
    cmap = CanMap.from_config(validate({"can": {}}, (CAN,), "t")["can"], "t: [can] ")
    depth = cmap.get("depth")
    rogue, enc = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port, tcp_tune=True), Encoder()
    try:
        end = time.monotonic() + 1.5                       # 7.5 s of mission time, at the vehicle's rate
        while time.monotonic() < end:
            rogue.send(enc.message(depth, {"Depth": 3.0, "Status": 0}))
            time.sleep(0.01)
    finally:
        rogue.shutdown()
    assert wait_exit(b, 20) == 0, procs.log("bridge")
    tr = harness.read_trace(tmp_path / "bridge.csv")
    finite = np.isfinite(tr["depth_m"])
    assert np.all(tr["depth_m"][finite] < 2.0), "the rogue's depth reached the controller"
    fs = tr["failsafe"]
    enter = _first(fs, lambda a: a != 0)
    assert enter is not None, "no failsafe while two nodes sent depth"
    assert not np.isfinite(tr["depth_m"][enter])           # the sample in hand was dropped
    assert fs[-1] == 0, "the failsafe never cleared after the rogue left"
    log = procs.log("bridge")
    assert "two senders on DEPTH" in log and "one sender on DEPTH again" in log
    assert "ballast by CAN" in log                         # the start line names the actuator bus
    c = daemon_counters(log)
    assert c["bad_two_senders"] > 0
    refused = [int(x) for x in re.findall(r"frames refused (\d+)", log)]
    assert refused and max(refused) >= c["bad_two_senders"]


def _rms(tr, t0, t1):
    t = tr["t_s"] - tr["t_s"][0]
    e = (tr["depth_m"] - tr["setpoint_m"])[(t >= t0) & (t < t1)]
    return float(np.sqrt(np.mean(e ** 2)))


@pytest.mark.timing
def test_paper_neutral_over_can_matches_the_offline_figures(tmp_path):
    """Over the CAN hub at speedup 20 (as over MAVLink), against the offline run of the same scenario.

    Bounds: the ramp's RMS error (100-200 s) within 20 %, the maximum error within
    15 %, the thruster impulse within 25 % (as over MAVLink).  After the ramp the
    vehicle coasts to rest wherever the thruster demand falls below half a PWM
    step (a 0.48 m dead zone), and where depends on a few ms of sampling jitter:
    the whole run's RMS may come out well under the offline run's, so it is held
    only to at most 20 % over it, and the final error to the dead zone.
    At 30x (3.3 ms a tick) the vehicle's physics, its hub and the daemon
    together can take a 2-core machine's whole time, and ticks and frames are
    lost; 20x leaves room.  One mission second is
    50 ms of wall time, so the depth timeout is 5 s here and the heartbeat's
    10 s (250 and 500 ms of wall time): this test is about the figures, the
    failsafe tests are elsewhere.
    """
    vp, cp = load_vehicle()
    port = harness.free_tcp_port()
    extra = {"mavlink": {"endpoint": ""}, "depth": {"source": "CAN", "timeout_s": 5.0},
             "failsafe": {"heartbeat_timeout_s": 10.0},
             "outputs": {"actuators": "can"}, "can": {"port": port}}
    trace, summary, (brc, vrc) = fly(tmp_path, "paper-neutral", speedup=20.0, quiet=True, extra_bridge=extra,
                                     vehicle_args=["--can", "--can-hub", str(port)])
    assert (brc, vrc) == (0, 0)
    assert summary["can"]["thruster_received"] > 2800
    live = live_figures(trace, summary, 0.1, vp.alpha2_n)
    offline = run(SCENARIOS["paper-neutral"], vp, cp)
    off = offline.figures
    assert len(trace["t_s"]) >= 0.95 * 3000 and np.all(trace["failsafe"] == 0)
    # 20 %, not the 10 % the MAVLink twin keeps: over CAN the live ramp's RMS sometimes comes
    # out more than 10 % under the offline one (the CAN depth's phase against the ticks), as it
    # did on main before the hostile-world work too; never over.
    assert _rms(trace, 100, 200) == pytest.approx(_rms(offline.trace, 100, 200), rel=0.20)
    assert live["rms_error_m"] <= 1.20 * off["rms_error_m"]
    assert abs(live["final_error_m"]) < 0.48
    assert live["max_abs_error_m"] == pytest.approx(off["max_abs_error_m"], rel=0.15)
    assert live["thruster_impulse_n_s"] == pytest.approx(off["thruster_impulse_n_s"], rel=0.25)


def test_depth_on_mavlink_and_commands_on_can(procs, tmp_path):
    port, uport = harness.free_tcp_port(), harness.free_udp_port()
    v = procs.vehicle(uport, "--initial-depth", "3", "--speedup", "10", "--can", "commands", "--can-hub", str(port))
    assert harness.wait_for(lambda: listening(port), 10), procs.log("vehicle")
    cfg = can_cfg(tmp_path, port, mavlink={"endpoint": f"udpout:127.0.0.1:{uport}"},
                  depth={"source": "SCALED_PRESSURE2"}, setpoint={"source": "fixed", "depth_m": 4.0})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "40")
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    tr = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))
    assert np.all(tr["failsafe"] == 0) and tr["depth_m"][0] == pytest.approx(3.0, abs=2e-3)
    assert np.abs(tr["depth_m"] - 4.0).min() < 0.2
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["can"]["thruster_received"] > 350 and s["can"].get("depth_sent", 0) == 0      # depth went on MAVLink
    # commands on CAN: no override, no relay or servo command, no arming over MAVLink (only the
    # depth stream asked for)
    assert s["counters"]["overrides_received"] == 0, s["counters"]
    assert s["applied"]["ballast_source"] == "can" and s["armed"] is False, s["applied"]
    c = daemon_counters(procs.log("bridge"))
    assert c.get("rx_depth", 0) == 0 and c["rx_status"] > 0


def test_depth_stream_stopping_on_can_enters_the_failsafe_and_recovers(procs, tmp_path):
    port = harness.free_tcp_port()
    # The window is in the vehicle's time: late enough for the daemon, started once the hub listens, to be flying.
    start_vehicle(procs, "--initial-depth", "5", "--speedup", "5", "--fault", "depth-dropout:20:25",
                  "--can", "--can-hub", str(port))
    assert harness.wait_for(lambda: listening(port), 10), procs.log("vehicle")
    cfg = can_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0}, failsafe={"recovery_s": 2.0})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "30")
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    tr = harness.read_trace(tmp_path / "bridge.csv")
    fs = tr["failsafe"]
    enter = _first(fs, lambda a: a == 3)
    assert enter is not None, "no failsafe during the dropout"
    assert tr["t_s"][enter] > 5.0                           # flying (not the start-up wait) when it came
    assert 1.0 < tr["sample_age_s"][enter] <= 1.0 + 0.25 and tr["sample_age_s"][enter - 1] <= 1.0
    seg = slice(enter, enter + 20)
    assert np.all(tr["pwm_cmd"][seg] == 0) and np.all(tr["ballast_cmd"][seg] == -1)
    leave = enter + _first(fs[enter:], lambda a: a == 0)
    assert 5.0 - 1.0 + 2.0 - 1.0 <= tr["t_s"][leave] - tr["t_s"][enter] <= 5.0 - 1.0 + 2.0 + 1.5
    assert np.all(fs[leave:] == 0)
    log = procs.log("bridge")
    assert "failsafe entered: depth_stale" in log
    assert "failsafe entered: heartbeat_lost" not in log            # the status frames kept coming


@pytest.mark.timing          # the outage and the reconnect backoffs are wall time; recovery judged in mission time
def test_hub_killed_and_restarted_daemon_and_vehicle_reconnect(procs, tmp_path):
    port = harness.free_tcp_port()
    hub = procs.start(["-m", "sim.cli", "can-hub", "--port", str(port)], "hub")
    assert harness.wait_for(lambda: listening(port), 10), procs.log("hub")
    # Retries at most every 0.5 s on both ends (the default backoff goes up to 5 s): the test stays short.
    cfg = can_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 5.0}, failsafe={"recovery_s": 1.0},
                  can={"reconnect_max_s": 0.5})
    v = start_vehicle(procs, "--initial-depth", "5", "--speedup", "5", "--can", "--can-config", str(cfg),
                      "--can-connect", f"127.0.0.1:{port}")
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "30")
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 10), procs.log("bridge")
    time.sleep(1.5)
    hub.send_signal(signal.SIGKILL)
    hub.wait(5)
    time.sleep(1.2)                                   # 6 s of mission time without a bus
    procs.start(["-m", "sim.cli", "can-hub", "--port", str(port)], "hub2")
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    log = procs.log("bridge")
    assert "lost (" in log and "reconnected after" in log
    assert "reconnected after" in procs.log("vehicle")
    tr = harness.read_trace(tmp_path / "bridge.csv")
    fs = tr["failsafe"]
    enter = _first(fs, lambda a: a != 0)
    assert enter is not None and fs[enter] == 3                  # depth stale: surface
    leave = enter + _first(fs[enter:], lambda a: a == 0)
    assert 3.0 <= tr["t_s"][leave] - tr["t_s"][enter] <= 12.0
    after = slice(leave, None)
    assert np.all(fs[after] == 0) and np.all(np.isfinite(tr["depth_m"][after]))
    assert tr["t_s"][-1] - tr["t_s"][leave] > 5.0                 # and it flew on for a while
    c = daemon_counters(log)
    assert c["reconnects"] >= 1 and c["bus_lost"] >= 1 and c["connected"]
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["counters"]["override_timeouts"] >= 1                # the vehicle went neutral meanwhile
    assert s["can"]["link"]["reconnects"] >= 1


def test_vehicle_checks_command_frames_and_neutralises_when_they_stop(procs, tmp_path):
    port = harness.free_tcp_port()
    v = start_vehicle(procs, "--initial-depth", "5", "--speedup", "5", "--can", "--can-hub", str(port))
    assert harness.wait_for(lambda: listening(port), 10), procs.log("vehicle")
    cmap = CanMap.from_config(validate({"can": {}}, (CAN,), "t")["can"], "t: [can] ")
    db = cmap.db
    enc = Encoder()
    bus = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port, tcp_tune=True)
    try:
        time.sleep(0.1)
        thr = cmap.get("thruster")
        for _ in range(10):
            bus.send(enc.message(thr, {"Bow": 60, "Stern": 20}))
            time.sleep(0.05)
        rep = enc.message(thr, {"Bow": -100, "Stern": -100})
        bus.send(rep)
        bus.send(rep)                                         # a repeated counter: refused
        bus.send(can.Message(arbitration_id=0x101, data=[1, 2], is_extended_id=False))     # wrong DLC
        status = []
        end = time.monotonic() + 2.5                          # 12 s of simulated time, over the 3 s timeout
        while time.monotonic() < end:
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id == 0x120:
                status.append((time.monotonic(), db.decode_message(0x120, m.data, decode_choices=False)))
    finally:
        bus.shutdown()
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 5) == 0
    seq = [(d["Bow"], d["Stern"], d["TimedOut"]) for _, d in status]
    # per jet as commanded, then the last command (the refused ones changed nothing), then neutral
    assert seq.index((60, 20, 0)) < seq.index((-100, -100, 0)) < seq.index((0, 0, 1))
    assert seq[-1] == (0, 0, 1) and (1, 2, 0) not in seq
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["can"]["bad_counter_repeat"] == 1 and s["can"]["bad_dlc"] == 1 and s["can"]["thruster_received"] == 11
    assert s["counters"]["override_timeouts"] == 1
    tr = harness.read_trace(tmp_path / "vehicle.csv")
    assert 40 in tr["pwm_cmd"] and -100 in tr["pwm_cmd"]       # the mean of the jets drove the plant


def _run(module, *args, timeout=20):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout)
    return r, time.monotonic() - t0


def test_bad_can_config_gives_one_line_errors(tmp_path):
    port = harness.free_tcp_port()
    f = can_cfg(tmp_path, port, "iface.toml", can={"interface": "nope"})
    r, _ = _run("bridge.cli", "run", "--config", str(f))
    assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1 and "'nope' does not exist" in r.stderr
    f = can_cfg(tmp_path, port, "hub.toml", can={"open_timeout_s": 0.5})
    r, took = _run("bridge.cli", "run", "--config", str(f))
    assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"127.0.0.1:{port} is unreachable: connection refused" in r.stderr and took < 8
    r, _ = _run("bridge.cli", "check", "--config", str(f))
    assert r.returncode == 3 and "unreachable" in r.stderr
    f = can_cfg(tmp_path, port, "sig.toml", can={"thruster_signals": ["Bow", "Aft"]})
    r, _ = _run("bridge.cli", "run", "--config", str(f))
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and str(f) in err[0] and "'Aft'" in err[0] and "Stern" in err[0]


def test_bad_can_options_of_the_vehicle(tmp_path):
    port = harness.free_tcp_port()
    f = can_cfg(tmp_path, port, "hub.toml", can={"open_timeout_s": 0.5})
    r, _ = _run("sim.cli", "vehicle", "--can", "bogus")
    assert r.returncode == 2 and "bad --can" in r.stderr
    r, _ = _run("sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{harness.free_udp_port()}", "--lockstep", "10",
                "--can")
    assert r.returncode == 2 and "lockstep" in r.stderr
    r, took = _run("sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{harness.free_udp_port()}", "--can",
                   "--can-config", str(f))
    assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"127.0.0.1:{port} is unreachable" in r.stderr
    g = can_cfg(tmp_path, port, "sig.toml", can={"depth_signal": "Depht"})
    r, _ = _run("sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{harness.free_udp_port()}", "--can",
                "--can-config", str(g))
    assert r.returncode == 2 and "depth_signal = 'Depht'" in r.stderr
