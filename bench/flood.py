"""What a junk flood costs the daemon: the price of dropping one datagram from a stranger.

Registered in bench/run.py as "flood".  A MavlinkNode on udpin, locked to its
autopilot, is sent batches of random datagrams from other source ports; each
batch is drained by one ``service`` pass.  The floor is a bare
``recvfrom_into`` loop over the same batch on a plain socket, in the same run:
the ratio is what the peer check, the counting and the bounded log add.
Then a ground-station link that no ground station has spoken on (it looks at
everyone's datagrams): junk that starts like a MAVLink frame, and one pass
over datagrams packed with 5000 empty frames, which pymavlink's parser alone
would take seconds over.
"""
from __future__ import annotations

import os
import socket
import statistics
import tempfile
import time
from pathlib import Path

from bridge.common.clock import Clock
from bridge.common.mavlink_codec import connect, mavlink
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.transports.mavlink import MavlinkNode
from sim import harness

BATCH = 2000           # datagrams per pass: well inside the socket buffer


def _send(socks, port, blobs, n):
    for i in range(n):
        socks[i % len(socks)].sendto(blobs[i % len(blobs)], ("127.0.0.1", port))


def bench_flood(opts) -> dict:
    rounds = 10 if opts.quick else 40
    tmp = Path(tempfile.mkdtemp(prefix="bench-flood-"))
    port = harness.free_udp_port()
    cfg = DaemonConfig(harness.write_config(tmp / "b.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{port}"}))
    clock = Clock()
    node = MavlinkNode(cfg, DepthValidator(-1.0, 300.0, 3.0, 1.0), clock.now, from_monotonic=clock.from_monotonic)
    ap = connect(f"udpout:127.0.0.1:{port}", 1, 1)
    floor_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    floor_sock.bind(("127.0.0.1", 0))
    floor_sock.setblocking(False)
    floor_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(64)]
    blobs = [os.urandom(1 + (i * 37) % 280) for i in range(256)]
    buf = bytearray(65535)
    per_node, per_floor = [], []
    try:
        ap.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 19, 4)
        time.sleep(0.05)
        node.service(0.0)                                   # locked to the autopilot
        for _ in range(rounds):
            _send(senders, port, blobs, BATCH)
            time.sleep(0.02)
            t0 = time.perf_counter_ns()
            node.service(0.0)
            per_node.append((time.perf_counter_ns() - t0) / BATCH / 1e3)
            _send(senders, floor_sock.getsockname()[1], blobs, BATCH)
            time.sleep(0.02)
            t0 = time.perf_counter_ns()
            n = 0
            try:
                while True:
                    floor_sock.recvfrom_into(buf)
                    n += 1
            except BlockingIOError:
                pass
            per_floor.append((time.perf_counter_ns() - t0) / max(n, 1) / 1e3)
        dropped = node.counters().get("rx_foreign", 0)
    finally:
        for s in senders:
            s.close()
        floor_sock.close()
        ap.close()
        node.close()
    gcs_us, packed_ms = _bench_gcs(rounds)
    med_n, med_f = statistics.median(per_node), statistics.median(per_floor)
    rows = [
        ("drop one foreign datagram, median", round(med_n, 2), "us", f"{rounds} passes of {BATCH}, 64 senders"),
        ("bare recvfrom_into, median", round(med_f, 2), "us", "the floor: the same datagrams, a plain socket"),
        ("drop / bare", round(med_n / med_f, 2), "x", "the peer check, counting and bounded log"),
        ("datagrams a second one core could drop", int(1e6 / med_n), "/s", "at the median cost"),
        ("open ground-station link: one datagram of junk that starts like a frame, median",
         round(statistics.median(gcs_us), 2), "us", "1-1400 random bytes after a 12-byte header: one frame "
                                                 "parsed, the rest dropped"),
        ("open ground-station link: a pass over 60 kB datagrams packed with frames, median",
         round(statistics.median(packed_ms), 2), "ms", f"{PACKED} datagrams of 5000 empty frames waiting; "
                                                        "the parse is bounded (FRAMES_MAX, DRAIN_MAX)"),
    ]
    return {"rows": rows, "dropped": dropped, "node_us": per_node, "floor_us": per_floor,
            "gcs_junk_us": gcs_us, "gcs_packed_pass_ms": packed_ms}


PACKED = 20            # 60 kB datagrams waiting at a pass


def _bench_gcs(rounds: int) -> tuple[list[float], list[float]]:
    """A udpin ground-station link no ground station has spoken on: everyone's datagrams are
    looked at.  Junk that starts like a MAVLink frame reaches the parser's bounded share."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-flood-gcs-"))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    gport = harness.free_udp_port()
    cfg = DaemonConfig(harness.write_config(tmp / "b.toml", mavlink={
        "endpoint": f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", "gcs_endpoint": f"udpin:127.0.0.1:{gport}"}))
    clock = Clock()
    node = MavlinkNode(cfg, DepthValidator(-1.0, 300.0, 3.0, 1.0), clock.now, from_monotonic=clock.from_monotonic)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(64)]
    blobs = [bytes([0xFD, 0, 0]) + os.urandom(9 + (i * 37) % 1400) for i in range(256)]
    packed = bytes([0xFD, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]) * 5000
    per_junk, per_pass = [], []
    try:
        def seen():
            c = node.counters()
            return c.get("rx_junk", 0) + c.get("bad_truncated", 0)

        def drain_all():
            while True:
                n = seen()
                node.service(0.0)
                if seen() == n:
                    return
        for _ in range(rounds):
            _send(senders, gport, blobs, BATCH)
            time.sleep(0.02)
            n0, t0 = seen(), time.perf_counter_ns()
            node.service(0.0)                               # a pass reads up to DRAIN_MAX frames
            per_junk.append((time.perf_counter_ns() - t0) / max(seen() - n0, 1) / 1e3)
            drain_all()
            for _ in range(PACKED):
                senders[0].sendto(packed, ("127.0.0.1", gport))
            time.sleep(0.02)
            t0 = time.perf_counter_ns()
            node.service(0.0)
            per_pass.append((time.perf_counter_ns() - t0) / 1e6)
            drain_all()
    finally:
        for s in senders:
            s.close()
        vehicle.close()
        node.close()
    return per_junk, per_pass
