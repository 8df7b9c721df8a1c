"""depth-sim vehicle: the simulated ArduSub, driven over real UDP on 127.0.0.1.

Most tests start the real process (``python -m sim.cli vehicle``) on a free port and
talk to it with a pymavlink client built by the shared codec, as the daemon would.
"""
from __future__ import annotations

import csv
import json
import math
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bridge import mavlink_link as ml
from sim.plant import HeavePlant, PlantState
from sim.vehicle_config import DEFAULT_VEHICLE_FILE, load_vehicle

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parent.parent
VP, _CP, SITL = load_vehicle(None, with_sitl=True)
M = ml.mavlink
SURF, RHO, G = SITL["surface_pressure_hpa"], VP.rho_kg_m3, VP.g_m_s2
CH = SITL["thruster_channels"][0]
SERVO = SITL["ballast_servo"]


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def depth_of(m) -> float:
    return ml.pressure_to_depth_m(m.press_abs, SURF, RHO, G)


def config_with(tmp_path: Path, **sitl) -> Path:
    """The default vehicle file with some [sitl] keys replaced."""
    text = DEFAULT_VEHICLE_FILE.read_text()
    head, sep, tail = text.partition("[sitl]")
    for k, v in sitl.items():
        tail, n = re.subn(rf"^{k} = .*$", f"{k} = {v}", tail, flags=re.M)
        assert n == 1, k
    p = tmp_path / "vehicle.toml"
    p.write_text(head + sep + tail)
    return p


class Vehicle:
    def __init__(self, tmp_path: Path, args, port: int | None = None, endpoint: str | None = None):
        self.port = port or free_udp_port()
        self.endpoint = endpoint or f"udpin:127.0.0.1:{self.port}"
        self.err_path = tmp_path / f"vehicle-{self.port}.err"
        self._err = open(self.err_path, "w")
        cmd = [sys.executable, "-m", "sim.cli", "vehicle", "--endpoint", self.endpoint, *map(str, args)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._err)

    def stop(self, sig=signal.SIGTERM, timeout: float = 5.0) -> int:
        self.proc.send_signal(sig)
        return self.proc.wait(timeout)

    def wait(self, timeout: float = 8.0) -> int:
        return self.proc.wait(timeout)

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text()

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(3)
        self._err.close()


@pytest.fixture
def vehicle(tmp_path):
    started: list[Vehicle] = []

    def start(*args, **kw) -> Vehicle:
        v = Vehicle(tmp_path, args, **kw)
        started.append(v)
        return v

    yield start
    for v in started:
        v.cleanup()


class Client:
    """The GCS side: udpout to the vehicle, sysid 255, companion component 191."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 191):
        self.conn = ml.connect(f"udpout:127.0.0.1:{port}", sysid, compid)
        self.msgs: list[tuple[float, object]] = []

    def close(self):
        self.conn.close()

    def heartbeat(self):
        self.conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                     M.MAV_STATE_ACTIVE)

    def poll(self, timeout: float) -> list:
        new = []
        r, _, _ = select.select([self.conn.port], [], [], max(0.0, timeout))
        if r:
            while (m := self.conn.recv_msg()) is not None:
                if m.get_type() != "BAD_DATA":
                    new.append(m)
                    self.msgs.append((time.monotonic(), m))
        return new

    def recv_for(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            out += self.poll(left)
        return out

    def wait_for(self, pred, timeout: float = 3.0):
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            for m in self.poll(min(left, 0.1)):
                if pred(m):
                    return m
        return None

    def seen(self, pred):
        """The latest message already received that satisfies pred, or None."""
        return next((m for _, m in reversed(self.msgs) if pred(m)), None)

    def hello(self, timeout: float = 8.0):
        """Send HEARTBEATs until the vehicle answers (it may still be starting)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.heartbeat()
            for m in self.poll(0.1):
                if m.get_srcSystem() == 1:
                    return m
        raise AssertionError("the vehicle never answered")

    def override(self, us: int, target: int = 1):
        self.conn.mav.rc_channels_override_send(target, 1, *ml.override_channels([CH], us))

    def command(self, cmd, p1=0.0, p2=0.0, target=1, comp=1, timeout=2.0):
        self.conn.mav.command_long_send(target, comp, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout)


@pytest.fixture
def client():
    made: list[Client] = []

    def make(port, **kw) -> Client:
        c = Client(port, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def of_type(msgs, t):
    return [m for m in msgs if m.get_type() == t]


# --- (1) telemetry ----------------------------------------------------------------

def test_heartbeat_and_depth_telemetry(vehicle, client):
    v = vehicle("--initial-depth", "3.5")
    c = client(v.port)
    c.hello()
    msgs = c.recv_for(2.0)
    hbs = [m for m in of_type(msgs, "HEARTBEAT") if m.get_srcSystem() == 1]
    assert 1 <= len(hbs) <= 3
    assert all(m.type == M.MAV_TYPE_SUBMARINE and m.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
               and m.get_srcComponent() == 1 for m in hbs)
    sp = of_type(msgs, "SCALED_PRESSURE2")
    assert 20 * 2.0 * 0.7 <= len(sp) <= 20 * 2.0 * 1.3, len(sp)
    for m in sp:
        assert abs(depth_of(m) - 3.5) < 1e-5
        assert m.temperature == 1500
    steps = {b.time_boot_ms - a.time_boot_ms for a, b in zip(sp, sp[1:])}
    assert steps == {50}, steps                           # 20 Hz of simulated time
    gp = of_type(msgs, "GLOBAL_POSITION_INT")
    assert abs(len(gp) - len(sp)) <= 1
    assert all(m.relative_alt == -3500 and m.vz == 0 and m.lat == 0 and m.lon == 0 for m in gp)
    assert {m.time_boot_ms for m in gp} & {m.time_boot_ms for m in sp}
    so = of_type(msgs, "SERVO_OUTPUT_RAW")
    assert so and all(getattr(m, f"servo{CH}_raw") == 1500 and m.port == 0 for m in so)
    assert all(getattr(m, f"servo{SERVO}_raw") == SITL["servo_stop_us"] for m in so)


# --- (2) RC override ------------------------------------------------------------

def test_rc_override_gcs_only_and_timeout(vehicle, client, tmp_path):
    summary = tmp_path / "s.json"
    v = vehicle("--speedup", "10", "--initial-depth", "5", "--json", summary)
    c = client(v.port)
    c.hello()
    # from sysid 42: ignored, the neutral vehicle stays put
    c.conn.mav.srcSystem = 42
    end = time.monotonic() + 0.4
    while time.monotonic() < end:
        c.override(1900)
        c.poll(0.03)
    c.conn.mav.srcSystem = 255
    msgs = c.recv_for(0.2)
    assert all(abs(depth_of(m) - 5.0) < 1e-5 for m in of_type(msgs, "SCALED_PRESSURE2"))
    assert all(getattr(m, f"servo{CH}_raw") == 1500 for m in of_type(msgs, "SERVO_OUTPUT_RAW"))
    # from the GCS: full down thrust
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        c.override(1900)
        c.poll(0.03)
    last_sim_us = of_type([m for _, m in c.msgs], "SERVO_OUTPUT_RAW")[-1].time_usec
    msgs = c.recv_for(0.05)
    sp = of_type([m for _, m in c.msgs], "SCALED_PRESSURE2")
    assert depth_of(sp[-1]) > 5.5
    assert of_type(msgs, "SERVO_OUTPUT_RAW")[-1].__dict__[f"servo{CH}_raw"] == 1900
    gp = of_type([m for _, m in c.msgs], "GLOBAL_POSITION_INT")[-1]
    assert gp.vz > 0 and abs(ml.relative_alt_to_depth_m(gp.relative_alt) - depth_of(sp[-1])) < 0.2
    # then silence: neutral after override_timeout_s (3 s simulated = 0.3 s wall)
    neutral = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW"
                         and getattr(m, f"servo{CH}_raw") == 1500, timeout=2.0)
    assert neutral is not None
    waited = (neutral.time_usec - last_sim_us) / 1e6
    assert SITL["override_timeout_s"] - 0.3 <= waited <= SITL["override_timeout_s"] + 0.6, waited
    assert v.stop() == 0
    s = json.loads(summary.read_text())
    assert s["counters"]["ignored"]["rc_override_wrong_sysid"] > 0
    assert s["counters"]["overrides_received"] > 0
    assert s["counters"]["override_timeouts"] == 1
    assert s["applied"]["pwm_cmd"] == 0
    assert "no RC override" in v.stderr()


# --- (3) commands ---------------------------------------------------------------------

def test_commands_acked(vehicle, client, tmp_path):
    summary = tmp_path / "s.json"
    v = vehicle("--json", summary)
    c = client(v.port)
    c.hello()
    A, D, U = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED

    ack = c.command(M.MAV_CMD_DO_SET_RELAY, SITL["valve_relay"], 1)
    assert ack.result == A and ack.target_system == 255 and ack.target_component == 191
    assert ack.get_srcSystem() == 1 and ack.get_srcComponent() == 1
    so = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW")
    assert getattr(so, f"servo{SERVO}_raw") == SITL["servo_inject_us"]        # valve open: inject

    assert c.command(M.MAV_CMD_DO_SET_RELAY, 7, 1).result == D
    assert c.command(M.MAV_CMD_DO_SET_RELAY, SITL["pump_relay"], 2).result == D
    assert c.command(M.MAV_CMD_NAV_TAKEOFF).result == U
    assert c.command(M.MAV_CMD_DO_SET_SERVO, SERVO, 1100).result == A
    so = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW")
    assert getattr(so, f"servo{SERVO}_raw") == 1100
    assert c.command(M.MAV_CMD_DO_SET_SERVO, 2, 1500).result == D
    # target_component 0 (broadcast) is addressed to it; another sysid is not
    assert c.command(M.MAV_CMD_DO_SET_RELAY, SITL["pump_relay"], 0, comp=0).result == A
    assert c.command(M.MAV_CMD_DO_SET_RELAY, SITL["valve_relay"], 0, target=7, timeout=0.4) is None
    # garbage and a frame with a broken CRC are counted, never fatal.  (A datagram ending in a
    # truncated frame header would also swallow the next datagram: pymavlink parses a stream.)
    frame = bytearray(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(c.conn.mav))
    frame[-1] ^= 0xFF
    c.conn.port.sendto(b"\x00garbage", ("127.0.0.1", v.port))
    c.conn.port.sendto(bytes(frame), ("127.0.0.1", v.port))
    assert c.command(M.MAV_CMD_NAV_TAKEOFF).result == U      # still answering
    assert v.proc.poll() is None

    assert v.stop() == 0
    s = json.loads(summary.read_text())
    cnt = s["counters"]
    assert (cnt["commands_accepted"], cnt["commands_denied"], cnt["commands_unsupported"]) == (3, 3, 2)
    assert cnt["commands_acked"] == 8
    assert cnt["bad_packets"] >= 2
    assert cnt["ignored"] == {"command_wrong_target": 1}
    # the last ballast command was the relay one: valve still on, pump off -> inject
    assert s["applied"]["ballast_source"] == "relay" and s["applied"]["ballast_cmd"] == 1


# --- (4) lockstep ----------------------------------------------------------------------

def test_lockstep_matches_offline_plant(vehicle, client, tmp_path):
    rate = 10.0
    summary, trace = tmp_path / "s.json", tmp_path / "t.csv"
    v = vehicle("--lockstep", rate, "--initial-depth", "2", "--net-buoyancy", "0.02",
                "--json", summary, "--trace", trace)
    c = client(v.port)
    c.hello()
    first = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2")
    assert first.time_boot_ms == 0 and abs(depth_of(first) - 2.0) < 1e-5
    # the initial sample repeats (every 0.2 s wall) until the first tick
    again = c.recv_for(0.5)
    assert of_type(again, "SCALED_PRESSURE2") and all(m.time_boot_ms == 0 for m in of_type(again, "SCALED_PRESSURE2"))

    pwms = [100] * 8 + [-60] * 8 + [0] * 6 + [40] * 8
    nsub = max(1, round(SITL["physics_rate_hz"] / rate))
    offline = HeavePlant(VP.with_(net_buoyancy_kg=0.02), PlantState(depth_m=2.0), substeps=1)
    ballast, depths = 0, []
    for k, pct in enumerate(pwms):
        if k == 8:
            assert c.command(M.MAV_CMD_DO_SET_RELAY, SITL["valve_relay"], 1).result == M.MAV_RESULT_ACCEPTED
            ballast = 1
        if k == 20:
            assert c.command(M.MAV_CMD_DO_SET_SERVO, SERVO, 1100).result == M.MAV_RESULT_ACCEPTED
            ballast = -1
        c.override(ml.pwm_pct_to_us(pct))
        want_ms = round((k + 1) * 1000 / rate)
        m = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms == want_ms)
        assert m is not None, f"no sample for tick {k + 1}"
        for _ in range(nsub):
            offline.advance(1.0 / rate / nsub, ballast, pct)
        depths.append(offline.state.depth_m)
        assert abs(depth_of(m) - offline.state.depth_m) < 2e-5, (k, depth_of(m), offline.state.depth_m)
        seen = {x.time_boot_ms for x in of_type([x for _, x in c.msgs], "SCALED_PRESSURE2")}
        assert max(seen) == want_ms                            # nothing ahead of the ticks
        is_gp = lambda g: g.get_type() == "GLOBAL_POSITION_INT" and g.time_boot_ms == want_ms  # noqa: E731
        gp = c.seen(is_gp) or c.wait_for(is_gp, 1.0)
        assert abs(gp.relative_alt - ml.depth_to_relative_alt_mm(offline.state.depth_m)) <= 1
    assert max(depths) - min(depths) > 0.05                    # the commands did move it
    seen = sorted({x.time_boot_ms for x in of_type([x for _, x in c.msgs], "SCALED_PRESSURE2")})
    assert seen == [round(i * 1000 / rate) for i in range(len(pwms) + 1)]

    # no tick for 0.5 s wall: the last sample is re-sent, time does not move
    later = of_type(c.recv_for(1.2), "SCALED_PRESSURE2")
    assert later and {m.time_boot_ms for m in later} == {seen[-1]}
    assert v.stop() == 0
    s = json.loads(summary.read_text())
    assert s["counters"]["command_ticks"] == len(pwms)
    assert s["final"]["depth_m"] == pytest.approx(offline.state.depth_m, abs=1e-9)
    assert s["final"]["t_s"] == pytest.approx(len(pwms) / rate)
    rows = list(csv.DictReader(trace.open()))
    assert len(rows) == len(pwms)
    assert [int(r["pwm_cmd"]) for r in rows] == pwms
    assert [int(r["ballast_cmd"]) for r in rows] == [0] * 8 + [1] * 12 + [-1] * 10


def test_lockstep_faults(vehicle, client):
    rate = 10.0
    v = vehicle("--lockstep", rate, "--initial-depth", "1",
                "--fault", "depth-nan:0.45:0.75", "--fault", "depth-stuck:1.15:1.45",
                "--fault", "depth-dropout:1.75:1.95")
    c = client(v.port)
    c.hello()
    for k in range(25):
        c.override(1900)
        want = round((k + 1) * 1e6 / rate)
        assert c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and m.time_usec == want) is not None
    c.recv_for(0.05)
    sp = {m.time_boot_ms: m for m in of_type([m for _, m in c.msgs], "SCALED_PRESSURE2")}
    nan_ms = sorted(ms for ms, m in sp.items() if math.isnan(m.press_abs))
    assert nan_ms == [500, 600, 700]
    assert depth_of(sp[1300]) == depth_of(sp[1200]) == depth_of(sp[1400])
    assert depth_of(sp[1500]) > depth_of(sp[1400]) > depth_of(sp[1100])
    assert 1800 not in sp and 1900 not in sp and 1700 in sp and 2000 in sp
    gp = {m.time_boot_ms: m for m in of_type([m for _, m in c.msgs], "GLOBAL_POSITION_INT")}
    assert gp[600].relative_alt < gp[400].relative_alt < 0       # depth-nan: only press_abs is NaN
    assert 1800 not in gp


# --- (5) faults in free-running ------------------------------------------------------

def test_depth_dropout_window(vehicle, client):
    v = vehicle("--fault", "depth-dropout:1:2", "--fault", "heartbeat-loss:0.5:2", "--initial-depth", "1")
    c = client(v.port)
    c.hello()
    assert c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms >= 2300, 6.0)
    got = [(w, m) for w, m in c.msgs]
    sp = [m.time_boot_ms for _, m in got if m.get_type() == "SCALED_PRESSURE2"]
    gp = [m.time_boot_ms for _, m in got if m.get_type() == "GLOBAL_POSITION_INT"]
    for ts in (sp, gp):
        assert not [t for t in ts if 1000 <= t < 2000]
        assert max(t for t in ts if t < 1000) >= 900
        assert min(t for t in ts if t >= 2000) <= 2100
    # the rest of the link goes on through the window
    servo = [m.time_usec for _, m in got if m.get_type() == "SERVO_OUTPUT_RAW"]
    assert [t for t in servo if 1_000_000 <= t < 2_000_000]
    # heartbeat-loss:0.5:2 -> the heartbeat of t = 1 s is not sent, the one of t = 2 s is
    hb_sim = []
    last_servo = None
    for _, m in got:
        if m.get_type() == "SERVO_OUTPUT_RAW":
            last_servo = m.time_usec / 1e6
        elif m.get_type() == "HEARTBEAT" and last_servo is not None:
            hb_sim.append(last_servo)
    assert not [t for t in hb_sim if 0.5 <= t < 2.0], hb_sim
    assert [t for t in hb_sim if t >= 2.0]
    assert v.proc.poll() is None


def test_sensor_delay_matches_trace(vehicle, client, tmp_path):
    cfg = config_with(tmp_path, delay_s=0.5)
    trace = tmp_path / "t.csv"
    v = vehicle("--config", cfg, "--speedup", "10", "--net-buoyancy", "-1", "--initial-depth", "1",
                "--trace", trace)
    c = client(v.port)
    c.hello()
    assert c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms >= 4000, 5.0)
    assert v.stop() == 0
    truth = {round(float(r["t_s"]) * 1000): float(r["depth_m"]) for r in csv.DictReader(trace.open())}
    sp = of_type([m for _, m in c.msgs], "SCALED_PRESSURE2")
    assert min(m.time_boot_ms for m in sp) >= 500          # nothing measured before t = 0 is sent earlier
    checked = 0
    for m in sp:
        if m.time_boot_ms - 500 in truth:
            assert abs(depth_of(m) - truth[m.time_boot_ms - 500]) < 2e-5
            checked += 1
    assert checked > 20
    assert truth[3400] - truth[0] > 0.1                    # sinking: a delay error would show


def test_sensor_noise_and_resolution(vehicle, client, tmp_path):
    cfg = config_with(tmp_path, noise_m=0.02, resolution_m=0.05, seed=7)
    v = vehicle("--config", cfg, "--speedup", "5", "--initial-depth", "3")
    c = client(v.port)
    c.hello()
    sp = of_type(c.recv_for(1.0), "SCALED_PRESSURE2")
    assert len(sp) > 50
    d = [depth_of(m) for m in sp]
    assert all(abs(x / 0.05 - round(x / 0.05)) < 1e-3 for x in d)
    assert len({round(x / 0.05) for x in d}) >= 2            # noise crosses steps
    assert abs(sum(d) / len(d) - 3.0) < 0.02


# --- (6) exit paths and errors --------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_exits_cleanly_with_outputs(vehicle, client, tmp_path, sig):
    summary, trace = tmp_path / "s.json", tmp_path / "t.csv"
    v = vehicle("--speedup", "2", "--initial-depth", "4", "--json", summary, "--trace", trace)
    c = client(v.port)
    c.hello()
    c.override(1600)
    c.recv_for(0.5)
    assert v.stop(sig) == 0
    s = json.loads(summary.read_text())
    assert s["exit_reason"] == sig.name and s["mode"] == "free-running"
    assert s["final"]["t_s"] > 0.5 and s["final"]["depth_m"] > 4.0
    assert s["applied"]["pwm_cmd"] == 25 and s["applied"]["thruster_us"] == 1600
    assert s["counters"]["overrides_received"] == 1
    rows = list(csv.DictReader(trace.open()))
    assert list(rows[0]) == ["t_s", "depth_m", "heave_m_s", "tank_kg", "pwm_cmd", "ballast_cmd"]
    assert len(rows) >= 50 and float(rows[0]["depth_m"]) == 4.0
    dts = {round(float(b["t_s"]) - float(a["t_s"]), 9) for a, b in zip(rows, rows[1:])}
    assert dts == {round(1 / SITL["physics_rate_hz"], 9)}


def test_duration_stops_with_outputs(vehicle, tmp_path):
    summary = tmp_path / "s.json"
    v = vehicle("--speedup", "20", "--duration", "4", "--json", summary)
    assert v.wait(8) == 0
    s = json.loads(summary.read_text())
    assert s["exit_reason"] == "duration" and s["final"]["t_s"] == pytest.approx(4.0)


def test_bad_endpoint_exit_3(vehicle):
    v = vehicle(endpoint="udpin:127.0.0.1:notaport")
    assert v.wait() == 3
    err = v.stderr().strip()
    assert err.startswith("depth-sim:") and "notaport" in err and len(err.splitlines()) == 1


def test_port_in_use_exit_3(vehicle):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        v = vehicle(port=s.getsockname()[1])
        assert v.wait() == 3
        err = v.stderr().strip()
        assert err.startswith("depth-sim:") and "already in use" in err and len(err.splitlines()) == 1
    finally:
        s.close()


@pytest.mark.parametrize("bad", ["depth-dropout:2:1", "bogus:1:2", "depth-nan:1", "depth-stuck:a:2",
                                 "heartbeat-loss:-1:2", "depth-nan:1:inf"])
def test_malformed_fault_is_usage_error(vehicle, bad):
    v = vehicle("--fault", bad)
    assert v.wait() == 2
    assert repr(bad) in v.stderr()


def test_bad_config_exit_2(vehicle, tmp_path):
    cfg = config_with(tmp_path, sensor_rate_hz=-5.0)
    v = vehicle("--config", cfg)
    assert v.wait() == 2
    assert "sensor_rate_hz" in v.stderr()


# --- the Python API, in a thread ----------------------------------------------------------

def test_api_in_thread_lockstep(client):
    from sim.vehicle import SimVehicle, VehicleOptions

    veh = SimVehicle(VP, SITL, VehicleOptions(endpoint=f"udpin:127.0.0.1:{free_udp_port()}", lockstep_hz=5.0,
                                              initial_depth_m=1.0))
    veh.open()
    out = []
    th = threading.Thread(target=lambda: out.append(veh.run()), daemon=True)
    th.start()
    try:
        c = client(veh.local_address[1])
        c.hello()
        c.override(1900)
        m = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms == 200)
        assert m is not None and depth_of(m) > 1.0
    finally:
        veh.stop()
        th.join(2.0)
    assert not th.is_alive()
    assert out[0]["counters"]["command_ticks"] == 1 and out[0]["exit_reason"] == "stopped"
