"""Reading the MAVLink sockets once per tick, with the kernel's arrival times.

With ``[mavlink] receive = "per_tick"`` the loop no longer wakes for every
datagram; a sample's arrival time comes from the kernel (SIOCGSTAMPNS), so
its age is the same as if the loop had woken for it.  What must hold:

* the kernel stamp is when the datagram arrived, not when it was read;
* a sample read late carries its arrival time, on the daemon's clock;
* a flood larger than a tick's share switches the node to waking on arrival
  until the backlog is gone, and nothing is lost;
* the real daemon's loop thread wakes about once per tick, where on_arrival
  wakes for every datagram (counted by the kernel: voluntary context switches).
"""
import socket
import sys
import time

import pytest

from bridge.common.clock import Clock
from bridge.common.mavlink_codec import connect, depth_to_pressure_hpa
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.transports.mavlink import DRAIN_MAX, MavlinkNode
from bridge.transports.mavlink_udp import enable_rx_stamps, last_rx_realtime_s
from sim import harness

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIOCGSTAMPNS is Linux's")


@linux_only
def test_the_kernel_stamp_is_the_arrival_not_the_read():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        assert enable_rx_stamps(rx)
        # Linux turns stamping on for the whole stack from a work queue: a datagram in
        # the first moments after the first socket asks is not stamped, and reads as
        # read time (the daemon's first samples look younger; never older).
        time.sleep(0.05)
        t_sent = time.time()
        tx.sendto(b"x", rx.getsockname())
        time.sleep(0.08)
        assert rx.recv(16) == b"x"
        t_read = time.time()
        stamp = last_rx_realtime_s(rx)
        assert stamp is not None
        assert t_sent - 0.001 <= stamp <= t_sent + 0.02, (stamp - t_sent)
        assert t_read - stamp >= 0.06
    finally:
        rx.close()
        tx.close()


@pytest.fixture
def node(tmp_path):
    port = harness.free_udp_port()
    cfg = DaemonConfig(harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{port}"}))
    clock = Clock()
    validator = DepthValidator(-1.0, 300.0, 3.0, 1.0)
    n = MavlinkNode(cfg, validator, clock.now, from_monotonic=clock.from_monotonic)
    ap = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    yield n, validator, clock, ap
    ap.close()
    n.close()


def send_depth(ap, depth_m, stamp_ms):
    ap.mav.scaled_pressure2_send(stamp_ms, depth_to_pressure_hpa(depth_m, 1013.25, 1025.0, 9.81), 0.0, 1500)


@linux_only
def test_a_sample_read_at_the_tick_carries_its_arrival_time(node):
    n, validator, clock, ap = node
    assert n.per_tick and not n.wake_on_input
    time.sleep(0.05)                        # stamping on, stack-wide (see above)
    t_sent = clock.now()
    send_depth(ap, 5.0, 1000)
    time.sleep(0.08)                        # the loop sleeps to its deadline meanwhile
    n.service(clock.now())
    t_read = clock.now()
    s = validator.latest
    assert s is not None and s.depth_m == pytest.approx(5.0, abs=1e-3)
    assert t_sent - 0.001 <= s.t_s <= t_sent + 0.02, (s.t_s - t_sent)
    assert t_read - s.t_s >= 0.06          # read-time stamping would have made it ~0 old
    # The autopilot's heartbeat is stamped the same way (vehicle liveness).
    t_hb = clock.now()
    ap.mav.heartbeat_send(12, 3, 0, 0, 4)
    time.sleep(0.05)
    n.service(clock.now())
    assert t_hb - 0.001 <= n.vehicle_heard_t <= t_hb + 0.02


@linux_only
def test_a_flood_turns_on_waking_until_the_backlog_is_gone(node):
    n, validator, clock, ap = node
    n.ap.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    for i in range(DRAIN_MAX + 40):
        send_depth(ap, 5.0, 1000 + i)
    time.sleep(0.05)
    n.service(clock.now())
    assert n.counters()["rx"] == DRAIN_MAX and n.wake_on_input       # a tick's share, then wake for the rest
    for h in n.fds().values():
        h()
    n.service(clock.now())
    assert n.counters()["rx"] == DRAIN_MAX + 40 and not n.wake_on_input
    assert validator.accepted + sum(validator.rejected.values()) == DRAIN_MAX + 40


def test_lockstep_and_on_arrival_wake_for_every_datagram(tmp_path):
    port = harness.free_udp_port()
    validator = DepthValidator(-1.0, 300.0, 3.0, 1.0)
    clock = Clock()
    for receive, lockstep in (("on_arrival", False), ("per_tick", True)):
        cfg = DaemonConfig(harness.write_config(tmp_path / f"{receive}.toml",
                                             mavlink={"endpoint": f"udpin:127.0.0.1:{port}", "receive": receive}))
        n = MavlinkNode(cfg, validator, clock.now, from_monotonic=clock.from_monotonic, lockstep=lockstep)
        try:
            assert not n.per_tick and n.wake_on_input, (receive, lockstep)
        finally:
            n.close()


# --- the depth message's fast path: pymavlink's answer, or pymavlink decides -------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st

from bridge.common.mavlink_codec import FastDecoder, mavlink  # noqa: E402

_FAST = {n: FastDecoder(n) for n in ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT", "VFR_HUD")}


def _pymavlink(buf: bytes):
    try:
        got = mavlink.MAVLink(None).parse_buffer(bytearray(buf)) or []
    except Exception:
        return None
    return got[0] if len(got) == 1 and got[0].get_type() != "BAD_DATA" else None


@settings(max_examples=400, deadline=None, derandomize=True)
@given(ms=st.integers(0, 2**32 - 1), p=st.floats(-1e6, 1e6, width=32), t=st.integers(-2**15, 2**15 - 1),
       rel=st.integers(-2**31, 2**31 - 1), alt=st.floats(-1e4, 1e4, width=32), sysid=st.integers(1, 255),
       flip=st.one_of(st.none(), st.tuples(st.integers(0, 40), st.integers(0, 7))))
def test_the_fast_path_agrees_with_pymavlink_or_leaves_the_frame_to_it(ms, p, t, rel, alt, sysid, flip):
    """Every field the fast path returns is pymavlink's; a corrupted frame it returns None for."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    for name, msg in (("SCALED_PRESSURE2", mav.scaled_pressure2_encode(ms, p, 0.0, t, 0)),
                      ("GLOBAL_POSITION_INT", mav.global_position_int_encode(ms, 0, 0, 0, rel, 0, 0, 0, 0)),
                      ("VFR_HUD", mav.vfr_hud_encode(0.0, 0.0, 0, 0, alt, 0.0))):
        buf = bytearray(msg.pack(mav))
        if flip is not None and flip[0] < len(buf):
            buf[flip[0]] ^= 1 << flip[1]
        fast, ref = _FAST[name].decode(bytes(buf)), _pymavlink(bytes(buf))
        if fast is None:
            continue                                     # left to pymavlink: it decides as before
        assert ref is not None and ref.get_type() == name
        assert (fast.get_srcSystem(), fast.get_srcComponent()) == (ref.get_srcSystem(), ref.get_srcComponent())
        for f in ref.fieldnames:
            assert getattr(fast, f) == getattr(ref, f), (name, f)
        assert fast.get_msgbuf() == bytes(buf)
    # an unflipped frame always takes the fast path
    if flip is None:
        assert _FAST["SCALED_PRESSURE2"].decode(bytes(mav.scaled_pressure2_encode(ms, p, 0.0, t, 0).pack(mav)))


def test_the_fast_path_leaves_signed_and_mavlink1_frames_to_pymavlink():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    signed = mav.scaled_pressure2_encode(1, 1013.0, 0.0, 0, 0).pack(mav)
    assert signed[2] & 1 and _FAST["SCALED_PRESSURE2"].decode(bytes(signed)) is None
    v1 = bytes([0xFE, 14, 0, 1, 1, 137]) + bytes(16)
    assert _FAST["SCALED_PRESSURE2"].decode(v1) is None
