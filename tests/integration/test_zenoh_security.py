"""Commands from shore need Zenoh authentication and access control; telemetry over mutual TLS.

The vehicle's own session is the gate: it listens with a usrpwd dictionary
and an ACL (config/zenoh-vehicle-commands.json5), so only the user "shore",
connected to the vehicle directly, can reach its command queryable.
"""
import json
import shutil
import time

import pytest
from pymavlink import mavutil

from sim import harness
from tests.support.zenoh import (SHORE_PW, CONFIG, Collector, daemon_config, loopback, make_certs, run_watch,
                                      watch_cmd)

pytestmark = pytest.mark.integration


def _setpoint_now(col):
    return col.records("telemetry")[-1]["setpoint_m"]


def _wait_setpoint(col, z, timeout_s=2.0):
    return col.wait(lambda c: _setpoint_now(c) == z, timeout_s)


def test_setpoint_accepted_only_from_the_authenticated_authorised_user(commanded, procs):
    c = commanded
    col, vehicle_ep, router_ep = c["col"], f"tcp/127.0.0.1:{c['pv']}", f"tcp/127.0.0.1:{c['pr']}"
    pw = lambda name: str(c["tmp"] / name)                                  # noqa: E731
    assert _setpoint_now(col) == 3.0
    # The operator, authenticated, straight to the vehicle: beyond [setpoint] max_m refused (never
    # clamped), inside it accepted and applied.
    r = run_watch("setpoint", "auv1", "12", "--connect", vehicle_ep, "--user", "shore", "--password-file", pw("shore.pw"))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "auv1 setpoint: REFUSED (setpoint 12 m from zenoh refused: outside [setpoint] min_m..max_m" in r.stdout
    r = run_watch("setpoint", "auv1", "7", "--connect", vehicle_ep, "--user", "shore", "--password-file", pw("shore.pw"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "auv1 setpoint: accepted (ok); setpoint in force 7.00 m" in r.stdout
    assert _wait_setpoint(col, 7.0), "the accepted setpoint is not in the telemetry"
    ev = [e for e in col.records("events") if e["event"] == "setpoint"]
    assert ev and "setpoint 7.00 m from zenoh" in ev[-1]["text"]
    # No credentials, a wrong password: the vehicle refuses the link itself.
    r = run_watch("setpoint", "auv1", "1", "--connect", vehicle_ep)
    assert r.returncode == 3 and "no Zenoh session" in r.stderr, r.stdout + r.stderr
    r = run_watch("setpoint", "auv1", "1", "--connect", vehicle_ep, "--user", "shore", "--password-file",
                  pw("wrong.pw"))
    assert r.returncode == 3, r.stdout + r.stderr
    # An authenticated user the ACL does not name for commands: the query never reaches the daemon.
    r = run_watch("setpoint", "auv1", "1", "--connect", vehicle_ep, "--user", "guest", "--password-file",
                  pw("guest.pw"), "--timeout", "1.5")
    assert r.returncode == 4 and "no answer" in r.stderr, r.stdout + r.stderr
    # ... though the guest may read the status, which shows no command arrived but the operator's.
    r = run_watch("status", "auv1", "--connect", vehicle_ep, "--user", "guest", "--password-file", pw("guest.pw"),
                  "--json")
    assert r.returncode == 0, r.stderr
    z = json.loads(r.stdout)["counters"]["transports"]["zenoh"]
    assert z["commands_received"] == 2 and z["commands_applied"] == 1          # the operator's two
    # Through the shore router (unauthenticated there): the vehicle did not authenticate the sender: refused.
    r = run_watch("setpoint", "auv1", "1", "--connect", router_ep, "--timeout", "1.5")
    assert r.returncode == 4, r.stdout + r.stderr
    time.sleep(0.3)
    assert _setpoint_now(col) == 7.0
    # The operator again: an in-range setpoint, answered "ok" with the setpoint in force.
    r = run_watch("set", "auv1", "5.5", "--connect", vehicle_ep, "--user", "shore", "--password-file", pw("shore.pw"),
                  "--json")
    assert r.returncode == 0, r.stderr
    ans = json.loads(r.stdout)
    assert ans["accepted"] and ans["reason"] == "ok" and ans["setpoint_m"] == 5.5 and ans["schema"] == 1
    assert _wait_setpoint(col, 5.5)


def test_bad_commands_are_refused_with_reasons_counted_and_change_nothing(commanded, zs):
    c = commanded
    col = c["col"]
    s = zs.open(loopback("client", connect=[f"tcp/127.0.0.1:{c['pv']}"], user="shore", password=SHORE_PW))
    time.sleep(0.3)

    def ask(name, payload):
        replies = list(s.get(f"auv/auv1/depth/cmd/{name}", payload=payload, timeout=3))
        assert len(replies) == 1, (name, payload)
        r = replies[0]
        if r.ok is not None:
            return True, json.loads(r.ok.payload.to_string())
        return False, json.loads(r.err.payload.to_string())

    bad = [
        ("setpoint", "{depth_m: 4}", "not JSON"),
        ("setpoint", '{"depth": 4}', "unknown key(s) 'depth'"),
        ("setpoint", '{"depth_m": "4"}', "must be a number"),
        ("setpoint", '{"depth_m": 50}', "deeper than the max-depth failsafe [failsafe] max_depth_m = 20"),
        ("setpoint", '{"depth_m": -2}', "above the surface"),
        ("setpoint", "[4]", "must be a JSON object"),
        ("dive", "{}", "unknown command 'dive'"),
        ("*", "{}", "names one vehicle and one command"),
    ]
    for name, payload, reason in bad:
        ok, doc = ask(name, payload)
        assert not ok and not doc["accepted"] and reason in doc["reason"], (name, payload, doc)
        assert doc["setpoint_m"] == 3.0 and doc["kind"] == "command_reply"
    time.sleep(0.2)
    assert _setpoint_now(col) == 3.0
    # hold: the current depth; resume: the configured setpoint.
    depth = col.records("telemetry")[-1]["depth_m"]
    ok, doc = ask("hold", "")
    assert ok and doc["accepted"] and doc["setpoint_m"] == pytest.approx(depth, abs=0.05)
    assert _wait_setpoint(col, doc["setpoint_m"])
    ok, doc = ask("setpoint", '{"depth_m": 6}')
    assert ok and doc["setpoint_m"] == 6.0
    ok, doc = ask("resume", "{}")
    assert ok and doc["setpoint_m"] == 3.0
    assert _wait_setpoint(col, 3.0)
    st = json.loads(list(s.get("auv/auv1/depth/status", timeout=3))[0].ok.payload.to_string())
    z = st["counters"]["transports"]["zenoh"]
    assert z["commands_received"] == len(bad) + 3 and z["commands_applied"] == 3
    assert z["commands_refused"] == {"malformed": 2, "invalid": 2, "unknown_command": 2}
    assert z["commands_refused_by_daemon"] == 2                     # the two out-of-range depths
    # every refusal is an event and in the log, those the loop decides (the depth against the
    # surface and the max-depth failsafe) as those refused on arrival
    assert col.wait(lambda c: len([e for e in c.records("events") if e["event"] == "command_refused"]) >= 8, 3)
    refused = [e for e in col.records("events") if e["event"] == "command_refused"]
    assert len(refused) == 8 and all(e["severity"] == "warning" for e in refused)
    texts = " | ".join(e["text"] for e in refused)
    assert "deeper than the max-depth failsafe" in texts and "above the surface" in texts
    log = c["tmp"].joinpath("bridge.log").read_text()
    # the first of a kind at once; the second (the same kind within 10 s) is held back, counted
    assert "command setpoint refused: depth_m = 50" in log and "depth_m = -2" not in log


def test_telemetry_over_mutual_tls(procs, tmp_path, zs):
    """The shore router over TLS with client certificates: the vehicle's telemetry arrives; plain TCP
    and a client without a certificate are refused."""
    import zenoh
    certs = make_certs(tmp_path / "certs")
    for f in ("zenoh-router-tls.json5", "zenoh-vehicle-tls.json5"):
        shutil.copy(CONFIG / f, certs / f)
    zport, uport = harness.free_tcp_port(), harness.free_udp_port()
    ep = f"tls/127.0.0.1:{zport}"
    w = procs.start(watch_cmd("--zenoh-config", str(certs / "zenoh-router-tls.json5"), "--listen", ep,
                              "--json", "--count", "20", "--duration", "12"), "watch")
    time.sleep(0.8)
    procs.vehicle(uport, "--initial-depth", "2")
    cfg = daemon_config(tmp_path, uport, zenoh={"config_file": "certs/zenoh-vehicle-tls.json5", "connect": [ep],
                                                "mode": None, "listen": None})
    procs.bridge(cfg)
    assert w.wait(15) == 0, procs.log("watch") + procs.log("bridge")
    items = [json.loads(x) for x in procs.log("watch").splitlines() if x.startswith("{")]
    tel = [i for i in items if i["kind"] == "telemetry"]
    assert len(tel) == 20 and all(i["record"]["vehicle"] == "auv1" for i in tel)
    assert any(i["kind"] == "alive" for i in items)
    # The same port refuses plain TCP, and TLS without a client certificate.
    router = zs.open(loopback("router", listen=[ep], config_file=certs / "zenoh-router-tls.json5"))
    assert router is not None
    with pytest.raises(Exception):
        zs.open(loopback("client", connect=[f"tcp/127.0.0.1:{zport}"]))
    no_cert = certs / "no-cert.json5"
    no_cert.write_text('{ mode: "client", scouting: { multicast: { enabled: false }, gossip: { enabled: false } }, '
                       'transport: { link: { tls: { root_ca_certificate: "ca.pem" } } } }')
    with pytest.raises(Exception):
        zs.open(loopback("client", connect=[ep], config_file=no_cert))
    # With the vehicle's certificate it connects.
    ok = zs.open(loopback("client", connect=[ep], config_file=certs / "zenoh-vehicle-tls.json5"))
    assert isinstance(ok, zenoh.Session)


def test_status_reports_the_configuration_in_force_and_the_last_ticks_time(procs, tmp_path, zs):
    """After a ground station sets CTL_ALLOC over MAVLink, the status query's config says the
    allocation in force; its state is the last tick's record, stamped with that tick's time."""
    zport, uport, gport = harness.free_tcp_port(), harness.free_udp_port(), harness.free_udp_port()
    zs.router(zport)
    shore = zs.client(zport)
    col = Collector(shore, "auv/auv1/depth/telemetry")
    procs.vehicle(uport, "--initial-depth", "3")
    cfg = daemon_config(tmp_path, uport, mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"},
                        setpoint={"source": "fixed", "depth_m": 3.0},
                        zenoh={"connect": [f"tcp/127.0.0.1:{zport}"], "vehicle": "auv1"})
    procs.bridge(cfg)
    assert col.wait(lambda c: len(c.records("telemetry")) > 5, 15), procs.log("bridge")

    def status():
        return json.loads(list(shore.get("auv/auv1/depth/status", timeout=3))[0].ok.payload.to_string())

    assert status()["config"]["allocation"] == "complementary"
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gport}", source_system=255, source_component=190)
    try:
        got = None
        end = time.monotonic() + 5
        while got is None and time.monotonic() < end:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
            gcs.mav.param_set_send(255, 191, b"CTL_ALLOC", 1.0, 9)
            got = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        assert got is not None and got.param_id == "CTL_ALLOC" and got.param_value == 1.0, got
    finally:
        gcs.close()
    st = status()
    assert st["config"]["allocation"] == "thrusters-only", st["config"]
    state = st["state"]
    assert state["wall_time_s"] < st["wall_time_s"]
    # the same tick's telemetry record carries the same wall time
    assert col.wait(lambda c: any(r["t_s"] == state["t_s"] for r in c.records("telemetry")), 3)
    rec = next(r for r in col.records("telemetry") if r["t_s"] == state["t_s"])
    assert rec["wall_time_s"] == state["wall_time_s"]
