"""systemd's notify protocol: the messages, the socket address, the watchdog gate; and the daemon
under a real NOTIFY_SOCKET against the simulated vehicle (READY, WATCHDOG, STATUS, STOPPING)."""
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.sd_notify import (STATUS_MIN_S, Notifier, Supervision, WatchdogGate, format_message, socket_address,
                              status_line, watchdog_period_s)
from sim import sitl

ROOT = Path(__file__).resolve().parent.parent


# -- the messages ---------------------------------------------------------------------------
def test_a_message_is_one_line_per_field_in_order():
    assert format_message(READY=1) == b"READY=1"
    assert format_message(STOPPING=1, STATUS="stopping") == b"STOPPING=1\nSTATUS=stopping"
    assert format_message(STATUS="déjà 3.00 m") == "STATUS=déjà 3.00 m".encode()


def test_a_newline_in_a_value_cannot_forge_another_assignment():
    assert format_message(STATUS="a\nREADY=1\rb") == b"STATUS=a READY=1 b"


@pytest.mark.parametrize("key", ["ready", "READY=1", "A B", ""])
def test_a_key_that_is_not_a_notify_variable_is_refused(key):
    with pytest.raises(ValueError):
        format_message(**{key: 1})


def test_the_status_line_names_the_failsafe_its_causes_the_depth_and_the_setpoint():
    assert status_line(None, [], 4.987, 5.0) == "failsafe none | depth 4.99 m | setpoint 5.00 m"
    assert status_line("surface", ["depth_stale", "heartbeat_lost"], 4.9, 5.0) == \
        "failsafe surface (depth_stale, heartbeat_lost) | depth 4.90 m | setpoint 5.00 m"
    assert status_line("hold", ["vehicle_disarmed"], None, math.nan) == \
        "failsafe hold (vehicle_disarmed) | depth none | setpoint none"


# -- the environment --------------------------------------------------------------------------
@pytest.mark.parametrize("value, address", [
    ("/run/systemd/notify", "/run/systemd/notify"),
    ("@/org/freedesktop/systemd1/notify", "\0/org/freedesktop/systemd1/notify"),
    ("", None), (None, None), ("vsock:2:1234", None), ("relative/path", None)])
def test_the_socket_address_of_each_notify_socket_form(value, address):
    assert socket_address(value) == address


@pytest.mark.parametrize("env, period_s", [
    ({"WATCHDOG_USEC": "5000000"}, 5.0),                              # no WATCHDOG_PID: this process
    ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "4242"}, 0.5),
    ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "4243"}, None),      # another process's (a parent's)
    ({"WATCHDOG_USEC": "0"}, None), ({"WATCHDOG_USEC": "-1"}, None), ({"WATCHDOG_USEC": "5s"}, None),
    ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "x"}, None), ({}, None)])
def test_the_watchdog_period_applies_to_the_process_watchdog_pid_names(env, period_s):
    assert watchdog_period_s(env, 4242) == period_s


def test_without_notify_socket_nothing_is_built():
    assert Supervision.from_env({}) is None
    assert Supervision.from_env({"WATCHDOG_USEC": "500000"}) is None
    assert Supervision.from_env({"NOTIFY_SOCKET": ""}) is None


def test_an_abstract_socket_receives_the_messages():
    name = f"depth-bridge-test-{os.getpid()}-{time.monotonic_ns()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as rx:
        rx.bind("\0" + name)
        rx.settimeout(5.0)
        sd = Supervision.from_env({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000"}, pid=os.getpid())
        assert sd is not None and sd.watchdog.interval_s == 0.5
        sd.after_tick(1, True, lambda: "failsafe none | depth 1.00 m | setpoint 3.00 m")
        got = [rx.recv(4096) for _ in range(3)]
        sd.close()
    assert got == [b"READY=1", b"WATCHDOG=1", b"STATUS=failsafe none | depth 1.00 m | setpoint 3.00 m"]


def test_a_send_never_raises_and_never_waits(tmp_path):
    n = Notifier(str(tmp_path / "nobody-listens"))
    assert n.send(READY=1) is False and n.failed == 1
    n.close()
    path = str(tmp_path / "full")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as rx:
        rx.bind(path)                          # never read: its queue fills
        n = Notifier(path)
        t0 = time.monotonic()
        results = [n.send(WATCHDOG=1) for _ in range(2000)]
        took_s = time.monotonic() - t0
        n.close()
    assert not all(results) and n.failed == results.count(False) and n.sent == results.count(True)
    assert took_s < 5.0                        # a blocking send would hang on the first full queue


# -- the watchdog gate and the loop's side ------------------------------------------------------
def test_the_ping_gate_passes_only_when_the_tick_count_advanced_since_the_last_ping():
    g = WatchdogGate(1.0)
    assert g.interval_s == 0.5
    assert g.passes(1, 0.0)
    assert not g.passes(1, 10.0)               # no tick since the last ping: a stalled loop, however long
    assert not g.passes(0, 10.0)
    assert g.passes(2, 10.0)
    assert not g.passes(3, 10.49)              # at most every half period
    assert g.passes(3, 10.5)


class FakeNotifier:
    def __init__(self):
        self.messages = []

    def send(self, **fields):
        self.messages.append(fields)
        return True

    def close(self):
        pass


def test_ready_once_after_the_first_tick_with_depth_and_status_at_most_once_a_second():
    clock = [0.0]
    n = FakeNotifier()
    sd = Supervision(n, 2.0, clock=lambda: clock[0])
    depth = [None]

    def status():
        return status_line(None, [], depth[0], 3.0)
    sent = []
    for k in range(1, 301):                    # 30 s of ticks at 10 Hz
        clock[0] = k * 0.1
        if k == 50:
            depth[0] = 1.0
        elif k > 50:
            depth[0] = 1.0 + 0.01 * (k - 50)   # a line that changes every tick
        sd.after_tick(k, k >= 50, status)
        sent += [(clock[0], m) for m in n.messages]
        n.messages.clear()
    ready = [t for t, m in sent if "READY" in m]
    assert ready == [pytest.approx(5.0)]
    # The status goes out when it changes, at most once a second although it changes every tick.
    st = [(t, m["STATUS"]) for t, m in sent if "STATUS" in m]
    assert st[0] == (pytest.approx(0.1), "failsafe none | depth none | setpoint 3.00 m")
    assert any(t == pytest.approx(5.0) and "depth 1.00 m" in s for t, s in st)
    after = [t for t, _ in st if t > 5.0]
    assert np.all(np.diff(after) >= STATUS_MIN_S - 1e-9) and len(after) >= 20
    # An unchanged line is not sent again.
    assert len([t for t, _ in st if t < 5.0]) == 1
    pings = [t for t, m in sent if "WATCHDOG" in m]
    assert np.all(np.diff(pings) >= 1.0 - 1e-9) and len(pings) >= 25


def test_stopping_tells_systemd_first_and_why():
    n = FakeNotifier()
    Supervision(n, None).stopping("SIGTERM")
    assert n.messages[0] == {"STOPPING": 1} and "SIGTERM" in n.messages[1]["STATUS"]


# -- the daemon under a real notify socket ---------------------------------------------------------
class Listener:
    """The service manager's end: a datagram socket bound in tmp, each message stamped on arrival."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.messages: list[tuple[float, str]] = []

    def pump(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            r, _, _ = select.select([self.sock], [], [], max(0.0, left))
            if r:
                self.messages.append((time.monotonic(), self.sock.recv(65536).decode()))
            elif left <= 0:
                return

    def wait(self, pred, timeout_s: float, since: int = 0):
        """The first message from index ``since`` on for which pred(text) holds, waiting up to timeout_s."""
        end = time.monotonic() + timeout_s
        i = since
        while True:
            while i < len(self.messages):
                if pred(self.messages[i][1]):
                    return i
                i += 1
            if time.monotonic() >= end:
                return None
            self.pump(0.05)

    def times(self, text: str, start: int = 0, end: int | None = None) -> list[float]:
        return [t for t, m in self.messages[start:end] if m == text]

    def close(self):
        self.sock.close()


def process_state(pid: int) -> str:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2]


@pytest.mark.integration
def test_the_daemon_notifies_systemd_ready_watchdog_status_stopping(tmp_path):
    sockdir = tmp_path if len(str(tmp_path)) < 80 else Path(tempfile.mkdtemp(prefix="sdn-"))
    listener = Listener(str(sockdir / "notify"))
    watchdog_s = 0.5
    port = sitl.free_udp_port()
    cfg = sitl.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                            setpoint={"source": "fixed", "depth_m": 3.0},
                            failsafe={"startup_timeout_s": 60.0, "recovery_s": 1.0},
                            log={"summary_period_s": 5.0})
    env = dict(os.environ, PYTHONUNBUFFERED="1", NOTIFY_SOCKET=str(sockdir / "notify"),
               WATCHDOG_USEC=str(int(watchdog_s * 1e6)))
    env.pop("WATCHDOG_PID", None)
    # As systemd gives it: WATCHDOG_PID names the daemon's own pid (the shell's, kept by exec).
    log = open(tmp_path / "bridge.log", "w")
    bridge = subprocess.Popen(["/bin/sh", "-c", 'WATCHDOG_PID=$$; export WATCHDOG_PID; exec "$0" "$@"',
                               sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--speedup", "5",
                               "--trace", str(tmp_path / "bridge.csv")],
                              env=env, cwd=str(ROOT), stdout=log, stderr=subprocess.STDOUT)
    vehicle = None
    try:
        # The loop ticks with no vehicle yet: it pings and says so, but it is not ready.
        first_ping = listener.wait(lambda m: m == "WATCHDOG=1", 60.0)
        assert first_ping is not None, (tmp_path / "bridge.log").read_text()
        first_status = listener.wait(lambda m: m.startswith("STATUS="), 10.0)
        assert first_status is not None and "depth none" in listener.messages[first_status][1]
        listener.pump(0.0)
        assert not listener.times("READY=1")

        # The vehicle, with a depth dropout over [15, 25) s of its time (3 to 5 s of wall time at 5x).
        t_vehicle = time.monotonic()
        vehicle = sitl.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}",
                              "--initial-depth", "2", "--speedup", "5", "--fault", "depth-dropout:15:25"],
                             log_path=tmp_path / "vehicle.log")
        i_ready = listener.wait(lambda m: m == "READY=1", 60.0)
        assert i_ready is not None, (tmp_path / "bridge.log").read_text()[-3000:]
        t_ready = listener.messages[i_ready][0]
        assert t_ready > t_vehicle and listener.times("READY=1") == [t_ready]

        # The dropout shows in STATUS, and so does its end.
        i_stale = listener.wait(lambda m: m.startswith("STATUS=") and "depth_stale" in m, 60.0, since=i_ready)
        assert i_stale is not None, [m for _, m in listener.messages if m.startswith("STATUS=")]
        assert "failsafe surface (" in listener.messages[i_stale][1]
        i_clear = listener.wait(lambda m: m.startswith("STATUS=") and "depth_stale" not in m, 60.0, since=i_stale)
        assert i_clear is not None, [m for _, m in listener.messages if m.startswith("STATUS=")]

        # Pings at about the requested rate: never more often than every half period, and
        # typically well inside the period.
        pings = listener.times("WATCHDOG=1", i_ready, i_clear)
        span_s = pings[-1] - pings[0]
        assert len(pings) >= 4 and len(pings) - 1 <= span_s / (watchdog_s / 2) + 1
        assert watchdog_s / 2 * 0.9 <= float(np.median(np.diff(pings))) < watchdog_s
        statuses = [t for t, m in listener.messages if m.startswith("STATUS=")]
        assert np.all(np.diff(statuses) >= STATUS_MIN_S * 0.9)

        # A stalled loop stops pinging: stopped for four watchdog periods, not one ping.
        os.kill(bridge.pid, signal.SIGSTOP)
        assert sitl.wait_for(lambda: process_state(bridge.pid) == "T", 10.0)
        listener.pump(0.0)                       # what was sent before the stop is already queued
        mark = len(listener.messages)
        listener.pump(4 * watchdog_s)
        assert listener.times("WATCHDOG=1", mark) == []
        os.kill(bridge.pid, signal.SIGCONT)
        mark = len(listener.messages)
        assert listener.wait(lambda m: m == "WATCHDOG=1", 10.0, since=mark) is not None
        i = listener.wait(lambda m: m == "WATCHDOG=1", 10.0, since=len(listener.messages))
        assert i is not None                     # and goes on

        # SIGTERM: STOPPING=1, then neutral, exit 0.
        bridge.send_signal(signal.SIGTERM)
        mark = len(listener.messages)
        assert listener.wait(lambda m: m == "STOPPING=1", 15.0, since=mark) is not None
        assert bridge.wait(15.0) == 0
    finally:
        if bridge.poll() is None:
            os.kill(bridge.pid, signal.SIGCONT)
            bridge.kill()
            bridge.wait()
        log.close()
        if vehicle is not None:
            sitl.stop(vehicle)
        listener.close()
    out = (tmp_path / "bridge.log").read_text()
    assert "READY=1" in out and "watchdog 0.5 s" in out
    # READY=1 came after the first tick with a valid depth sample had sent its commands, and
    # the daemon had ticked without depth before it (it was not sent at start).
    tr = sitl.read_trace(tmp_path / "bridge.csv")
    good = np.flatnonzero(np.isfinite(tr["depth_m"]))
    assert good.size and good[0] > 0
    assert tr["tx_mono_s"][good[0]] <= t_ready
    assert tr["tx_mono_s"][0] < listener.messages[first_ping][0] + 1e-3
