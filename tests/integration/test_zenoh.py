"""depth-bridge over Zenoh against the simulated vehicle: real processes, Zenoh on 127.0.0.1 only.

Topology as documented: the vehicle's daemon is a Zenoh client of a shore
router (here the test process's own router session, or depth-watch as the
router); multicast scouting and gossip are off everywhere.
"""
import json
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from bridge.transports.zenoh import EVENT_FIELDS, TELEMETRY_FIELDS
from sim import harness
from tests.support.zenoh import Collector, bridge_stats, daemon_config, json_lines, run_watch, watch_cmd

pytestmark = pytest.mark.integration


def _listening(port):
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


def _wait_exit(p, timeout_s):
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        return None


@pytest.mark.timing
def test_telemetry_at_50_hz_nothing_lost_documented_fields_and_status(procs, tmp_path, zs):
    """10 s at 50 Hz through a router: every record arrives, in order, with the documented fields."""
    zport, uport = harness.free_tcp_port(), harness.free_udp_port()
    zs.router(zport)
    shore = zs.client(zport)
    col = Collector(shore, "auv/*/depth/telemetry", "auv/*/depth/events", liveliness="auv/*/alive")
    procs.vehicle(uport, "--initial-depth", "5")
    cfg = daemon_config(tmp_path, uport, controller={"rate_hz": 50.0},
                        setpoint={"source": "fixed", "depth_m": 6.0},
                        zenoh={"connect": [f"tcp/127.0.0.1:{zport}"], "vehicle": "auv1"})
    b = procs.bridge(cfg, "--duration", "10")
    assert col.wait(lambda c: len(c.records("telemetry")) >= 100, 10), procs.log("bridge")
    # The status query while it runs.
    replies = list(shore.get("auv/auv1/depth/status", timeout=3))
    assert len(replies) == 1 and replies[0].ok is not None
    assert str(replies[0].ok.encoding) == "application/json"
    st = json.loads(replies[0].ok.payload.to_string())
    assert st["schema"] == 1 and st["kind"] == "status" and st["vehicle"] == "auv1"
    assert set(st["state"]) == set(TELEMETRY_FIELDS) and st["state"]["setpoint_m"] == 6.0
    assert st["config"]["rate_hz"] == 50.0 and st["config"]["setpoint"]["source"] == "fixed"
    assert st["config"]["zenoh"]["mode"] == "client" and st["config"]["zenoh"]["lease_s"] == 2.0
    assert st["counters"]["loop"]["ticks"] >= 100 and st["counters"]["loop"]["overruns"] == 0
    assert st["counters"]["transports"]["zenoh"]["status_queries"] == 1
    assert st["counters"]["transports"]["mavlink"]["rx"] > 0
    assert _wait_exit(b, 15) == 0, procs.log("bridge")
    assert col.wait(lambda c: c.select("alive", "gone"), 3)
    time.sleep(0.2)
    tel = col.select("telemetry", "put")
    recs = [i[3] for i in tel]
    stats = bridge_stats(procs.log("bridge"))
    zc = stats["transports"]["zenoh"]
    # Nothing lost: one record per tick, seq 1..N without a gap, every one published and received.
    assert len(recs) == stats["ticks"] == zc["records_published"], (len(recs), stats["ticks"], zc)
    assert [r["seq"] for r in recs] == list(range(1, len(recs) + 1))
    assert zc["records_dropped_queue"] == 0 and zc["put_errors"] == 0
    assert all(i[4] == "application/json" for i in tel)
    assert all(tuple(r) == TELEMETRY_FIELDS for r in recs)
    assert all(r["schema"] == 1 and r["kind"] == "telemetry" and r["vehicle"] == "auv1" for r in recs)
    # At the control rate: mission time steps of 20 ms (or a multiple, exactly where the loop skipped
    # ticks after an overrun), and arrivals at about 50 per second.
    steps = np.diff(np.array([r["t_s"] for r in recs])) / 0.02
    assert np.allclose(steps, np.round(steps), atol=1e-6) and steps.min() > 0.5
    assert int(round(steps.sum())) - len(steps) == stats["skipped_ticks"]
    arrivals = np.array([i[0] for i in tel])
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert 47.0 < rate < 53.0, rate
    # In control from the first tick it could be (the vehicle armed, the source checked) on.
    first = next(i for i, r in enumerate(recs) if r["in_control"])
    ok = [r for r in recs[first:] if r["in_control"]]
    assert len(ok) > 0.95 * len(recs[first:]) and first < 0.25 * len(recs)     # arming: a heartbeat or two
    r = ok[-1]
    assert isinstance(r["depth_m"], float) and r["setpoint_m"] == 6.0
    assert r["error_m"] == pytest.approx(r["setpoint_m"] - r["depth_m"])
    assert r["pwm_cmd"] % 10 == 0 and r["ballast_cmd"] in (-1, 0, 1) and r["failsafe"] is None
    assert 0.0 <= r["sample_age_s"] < 0.2 and 0.0 <= r["lateness_s"] < 0.02
    # Start and stop events, documented fields.
    ev = col.records("events")
    # start and stop, and between them only the autopilot armed by the daemon at start (the
    # hold while it was disarmed, its own STATUSTEXT), no other failsafe
    kinds = [e["event"] for e in ev]
    assert kinds[0] == "start" and kinds[-1] == "stop", kinds
    between = [e for e in ev[1:-1] if not (e["event"] in ("vehicle", "autopilot_text")
                                           or "vehicle_disarmed" in e["text"])]
    assert between == [], between
    assert all(tuple(e) == EVENT_FIELDS for e in ev)
    assert col.select("alive", "alive")


def test_failsafe_entry_and_exit_are_events_and_visible_in_telemetry(procs, tmp_path, zs):
    zport, uport = harness.free_tcp_port(), harness.free_udp_port()
    zs.router(zport)
    col = Collector(zs.client(zport), "auv/auv1/depth/telemetry", "auv/auv1/depth/events")
    # The fault window counts from the vehicle's start, so the daemon starts first and the vehicle
    # once the daemon runs (a CI run saw the daemon start late and the dropout come 3.3 s into its
    # flight, not 5): the vehicle then hears the daemon at once, and its clock starts with its first
    # sample, the daemon's first depth.
    cfg = daemon_config(tmp_path, uport, setpoint={"source": "fixed", "depth_m": 5.0},
                        failsafe={"recovery_s": 1.0, "startup_timeout_s": 60.0},
                        zenoh={"connect": [f"tcp/127.0.0.1:{zport}"]})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "30")
    procs.wait_running()
    procs.vehicle(uport, "--initial-depth", "5", "--speedup", "5", "--fault", "depth-dropout:10:13")
    assert _wait_exit(b, 25) == 0, procs.log("bridge")
    assert col.wait(lambda c: any(e["event"] == "stop" for e in c.records("events")), 3)
    every = col.records("events")
    assert [e["seq"] for e in every] == list(range(1, len(every) + 1))
    # The dropout's, among the autopilot's own (disarmed at boot, armed by the daemon, its texts).
    ev = [e for e in every if e["event"] in ("start", "stop") or "depth_stale" in e["text"]]
    kinds = [e["event"] for e in ev]
    assert kinds == ["start", "failsafe_entered", "failsafe_cleared", "stop"], kinds
    assert any(e["event"] == "autopilot_text" and e["text"] == "Arming motors" for e in every), every
    entered, cleared = ev[1], ev[2]
    assert entered["severity"] == "critical" and "depth_stale" in entered["text"] and "surface" in entered["text"]
    assert cleared["severity"] == "notice" and "depth_stale cleared" in cleared["text"]
    # The dropout starts at vehicle time 10 s and the sample times out 1 s later.
    tel = col.records("telemetry")
    t_first = next(r["t_s"] for r in tel if r["depth_m"] is not None)
    assert 10.0 < entered["t_s"] - t_first < 12.5 and cleared["t_s"] > entered["t_s"] + 2.0, (entered, t_first)
    during = [r for r in tel if entered["t_s"] <= r["t_s"] < cleared["t_s"]]
    assert during and all(r["failsafe"] == "surface" and r["ballast_cmd"] == -1 and not r["in_control"]
                          for r in during)
    assert tel[-1]["failsafe"] is None


def test_liveliness_ends_within_seconds_on_sigkill_and_on_a_frozen_daemon(procs, tmp_path, zs):
    """SIGKILL: the router sees the TCP link close at once.  SIGSTOP: only the 2 s lease tells."""
    zport = harness.free_tcp_port()
    zs.router(zport)
    col = Collector(zs.client(zport), "auv/*/depth/telemetry", liveliness="auv/*/alive")
    bridges = {}
    for name in ("auv1", "auv2"):
        uport = harness.free_udp_port()
        procs.vehicle(uport, "--initial-depth", "3", name=f"vehicle-{name}")
        cfg = daemon_config(tmp_path, uport, name=f"{name}.toml",
                            zenoh={"connect": [f"tcp/127.0.0.1:{zport}"], "vehicle": name})
        bridges[name] = procs.bridge(cfg, name=f"bridge-{name}")
    assert col.wait(lambda c: len(c.select("auv1/alive", "alive")) and len(c.select("auv2/alive", "alive")), 10)
    assert col.wait(lambda c: len(c.select("auv2/depth/telemetry")) > 5, 5)
    t_kill = time.monotonic()
    bridges["auv1"].send_signal(signal.SIGKILL)
    assert col.wait(lambda c: c.select("auv1/alive", "gone"), 3.0), "no DELETE within 3 s of SIGKILL"
    dt_kill = col.select("auv1/alive", "gone")[0][0] - t_kill
    t_stop = time.monotonic()
    bridges["auv2"].send_signal(signal.SIGSTOP)
    try:
        assert col.wait(lambda c: c.select("auv2/alive", "gone"), 4.0), "no DELETE within 4 s of SIGSTOP"
        dt_stop = col.select("auv2/alive", "gone")[0][0] - t_stop
    finally:
        bridges["auv2"].send_signal(signal.SIGCONT)
    print(f"liveliness DELETE after SIGKILL {dt_kill * 1e3:.0f} ms, after SIGSTOP {dt_stop:.2f} s")
    assert dt_kill < 3.0 and 0.5 < dt_stop < 3.5


def test_depth_watch_as_the_router_shows_a_fleet_and_a_vehicle_going_away(procs, tmp_path):
    """depth-watch --listen is the router; two vehicles (clients) show up in one view; one is killed."""
    zport = harness.free_tcp_port()
    rec = tmp_path / "fleet.jsonl"
    w = procs.start(watch_cmd("--listen", f"tcp/127.0.0.1:{zport}", "--duration", "30", "--interval", "0.5",
                              "--record", str(rec)), "watch")
    assert harness.wait_for(lambda: _listening(zport), 15), procs.log("watch")      # the router is up
    bridges = {}
    for name, depth in (("auv1", 3.0), ("auv2", 7.0)):
        uport = harness.free_udp_port()
        procs.vehicle(uport, "--initial-depth", str(depth), name=f"vehicle-{name}")
        cfg = daemon_config(tmp_path, uport, name=f"{name}.toml", setpoint={"source": "fixed", "depth_m": depth},
                            zenoh={"connect": [f"tcp/127.0.0.1:{zport}"], "vehicle": name})
        bridges[name] = procs.bridge(cfg, name=f"bridge-{name}")
    assert harness.wait_for(lambda: "auv1 ALIVE" in procs.log("watch") and "auv2 ALIVE" in procs.log("watch"), 8), \
        procs.log("watch") + procs.log("bridge-auv1")
    time.sleep(1.5)
    # The status query through depth-watch's router, from another depth-watch.
    r = run_watch("status", "*", "--connect", f"tcp/127.0.0.1:{zport}", "--json")
    assert r.returncode == 0, r.stderr
    st = {d["vehicle"]: d for d in json_lines(r.stdout)}
    assert set(st) == {"auv1", "auv2"} and st["auv2"]["config"]["setpoint"]["depth_m"] == 7.0
    t_kill = time.time()
    bridges["auv2"].send_signal(signal.SIGKILL)
    assert harness.wait_for(lambda: "auv2 GONE" in procs.log("watch"), 3.0), procs.log("watch")[-2000:]
    time.sleep(0.8)                                 # one more view
    w.send_signal(signal.SIGINT)
    assert _wait_exit(w, 5) == 0, procs.log("watch")
    out = procs.log("watch")
    views = [blk for blk in out.split("--- ") if "vehicle(s)" in blk]
    both = [v for v in views if "auv1 " in v and "auv2 " in v and "2 vehicle(s)" in v]
    assert both, out[-3000:]
    line = next(ln for ln in both[-1].splitlines() if ln.startswith("auv1 "))
    assert " alive " in line and "depth    3.00 m" in line and "sp    3.00 m" in line and "failsafe none" in line
    assert "auv2 GONE (liveliness ended)" in out
    assert any(ln.startswith("auv2 ") and " GONE " in ln for ln in views[-1].splitlines())
    items = [json.loads(x) for x in rec.read_text().splitlines()]
    gone = [i for i in items if i["kind"] == "gone"]
    assert [i["record"]["vehicle"] for i in gone] == ["auv2"] and gone[0]["rx_wall_s"] - t_kill < 3.0
    tel = [i for i in items if i["kind"] == "telemetry"]
    assert {i["record"]["vehicle"] for i in tel} == {"auv1", "auv2"}
    # depth-watch plot draws the recording.
    r = run_watch("plot", str(rec), "--out", str(tmp_path / "fleet.png"))
    assert r.returncode == 0 and (tmp_path / "fleet.png").stat().st_size > 10_000, r.stderr


def test_depth_watch_count_once_json_csv_and_no_router(procs, tmp_path, zs):
    zport, uport = harness.free_tcp_port(), harness.free_udp_port()
    # Nothing listening: a clear error and exit 3.
    r = run_watch("--connect", f"tcp/127.0.0.1:{zport}", "--once")
    assert r.returncode == 3 and "no Zenoh session" in r.stderr and "nothing listening there" in r.stderr
    assert "credentials" not in r.stderr                      # none were given
    zs.router(zport)
    # Its listen port held by another process: said so, not blamed on anything else.
    r = run_watch("--listen", f"tcp/127.0.0.1:{zport}", "--once")
    assert r.returncode == 3 and f"cannot listen on tcp/127.0.0.1:{zport}" in r.stderr, r.stderr
    assert "in use" in r.stderr and "credentials" not in r.stderr
    procs.vehicle(uport, "--initial-depth", "4")
    cfg = daemon_config(tmp_path, uport, controller={"rate_hz": 20.0},
                        zenoh={"connect": [f"tcp/127.0.0.1:{zport}"], "telemetry_rate_hz": 5.0})
    procs.bridge(cfg)
    r = run_watch("--connect", f"tcp/127.0.0.1:{zport}", "--json", "--count", "10", "--record",
                  str(tmp_path / "t.csv"))
    assert r.returncode == 0, r.stderr
    items = [i for i in json_lines(r.stdout) if i["kind"] == "telemetry"]
    assert len(items) == 10 and all(i["encoding"] == "application/json" for i in items)
    t = [i["record"]["t_s"] for i in items]
    assert np.allclose(np.diff(t), 0.2, atol=1e-9)                      # decimated 20 Hz -> 5 Hz
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].startswith("rx_wall_s,vehicle,seq,t_s") and len(rows) == 11
    r = run_watch("--connect", f"tcp/127.0.0.1:{zport}", "--once")
    assert r.returncode == 0, r.stderr
    assert "1 vehicle(s)" in r.stdout and "auv1 " in r.stdout and " alive " in r.stdout
