"""depth-sim vehicle: the simulated ArduSub, driven over real UDP on 127.0.0.1.

Most tests start the real process (``python -m sim.cli vehicle``) on a free port and
talk to it with a pymavlink client (conftest's ``mav_client``), as the daemon would.
By default the vehicle behaves as a real ArduSub (boots disarmed, Sub's stream rates,
overrides held, the failsafes on; above 1500 us is up); the tests of the old, kinder
model turn it back on with [sitl] keys (OLD_MODEL).

The vehicle's simulated time is read from what it sends (SERVO_OUTPUT_RAW.time_usec,
time_boot_ms), so the timing checks hold whatever the machine's load.
"""
from __future__ import annotations

import csv
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bridge.common import ardusub as ap, mavlink_codec as ml
from sim.plant import HeavePlant, PlantState
from sim.vehicle_config import DEFAULT_VEHICLE_FILE, load_vehicle

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
VP, _CP, SITL = load_vehicle(None, with_sitl=True)
M = ml.mavlink
SURF, RHO, G = SITL["surface_pressure_hpa"], VP.rho_kg_m3, VP.g_m_s2
CH = SITL["thruster_channels"][0]
SERVO = SITL["ballast_servo"]
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
# The model before the simulator followed ArduSub: armed at boot, everything at the sensor
# rate, neutral when overrides stop, no failsafes, above 1500 us down.
OLD_MODEL = dict(armed_at_boot="true", stream_defaults='"sensor"', override_timeout_neutral="true",
                 fs_pilot_input=0, fs_gcs_enable=0, thrust_above_1500='"down"')


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def depth_of(m) -> float:
    return ml.pressure_to_depth_m(m.press_abs, SURF, RHO, G)


def us_down(pct: int) -> int:
    """The channel-3 override for a thrust of pct percent DOWN (ArduSub: above 1500 is up)."""
    return 1500 - 4 * pct


def config_with(tmp_path: Path, **sitl) -> Path:
    """The default vehicle file with some [sitl] keys replaced."""
    text = DEFAULT_VEHICLE_FILE.read_text()
    head, sep, tail = text.partition("[sitl]")
    for k, v in sitl.items():
        tail, n = re.subn(rf"^{k} = .*$", f"{k} = {v}", tail, flags=re.M)
        assert n == 1, k
    p = tmp_path / f"vehicle-{len(list(tmp_path.glob('vehicle*.toml')))}.toml"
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
    """The GCS side: udpout to the vehicle (sysid 255, companion component 191 by default)."""

    def __init__(self, conn):
        self.conn = conn
        self.msgs: list[tuple[float, object]] = []

    def heartbeat(self):
        self.conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                     M.MAV_STATE_ACTIVE)

    def poll(self, timeout: float) -> list:
        import select
        new = []
        r, _, _ = select.select([self.conn.port], [], [], max(0.0, timeout))
        if r:
            while (m := self.conn.recv_msg()) is not None:
                if m.get_type() != "BAD_DATA":
                    new.append(m)
                    self.msgs.append((time.monotonic(), m))
        return new

    def recv_for(self, seconds: float, keepalive=None, every: float = 0.1) -> list:
        """Receive for a while; keepalive() (e.g. an override) is called every `every` s."""
        out, end, nxt = [], time.monotonic() + seconds, 0.0
        while (left := end - time.monotonic()) > 0:
            if keepalive is not None and time.monotonic() >= nxt:
                keepalive()
                nxt = time.monotonic() + every
            out += self.poll(min(left, 0.05))
        return out

    def wait_for(self, pred, timeout: float = 3.0, keepalive=None, every: float = 0.1):
        end, nxt = time.monotonic() + timeout, 0.0
        while (left := end - time.monotonic()) > 0:
            if keepalive is not None and time.monotonic() >= nxt:
                keepalive()
                nxt = time.monotonic() + every
            for m in self.poll(min(left, 0.05)):
                if pred(m):
                    return m
        return None

    def seen(self, pred):
        """The latest message already received that satisfies pred, or None."""
        return next((m for _, m in reversed(self.msgs) if pred(m)), None)

    def all(self, kind: str) -> list:
        return [m for _, m in self.msgs if m.get_type() == kind]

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

    def arm(self, on: bool = True):
        ack = self.command(ARM, 1 if on else 0)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        return ack

    def set_mode(self, name: str):
        self.conn.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ap.mode_number(name))
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ap.SET_MODE_ACK_COMMAND)

    def interval(self, name: str, interval_us: float):
        ack = self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(M, f"MAVLINK_MSG_ID_{name}"), interval_us)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, (name, ack)

    def param_set(self, name: str, value: float, ptype=M.MAV_PARAM_TYPE_REAL32):
        self.conn.mav.param_set_send(1, 1, name.encode(), value, ptype)
        return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)

    def param_get(self, name: str):
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name)

    def text(self, text: str, timeout: float = 3.0, keepalive=None):
        return self.seen(lambda m: m.get_type() == "STATUSTEXT" and m.text == text) or self.wait_for(
            lambda m: m.get_type() == "STATUSTEXT" and m.text == text, timeout, keepalive)


@pytest.fixture
def client(mav_client):
    def make(port, sysid=255, compid=191) -> Client:
        return Client(mav_client(f"udpout:127.0.0.1:{port}", sysid, compid))
    return make


def of_type(msgs, t):
    return [m for m in msgs if m.get_type() == t]


def servo3(m) -> int:
    return getattr(m, f"servo{CH}_raw")


def rate_hz(msgs) -> float:
    """Messages per second of simulated time, from their stamps."""
    ts = sorted(m.time_boot_ms for m in msgs)
    return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1000.0)


# --- (1) boot: disarmed, neutral, Sub's telemetry -----------------------------------------------

def test_boots_disarmed_with_neutral_output_and_sub_telemetry(vehicle, client, tmp_path):
    v = vehicle("--initial-depth", "3.5", "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    msgs = c.recv_for(2.5, keepalive=lambda: c.override(1900), every=0.2)   # full thrust asked, disarmed
    hbs = [m for m in of_type(msgs, "HEARTBEAT") if m.get_srcSystem() == 1]
    assert 1 <= len(hbs) <= 4
    for m in hbs:
        assert (m.type, m.autopilot, m.get_srcComponent()) == (M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 1)
        assert not ap.is_armed(m.base_mode) and m.custom_mode == ap.SUB_MODES["MANUAL"]
        assert m.system_status == M.MAV_STATE_STANDBY
    sp = of_type(msgs, "SCALED_PRESSURE2")
    assert 3 <= len(sp) <= 7, len(sp)                                       # 2 Hz
    assert all(abs(depth_of(m) - 3.5) < 1e-5 and m.temperature == 1500 for m in sp)
    assert {b.time_boot_ms - a.time_boot_ms for a, b in zip(sp, sp[1:])} == {500}
    gp = of_type(msgs, "GLOBAL_POSITION_INT")
    assert 5 <= len(gp) <= 10, len(gp)                                      # 3 Hz
    assert all(m.relative_alt == -3500 and m.vz == 0 and m.lat == 0 and m.lon == 0 for m in gp)
    so = of_type(msgs, "SERVO_OUTPUT_RAW")
    assert so and all(servo3(m) == 1500 and m.port == 0 for m in so)       # neutral whatever the override
    assert all(getattr(m, f"servo{SERVO}_raw") == 0 for m in so)           # Disabled output, never set
    rc = of_type(msgs, "RC_CHANNELS")
    assert rc and rc[-1].chan3_raw == 1900                                 # the override is in force
    assert of_type(msgs, "SYS_STATUS") and of_type(msgs, "VFR_HUD") and of_type(msgs, "SCALED_PRESSURE")
    assert v.stop() == 0


def test_pilot_input_failsafe_reports_critical_even_disarmed(vehicle, client):
    v = vehicle("--speedup", "5")
    c = client(v.port)
    c.hello()
    assert c.text(ap.TEXT_LOST_MANUAL_CONTROL, 5.0) is not None
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert hb.system_status == M.MAV_STATE_CRITICAL and not ap.is_armed(hb.base_mode)
    assert c.seen(lambda m: m.get_type() == "STATUSTEXT" and m.text == ap.TEXT_DISARMING) is None


# --- (2) arming, modes, HEARTBEAT flags ---------------------------------------------------------

def test_arm_disarm_and_mode_acks_and_heartbeat_flags(vehicle, client, tmp_path):
    v = vehicle("--config", config_with(tmp_path, fs_pilot_input=0, fs_gcs_enable=0))
    c = client(v.port)
    c.hello()
    ack = c.arm()
    assert (ack.target_system, ack.target_component) == (255, 191)
    assert ack.get_srcSystem() == 1 and ack.get_srcComponent() == 1
    assert c.text(ap.TEXT_ARMING) is not None
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and ap.is_armed(m.base_mode))
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.custom_mode == ap.SUB_MODES["MANUAL"]
    ack = c.set_mode("ALT_HOLD")
    assert (ack.result, ack.target_system) == (M.MAV_RESULT_ACCEPTED, 255)
    assert c.seen(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == ap.SUB_MODES["ALT_HOLD"]) or \
        c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == ap.SUB_MODES["ALT_HOLD"])
    assert c.set_mode("POSHOLD").result == M.MAV_RESULT_FAILED
    assert c.text("Mode change failed: POSHOLD requires position") is not None
    ack = c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ap.SUB_MODES["MANUAL"])
    assert ack.result == M.MAV_RESULT_ACCEPTED
    c.arm(False)
    assert c.text(ap.TEXT_DISARMING) is not None
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not ap.is_armed(m.base_mode))
    assert hb.system_status == M.MAV_STATE_STANDBY and hb.custom_mode == ap.SUB_MODES["MANUAL"]
    assert v.stop() == 0


def test_prearm_failure_refuses_arming(vehicle, client, tmp_path):
    v = vehicle("--config", config_with(tmp_path, prearm_failure='"Hardware safety switch"'))
    c = client(v.port)
    c.hello()
    assert c.command(ARM, 1).result == M.MAV_RESULT_FAILED
    t = c.text("PreArm: Hardware safety switch")
    assert t is not None and t.severity == M.MAV_SEVERITY_CRITICAL
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT")
    assert not ap.is_armed(hb.base_mode)


# --- (3) streams ----------------------------------------------------------------------------------

def test_stream_defaults_raised_by_message_interval_and_reset_by_data_stream(vehicle, client, tmp_path):
    v = vehicle("--initial-depth", "2", "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    msgs = c.recv_for(3.0, keepalive=c.heartbeat, every=0.5)
    assert rate_hz(of_type(msgs, "SCALED_PRESSURE2")) == pytest.approx(2.0, rel=0.05)
    assert rate_hz(of_type(msgs, "GLOBAL_POSITION_INT")) == pytest.approx(3.0, rel=0.05)
    assert 4 <= len(of_type(msgs, "SCALED_PRESSURE2")) <= 8 and 7 <= len(of_type(msgs, "GLOBAL_POSITION_INT")) <= 11
    c.interval("SCALED_PRESSURE2", 50_000)                                # 20 Hz
    c.interval("GLOBAL_POSITION_INT", 100_000)                            # 10 Hz
    c.conn.mav.command_long_send(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_SCALED_PRESSURE2,
                                 0, 0, 0, 0, 0, 0)
    mi = c.wait_for(lambda m: m.get_type() == "MESSAGE_INTERVAL")
    assert (mi.message_id, mi.interval_us) == (M.MAVLINK_MSG_ID_SCALED_PRESSURE2, 50_000)
    msgs = c.recv_for(2.0, keepalive=c.heartbeat, every=0.5)
    sp, gp = of_type(msgs, "SCALED_PRESSURE2"), of_type(msgs, "GLOBAL_POSITION_INT")
    assert rate_hz(sp) == pytest.approx(20.0, rel=0.05) and 30 <= len(sp) <= 50
    assert rate_hz(gp) == pytest.approx(10.0, rel=0.05) and 15 <= len(gp) <= 25
    # a GCS asks for the raw sensors group: SCALED_PRESSURE2 falls back to the group's rate
    c.conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_RAW_SENSORS, 2, 1)
    c.recv_for(0.6)
    msgs = c.recv_for(3.0, keepalive=c.heartbeat, every=0.5)
    assert rate_hz(of_type(msgs, "SCALED_PRESSURE2")) == pytest.approx(2.0, rel=0.05)
    assert rate_hz(of_type(msgs, "GLOBAL_POSITION_INT")) == pytest.approx(10.0, rel=0.05)   # another group
    assert c.param_get("SR0_RAW_SENS").param_value == 2
    assert v.stop() == 0


def test_stream_sends_the_newest_delayed_reading_stamped_at_send_time(vehicle, client, tmp_path):
    cfg = config_with(tmp_path, delay_s=0.5, fs_pilot_input=0)
    trace = tmp_path / "t.csv"
    v = vehicle("--config", cfg, "--speedup", "10", "--net-buoyancy", "-1", "--initial-depth", "1",
                "--trace", trace)
    c = client(v.port)
    c.hello()
    assert c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms >= 8000, 5.0)
    assert v.stop() == 0
    truth = {round(float(r["t_s"]) * 1000): float(r["depth_m"]) for r in csv.DictReader(trace.open())}
    sp = c.all("SCALED_PRESSURE2")
    assert min(m.time_boot_ms for m in sp) >= 500            # nothing before the first delivered reading
    for m in sp:                                             # sent at T: the sample of T - delay
        assert m.time_boot_ms % 500 == 0
        assert abs(depth_of(m) - truth[m.time_boot_ms - 500]) < 2e-5
    assert len(sp) >= 10 and truth[7000] - truth[0] > 0.5


# --- (4) overrides and the pilot-input failsafe -------------------------------------------------

@pytest.mark.timing                    # windows of a few hundred wall milliseconds: run alone
def test_override_held_after_rc_override_time(vehicle, client, tmp_path):
    v = vehicle("--speedup", "5", "--initial-depth", "5", "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    c.arm()
    c.interval("SERVO_OUTPUT_RAW", 100_000)
    m = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and servo3(m) == 1300, 3.0,
                   keepalive=lambda: c.override(1300), every=0.05)
    assert m is not None
    c.recv_for(0.3, keepalive=lambda: c.override(1300), every=0.05)
    last = c.all("SERVO_OUTPUT_RAW")[-1].time_usec
    # overrides stop, the GCS heartbeat goes on: 6 s later the value is still in force
    later = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and m.time_usec > last + 6e6, 5.0,
                       keepalive=c.heartbeat, every=0.2)
    assert later is not None and servo3(later) == 1300
    assert all(servo3(m) == 1300 for m in c.all("SERVO_OUTPUT_RAW") if m.time_usec > last)
    assert c.seen(lambda m: m.get_type() == "RC_CHANNELS").chan3_raw == 1300
    assert ap.is_armed(c.seen(lambda m: m.get_type() == "HEARTBEAT").base_mode)
    assert depth_of(c.all("SCALED_PRESSURE2")[-1]) > 5.5                # still pushing down
    assert "RC override expired" in v.stderr()


def test_pilot_input_failsafe_neutral_and_disarm(vehicle, client):
    v = vehicle("--speedup", "5", "--initial-depth", "5")
    c = client(v.port)
    c.hello()
    c.arm()
    c.interval("SERVO_OUTPUT_RAW", 50_000)
    assert c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and servo3(m) == 1300, 3.0,
                      keepalive=lambda: c.override(1300), every=0.05)
    c.recv_for(0.3, keepalive=lambda: c.override(1300), every=0.05)
    last = c.all("SERVO_OUTPUT_RAW")[-1].time_usec
    neutral = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and servo3(m) == 1500, 5.0,
                         keepalive=c.heartbeat, every=0.2)
    assert neutral is not None
    waited = (neutral.time_usec - last) / 1e6
    assert 3.0 - 0.3 <= waited <= 3.0 + 0.6, waited                      # FS_PILOT_TIMEOUT
    assert c.text(ap.TEXT_LOST_MANUAL_CONTROL) is not None and c.text(ap.TEXT_DISARMING) is not None
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert not ap.is_armed(hb.base_mode) and hb.system_status == M.MAV_STATE_CRITICAL


@pytest.mark.timing                    # windows of a few hundred wall milliseconds: run alone
def test_old_model_neutral_on_override_timeout(vehicle, client, tmp_path):
    """The old switches: armed at boot, sensor-rate streams, neutral after override_timeout_s."""
    summary = tmp_path / "s.json"
    v = vehicle("--speedup", "10", "--initial-depth", "5", "--json", summary,
                "--config", config_with(tmp_path, **OLD_MODEL))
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
    assert all(servo3(m) == 1500 for m in of_type(msgs, "SERVO_OUTPUT_RAW"))
    # from the GCS: full down thrust (in the old frame above 1500 is down)
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        c.override(1900)
        c.poll(0.03)
    last_sim_us = c.all("SERVO_OUTPUT_RAW")[-1].time_usec
    msgs = c.recv_for(0.05)
    sp = c.all("SCALED_PRESSURE2")
    assert depth_of(sp[-1]) > 5.5
    assert servo3(of_type(msgs, "SERVO_OUTPUT_RAW")[-1]) == 1900
    gp = c.all("GLOBAL_POSITION_INT")[-1]
    assert gp.vz > 0 and abs(ml.relative_alt_to_depth_m(gp.relative_alt) - depth_of(sp[-1])) < 0.2
    assert {b.time_boot_ms - a.time_boot_ms for a, b in zip(sp, sp[1:])} == {50}    # the sensor rate
    neutral = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and servo3(m) == 1500, timeout=2.0)
    assert neutral is not None
    waited = (neutral.time_usec - last_sim_us) / 1e6
    assert SITL["override_timeout_s"] - 0.3 <= waited <= SITL["override_timeout_s"] + 0.6, waited
    assert v.stop() == 0
    s = json.loads(summary.read_text())
    assert s["counters"]["ignored"]["rc_override_wrong_sysid"] > 0
    assert s["counters"]["overrides_received"] > 0 and s["counters"]["override_timeouts"] == 1
    assert s["applied"]["pwm_cmd"] == 0 and s["armed"] is True, v.stderr()[-3000:]
    assert "no RC override" in v.stderr()


# --- (5) the GCS failsafe -------------------------------------------------------------------------

def test_gcs_failsafe_disarms_and_warns(vehicle, client, tmp_path):
    summary = tmp_path / "s.json"
    v = vehicle("--speedup", "10", "--json", summary, "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    c.arm()
    c.interval("SERVO_OUTPUT_RAW", 100_000)
    c.recv_for(0.3, keepalive=c.heartbeat, every=0.01)
    last = c.all("SERVO_OUTPUT_RAW")[-1].time_usec                      # about the last GCS heartbeat
    assert c.text(ap.TEXT_DISARMING, 3.0) is not None                     # silence: FS_GCS_ENABLE 2
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert not ap.is_armed(hb.base_mode)
    i = next(k for k, (_, m) in enumerate(c.msgs) if m.get_type() == "STATUSTEXT" and m.text == ap.TEXT_DISARMING)
    disarmed_at = next(m.time_usec for _, m in c.msgs[i:] if m.get_type() == "SERVO_OUTPUT_RAW")
    assert 2.5 - 0.3 <= (disarmed_at - last) / 1e6 <= 2.5 + 1.0, (disarmed_at - last) / 1e6
    assert c.text(ap.gcs_failsafe_text(255), 8.0) is not None              # every 30 s of loss, from boot
    assert v.stop() == 0
    s = json.loads(summary.read_text())
    assert s["armed"] is False
    assert [e["action"] for e in s["autopilot"]["failsafe_events"] if e["failsafe"] == "gcs"] == ["disarm"]


def test_gcs_failsafe_depth_hold_set_by_parameter(vehicle, client, tmp_path):
    v = vehicle("--speedup", "10", "--initial-depth", "3", "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    pv = c.param_set(ap.PARAM_FS_GCS_ENABLE, ap.FS_GCS_HOLD, M.MAV_PARAM_TYPE_INT8)
    assert pv.param_value == 3 and pv.param_type == M.MAV_PARAM_TYPE_INT8
    c.arm()
    hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == ap.SUB_MODES["ALT_HOLD"], 5.0)
    assert hb is not None and ap.is_armed(hb.base_mode) and hb.system_status == M.MAV_STATE_CRITICAL


# --- (6) MANUAL_CONTROL ------------------------------------------------------------------------------

@pytest.mark.timing                    # windows of a few hundred wall milliseconds: run alone
def test_manual_control_rewrites_channel3(vehicle, client):
    v = vehicle()
    c = client(v.port)
    c.hello()
    c.interval("RC_CHANNELS", 50_000)
    joy = lambda: c.conn.mav.manual_control_send(1, 0, 0, 1000, 0, 0)     # noqa: E731  full up, gain 0.5
    assert c.wait_for(lambda m: m.get_type() == "RC_CHANNELS" and m.chan3_raw == 1700, 3.0, keepalive=joy)
    assert c.wait_for(lambda m: m.get_type() == "RC_CHANNELS" and m.chan3_raw == 1580, 3.0,
                      keepalive=lambda: c.override(1580))
    # a joystick and the companion at once, each at its own rate: channel 3 alternates between them
    # (RC_CHANNELS at 50 Hz, faster than the writers alternate, so no aliasing shows one value only)
    c.interval("RC_CHANNELS", 20_000)
    n = [0]

    def both():
        n[0] += 1
        joy() if n[0] % 2 else c.override(1580)
    seen = [m.chan3_raw for m in c.recv_for(1.5, keepalive=both, every=0.035) if m.get_type() == "RC_CHANNELS"]
    assert {1700, 1580} <= set(seen) and set(seen) <= {1700, 1580}, seen
    # MANUAL_CONTROL addressed to another vehicle changes nothing
    c.recv_for(0.3, keepalive=lambda: c.override(1540))
    c.recv_for(0.5, keepalive=lambda: c.conn.mav.manual_control_send(2, 0, 0, 0, 0, 0))
    assert c.all("RC_CHANNELS")[-1].chan3_raw == 1540
    assert v.stop() == 0


# --- (7) relays and servos ---------------------------------------------------------------------------

def test_commands_acked(vehicle, client, tmp_path):
    summary = tmp_path / "s.json"
    v = vehicle("--json", summary, "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    A, F, U = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED, M.MAV_RESULT_UNSUPPORTED

    ack = c.command(M.MAV_CMD_DO_SET_RELAY, SITL["valve_relay"], 1)          # disarmed: relays still work
    assert ack.result == A and ack.target_system == 255 and ack.target_component == 191
    assert c.command(M.MAV_CMD_DO_SET_RELAY, 7, 1).result == F               # no pin, no function
    assert c.command(M.MAV_CMD_DO_SET_RELAY, SITL["pump_relay"], 2).result == A    # toggle: pump on
    assert c.command(M.MAV_CMD_NAV_TAKEOFF).result == U
    assert c.command(M.MAV_CMD_DO_SET_SERVO, SERVO, 1100).result == A
    c.interval("SERVO_OUTPUT_RAW", 50_000)
    so = c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and getattr(m, f"servo{SERVO}_raw") == 1100)
    assert so is not None
    assert c.command(M.MAV_CMD_DO_SET_SERVO, CH, 1500).result == F           # the thruster output is in use
    assert c.text(f"ServoRelayEvent: Channel {CH} is already in use") is not None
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
    assert (cnt["commands_accepted"], cnt["commands_failed"], cnt["commands_unsupported"]) == (5, 2, 2)
    assert cnt["commands_acked"] == 9
    assert cnt["bad_packets"] >= 2
    assert cnt["ignored"] == {"command_wrong_target": 1}
    # the last ballast command was the relay one: valve still on, pump off -> inject
    assert s["applied"]["ballast_source"] == "relay" and s["applied"]["ballast_cmd"] == 1


def test_relay_failed_until_configured(vehicle, client, tmp_path):
    v = vehicle("--config", config_with(tmp_path, relays_configured="false", fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    inst = SITL["valve_relay"]
    assert c.command(M.MAV_CMD_DO_SET_RELAY, inst, 1).result == M.MAV_RESULT_FAILED
    assert c.param_get(ap.relay_param(inst, "FUNCTION")).param_value == 0
    assert c.param_set(ap.relay_param(inst, "PIN"), 55, M.MAV_PARAM_TYPE_INT16).param_value == 55
    assert c.command(M.MAV_CMD_DO_SET_RELAY, inst, 1).result == M.MAV_RESULT_FAILED   # 4.5+: FUNCTION too
    assert c.param_set(ap.relay_param(inst, "FUNCTION"), 1, M.MAV_PARAM_TYPE_INT8).param_value == 1
    assert c.command(M.MAV_CMD_DO_SET_RELAY, inst, 1).result == M.MAV_RESULT_ACCEPTED


# --- (8) depth-source faults -------------------------------------------------------------------------

def test_dry_baro_in_scaled_pressure2(vehicle, client, tmp_path):
    v = vehicle("--initial-depth", "4", "--config", config_with(tmp_path, sp2_dry_baro="true"))
    c = client(v.port)
    c.hello()
    sp = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2")
    gp = c.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT")
    assert abs(sp.press_abs - SURF) < 1.0 and abs(depth_of(sp)) < 0.01    # a dry baro: about 0 m
    assert gp.relative_alt == -4000                                        # the depth sensor is fine
    assert c.param_get(ap.PARAM_BARO_PRIMARY).param_value == 2
    assert c.param_get(ap.gnd_press_param(2)).param_value == pytest.approx(SURF * 100, rel=1e-6)


def test_no_depth_sensor_relative_alt_zero(vehicle, client, tmp_path):
    v = vehicle("--initial-depth", "4", "--config", config_with(tmp_path, no_depth_sensor="true"))
    c = client(v.port)
    c.hello()
    msgs = c.recv_for(1.5)
    assert all(m.relative_alt == 0 for m in of_type(msgs, "GLOBAL_POSITION_INT")) and of_type(msgs, "GLOBAL_POSITION_INT")
    assert not of_type(msgs, "SCALED_PRESSURE2")
    assert c.set_mode("ALT_HOLD").result == M.MAV_RESULT_FAILED
    assert c.text(ap.TEXT_DEPTH_SENSOR_MISSING) is not None


def test_home_reset_at_arming(vehicle, client, tmp_path):
    v = vehicle("--initial-depth", "4", "--config", config_with(tmp_path, home_reset_at_arming="true",
                                                                fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    assert c.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT").relative_alt == -4000
    c.arm()
    gp = c.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", keepalive=lambda: c.override(1500))
    assert abs(gp.relative_alt) <= 2 and gp.alt == -4000                   # home moved, MSL did not
    sp = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2")
    assert abs(depth_of(sp) - 4.0) < 1e-5                                 # the pressure says 4 m


# --- (9) ALT_HOLD ------------------------------------------------------------------------------------

def test_althold_climb_rate_dead_band(vehicle, client, tmp_path):
    """A heavy vehicle in ALT_HOLD holds its depth with channel 3 inside ArduSub's dead band
    (1500 +- THR_DZ x gain: 40 us) and climbs above it."""
    v = vehicle("--speedup", "5", "--initial-depth", "5", "--net-buoyancy", "-0.2",
                "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    c.interval("GLOBAL_POSITION_INT", 100_000)
    c.arm()
    assert c.set_mode("ALT_HOLD").result == M.MAV_RESULT_ACCEPTED
    start = c.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", keepalive=lambda: c.override(1530))
    band = c.recv_for(2.0, keepalive=lambda: c.override(1530), every=0.05)   # 10 s inside the band
    depths = [ml.relative_alt_to_depth_m(m.relative_alt) for m in of_type(band, "GLOBAL_POSITION_INT")]
    assert len(depths) > 50 and max(abs(d - 5.0) for d in depths) < 0.15, (min(depths), max(depths))
    assert start.time_boot_ms + 9000 < of_type(band, "GLOBAL_POSITION_INT")[-1].time_boot_ms
    climb = c.recv_for(1.0, keepalive=lambda: c.override(1600), every=0.05)  # 83 cm/s up asked
    assert ml.relative_alt_to_depth_m(of_type(climb, "GLOBAL_POSITION_INT")[-1].relative_alt) < 4.0
    assert v.stop() == 0


# --- (10) lockstep -----------------------------------------------------------------------------------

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
    c.arm()                                                    # before the first tick: time does not move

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
        c.override(us_down(pct))
        want_ms = round((k + 1) * 1000 / rate)
        m = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms == want_ms)
        assert m is not None, f"no sample for tick {k + 1}"
        for _ in range(nsub):
            offline.advance(1.0 / rate / nsub, ballast, pct)
        depths.append(offline.state.depth_m)
        assert abs(depth_of(m) - offline.state.depth_m) < 2e-5, (k, depth_of(m), offline.state.depth_m)
        seen = {x.time_boot_ms for x in c.all("SCALED_PRESSURE2")}
        assert max(seen) == want_ms                            # nothing ahead of the ticks
        is_gp = lambda g: g.get_type() == "GLOBAL_POSITION_INT" and g.time_boot_ms == want_ms  # noqa: E731
        gp = c.seen(is_gp) or c.wait_for(is_gp, 1.0)
        assert abs(gp.relative_alt - ml.depth_to_relative_alt_mm(offline.state.depth_m)) <= 1
    assert max(depths) - min(depths) > 0.05                    # the commands did move it
    seen = sorted({x.time_boot_ms for x in c.all("SCALED_PRESSURE2")})
    assert seen == [round(i * 1000 / rate) for i in range(len(pwms) + 1)]

    # no tick for 0.5 s wall: the last sample is re-sent, time does not move
    later = of_type(c.recv_for(1.2), "SCALED_PRESSURE2")
    assert later and {m.time_boot_ms for m in later} == {seen[-1]}
    assert v.stop() == 0
    s = json.loads(summary.read_text())
    assert s["counters"]["command_ticks"] == len(pwms) and s["armed"] is True
    assert s["final"]["depth_m"] == pytest.approx(offline.state.depth_m, abs=1e-9)
    assert s["final"]["t_s"] == pytest.approx(len(pwms) / rate)
    rows = list(csv.DictReader(trace.open()))
    assert len(rows) == len(pwms)
    assert [int(r["pwm_cmd"]) for r in rows] == pwms
    assert [int(r["ballast_cmd"]) for r in rows] == [0] * 8 + [1] * 12 + [-1] * 10


def test_lockstep_through_a_delayed_sensor(vehicle, client):
    """With a sensor delay, each tick's sample is the true depth delay_s before it (the initial
    depth until then), stamped at the tick: one new sample per tick, none repeated."""
    rate = 10.0
    v = vehicle("--lockstep", rate, "--initial-depth", "2", "--net-buoyancy", "0.02", "--sitl", "delay_s=0.2")
    c = client(v.port)
    c.hello()
    c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2")
    c.arm()
    nsub = max(1, round(SITL["physics_rate_hz"] / rate))
    offline = HeavePlant(VP.with_(net_buoyancy_kg=0.02), PlantState(depth_m=2.0), substeps=1)
    true = [2.0]
    for k in range(12):
        c.override(us_down(100))
        want_ms = round((k + 1) * 1000 / rate)
        m = c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms == want_ms)
        assert m is not None, f"no sample for tick {k + 1}"
        for _ in range(nsub):
            offline.advance(1.0 / rate / nsub, 0, 100)
        true.append(offline.state.depth_m)
        assert abs(depth_of(m) - true[max(0, k + 1 - 2)]) < 2e-5, (k, depth_of(m), true)
    assert true[-1] - true[0] > 0.05
    assert v.stop() == 0


def test_lockstep_faults(vehicle, client):
    rate = 10.0
    v = vehicle("--lockstep", rate, "--initial-depth", "1",
                "--fault", "depth-nan:0.45:0.75", "--fault", "depth-stuck:1.15:1.45",
                "--fault", "depth-dropout:1.75:1.95")
    c = client(v.port)
    c.hello()
    c.arm()
    for k in range(25):
        c.override(us_down(100))
        want = round((k + 1) * 1e6 / rate)
        assert c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and m.time_usec == want) is not None
    c.recv_for(0.05)
    sp = {m.time_boot_ms: m for m in c.all("SCALED_PRESSURE2")}
    nan_ms = sorted(ms for ms, m in sp.items() if math.isnan(m.press_abs))
    assert nan_ms == [500, 600, 700]
    assert depth_of(sp[1300]) == depth_of(sp[1200]) == depth_of(sp[1400])
    assert depth_of(sp[1500]) > depth_of(sp[1400]) > depth_of(sp[1100])
    assert 1800 not in sp and 1900 not in sp and 1700 in sp and 2000 in sp
    gp = {m.time_boot_ms: m for m in c.all("GLOBAL_POSITION_INT")}
    assert gp[600].relative_alt < gp[400].relative_alt < 0       # depth-nan: only press_abs is NaN
    assert 1800 not in gp


# --- (11) faults and the sensor in free-running ----------------------------------------------------

def test_depth_dropout_window(vehicle, client, tmp_path):
    v = vehicle("--fault", "depth-dropout:3:4", "--fault", "heartbeat-loss:2.5:4", "--initial-depth", "1",
                "--config", config_with(tmp_path, fs_pilot_input=0))
    c = client(v.port)
    c.hello()
    for name in ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW"):
        c.interval(name, 50_000)
    assert c.wait_for(lambda m: m.get_type() == "SERVO_OUTPUT_RAW").time_usec < 2.0e6   # raised in time
    assert c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms >= 4300, 8.0,
                      keepalive=c.heartbeat, every=0.5)
    got = list(c.msgs)
    sp = [m.time_boot_ms for _, m in got if m.get_type() == "SCALED_PRESSURE2"]
    gp = [m.time_boot_ms for _, m in got if m.get_type() == "GLOBAL_POSITION_INT"]
    for ts in (sp, gp):
        assert not [t for t in ts if 3000 <= t < 4000]
        assert max(t for t in ts if t < 3000) >= 2900
        assert min(t for t in ts if t >= 4000) <= 4100
    # the rest of the link goes on through the window
    servo = [m.time_usec for _, m in got if m.get_type() == "SERVO_OUTPUT_RAW"]
    assert [t for t in servo if 3_000_000 <= t < 4_000_000]
    # heartbeat-loss:2.5:4 -> the heartbeats of t = 3 s is not sent, the one of t = 4 s is
    hb_sim, last_servo = [], None
    for _, m in got:
        if m.get_type() == "SERVO_OUTPUT_RAW":
            last_servo = m.time_usec / 1e6
        elif m.get_type() == "HEARTBEAT" and last_servo is not None:
            hb_sim.append(last_servo)
    assert not [t for t in hb_sim if 2.5 <= t < 3.95], hb_sim
    assert [t for t in hb_sim if t >= 3.95]
    assert v.proc.poll() is None


def test_sensor_model_delay_matches_trace(vehicle, client, tmp_path):
    cfg = config_with(tmp_path, delay_s=0.5, stream_defaults='"sensor"', fs_pilot_input=0)
    trace = tmp_path / "t.csv"
    v = vehicle("--config", cfg, "--speedup", "10", "--net-buoyancy", "-1", "--initial-depth", "1",
                "--trace", trace)
    c = client(v.port)
    c.hello()
    assert c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms >= 4000, 5.0)
    assert v.stop() == 0
    truth = {round(float(r["t_s"]) * 1000): float(r["depth_m"]) for r in csv.DictReader(trace.open())}
    sp = c.all("SCALED_PRESSURE2")
    assert min(m.time_boot_ms for m in sp) >= 500          # nothing measured before t = 0 is sent earlier
    checked = 0
    for m in sp:
        if m.time_boot_ms - 500 in truth:
            assert abs(depth_of(m) - truth[m.time_boot_ms - 500]) < 2e-5
            checked += 1
    assert checked > 20
    assert truth[3400] - truth[0] > 0.1                    # sinking: a delay error would show


def test_sensor_noise_and_resolution(vehicle, client, tmp_path):
    cfg = config_with(tmp_path, noise_m=0.02, resolution_m=0.05, seed=7, stream_defaults='"sensor"')
    v = vehicle("--config", cfg, "--speedup", "5", "--initial-depth", "3")
    c = client(v.port)
    c.hello()
    sp = of_type(c.recv_for(1.0), "SCALED_PRESSURE2")
    assert len(sp) > 50
    d = [depth_of(m) for m in sp]
    assert all(abs(x / 0.05 - round(x / 0.05)) < 1e-3 for x in d)
    assert len({round(x / 0.05) for x in d}) >= 2            # noise crosses steps
    assert abs(sum(d) / len(d) - 3.0) < 0.02


# --- (12) exit paths and errors --------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_exits_cleanly_with_outputs(vehicle, client, tmp_path, sig):
    summary, trace = tmp_path / "s.json", tmp_path / "t.csv"
    v = vehicle("--speedup", "2", "--initial-depth", "4", "--json", summary, "--trace", trace)
    c = client(v.port)
    c.hello()
    c.arm()
    c.override(1400)                                          # 25 % down
    c.recv_for(0.5)
    assert v.stop(sig) == 0
    s = json.loads(summary.read_text())
    assert s["exit_reason"] == sig.name and s["mode"] == "free-running"
    assert s["final"]["t_s"] > 0.5 and s["final"]["depth_m"] > 4.0
    assert s["applied"]["pwm_cmd"] == 25 and s["applied"]["thruster_us"] == 1400
    assert s["counters"]["overrides_received"] == 1 and s["counters"]["arms"] == 1
    assert (s["armed"], s["flight_mode"]) == (True, "MANUAL")
    a = s["autopilot"]
    assert a["stream_intervals_s"]["SCALED_PRESSURE2"] == 0.5 and a["stream_intervals_s"]["HEARTBEAT"] == 1.0
    assert [t["text"] for t in a["statustexts"]] == [ap.TEXT_ARMING]
    assert a["failsafe_events"] == [] and a["counters"]["commands_accepted"] == 1
    rows = list(csv.DictReader(trace.open()))
    assert list(rows[0]) == ["t_s", "depth_m", "heave_m_s", "tank_kg", "pwm_cmd", "ballast_cmd"]
    assert len(rows) >= 50 and float(rows[0]["depth_m"]) == 4.0
    dts = {round(float(r1["t_s"]) - float(r0["t_s"]), 9) for r0, r1 in zip(rows, rows[1:])}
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

def _lockstep_in_thread(client, then):
    """A lockstep vehicle (5 Hz, at 1 m) run by the Python API in a thread: armed, one full-down
    override, its first tick's sample awaited; ``then(c, sample)`` runs before the vehicle stops.
    Returns the vehicle's summary."""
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
        c.arm()
        c.override(us_down(100))
        then(c, c.wait_for(lambda m: m.get_type() == "SCALED_PRESSURE2" and m.time_boot_ms == 200))
    finally:
        veh.stop()
        th.join(2.0)
    assert not th.is_alive()
    return out[0]


def test_api_in_thread_lockstep(client):
    def check(c, m):
        assert m is not None and depth_of(m) > 1.0
    s = _lockstep_in_thread(client, check)
    assert s["counters"]["command_ticks"] == 1 and s["exit_reason"] == "stopped" and s["armed"]


def test_summary_thrust_is_the_output_in_force_at_exit(client):
    """The summary's applied thrust is the output in force when the vehicle stops, though the plant
    has not stepped since it changed: here a disarm after the last lockstep tick (free-running, an
    override timeout fired by a depth reading between two physics steps does the same)."""

    def disarm(c, m):
        assert m is not None
        c.arm(False)
    s = _lockstep_in_thread(client, disarm)
    assert s["counters"]["command_ticks"] == 1 and not s["armed"]
    assert (s["applied"]["thruster_us"], s["applied"]["pwm_cmd"]) == (1500, 0), s["applied"]
