"""systemd's notify protocol (bridge/sd_notify.py): the messages, the socket address, the watchdog gate,
the supervision's READY, STATUS and STOPPING. The daemon under a real NOTIFY_SOCKET is in
tests/integration/test_systemd.py."""
import math
import os
import socket
import time

import numpy as np
import pytest

from bridge.sd_notify import (STATUS_MIN_S, Notifier, Supervision, WatchdogGate, format_message, socket_address,
                              status_line, watchdog_period_s)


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
