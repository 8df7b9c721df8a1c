"""A hostile world: junk floods, strangers on the link, a second instance, clock steps, stalls.

The link accepts only its peer (bridge/transports/mavlink_udp.py UdpPeer): a udpin link
locks to the address the autopilot's valid heartbeat came from, a udpout
socket is connected to its address, and everything else is counted and
dropped unread.  Arrival times survive a step of the wall clock
(ArrivalClock).  After a stall the loop reads everything that came.
"""
from __future__ import annotations

import json
import logging
import math
import os
import random
import re
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.procfs import run_s
from bridge.common.clock import Clock
from bridge.common.mavlink_codec import connect, depth_to_pressure_hpa, mavlink
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.transports import mavlink as mavlink_node
from bridge.transports import mavlink_udp
from bridge.transports.mavlink import MavlinkNode
from sim import harness
from tests.support.daemon import bridge_cfg, hooked_env, wait_exit

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIOCGSTAMPNS is Linux's")
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def make_node(tmp_path, endpoint, **sections):
    sections["mavlink"] = {"endpoint": endpoint, **sections.get("mavlink", {})}
    cfg = DaemonConfig(harness.write_config(tmp_path / "b.toml", **sections))
    clock = Clock()
    validator = DepthValidator(-1.0, 300.0, 3.0, 1.0)
    return MavlinkNode(cfg, validator, clock.now, from_monotonic=clock.from_monotonic), validator, clock


def drain(node, passes=3):
    for _ in range(passes):
        time.sleep(0.01)
        node.service(0.0)


def addr_of(c):
    """Where a pymavlink udpout client's datagrams come from (it binds 0.0.0.0: loopback here)."""
    return ("127.0.0.1", c.port.getsockname()[1])


def heartbeat(c):
    c.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ARMED, 19, 4)


def send_depth(c, depth_m, stamp_ms=1000):
    c.mav.scaled_pressure2_send(stamp_ms, depth_to_pressure_hpa(depth_m, 1013.25, 1025.0, 9.81), 0.0, 1500)


@pytest.fixture
def udpin(tmp_path):
    port = harness.free_udp_port()
    node, validator, clock = make_node(tmp_path, f"udpin:127.0.0.1:{port}")
    ap = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    yield node, validator, clock, ap, port
    ap.close()
    node.close()


def test_udpin_listens_to_the_autopilot_alone_once_its_heartbeat_came(udpin, caplog):
    node, validator, _, ap, port = udpin
    heartbeat(ap)
    drain(node)
    peer = node.peers[node.ap]
    assert peer.peer == addr_of(ap)
    # A stranger with a well-formed depth message of the right system: not even parsed.
    evil = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    try:
        rejected = dict(validator.rejected)
        accepted = validator.accepted
        send_depth(evil, 42.0)
        drain(node)
        assert node.counters()["rx_foreign"] == 1
        assert validator.accepted == accepted and dict(validator.rejected) == rejected
        # Many senders: none of them joins pymavlink's client list, so nothing is written to them.
        senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(64)]
        try:
            with caplog.at_level(logging.WARNING, logger="depth-bridge"):
                for s in senders:
                    s.sendto(os.urandom(40), ("127.0.0.1", port))
                drain(node)
            assert node.counters()["rx_foreign"] == 65
            assert node.ap.clients == {addr_of(ap)}
            node.ap.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            for s in senders:
                s.setblocking(False)
                with pytest.raises(BlockingIOError):
                    s.recv(512)
            # The flood is logged at a bounded rate: one line, not one per datagram.
            lines = [r for r in caplog.records if "ignored datagrams from" in r.getMessage()]
            assert len(lines) == 1
        finally:
            for s in senders:
                s.close()
        # The autopilot itself is still heard.
        send_depth(ap, 5.0, 2000)
        drain(node)
        assert validator.accepted == accepted + 1
        assert validator.latest.depth_m == pytest.approx(5.0, abs=1e-3)
    finally:
        evil.close()


def test_junk_is_dropped_before_the_parser_and_counted(udpin):
    node, validator, _, ap, port = udpin
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rng = random.Random(3)
        junk = [bytes([rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)])]) + os.urandom(rng.randint(0, 279))
                for _ in range(50)]
        for d in junk:
            raw.sendto(d, ("127.0.0.1", port))
        drain(node)
        c = node.counters()
        assert c["rx_junk"] == 50 and c.get("rx", 0) == 0 and c.get("bad_bad_data", 0) == 0
    finally:
        raw.close()

@pytest.fixture
def gcs_link(tmp_path):
    """A node with a udpin ground-station link no ground station has spoken on yet (its places free)."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    gport = harness.free_udp_port()
    node, _, _ = make_node(tmp_path, f"udpout:127.0.0.1:{vehicle.getsockname()[1]}",
                           mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    yield node, node.links[1], gport
    node.close()
    vehicle.close()


def _magic_junk(rng, n):
    """Random datagrams that begin like a MAVLink 2 frame: they pass a look at the first header."""
    return [bytes([0xFD, 0, 0]) + rng.randbytes(rng.randint(9, 1400)) for _ in range(n)]


def test_junk_never_takes_a_ground_station_place(gcs_link, mav_client):
    """pymavlink returns a frame of an unknown message ID as a message (MAVLink_unknown), its CRC
    unchecked: random bytes are full of them.  None of them is a ground station."""
    node, gcs_conn, gport = gcs_link
    rng = random.Random(5)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(8)]
    try:
        for i, d in enumerate(_magic_junk(rng, 400)):
            senders[i % len(senders)].sendto(d, ("127.0.0.1", gport))
            if i % 50 == 49:
                drain(node, 1)
        drain(node)
        assert node.peers[gcs_conn].peers == {}, node.peers[gcs_conn].peers
        assert node.counters().get("peer_locks", 0) == 0
    finally:
        for s in senders:
            s.close()
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    drain(node)
    assert node.peers[gcs_conn].peer == addr_of(gcs)          # the real one is heard


def test_a_datagram_packed_with_frames_costs_a_bounded_parse(gcs_link):
    """One 60 kB datagram of 5000 empty MAVLink frames, or a frame header followed by 60 kB of
    junk, costs pymavlink's parser 10-40 ms; DRAIN_MAX of them would hold the loop for seconds.
    A pass parses at most DRAIN_MAX frames, plus one datagram's FRAMES_MAX."""
    node, gcs_conn, gport = gcs_link
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    packed = bytes([0xFD, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]) * 5000
    tail = bytes([0xFD, 0, 0]) + random.Random(2).randbytes(60000)
    try:
        for i in range(40):
            raw.sendto(packed if i % 2 else tail, ("127.0.0.1", gport))
        time.sleep(0.05)
        t0 = time.perf_counter()
        node.service(0.0)
        pass_s = time.perf_counter() - t0
        c = node.counters()
        parsed = c.get("bad_bad_data", 0) + c.get("rx", 0) + c.get("rx_unused", 0)
        assert parsed <= mavlink_node.DRAIN_MAX + mavlink_node.FRAMES_MAX, c
        assert pass_s < 0.25, pass_s                 # before: 40 x 10-40 ms
        for _ in range(30):                          # the rest is read over the next passes
            node.service(0.0)
        assert node.counters().get("bad_truncated", 0) >= 40
    finally:
        raw.close()



def test_a_setpoint_that_is_not_a_number_is_refused_as_one_out_of_range_is(tmp_path, mav_client):
    """NaN and infinity from the named sender: refused by the daemon like 1e38, counted, and told
    (a STATUSTEXT, the sender's one way to learn of it), not dropped as bad input unseen."""
    from bridge.daemon import Daemon
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    gport = harness.free_udp_port()
    cfg = harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{vehicle.getsockname()[1]}",
                                                            "gcs_endpoint": f"udpin:127.0.0.1:{gport}"},
                               setpoint={"source": "mavlink", "depth_m": 2.0, "max_m": 8.0})
    d = Daemon(DaemonConfig(cfg))
    try:
        gcs = mav_client(f"udpout:127.0.0.1:{gport}")
        for z, accepted, refused in ((math.nan, 0, 1), (math.inf, 0, 2), (1e38, 0, 3), (4.0, 1, 3)):
            texts = d.node.counters().get("statustext_sent", 0)
            gcs.mav.set_position_target_local_ned_send(0, 255, 191, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111011,
                                                       0, 0, z, 0, 0, 0, 0, 0, 0, 0, 0)
            drain(d.node)
            assert (d.setpoints_accepted, d.setpoints_refused) == (accepted, refused), z
            if z != z:
                assert d.node.counters().get("statustext_sent", 0) == texts + 1      # the first refusal: told
        assert d.setpoint.external_m == 4.0
    finally:
        d.close()
        vehicle.close()


def test_a_silent_autopilot_may_be_replaced_by_a_valid_heartbeat_from_a_new_port(tmp_path):
    port = harness.free_udp_port()
    node, _, _ = make_node(tmp_path, f"udpin:127.0.0.1:{port}", failsafe={"heartbeat_timeout_s": 0.5})
    first = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    second = connect(f"udpout:127.0.0.1:{port}", 1, 1)          # the autopilot restarted, a new source port
    try:
        heartbeat(first)
        drain(node)
        heartbeat(second)
        drain(node)
        peer = node.peers[node.ap]
        assert peer.peer == addr_of(first)             # the first still speaks: not replaced
        time.sleep(0.6)
        heartbeat(second)
        drain(node)
        assert peer.peer == addr_of(second) and node.ap.clients == {peer.peer}
    finally:
        first.close()
        second.close()
        node.close()


def test_a_configured_peer_is_the_only_one_ever_heard(tmp_path):
    port = harness.free_udp_port()
    ap = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    ap.mav.heartbeat_send(0, 0, 0, 0, 0)             # binds its port, so it can be named
    ap_port = ap.port.getsockname()[1]
    node, _, _ = make_node(tmp_path, f"udpin:127.0.0.1:{port}", mavlink={"peer": f"127.0.0.1:{ap_port}"})
    other = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    try:
        heartbeat(other)
        drain(node)
        assert node.peers[node.ap].peer == ("127.0.0.1", ap_port) and node.counters()["rx_foreign"] == 1
        heartbeat(ap)
        drain(node)
        assert node.ap_heartbeat_t is not None
    finally:
        other.close()
        ap.close()
        node.close()


def test_udpout_is_connected_so_a_stranger_never_reaches_the_daemon(tmp_path):
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    node, validator, _ = make_node(tmp_path, f"udpout:127.0.0.1:{vehicle.getsockname()[1]}")
    stranger = connect("udpout:127.0.0.1:9", 1, 1)
    try:
        local = node.ap.port.getsockname()
        assert local[0] == "127.0.0.1"                  # bound where it talks: loopback, not 0.0.0.0
        frame = stranger.mav.scaled_pressure2_encode(1000, depth_to_pressure_hpa(9.0, 1013.25, 1025.0, 9.81),
                                                     0.0, 1500).pack(stranger.mav)
        stranger.port.sendto(frame, local)
        drain(node)
        assert validator.accepted == 0 and node.counters().get("rx", 0) == 0
        vehicle.sendto(frame, local)                    # the same frame from the vehicle: taken
        drain(node)
        assert validator.accepted == 1
    finally:
        stranger.close()
        vehicle.close()
        node.close()


@linux_only
@pytest.mark.parametrize("step_s", [2.0, -2.0, 3600.0, -3600.0, 1.7e9])
def test_a_wall_clock_step_between_arrival_and_read_does_not_age_the_sample(udpin, monkeypatch, caplog, step_s):
    """Emulated as in the reproduction: the datagram is stamped by the kernel on the old wall
    clock, and the daemon reads it after the wall clock moved by step_s.  Datagrams the kernel
    stamps after the step carry the new wall time, as a real step makes them (1.7e9 s: a Raspberry
    Pi without an RTC booting at the epoch, then NTP)."""
    node, validator, clock, ap, _ = udpin
    heartbeat(ap)
    drain(node)                                     # one pass before the step: the offset is known
    time.sleep(0.05)                                # stamping switched on for the stack
    send_depth(ap, 5.0, 1000)
    time.sleep(0.02)
    real, real_stamp = time.time, mavlink_udp.last_rx_realtime_s
    step_at = real()
    monkeypatch.setattr(mavlink_udp.time, "time", lambda: real() + step_s)
    import bridge.transports.mavlink as mavlink_node
    monkeypatch.setattr(mavlink_node, "last_rx_realtime_s",
                        lambda sock: None if (r := real_stamp(sock)) is None else r + (step_s if r >= step_at else 0.0))
    with caplog.at_level(logging.WARNING, logger="depth-bridge"):
        node.service(clock.now())
    age = clock.now() - validator.latest.t_s
    assert 0.0 <= age < 0.2, age
    assert node.counters()["clock_steps"] == 1
    assert any(f"the wall clock stepped by {step_s:+.3f} s" in r.getMessage() for r in caplog.records)
    # After the step, samples are dated right too: one read at once, and one that waited a
    # while in the socket (a pass in between found nothing, so the offset is the new one).
    send_depth(ap, 5.0, 1100)
    time.sleep(0.02)
    node.service(clock.now())
    age = clock.now() - validator.latest.t_s
    assert 0.0 <= age < 0.1, age
    node.service(clock.now())
    send_depth(ap, 5.0, 1200)
    time.sleep(0.3)
    node.service(clock.now())
    age = clock.now() - validator.latest.t_s
    assert 0.28 <= age < 0.4, age
    assert node.counters()["clock_steps"] == 1


# --- the real daemon beside the simulated vehicle ------------------------------------------------

SPEEDUP = 2.0


def _pair(procs, tmp_path, link):
    """The daemon and the vehicle, in control; returns (daemon process, the port to flood)."""
    sp = {"source": "fixed", "depth_m": 3.0}
    if link == "udpin":                            # as config/bridge-ardusub.toml: the vehicle sends to us
        dport = harness.free_udp_port()
        cfg = harness.write_config(tmp_path / "bridge.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{dport}",
                                                                   "arm": True, "mode": "MANUAL"}, setpoint=sp)
        b = procs.bridge(cfg, "--speedup", str(SPEEDUP))
        procs.wait_running()
        procs.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpout:127.0.0.1:{dport}", "--speedup",
                     str(SPEEDUP), "--initial-depth", "3"], "vehicle")
    else:                                          # as config/bridge.toml: we send to the vehicle
        port = harness.free_udp_port()
        # "gcs": a udpin ground-station endpoint beside it, that no ground station has spoken on
        gport = harness.free_udp_port()
        mav = {"gcs_endpoint": f"udpin:127.0.0.1:{gport}"} if link == "gcs" else {}
        procs.vehicle(port, "--initial-depth", "3", "--speedup", str(SPEEDUP))
        b = procs.bridge(bridge_cfg(tmp_path, port, setpoint=sp, mavlink=mav), "--speedup", str(SPEEDUP))
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    if link == "udpin":
        assert harness.wait_for(lambda: "listening to 127.0.0.1:" in procs.log("bridge"), 30), procs.log("bridge")
        return b, dport
    if link == "gcs":
        return b, gport
    return b, _udp_ports_of(b.pid)[0]


def _socket_inodes(pid) -> set[str]:
    """The inodes of a process's sockets (its fds in /proc), as /proc/net/udp names them."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _udp_ports_of(pid):
    """The local ports of a process's UDP sockets (from /proc: its fds' inodes in /proc/net/udp)."""
    inodes = _socket_inodes(pid)
    ports = []
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                ports.append(int(cols[1].split(":")[1], 16))
    return ports


FLOOD_PER_S = 50_000          # the reproduction's rate
PACKED_PER_S = 200            # 60 kB datagrams that start like MAVLink: 12 MB a second


def _flood(socks, port, seconds, kind="random"):
    """Datagrams from the sockets in turn, for seconds: "random", 1-280 random bytes, FLOOD_PER_S
    a second; "packed", PACKED_PER_S a second of 5000 empty MAVLink frames or a frame header and
    60 kB of random bytes (each costs pymavlink's parser 10-40 ms)."""
    rng = random.Random(1)
    if kind == "random":
        rate, blobs = FLOOD_PER_S, [os.urandom(rng.randint(1, 280)) for _ in range(512)]
    else:
        rate, blobs = PACKED_PER_S, [bytes([0xFD, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]) * 5000,
                                     bytes([0xFD, 0, 0]) + rng.randbytes(60000)]
    t0 = time.monotonic()
    sent, i, end = 0, 0, t0 + seconds
    while time.monotonic() < end:
        ahead = sent / rate - (time.monotonic() - t0)
        if ahead > 0:
            time.sleep(ahead)
        for _ in range(min(256, rate // 50)):
            try:
                socks[i % len(socks)].sendto(blobs[i % len(blobs)], ("127.0.0.1", port))
                sent += 1
            except OSError:
                pass
            i += 1
    return sent


def _summaries(procs):
    return len(re.findall(r"\| failsafe ", procs.log("bridge")))


@pytest.mark.integration
@pytest.mark.timing                   # it judges the loop's lateness after the flood: run alone
# The ground-station link's random flood is left to test_junk_never_takes_a_ground_station_place,
# which does it deterministically; its packed flood is here.
@pytest.mark.parametrize("link, senders, kind", [("udpin", 256, "random"), ("udpin", 1, "random"),
                                                 ("udpout", 1, "random"), ("gcs", 4, "packed")])
def test_a_junk_flood_changes_nothing_and_the_loop_is_itself_a_second_after(procs, tmp_path, link, senders, kind):
    b, port = _pair(procs, tmp_path, link)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(senders)]
    try:
        sent = _flood(socks, port, 4.0, kind)
        flood_end = time.monotonic()
        assert sent > (10000 if kind == "random" else 400), sent
        # The daemon's CPU in the second from 1 s after the flood's end (a measuring window):
        # as before the flood, not a daemon still busy with it.
        time.sleep(1.0)
        cpu0, t0 = run_s(b.pid), time.monotonic()
        time.sleep(1.0)
        cpu_after = (run_s(b.pid) - cpu0) / (time.monotonic() - t0)
        n = _summaries(procs)
        assert harness.wait_for(lambda: _summaries(procs) >= n + 2, 30), procs.log("bridge")  # seconds of ticks after
        # Writes go to the peer alone: none of the senders was ever sent a thing.
        heard = 0
        for s in socks:
            s.setblocking(False)
            try:
                s.recv(512)
                heard += 1
            except BlockingIOError:
                pass
        assert heard == 0, heard
    finally:
        for s in socks:
            s.close()
    assert cpu_after < 0.5, cpu_after
    b.send_signal(signal.SIGTERM)
    assert wait_exit(b, 15) == 0
    log = procs.log("bridge")
    assert "failsafe entered" not in log.split("in control at", 1)[1], log
    assert len(re.findall(r"ignored datagrams", log)) <= 4, log           # bounded, never per datagram
    tr = harness.read_trace(tmp_path / "bridge.csv")
    after = tr["start_mono_s"] > flood_end + 1.0
    assert after.sum() >= 20, after.sum()
    late_wall_s = tr["lateness_s"][after] / SPEEDUP
    gaps = (tr["tx_mono_s"][after][1:] - tr["tx_mono_s"][after][:-1])
    assert late_wall_s.max() < 0.05 and gaps.max() < 2.0 / (10 * SPEEDUP), (late_wall_s.max(), gaps.max())


def _udp_drops_of(pid):
    """Datagrams the kernel dropped on a process's UDP sockets (a full receive buffer): /proc/net/udp."""
    inodes = _socket_inodes(pid)
    with open("/proc/net/udp") as f:
        return sum(int(cols[12]) for cols in (line.split() for line in f.readlines()[1:]) if cols[9] in inodes)


@pytest.mark.integration
@pytest.mark.parametrize("rcvbuf", [None, 32768], ids=["buffer-holds-the-stall", "newest-dropped"])
def test_a_stopped_daemon_resumes_without_a_false_failsafe(procs, tmp_path, rcvbuf):
    """SIGSTOP for 5 s, then SIGCONT.  The vehicle's own failsafes are off: at 5 s without
    overrides a real ArduSub would disarm (FS_PILOT_INPUT), which is not what this is about.

    buffer-holds-the-stall: the socket holds all that came meanwhile, the loop reads it all at
    once, and the first tick after has the newest sample.

    newest-dropped: a receive buffer smaller than the stall, as the shipped unit gets on a
    machine with the default net.core.rmem_max (208 KiB: a stall of about 10 s with the
    simulator's streams; no CAP_NET_ADMIN for more), here 32 KiB so that 5 s overflow it.  The
    kernel dropped the newest datagrams; what the loop finds is seconds old.  That is not a
    silent vehicle: control holds until new samples come (a tick or two), then resumes from the
    frozen controller; no failsafe, no controller reset."""
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--sitl", "fs_pilot_input=0", "--sitl", "fs_gcs_enable=0")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 3.0})
    env = hooked_env(SMALL_RCVBUF_BYTES=rcvbuf) if rcvbuf else None
    b = procs.start(["-m", "bridge.cli", "run", "--config", str(cfg), "--trace", str(tmp_path / "bridge.csv")],
                    "bridge", extra_env=env)
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    drops0 = _udp_drops_of(b.pid)
    b.send_signal(signal.SIGSTOP)
    time.sleep(5.0)                                  # the stall under test, not a wait for readiness
    dropped = _udp_drops_of(b.pid) - drops0
    t_cont = time.monotonic()
    b.send_signal(signal.SIGCONT)

    def ticks_after():                               # a second of ticks after the stall, in the trace
        try:
            return (harness.read_trace(tmp_path / "bridge.csv")["start_mono_s"] > t_cont).sum()
        except (OSError, ValueError, KeyError, IndexError):
            return 0
    assert harness.wait_for(lambda: ticks_after() >= 10, 30), procs.log("bridge")
    b.send_signal(signal.SIGTERM)
    assert wait_exit(b, 15) == 0
    log = procs.log("bridge")
    assert "failsafe entered" not in log.split("in control at", 1)[1], log
    assert "controller reset" not in log, log
    tr = harness.read_trace(tmp_path / "bridge.csv")
    after = tr["start_mono_s"] > t_cont
    first = int(np.flatnonzero(after)[0])
    if rcvbuf is None:
        assert dropped == 0, dropped
        assert tr["sample_age_s"][first] < 0.3, tr["sample_age_s"][first]      # the newest, read first
    else:
        assert dropped > 0, dropped                                         # the kernel dropped the newest
        assert tr["sample_age_s"][first] > 1.0, tr["sample_age_s"][first]      # the case under test
        assert "control resumes from the frozen controller" in log, log
        # held only until new samples came
        back = np.flatnonzero(after & np.isfinite(tr["u_c_n"]))
        assert back.size and tr["start_mono_s"][back[0]] - t_cont < 0.5, tr["start_mono_s"][back[:1]] - t_cont
    assert (tr["failsafe"][after] == 0).all()


@linux_only
@pytest.mark.integration
def test_wall_clock_steps_give_the_real_daemon_no_false_failsafe(procs, tmp_path):
    """Twelve steps of the wall clock (2 s, 3600 s and 1.7e9 s, forward and back), each between
    the arrival of the datagrams waiting in the socket and their read, emulated in the daemon's
    process for its clock and the kernel's stamps alike (tests/support/child_hooks): every one
    detected, no failsafe, no controller reset, the flight log intact."""
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--sitl", "fs_pilot_input=0", "--sitl", "fs_gcs_enable=0")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 3.0})
    sizes = [2.0, -2.0, 3600.0, -3600.0, 1.7e9, -1.7e9]
    steps = ",".join(f"{3.0 + 0.55 * k:.2f}:{sizes[k % len(sizes)]}" for k in range(12))
    out = tmp_path / "steps.json"
    b = procs.start(["-m", "bridge.cli", "run", "--config", str(cfg), "--duration", "12", "--stats",
                     str(tmp_path / "stats.json"), "--log-dir", str(tmp_path / "flight"), "--trace",
                     str(tmp_path / "bridge.csv")], "bridge",
                    extra_env=hooked_env(WALL_STEPS=steps, WALL_STEPS_OUT=out))
    assert wait_exit(b, 90) == 0, procs.log("bridge")
    log = procs.log("bridge")
    made = json.loads(out.read_text())
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert made["steps"] == 12 and made["across"] >= 12, made          # the case under test, every time
    assert stats["transports"]["mavlink"]["clock_steps"] == 12, stats["transports"]["mavlink"]
    assert "the wall clock stepped by +2.000 s" in log
    entries = {k: v for k, v in stats["failsafe_entries"].items() if v and k != "vehicle_disarmed"}
    assert entries == {} and stats["controller_resets"] == 0, (entries, log)
    assert "in control at" in log and "failsafe entered" not in log.split("in control at", 1)[1], log
    ages = harness.from_first_control(harness.read_trace(tmp_path / "bridge.csv"))["sample_age_s"]
    assert np.nanmax(np.abs(ages)) < 0.5, np.nanmax(np.abs(ages))      # no sample dated by a step
    recs = [json.loads(x) for f in (tmp_path / "flight").glob("flight-*.jsonl") for x in f.read_text().splitlines()]
    assert sum(r["type"] == "tick" for r in recs) >= 100


@pytest.mark.integration
@pytest.mark.parametrize("source", ["mavlink", "paper"])
def test_a_setpoint_flood_is_bounded_in_the_log_the_flight_log_and_statustext(procs, tmp_path, mav_client, source):
    """Thousands of setpoints a second from the named sender: taken (source = mavlink) or refused
    (source = paper), counted every one, and told at most once a second in each place."""
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "2", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": source, "depth_m": 2.0, "max_m": 8.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    logdir = tmp_path / "flight"
    b = procs.bridge(cfg, "--speedup", "2", "--log-dir", str(logdir), "--stats", str(tmp_path / "stats.json"))
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 3.0:
        for _ in range(100):
            z = 3.0 + (n % 40) * 0.1
            gcs.mav.set_position_target_local_ned_send(0, 255, 191, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111011,
                                                       0, 0, z, 0, 0, 0, 0, 0, 0, 0, 0)
            n += 1
        time.sleep(0.01)
    flood_s = time.monotonic() - t0
    m = _summaries(procs)
    assert harness.wait_for(lambda: _summaries(procs) >= m + 1, 30), procs.log("bridge")
    b.send_signal(signal.SIGTERM)
    assert wait_exit(b, 15) == 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    told_most = flood_s + 3                                   # one a second, plus the edges
    log = procs.log("bridge")
    # Every one arrived and was counted; only the newest of each receive pass is decoded and
    # applied (or refused): the others could never have mattered.
    assert stats["transports"]["mavlink"]["setpoints_rx"] > 5000, stats["transports"]["mavlink"]
    if source == "mavlink":
        assert stats["setpoints_accepted"] >= 10, stats["setpoints_accepted"]
        assert len(re.findall(r"setpoint from mavlink: ", log)) <= told_most, log
        kind = "setpoint"
    else:
        assert stats["setpoints_refused"] >= 10, stats["setpoints_refused"]
        assert len(re.findall(r"setpoint from mavlink ignored", log)) <= told_most, log
        kind = "setpoint_refused"
        texts = stats["transports"]["mavlink"].get("statustext_sent", 0)
        assert texts <= told_most + 10, texts                 # the flood's, plus the start's and stop's
    recs = [json.loads(x) for f in logdir.glob("flight-*.jsonl") for x in f.read_text().splitlines()]
    events = [r for r in recs if r["type"] == "event" and r["kind"] == kind]
    assert 1 <= len(events) <= told_most, len(events)
    ticks = [r for r in recs if r["type"] == "tick"]
    # The flood's cost is bounded (DRAIN_MAX messages a pass): the loop keeps its ticks.
    assert stats["skipped_ticks"] <= 0.05 * stats["ticks"], stats
    assert len(ticks) >= 0.9 * stats["ticks"]


def _vehicle_and_config(procs, tmp_path, link):
    """The simulated vehicle on `link` (started) and a daemon config for it, with what the
    refusal must name."""
    sp = {"source": "fixed", "depth_m": 3.0}
    if link == "udpin":                              # the vehicle sends to the daemon's port
        dport = harness.free_udp_port()
        cfg = harness.write_config(tmp_path / "bridge.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{dport}",
                                   "arm": True, "mode": "MANUAL"}, setpoint=sp, log={"summary_period_s": 5.0})
        procs.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpout:127.0.0.1:{dport}", "--initial-depth", "3",
                     "--speedup", "2"], "vehicle")
        return cfg, f"udpin:127.0.0.1:{dport}"
    if link == "can":                                # everything on CAN, through the vehicle's socketcand hub
        cport = harness.free_tcp_port()
        procs.vehicle(harness.free_udp_port(), "--initial-depth", "3", "--speedup", "2", "--can", "--can-hub", str(cport))
        cfg = harness.write_config(tmp_path / "bridge.toml", mavlink={"endpoint": ""}, depth={"source": "CAN"},
                                   outputs={"actuators": "can"}, can={"port": cport}, setpoint=sp,
                                   log={"summary_period_s": 5.0})
        return cfg, f"can socketcand 127.0.0.1:{cport} vcan0"
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "2")
    return bridge_cfg(tmp_path, port, setpoint=sp), f"udpout:127.0.0.1:{port}"


@pytest.mark.integration
@pytest.mark.parametrize("link", ["udpout", "udpin", "can"])
def test_a_second_daemon_for_the_same_vehicle_is_refused_and_the_first_flies_on(procs, tmp_path, link):
    """On udpin the second daemon's port is taken too; it is still told who holds the vehicle
    (exit 4), not that the port is in use (exit 3): the lock comes before the endpoint checks."""
    cfg, names = _vehicle_and_config(procs, tmp_path, link)
    first = procs.bridge(cfg, "--speedup", "2", "--log-dir", str(tmp_path / "flight"))
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    second = procs.bridge(cfg, "--speedup", "2", "--log-dir", str(tmp_path / "flight"), name="bridge2")
    assert second.wait(30) == 4, procs.log("bridge2")
    words = procs.log("bridge2")
    assert "another depth-bridge already commands this vehicle" in words and f"pid {first.pid}" in words, words
    assert names in words, words
    # The commissioning manoeuvre is a daemon too: refused alike, before its endpoint checks.
    cm = procs.start(["-m", "bridge.cli", "commission", "--config", str(cfg), "--log-dir", str(tmp_path / "flight")],
                     "commission2")
    assert cm.wait(30) == 4, procs.log("commission2")
    assert f"pid {first.pid}" in procs.log("commission2"), procs.log("commission2")
    n = _summaries(procs)
    assert harness.wait_for(lambda: _summaries(procs) >= n + 1, 30)      # the first still in control
    first.send_signal(signal.SIGTERM)
    assert wait_exit(first, 15) == 0
    assert len(list((tmp_path / "flight").glob("flight-*.jsonl"))) == 1   # the second opened nothing
    # Once the first is gone, its lock is: a new daemon takes over.
    third = procs.bridge(cfg, "--speedup", "2", "--duration", "4", name="bridge3")
    assert third.wait(60) == 0, procs.log("bridge3")


# The shipped unit's sandbox, as far as the lock sees it: ProtectSystem=strict mounts /run/lock
# read-only, and PrivateTmp=true gives the unit a /tmp (where the lock fell back to) no other
# process shares.  Emulated in a mount namespace of the daemon's own (unshare -m), with TMPDIR
# for the private temporary directory.
SANDBOX = ("mount --bind /run/lock /run/lock && mount -o remount,bind,ro /run/lock && "
           "! touch /run/lock/.depth-bridge-probe 2>/dev/null && exec \"$@\"")


def _can_sandbox():
    import shutil
    import subprocess
    if os.geteuid() != 0 or shutil.which("unshare") is None or not os.path.isdir("/run/lock"):
        return False
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", SANDBOX, "sh", "true"],
                       capture_output=True, timeout=10)
    return r.returncode == 0


@linux_only
@pytest.mark.integration
@pytest.mark.skipif(not _can_sandbox(), reason="needs root and unshare -m to emulate the unit's sandbox")
@pytest.mark.parametrize("sandboxed", ["first", "second"])
def test_a_daemon_in_the_units_sandbox_and_one_started_by_hand_do_not_both_fly(procs, tmp_path, sandboxed):
    """Under config/depth-bridge.service /run/lock is read-only and /tmp private: a lock file
    there, or in the temporary directory, is seen by no daemon outside the unit.  The lock in
    the abstract socket namespace is, however each daemon's files are sandboxed."""
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "2")
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 3.0})
    private = tmp_path / "private-tmp"
    private.mkdir()

    def start(name, inside):
        args = ["-m", "bridge.cli", "run", "--config", str(cfg), "--speedup", "2"]
        if not inside:
            return procs.start(args, name)
        # unshare and sh exec the daemon: its pid is the process's
        return procs.start(["-m", "--propagation", "private", "sh", "-c", SANDBOX, "sh", sys.executable, *args], name,
                           program="unshare", extra_env={"TMPDIR": str(private)})
    first = start("bridge", sandboxed == "first")
    assert harness.wait_for(lambda: "in control at" in procs.log("bridge"), 60), procs.log("bridge")
    second = start("bridge2", sandboxed == "second")
    assert wait_exit(second, 30) == 4, procs.log("bridge2")
    assert f"pid {first.pid}" in procs.log("bridge2"), procs.log("bridge2")
    assert first.poll() is None, procs.log("bridge")


def test_the_instance_lock_is_exclusive_names_its_holder_and_leaves_no_file(tmp_path):
    import uuid
    from bridge.common.errors import AlreadyRunning
    from bridge.instance_lock import InstanceLock
    key = f"mavlink udpout:127.0.0.1:1 system {uuid.uuid4().hex}"      # unique: other runs share the namespace
    a, b = InstanceLock(key, tmp_path), InstanceLock(key, tmp_path)
    other = InstanceLock(key + "0", tmp_path)
    a.acquire()
    other.acquire()                                  # another vehicle: its own lock
    with pytest.raises(AlreadyRunning, match=f"pid {os.getpid()}"):
        b.acquire()
    assert a.path.read_text() == f"pid {os.getpid()}, {key}\n"
    a.release()
    assert not a.path.exists()
    b.acquire()                                      # free again once released
    assert b.path.exists()
    b.release()
    other.release()
    assert list(tmp_path.iterdir()) == []


def test_without_unix_sockets_the_lock_file_alone_keeps_one_daemon(tmp_path, monkeypatch, caplog):
    """A sandbox that forbids AF_UNIX (RestrictAddressFamilies without it): said, not raised,
    and the file lock still refuses a second daemon."""
    import socket
    import uuid
    from bridge import instance_lock
    from bridge.common.errors import AlreadyRunning
    real = socket.socket

    def no_unix(family=-1, *a, **kw):
        if family == socket.AF_UNIX:
            raise OSError(97, "Address family not supported by protocol")
        return real(family, *a, **kw)

    monkeypatch.setattr(instance_lock.socket, "socket", no_unix)
    key = f"mavlink udpout:127.0.0.1:1 system {uuid.uuid4().hex}"
    a, b = instance_lock.InstanceLock(key, tmp_path), instance_lock.InstanceLock(key, tmp_path)
    with caplog.at_level("WARNING", logger="depth-bridge"):
        a.acquire()
    assert "no Unix socket here" in caplog.text and a._sock is None
    with pytest.raises(AlreadyRunning, match=f"pid {os.getpid()}"):
        b.acquire()
    a.release()
    b.acquire()
    b.release()


@linux_only
def test_the_instance_lock_holds_whatever_directory_each_daemon_can_write(tmp_path):
    """A daemon under the unit writes its lock file where the unit lets it (its private /tmp:
    /run/lock is read-only there), one started by hand in /run/lock: two directories, one
    vehicle.  The second is refused all the same."""
    import uuid
    from bridge.common.errors import AlreadyRunning
    from bridge.instance_lock import InstanceLock
    key = f"mavlink udpout:127.0.0.1:14550 system {uuid.uuid4().hex}"
    (tmp_path / "unit").mkdir()
    (tmp_path / "hand").mkdir()
    a = InstanceLock(key, tmp_path / "unit")
    a.acquire()
    try:
        with pytest.raises(AlreadyRunning, match=f"pid {os.getpid()}"):
            InstanceLock(key, tmp_path / "hand").acquire()
    finally:
        a.release()
    b = InstanceLock(key, tmp_path / "hand")
    b.acquire()
    b.release()


def test_one_vehicle_is_one_lock_however_its_endpoint_is_spelled():
    from bridge.instance_lock import vehicle_key

    def key(endpoint, **can):
        cfg = {"outputs": {"actuators": "can" if can else "mavlink"},
               "mavlink": {"endpoint": endpoint, "autopilot_system_id": 1},
               "can": {"interface": "socketcand", "channel": "vcan0", "port": 29536, **can}}
        return vehicle_key(cfg)
    assert key("udpout:localhost:14550") == key("udpout:127.0.0.1:14550")
    assert key("udp:127.0.0.1:14550") == key("udpin:127.0.0.1:14550")
    assert key("udpout:127.0.0.1:14550") != key("udpout:127.0.0.1:14551")
    assert key("", host="localhost") == key("", host="127.0.0.1")


@linux_only
@pytest.mark.skipif(os.geteuid() != 0, reason="another user's lock file needs root to make")
@pytest.mark.parametrize("holder_alive", [True, False])
def test_another_users_lock_file_refuses_or_yields_but_never_crashes(tmp_path, holder_alive):
    """The unit's UMask=0027 made the lock file 0640: another user could not open it at all, and
    its daemon died with a PermissionError traceback (exit 1, restarted every 2 s), whether the
    holder was alive or long dead.  Now the file is made 0644 whatever the umask; and a file
    nobody else may read (left by a killed daemon) yields to the socket lock."""
    import subprocess
    import uuid
    from bridge.instance_lock import InstanceLock
    shared = tmp_path / "lock"
    shared.mkdir()
    shared.chmod(0o1777)
    tmp_path.chmod(0o755)
    key = f"mavlink udpout:127.0.0.1:14550 system {uuid.uuid4().hex}"
    old = os.umask(0o027)
    try:
        held = InstanceLock(key, shared)
        held.acquire()
    finally:
        os.umask(old)
    assert held.path.stat().st_mode & 0o777 == 0o644
    if not holder_alive:
        path = held.path
        held.release()
        path.write_text("pid 1, left by a killed daemon\n")
        path.chmod(0o600)                               # as the unit's umask would leave it (0640) or worse
    code = ("import sys; sys.path.insert(0, sys.argv[1]);\n"
            "from bridge.instance_lock import InstanceLock\n"
            "from bridge.common.errors import AlreadyRunning\n"
            "try:\n    InstanceLock(sys.argv[2], __import__('pathlib').Path(sys.argv[3])).acquire(); print('took it')\n"
            "except AlreadyRunning as e:\n    print('refused:', e)\n")

    def drop():
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)
    from tests.integration.test_systemd import interpreter_for_nobody
    python, env = interpreter_for_nobody(drop)
    root = str(Path(__file__).resolve().parents[2])
    r = subprocess.run([python, "-c", code, root, key, str(shared)], preexec_fn=drop, capture_output=True,
                       text=True, timeout=60, env=env, cwd=root)
    assert r.returncode == 0, r.stderr
    if holder_alive:
        assert r.stdout.startswith("refused:") and f"pid {os.getpid()}" in r.stdout, r.stdout
        held.release()
    else:
        assert r.stdout.startswith("took it"), r.stdout
