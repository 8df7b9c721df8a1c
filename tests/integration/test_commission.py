"""`depth-bridge commission` against the simulated ArduSub vehicle: real processes, MAVLink over UDP on 127.0.0.1.

Each test starts the daemon's commissioning manoeuvre and `depth-sim vehicle` with free ports, at a
speedup, with a short plan (the [commission] keys), and reads what the daemon wrote: its flight log
(.jsonl: ticks and events; .tlog: the MAVLink it sent), its trace and its last line.
"""
import json
import re
import signal

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.commission import Schedule, plan_from_config
from bridge.common.mavlink_codec import mavlink
from bridge.daemon_config import DaemonConfig
from sim import harness
from sim.vehicle_config import load_vehicle

pytestmark = pytest.mark.integration

T = 0.1
_T_S = re.compile(r"t_s=([0-9.]+)")

# Short phases, so a manoeuvre takes seconds of wall time at the speedup; the default band 2..10 m.
SHORT = {"quiet_s": 4.0, "step_pwm_pct": [20, 60], "step_s": 2.0, "step_rest_s": 6.0, "prbs_pwm_pct": [40],
         "prbs_order": 5, "prbs_bit_s": 0.5, "ballast_inject_s": 15.0, "ballast_hold_s": 8.0,
         "ballast_eject_s": 15.0, "hold_s": 8.0, "settle_dwell_s": 2.0, "max_interruptions": 10}


def config(tmp_path, port, **commission):
    return harness.write_config(tmp_path / "bridge.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                             log={"summary_period_s": 30.0}, commission={**SHORT, **commission},
                             failsafe={"startup_timeout_s": 60.0})


def commission(procs, cfg, speedup, *extra):
    tmp = procs.log_dir
    return procs.start(["-m", "bridge.cli", "commission", "--config", str(cfg), "--speedup", str(speedup),
                        "--log-dir", str(tmp / "flight"), "--trace", str(tmp / "bridge.csv"), *extra], "bridge")


def wait_exit(p, timeout_s):
    try:
        return p.wait(timeout_s)
    except Exception:
        return None


class Flight:
    """What one commissioning run wrote: its ticks, its commissioning events (with their mission time),
    the plan it flew."""

    def __init__(self, tmp_path, cfg):
        files = sorted((tmp_path / "flight").glob("flight-*.jsonl"))
        assert len(files) == 1, files
        recs = [json.loads(x) for x in files[0].read_text().splitlines()]
        self.ticks = [r for r in recs if r["type"] == "tick"]
        self.t = np.array([r["t_s"] for r in self.ticks])
        self.events = [r for r in recs if r["type"] == "event"]
        self.cm = [(e["kind"], e["text"], float(_T_S.search(e["text"]).group(1)))
                   for e in self.events if e["kind"].startswith("commission")]
        self.plan = plan_from_config(DaemonConfig(cfg))
        self.phases = {p.name: p for p in Schedule(self.plan).phases}
        self.tlog = sorted((tmp_path / "flight").glob("flight-*.tlog"))

    def flown(self):
        """(phase, start t_s, end t_s, outcome) of every phase flown, in order."""
        out, open_ = [], {}
        for kind, text, t in self.cm:
            if kind != "commission_phase":
                continue
            name, what = text.split()[1:3]
            if what == "start":
                open_[name] = t
            else:
                out.append((name, open_.pop(name), t, text.split("outcome=")[1]))
        return out

    def between(self, t0, t1):
        return [r for r, t in zip(self.ticks, self.t) if t0 - 1e-6 <= t < t1 - 1e-6]

    def sent(self, mtype):
        """The daemon's own messages of a type in its .tlog, in order."""
        log = mavutil.mavlink_connection(str(self.tlog[0]), dialect="ardupilotmega")
        out = []
        while True:
            m = log.recv_match(type=mtype, blocking=False)
            if m is None:
                return out
            if m.get_srcSystem() == 255 and m.get_srcComponent() == 191:
                out.append(m)


def test_the_manoeuvre_flies_every_phase_in_the_band_and_logs_it(procs, tmp_path):
    port = harness.free_udp_port()
    cfg = config(tmp_path, port)
    procs.vehicle(port, "--initial-depth", "6", "--speedup", "10")
    b = commission(procs, cfg, 10, "--plot", str(tmp_path / "flight.png"))
    assert wait_exit(b, 90) == 0, procs.log("bridge")
    f = Flight(tmp_path, cfg)
    # the last line: the outcome and where the logs are
    last = procs.log("bridge").strip().splitlines()[-1]
    assert last.startswith("depth-bridge commission: commissioning complete: 16 of 16 phases"), last
    for p in [*f.tlog, *(tmp_path / "flight").glob("*.jsonl"), tmp_path / "bridge.csv", tmp_path / "flight.png"]:
        assert str(p) in last
    assert (tmp_path / "flight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # every phase of the plan, started and ended, in the plan's order (a phase a loaded machine's
    # stale sample interrupted is flown again: the last time it ran to its end)
    flown = f.flown()
    done = [x for x in flown if x[3] == "done"]
    assert [x[0] for x in done] == list(f.phases)
    assert f.cm[-1][0] == "commission_end" and "commissioning complete" in f.cm[-1][1]
    # each open-loop phase commanded exactly its schedule, tick by tick, instead of the controller
    for name, t0, t1, _ in done:
        ph = f.phases[name]
        seg = f.between(t0, t1)
        n = ph.duration_s / T
        assert 0.9 * n <= len(seg) <= n + 1, (name, len(seg))        # a loaded machine may skip a tick
        for r in seg:
            if ph.kind == "hold":
                assert r["u_c_n"] is not None                     # the controller holds
                continue
            tau = round((r["t_s"] - t0) / T) * T + 1e-6
            assert (r["ballast_cmd"], r["pwm_cmd"]) == ph.command(tau), (name, r)
            assert r["u_c_n"] is None and r["failsafe"] is None
    # the vehicle stayed in the band from the first phase's start to the end
    start, end = done[0][1], done[-1][2]
    depth = np.array([r["depth_m"] for r in f.between(start, end) if r["depth_m"] is not None])
    assert len(depth) > 0.9 * (end - start) / T
    assert f.plan.depth_min_m <= depth.min() and depth.max() <= f.plan.depth_max_m
    assert depth.max() - depth.min() > 0.5                       # and it moved
    # the depth and the commands of every tick are in the log
    assert all(r["pwm_cmd"] % 10 == 0 and abs(r["pwm_cmd"]) <= 100 for r in f.ticks)
    assert {r["ballast_cmd"] for r in f.ticks} >= {-1, 0, 1}


def _runs(mask):
    """(start, length) of each run of True in a boolean array."""
    d = np.diff(np.concatenate(([0], np.asarray(mask, dtype=np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), (ends - starts).tolist()))


def test_a_depth_dropout_mid_manoeuvre_is_the_failsafe_and_no_thrust_is_commanded(procs, tmp_path):
    port = harness.free_udp_port()
    cfg = config(tmp_path, port, step_pwm_pct=[40])
    # the fault window is in the vehicle's time: the daemon is started first (see test_daemon_sitl)
    b = commission(procs, cfg, 5)
    procs.wait_running()
    procs.vehicle(port, "--initial-depth", "6", "--speedup", "5", "--fault", "depth-dropout:14:18")
    assert wait_exit(b, 90) == 0, procs.log("bridge")
    f = Flight(tmp_path, cfg)
    on = np.array([r["failsafe"] == "surface" for r in f.ticks])
    assert on.any(), "no failsafe during the dropout"
    # the failsafe's action, not the excitation's, on every failsafe tick: thrust neutral, ballast eject
    # (the default depth action)
    assert all(r["pwm_cmd"] == 0 and r["ballast_cmd"] == -1 for r, x in zip(f.ticks, on) if x)
    assert any("FAILSAFE depth_stale" in e["text"] for e in f.events)
    # the dropout (4 s, less the 1 s timeout, plus the 2 s recovery: the longest failsafe; a loaded
    # machine's late sample may add a short one) interrupted the phase in force on its first tick ...
    i0, n = max(_runs(on), key=lambda r: r[1])
    assert n * T >= 4.0, n
    t_fs = f.ticks[i0]["t_s"]
    inter = [(text, t) for kind, text, t in f.cm if kind == "commission_interrupted" and t == pytest.approx(t_fs)]
    assert len(inter) == 1 and "pre-empted" in inter[0][0], f.cm
    name = inter[0][0].split(" in phase ")[1].split(":")[0]
    flown = f.flown()
    k = next(j for j, x in enumerate(flown) if x[2] == pytest.approx(t_fs))
    assert flown[k][0] == name and flown[k][3] == "interrupted"
    # ... no open-loop command until it starts over, once the vehicle is settled again ...
    restart = flown[k + 1]
    assert restart[0] == name and restart[1] > f.ticks[i0 + n - 1]["t_s"]
    for r in f.between(t_fs, restart[1]):
        assert r["failsafe"] is not None or r["u_c_n"] is not None, r
    # ... and the manoeuvre went on to its end
    assert [x[0] for x in flown if x[3] == "done"] == list(f.phases)
    assert "commissioning complete" in procs.log("bridge").strip().splitlines()[-1]


def test_sigterm_mid_manoeuvre_leaves_neutral_and_releases_the_channels(procs, tmp_path):
    port = harness.free_udp_port()
    cfg = config(tmp_path, port, step_pwm_pct=[20], step_s=8.0)
    procs.vehicle(port, "--initial-depth", "6", "--speedup", "5")
    b = commission(procs, cfg, 5)
    assert procs.wait_log("bridge", "phase step_down_20 start", 60), procs.log("bridge")
    b.send_signal(signal.SIGTERM)
    assert wait_exit(b, 10) == 0, procs.log("bridge")
    f = Flight(tmp_path, cfg)
    flown = f.flown()
    assert flown[-1][0] == "step_down_20" and flown[-1][3] == "stopped"
    assert "commissioning incomplete: stopped (SIGTERM)" in f.cm[-1][1]
    last = procs.log("bridge").strip().splitlines()[-1]
    assert "commissioning incomplete: stopped (SIGTERM)" in last and str(f.tlog[0]) in last
    # on the wire (the .tlog holds what the daemon sent): the step (20 % down: below 1500 us on ArduSub's
    # channel 3), then neutral three times, then the channel released, as `run` does
    ch3 = [m.chan3_raw for m in f.sent("RC_CHANNELS_OVERRIDE")]
    assert 1420 in ch3 and ch3[-4:] == [1500, 1500, 1500, 0], ch3[-10:]
    relays = {}
    for m in f.sent("COMMAND_LONG"):
        if m.command == mavlink.MAV_CMD_DO_SET_RELAY:
            relays[int(m.param1)] = m.param2
    assert relays == {0: 0.0, 1: 0.0}                            # valve closed, pump off
    v = procs.procs[0]
    v.send_signal(signal.SIGTERM)
    assert wait_exit(v, 10) == 0
    applied = json.loads((tmp_path / "vehicle.json").read_text())["applied"]
    assert applied["pwm_cmd"] == 0 and applied["ballast_cmd"] == 0


def test_leaving_the_band_interrupts_and_the_controller_brings_the_vehicle_back(procs, tmp_path):
    """A step far too big for a narrow band: the vehicle leaves it, the excitation stops, the
    controller (not neutral: see bridge/commission.py) brings it back to the middle, and the
    excitation resumes past what would leave again (the rest of the 60 % steps) with the PRBS."""
    port = harness.free_udp_port()
    cfg = config(tmp_path, port, depth_min_m=4.0, depth_max_m=8.0, settle_tolerance_m=0.5, max_interruptions=3,
                 quiet_s=1.0, step_pwm_pct=[20, 60], step_s=3.0, step_rest_s=10.0, prbs_pwm_pct=[20], prbs_order=4,
                 ballast_inject_s=0.0, ballast_hold_s=0.0, ballast_eject_s=0.0, hold_s=5.0)
    procs.vehicle(port, "--initial-depth", "6", "--speedup", "5")
    b = commission(procs, cfg, 5)
    assert wait_exit(b, 90) == 0, procs.log("bridge")
    f = Flight(tmp_path, cfg)
    inter = [(text, t) for kind, text, t in f.cm if kind == "commission_interrupted"]
    band = [(text, t) for text, t in inter if "left the band 4..8 m" in text]
    assert len(band) == 1, inter
    flown = f.flown()
    k = next(j for j, x in enumerate(flown) if x[2] == band[0][1])
    left_in = flown[k][0]
    assert left_in.endswith("_60") and flown[k][3] == "interrupted"
    # no phase of the 60 % block after it; the excitation resumed with the PRBS once back at the middle
    assert not any(x[0].endswith("_60") for x in flown[k + 1:])
    assert flown[k + 1][0] == "prbs_20" and "resumes with phase prbs_20" in band[0][0]
    back = f.between(band[0][1], flown[k + 1][1])
    assert back and all(r["u_c_n"] is not None or r["failsafe"] is not None for r in back)   # no open loop
    settled = [r["depth_m"] for r in back[-15:]]
    assert all(abs(z - 6.0) <= 0.5 for z in settled), settled
    # the controller stopped the excursion sooner than neutral would have: the vehicle went less far past
    # the band than it would coast from its speed at the exit (M / beta times that speed)
    i = int(np.searchsorted(f.t, band[0][1]))
    z = np.array([np.nan if r["depth_m"] is None else r["depth_m"] for r in f.ticks])
    v_exit = (z[i] - z[i - 5]) / (5 * T)
    vp, _ = load_vehicle()
    coast_m = abs(v_exit) * (vp.mass_inertial_kg + vp.mass_added_kg) / vp.damping_n_s_m
    past = np.nanmax(z[i:] - 8.0) if v_exit > 0 else np.nanmax(4.0 - z[i:])
    assert abs(v_exit) > 0.3 and 0 < past < 0.8 * coast_m, (v_exit, past, coast_m)
    # the hold then flew, and the outcome names what was not flown
    assert flown[-1][0] == "hold" and flown[-1][3] == "done"
    assert "incomplete" in f.cm[-1][1] and f"skipped ({left_in}" in f.cm[-1][1]
    assert "commissioning incomplete" in procs.log("bridge").strip().splitlines()[-1]


def test_a_shore_hold_over_zenoh_stops_the_manoeuvre_to_neutral(procs, tmp_path, zs):
    """The operator's `hold` (authenticated, as tests/integration/test_zenoh_security.py sets it up)
    stops the excitation: neutral, the channels released, the daemon exits 0.  A shore setpoint
    meanwhile is refused: the manoeuvre owns the setpoint."""
    from tests.support.zenoh import CONFIG, SHORE_PW, daemon_config, loopback
    pv, pr, uport = harness.free_tcp_port(), harness.free_tcp_port(), harness.free_udp_port()
    text = (CONFIG / "zenoh-vehicle-commands.json5").read_text()
    text = text.replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{pv}")
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{pr}")
    (tmp_path / "zenoh-vehicle-commands.json5").write_text(text)
    (tmp_path / "zenoh-users.txt").write_text(f"shore:{SHORE_PW}\n")
    (tmp_path / "zenoh-users.txt").chmod(0o600)
    zs.router(pr)
    procs.vehicle(uport, "--initial-depth", "6", "--speedup", "5")
    cfg = daemon_config(tmp_path, uport, setpoint={"source": "zenoh", "depth_m": 6.0, "min_m": 0.0, "max_m": 20.0},
                        failsafe={"max_depth_m": 30.0, "startup_timeout_s": 60.0},
                        zenoh={"config_file": "zenoh-vehicle-commands.json5", "commands": True,
                               "mode": None, "connect": None, "listen": None},
                        commission={**SHORT, "step_pwm_pct": [20], "step_s": 8.0})
    b = commission(procs, cfg, 5)
    assert procs.wait_log("bridge", "phase step_down_20 start", 60), procs.log("bridge")
    s = zs.open(loopback("client", connect=[f"tcp/127.0.0.1:{pv}"], user="shore", password=SHORE_PW))

    def ask(name, payload):
        replies = list(s.get(f"auv/auv1/depth/cmd/{name}", payload=payload, timeout=5))
        assert len(replies) == 1, (name, payload)
        r = replies[0]
        ok = r.ok is not None
        return ok, json.loads((r.ok if ok else r.err).payload.to_string())

    ok, doc = ask("setpoint", '{"depth_m": 4}')
    assert not doc["accepted"] and "a commissioning manoeuvre is flying" in doc["reason"], doc
    ok, doc = ask("hold", "")
    assert ok and doc["accepted"] and "commissioning stopped" in doc["reason"], doc
    assert wait_exit(b, 15) == 0, procs.log("bridge")
    f = Flight(tmp_path, cfg)
    assert f.flown()[-1][3] == "stopped"
    assert "commissioning incomplete: stopped (shore hold from zenoh)" in f.cm[-1][1]
    ch3 = [m.chan3_raw for m in f.sent("RC_CHANNELS_OVERRIDE")]
    assert 1420 in ch3 and ch3[-4:] == [1500, 1500, 1500, 0], ch3[-10:]
    assert "commissioning incomplete: stopped (shore hold from zenoh)" in procs.log("bridge").strip().splitlines()[-1]
