"""The daemon's CAN transport (bridge/transports/can.py) against a hub in this process.

The test plays the vehicle with python-can's socketcand client, so it sees
exactly what goes on the wire, and it calls ``service()`` as the loop does.
"""
import logging
import os
import time

import can
import pytest

from bridge.common.can_bus import CanLink, open_bus
from bridge.common.dbc import Encoder
from bridge.common.errors import CanBusError
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.transports import TickRecord
from sim import harness
from sim.can_hub import CanHub

pytestmark = pytest.mark.integration


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def make_cfg(tmp_path, port, name="can.toml", **over):
    over.setdefault("mavlink", {}).setdefault("endpoint", "")
    over.setdefault("depth", {}).setdefault("source", "CAN")
    over.setdefault("outputs", {}).setdefault("actuators", "can")
    over.setdefault("can", {}).update(port=port, reconnect_min_s=0.05, reconnect_max_s=0.2)
    return DaemonConfig(harness.write_config(tmp_path / name, **over))


@pytest.fixture
def rig(tmp_path, hub):
    """(transport, validator, clock, vehicle bus, encoder, cfg) with the transport started."""
    from bridge.transports.can import CanTransport
    cfg = make_cfg(tmp_path, hub.port)
    d = cfg["depth"]
    val = DepthValidator(d["min_m"], d["max_m"], d["max_rate_m_s"], d["timeout_s"])
    clock = FakeClock()
    tr = CanTransport(cfg, val, clock)
    tr.start()
    veh = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=hub.port, tcp_tune=True)
    time.sleep(0.12)
    yield tr, val, clock, veh, Encoder(), cfg
    veh.shutdown()
    tr.close()


def settle(tr, clock, n_expected=None, timeout_s=1.0):
    """Let frames arrive (the receive thread), then service() as the loop would."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        time.sleep(0.02)
        if n_expected is None or tr.link.counters.get("rx", 0) >= n_expected:
            break
    time.sleep(0.02)
    tr.service(clock.t)


def depth_frame(enc, cfg_map, z, status=0):
    return enc.message(cfg_map.get("depth"), {"Depth": z, "Status": status})


def test_good_depth_and_status_reach_the_validator(rig):
    tr, val, clock, veh, enc, cfg = rig
    for k in range(5):
        clock.t = 0.05 * k
        veh.send(depth_frame(enc, cfg.can_map, 3.0 + 0.01 * k))
        settle(tr, clock, k + 1)
    assert val.accepted == 5 and val.latest.depth_m == pytest.approx(3.04)
    assert tr.vehicle_heard_t is None
    clock.t = 0.3                                 # before the send: the receive thread stamps arrival
    veh.send(enc.message(cfg.can_map.get("status"), {"TankWater": 0.1, "Ballast": 1, "Bow": 10, "Stern": 10,
                                                   "TimedOut": 0}))
    settle(tr, clock, 6)
    assert tr.vehicle_heard_t == 0.3
    assert tr.last_status["TankWater"] == pytest.approx(0.1)
    c = tr.counters()
    assert c["rx_depth"] == 5 and c["rx_status"] == 1 and not any(k.startswith("bad_") for k in c)


def test_bad_frames_are_counted_by_reason_logged_at_a_bounded_rate_and_never_reach_the_validator(rig, caplog):
    tr, val, clock, veh, enc, cfg = rig
    m = cfg.can_map
    veh.send(depth_frame(enc, m, 5.0))                         # counter 0: good
    settle(tr, clock, 1)
    assert val.accepted == 1
    good = depth_frame(enc, m, 5.0)                            # counter 1
    bad = [
        can.Message(arbitration_id=0x555, data=[1], is_extended_id=False),           # unknown_id
        can.Message(arbitration_id=0x110, data=bytes(good.data), is_extended_id=True),  # unknown_id (extended)
        can.Message(arbitration_id=0x110, data=bytes(good.data)[:3], is_extended_id=False),  # dlc
        can.Message(arbitration_id=0x110, data=bytes([0xFF, 0xFF, 0xFF, 0x7F, 0x10]), is_extended_id=False),  # range
        enc.message(m.get("ballast"), {"Ballast": 1}),                                # foreign_sender
    ]
    with caplog.at_level(logging.WARNING, logger="depth-bridge"):
        for rep in range(3):                                   # three of each: counted thrice, logged once
            for b in bad:
                veh.send(b)
        clock.t = 0.1
        settle(tr, clock, 1 + 3 * len(bad))
        assert val.accepted == 1 and val.latest.depth_m == 5.0
        veh.send(good)                                         # counter 1: taken
        veh.send(good)                                         # repeated
        clock.t = 0.15
        settle(tr, clock, 2 + 3 * len(bad) + 1)
        assert val.accepted == 2
        frozen = depth_frame(enc, m, 5.01)                     # counter 2: taken ...
        veh.send(frozen)
        for _ in range(4):
            veh.send(frozen)                                   # ... then frozen: refused every time
        clock.t = 0.2
        settle(tr, clock, 3 + 3 * len(bad) + 5)
        assert val.accepted == 3 and val.latest.depth_m == pytest.approx(5.01)
    c = tr.counters()
    assert c["bad_unknown_id"] == 6 and c["bad_dlc"] == 3 and c["bad_range"] == 3 and c["bad_foreign_sender"] == 3
    assert c["bad_counter_repeat"] == 1 + 4
    msgs = [r.getMessage() for r in caplog.records if "ignored frame" in r.getMessage()]
    kinds = [x.split("(")[1].split(")")[0] for x in msgs]
    assert sorted(kinds) == sorted(set(kinds)) and {"unknown_id", "dlc", "range", "foreign_sender",
                                                    "counter_repeat"} <= set(kinds)


def test_counter_skip_counts_lost_frames_and_stale_frames_are_refused(rig):
    tr, val, clock, veh, enc, cfg = rig
    m = cfg.can_map
    frames = [depth_frame(enc, m, 4.0 + 0.001 * i) for i in range(8)]        # counters 0..7
    for i in (0, 1, 4):                                         # 2 and 3 lost
        veh.send(frames[i])
    settle(tr, clock, 3)
    assert val.accepted == 3 and val.latest.depth_m == pytest.approx(4.004)
    veh.send(frames[2])                                         # late: stale, refused
    veh.send(frames[5])
    clock.t = 0.1
    settle(tr, clock, 5)
    c = tr.counters()
    assert c["lost_depth"] == 2 and c["bad_counter_stale"] == 1
    assert val.accepted == 4 and val.latest.depth_m == pytest.approx(4.005)


def test_sensor_status_and_validator_rejections(rig):
    tr, val, clock, veh, enc, cfg = rig
    m = cfg.can_map
    veh.send(depth_frame(enc, m, 5.0, status=2))                # FAULT: never offered
    settle(tr, clock, 1)
    assert val.accepted == 0 and tr.counters()["bad_sensor_status"] == 1
    veh.send(depth_frame(enc, m, 5.0))
    clock.t = 0.1
    settle(tr, clock, 2)
    veh.send(depth_frame(enc, m, 50.0))                         # 45 m in 0.1 s: the validator's rate check
    clock.t = 0.2
    settle(tr, clock, 3)
    assert val.accepted == 1 and val.rejected["rate_of_change"] == 1 and val.latest.depth_m == 5.0


def test_commands_and_heartbeat_on_the_wire(rig):
    tr, val, clock, veh, enc, cfg = rig
    db = cfg.can_map.db
    tr.send_commands(1, 30, 0.0)
    tr.send_commands(-1, -100, 0.1)
    tr.on_tick(TickRecord(0.1, 4.5, 4.0, None, -1, 0, "surface", 1.5, 0.0))
    tr.send_neutral()
    got = []
    end = time.monotonic() + 2
    while len(got) < 7 and time.monotonic() < end:
        msg = veh.recv(0.1)
        if msg is not None:
            got.append(msg)
    assert all(not g.is_extended_id for g in got)
    dec = [(db.get_message_by_frame_id(g.arbitration_id).name, db.decode_message(g.arbitration_id, g.data,
                                                                                   decode_choices=False))
           for g in got]
    ballast = [d for n, d in dec if n == "BALLAST_CMD"]
    thr = [d for n, d in dec if n == "THRUSTER_CMD"]
    hb = [d for n, d in dec if n == "BRIDGE_HEARTBEAT"]
    assert [b["Ballast"] for b in ballast] == [1, -1, 0] and [b["Counter"] for b in ballast] == [0, 1, 2]
    assert [(t["Bow"], t["Stern"]) for t in thr] == [(30, 30), (-100, -100), (0, 0)]
    assert [t["Counter"] for t in thr] == [0, 1, 2]
    assert hb and hb[0]["State"] == 2 and hb[0]["Failsafe"] == 3 and hb[0]["Setpoint"] == pytest.approx(4.5)


def test_thruster_signs_and_pressure_depth(tmp_path, hub):
    from bridge.transports.can import CanTransport
    cfg = make_cfg(tmp_path, hub.port, can={"thruster_signs": [1, -1], "depth_frame": "PRESSURE",
                                            "depth_signal": "Pressure"})
    val = DepthValidator(-1, 1000, 3, 1)
    tr = CanTransport(cfg, val, FakeClock())
    tr.start()
    veh = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=hub.port, tcp_tune=True)
    try:
        time.sleep(0.12)
        tr.send_commands(0, 40, 0.0)
        msg = None
        while msg is None or msg.arbitration_id != 0x101:
            msg = veh.recv(2)
            assert msg is not None
        d = cfg.can_map.db.decode_message(0x101, msg.data)
        assert (d["Bow"], d["Stern"]) == (40, -40)
        p = cfg.can_map.value_from_depth(6.25, 1013.25, 1025.0, 9.81)
        veh.send(Encoder().message(cfg.can_map.get("depth"), {"Pressure": p, "Status": 0}))
        settle(tr, tr.stamp, 1)
        assert val.latest is not None and val.latest.depth_m == pytest.approx(6.25, abs=1e-4)
    finally:
        veh.shutdown()
        tr.close()


def test_hub_restart_reconnects_without_blocking_the_loop(rig, hub):
    tr, val, clock, veh, enc, cfg = rig
    port = hub.port
    veh.send(depth_frame(enc, cfg.can_map, 5.0))
    settle(tr, clock, 1)
    assert val.accepted == 1
    hub.stop()
    veh.shutdown()
    worst = 0.0
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:                              # the loop keeps ticking meanwhile
        t0 = time.perf_counter()
        tr.service(clock.t)
        tr.send_commands(0, 0, clock.t)
        worst = max(worst, time.perf_counter() - t0)
        time.sleep(0.01)
    assert worst < 0.02, f"service()/send_commands() took {worst * 1e3:.1f} ms"
    assert tr.counters()["bus_lost"] == 1 and not tr.counters()["connected"]
    h2 = CanHub("127.0.0.1", port).start()
    try:
        assert tr.link.connected.wait(3), tr.counters()
        veh2 = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port, tcp_tune=True)
        time.sleep(0.12)
        clock.t = 5.0                                             # after the counter's resync time
        veh2.send(depth_frame(enc, cfg.can_map, 5.1))
        settle(tr, clock, 2)
        assert val.accepted == 2 and val.latest.depth_m == pytest.approx(5.1)
        tr.send_commands(1, 10, 5.0)
        got = None
        end = time.monotonic() + 2
        while time.monotonic() < end and (got is None or got.arbitration_id != 0x100):
            got = veh2.recv(0.2)
        assert got is not None and got.arbitration_id == 0x100
        c = tr.counters()
        assert c["reconnects"] == 1 and c["connected"] and c.get("tx_dropped_no_bus", 0) > 0
        veh2.shutdown()
    finally:
        h2.stop()


def test_unreachable_hub_and_unknown_interface_fail_fast_with_one_line(tmp_path):
    from bridge.transports.can import CanTransport
    port = harness.free_tcp_port()
    cfg = make_cfg(tmp_path, port, can={"open_timeout_s": 0.5})
    t0 = time.monotonic()
    with pytest.raises(CanBusError, match="unreachable: connection refused") as e:
        CanTransport(cfg, DepthValidator(-1, 100, 3, 1), FakeClock())
    assert time.monotonic() - t0 < 2.0 and "\n" not in str(e.value)
    with pytest.raises(CanBusError, match="'nope' does not exist; python-can knows: .*socketcand"):
        open_bus({"interface": "nope", "channel": "x"}, 1.0)
    with pytest.raises(CanBusError, match="no kernel CAN|channel does not exist"):
        if os.path.exists("/sys/class/net/vcan0"):
            open_bus({"interface": "socketcan", "channel": "vcan-missing"}, 1.0)
        else:
            open_bus({"interface": "socketcan", "channel": "vcan0"}, 1.0)


def test_silent_server_does_not_hang_the_open(tmp_path):
    """A server that accepts and says nothing: python-can would block in its handshake forever."""
    import socket
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    try:
        t0 = time.monotonic()
        with pytest.raises(CanBusError, match="said nothing"):
            open_bus({"interface": "socketcand", "channel": "vcan0", "host": "127.0.0.1",
                      "port": srv.getsockname()[1], "tcp_tune": True}, 0.3)
        assert time.monotonic() - t0 < 1.5
    finally:
        srv.close()


def _vcan0():
    return os.path.exists("/sys/class/net/vcan0")


@pytest.mark.skipif(not _vcan0(), reason="no vcan0 here (no kernel CAN; on Linux: sudo modprobe vcan; "
                                         "sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0)")
def test_socketcan_vcan0_both_ends(tmp_path):
    kw = {"interface": "socketcan", "channel": "vcan0"}
    a, b = CanLink(kw, name="a"), CanLink(kw, name="b")
    a.open()
    b.open()
    a.start()
    b.start()
    try:
        a.send(can.Message(arbitration_id=0x110, data=[1, 2, 3, 4, 5], is_extended_id=False))
        end = time.monotonic() + 2
        got = []
        while not got and time.monotonic() < end:
            got = b.drain()
            time.sleep(0.01)
        assert got and got[0][1].arbitration_id == 0x110
    finally:
        a.close()
        b.close()
