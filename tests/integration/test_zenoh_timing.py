"""Publishing never delays the control loop: tick lateness with no router, a stalled subscriber, a frozen router.

The tests assert a loose bound (no overrun at 50 Hz); the figures come from
the same cases run longer:

    .venv/bin/python -m tests.integration.test_zenoh_timing --seconds 20

which prints a Markdown table (ticks, overruns, lateness median / p99 / max,
records published, the slowest put) for every case.
"""
from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from sim import harness
from tests.support.zenoh import bridge_stats, daemon_config, watch_cmd

RATE_HZ = 50.0
CASES = ("zenoh-off", "no-router", "router+watcher", "stalled-subscriber-via-router",
         "stalled-subscriber-direct", "frozen-router")

# A subscriber whose callback never returns: its receive path stops, the TCP window closes,
# and whoever sends to it (router or vehicle) finds its queue full.
STALLED = """
import time, zenoh
from bridge.common.zenoh_config import session_config
zc = session_config(mode={mode!r}, connect=[{ep!r}], listen=[])
zc.insert_json5("transport/link/tcp/so_rcvbuf", "4096")     # small buffers: the stall bites in a second
zc.insert_json5("connect/retry", '{{"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 1}}')
s = zenoh.open(zc)
s.declare_subscriber("auv/**", lambda smp: time.sleep(3600))
print("stalled subscriber ready", flush=True)
time.sleep(3600)
"""


def run_case(tmp: Path, case: str, seconds: float) -> dict:
    """Run the daemon at 50 Hz for `seconds` against the simulator in one Zenoh situation."""
    tmp.mkdir(parents=True, exist_ok=True)
    procs = harness.Procs(tmp)
    zport, vport, uport = harness.free_tcp_port(), harness.free_tcp_port(), harness.free_udp_port()
    router_ep, vehicle_ep = f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{vport}"
    try:
        zen = {"connect": [router_ep]}
        if case == "zenoh-off":
            zen = {"enabled": False}
        elif case == "stalled-subscriber-direct":
            # The vehicle is a peer listening for shore; the stalled subscriber links to it directly.
            # Small socket buffers and batches (Zenoh queues 2 batches of 64 KB per priority by
            # default: 6 s of telemetry) so that the vehicle's queue to it fills within a second.
            (tmp / "small-buffers.json5").write_text(
                '{ scouting: { multicast: { enabled: false }, gossip: { enabled: false } }, '
                'transport: { link: { tcp: { so_sndbuf: 4096, so_rcvbuf: 4096 }, tx: { batch_size: 8192 } } } }')
            zen = {"mode": "peer", "connect": [], "listen": [vehicle_ep], "config_file": "small-buffers.json5"}
        if case in ("router+watcher", "stalled-subscriber-via-router", "frozen-router"):
            procs.start(watch_cmd("--listen", router_ep, "--quiet", "--duration", str(seconds + 10)), "watch")
            assert harness.wait_for(lambda: _accepts(zport), 10), procs.log("watch")
        if case == "stalled-subscriber-via-router":
            procs.start(["-c", STALLED.format(mode="client", ep=router_ep)], "stalled")
        if case == "stalled-subscriber-direct":      # a peer: it retries until the vehicle listens
            procs.start(["-c", STALLED.format(mode="peer", ep=vehicle_ep)], "stalled")
            assert harness.wait_for(lambda: "ready" in procs.log("stalled"), 10), procs.log("stalled")
        procs.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{uport}", "--initial-depth", "5"],
                    "vehicle")
        cfg = daemon_config(tmp, uport, controller={"rate_hz": RATE_HZ}, setpoint={"source": "fixed", "depth_m": 5.0},
                            zenoh=zen)
        trace = tmp / "bridge.csv"
        b = procs.start(["-m", "bridge.cli", "run", "--config", str(cfg), "--duration", str(seconds),
                         "--trace", str(trace)], "bridge")
        if case == "frozen-router":
            assert harness.wait_for(lambda: "auv1 ALIVE" in procs.log("watch"), 5), procs.log("watch")
            t_frozen = time.monotonic()
            procs.procs[0].send_signal(signal.SIGSTOP)        # depth-watch, the router, frozen
            time.sleep(max(0.5, seconds - 2.5))
            procs.procs[0].send_signal(signal.SIGCONT)
            frozen_s = time.monotonic() - t_frozen
        rc = b.wait(seconds + 20)
        assert rc == 0, procs.log("bridge")[-3000:]
        if "stalled" in case:
            assert "stalled subscriber ready" in procs.log("stalled"), procs.log("stalled")
        log = procs.log("bridge")
        watch_log = procs.log("watch")
    finally:
        procs.stop_all()
    tr = harness.read_trace(trace)
    keep = tr["t_s"] >= 0.5                      # after start-up (imports, first sample)
    lat = tr["lateness_s"][keep]
    worst_t = float(tr["t_s"][keep][np.argmax(lat)])
    st = bridge_stats(log)
    z = st["transports"].get("zenoh", {})
    return {"case": case, "seconds": seconds, "ticks": st["ticks"], "overruns": st["overruns"],
            "skipped_ticks": st["skipped_ticks"], "lateness_median_ms": float(np.median(lat) * 1e3),
            "lateness_p99_ms": float(np.percentile(lat, 99) * 1e3), "lateness_max_ms": float(lat.max() * 1e3),
            "records_published": z.get("records_published"), "records_unsent": z.get("records_unsent_no_session"),
            "records_dropped_queue": z.get("records_dropped_queue"),
            "put_max_ms": None if z.get("put_max_s") is None else z["put_max_s"] * 1e3,
            "session_open_failures": z.get("session_open_failures"), "worst_tick_t_s": worst_t,
            "frozen_s": frozen_s if case == "frozen-router" else None,
            "alive_lines": watch_log.count("auv1 ALIVE"), "gone_lines": watch_log.count("auv1 GONE")}


def _accepts(port: int) -> bool:
    import socket
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _check(r: dict) -> None:
    # Loose by design (two cores shared with the simulator, the router and whatever else runs): a
    # publisher that held the loop (a blocking put, a session open in the loop thread) would miss
    # deadlines by seconds and skip hundreds of ticks; scheduling noise skips a few at most.
    assert r["overruns"] <= 2 and r["skipped_ticks"] <= 10, r
    assert r["ticks"] >= 0.95 * r["seconds"] * RATE_HZ, r


pytestmark = [pytest.mark.integration, pytest.mark.timing]


def test_no_router_at_all_changes_nothing(tmp_path):
    r = run_case(tmp_path, "no-router", 6.0)
    print(r)
    _check(r)
    assert r["records_published"] == 0 and r["session_open_failures"] >= 3 and r["records_unsent"] > 0


def test_a_stalled_subscriber_linked_to_the_vehicle_changes_nothing(tmp_path):
    r = run_case(tmp_path, "stalled-subscriber-direct", 8.0)
    print(r)
    _check(r)
    # The stall bit (a DROP put waits wait_before_drop, 1 ms, once the queue is full) and no put
    # blocked (BLOCK would wait up to 5 s, then close the link).
    assert 0.9 <= r["put_max_ms"] < 100.0, r
    assert r["records_published"] == r["ticks"] and r["records_dropped_queue"] == 0, r


def test_a_frozen_router_changes_nothing(tmp_path):
    r = run_case(tmp_path, "frozen-router", 7.0)
    print(r)
    _check(r)
    # The router noticed the vehicle's link gone (lease) and saw it come back by itself after the thaw.
    assert r["alive_lines"] == 2 and r["gone_lines"] >= 1, r       # (and a last GONE when the run ends)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--cases", nargs="*", default=list(CASES))
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for case in args.cases:
            r = run_case(Path(d) / case, case, args.seconds)
            rows.append(r)
            print(r, file=sys.stderr)
    cols = ("case", "ticks", "overruns", "lateness_median_ms", "lateness_p99_ms", "lateness_max_ms",
            "records_published", "put_max_ms")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
