"""Zenoh pieces without processes: config rules, command checks, record format, loop-thread cost."""
import json
import re
import time
from pathlib import Path

import pytest

from bridge.common.errors import CommandError, ConfigError
from bridge.common.zenoh_config import _get, check_command_security, keys, parse_command, session_config
from bridge.daemon_config import DaemonConfig
from bridge.transports import CommandResult, TickRecord
from bridge.transports.zenoh import EVENT_FIELDS, STATUS_QUEUE, TELEMETRY_FIELDS, ZenohTransport, telemetry_record
from controller.complementary import ControlOutput
from tests.support.zenoh import CONFIG, ZENOH_TOML, daemon_config, loopback

SHORE_DOC = Path(__file__).resolve().parents[2] / "docs" / "shore.md"


def doc_section(heading: str) -> str:
    """The text of docs/shore.md under '## <heading>', up to the next heading of that level."""
    text = SHORE_DOC.read_text(encoding="utf-8")
    return text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


# --- shipped files ---------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(CONFIG.glob("zenoh-*.json5")), ids=lambda p: p.name)
def test_shipped_zenoh_files_parse_disable_discovery_and_name_loopback(path):
    import zenoh
    text = path.read_text()
    assert "multicast" in text
    zc = zenoh.Config.from_file(str(path))
    assert _get(zc, "scouting/multicast/enabled") is False
    assert _get(zc, "scouting/gossip/enabled") is False
    eps = _get(zc, "listen/endpoints")
    assert isinstance(eps, list), "a shipped file names its listen endpoints (or none)"
    for ep in eps + _get(zc, "connect/endpoints"):
        assert re.match(r"^(tcp|tls)/127\.0\.0\.1:\d+$", ep), ep
    assert _get(zc, "transport/link/tx/lease") == 2000


def test_shipped_bridge_zenoh_toml_is_valid_and_loopback():
    cfg = DaemonConfig(ZENOH_TOML)
    z = cfg["zenoh"]
    assert z["enabled"] and not z["multicast_scouting"] and not z["gossip"]
    assert z["connect"] == ["tcp/127.0.0.1:7447"] and z["listen"] == [] and z["lease_s"] == 2.0


# --- session_config rules ------------------------------------------------------------------------
def test_session_config_defaults_to_a_loopback_client_with_discovery_off_and_a_short_lease():
    zc = session_config()
    assert _get(zc, "mode") == "client"
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(zc, "listen/endpoints") == []
    assert _get(zc, "scouting/multicast/enabled") is False and _get(zc, "scouting/gossip/enabled") is False
    assert _get(zc, "transport/link/tx/lease") == 2000


def test_a_file_without_listen_endpoints_never_listens_on_every_interface(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    zc = session_config(config_file=f)
    assert _get(zc, "listen/endpoints") == []                 # not Zenoh's tcp/[::]:0
    assert _get(zc, "scouting/multicast/enabled") is False      # off unless the flag says so
    assert _get(zc, "mode") == "peer"


def test_explicit_keys_win_over_the_file_and_relative_paths_follow_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    f = tmp_path / "sub" / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:1"] }, '
                 'transport: { auth: { usrpwd: { dictionary_file: "users.txt" } } } }')
    zc = session_config(config_file=f, mode="router", listen=["tcp/127.0.0.1:2"], lease_s=3.0)
    assert _get(zc, "mode") == "router" and _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:2"]
    assert _get(zc, "transport/auth/usrpwd/dictionary_file") == str(tmp_path / "sub" / "users.txt")
    assert _get(zc, "transport/link/tx/lease") == 3000


def test_a_typo_in_a_zenoh_file_is_refused_naming_the_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ scouting: { multicast: { enabeld: false } } }')
    with pytest.raises(ConfigError, match=r"z\.json5"):
        session_config(config_file=f)


# --- the [zenoh] section ------------------------------------------------------------------------------
def _cfg(tmp_path, **zenoh):
    return daemon_config(tmp_path, 14551, zenoh=zenoh)


@pytest.mark.parametrize("over, match", [
    ({"mode": "server"}, r"mode = 'server'.*allowed"),
    ({"vehicle": "auv/1"}, r"vehicle = 'auv/1'"),
    ({"vehicle": "auv*"}, r"vehicle = 'auv\*'"),
    ({"connect": ["127.0.0.1:7447"]}, r"not a Zenoh endpoint"),
    ({"lease_s": 0.1}, r"lease_s = 0.1.*below the minimum"),
    ({"commands": True}, r"commands = true needs \[setpoint\] source = \"zenoh\""),
    ({"unknown": 1}, r"unknown key 'unknown'"),
])
def test_bad_zenoh_settings_are_refused_with_the_key(tmp_path, over, match):
    with pytest.raises(ConfigError, match=match):
        DaemonConfig(_cfg(tmp_path, **over))


def test_setpoint_source_zenoh_needs_commands(tmp_path):
    f = daemon_config(tmp_path, 14551, setpoint={"source": "zenoh"})
    with pytest.raises(ConfigError, match=r"source = \"zenoh\" needs \[zenoh\] commands = true"):
        DaemonConfig(f)


def _commands_setup(tmp_path, acl_edit=None, users=True):
    """The shipped commands json5 beside a users file, optionally with its ACL edited."""
    text = (CONFIG / "zenoh-vehicle-commands.json5").read_text()
    if acl_edit:
        text = acl_edit(text)
    (tmp_path / "zenoh-vehicle-commands.json5").write_text(text)
    if users:
        (tmp_path / "zenoh-users.txt").write_text("shore:pw\n")
    return daemon_config(tmp_path, 14551, setpoint={"source": "zenoh"},
                         zenoh={"config_file": "zenoh-vehicle-commands.json5", "commands": True,
                                "mode": None, "connect": None, "listen": None})    # "auto": the file's


def test_commands_with_the_shipped_auth_and_acl_are_accepted(tmp_path):
    cfg = DaemonConfig(_commands_setup(tmp_path))
    assert cfg["zenoh"]["commands"]


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace('auth: { usrpwd: { dictionary_file: "zenoh-users.txt" } },', ""), "no authentication"),
    (lambda t: t.replace("enabled: true,\n    default_permission", "enabled: false,\n    default_permission"),
     "access_control is not enabled"),
    (lambda t: t.replace('default_permission: "deny"', 'default_permission: "allow"'), "default_permission"),
    # The commands rule given to the interface-only subject too: anyone on the link could command.
    (lambda t: t.replace('subjects: ["uplink"]', 'subjects: ["uplink"] }, { id: "x", rules: ["commands-in"], '
                         'subjects: ["uplink"]'), r"subject 'uplink'.*names no username"),
    # A broad rule that covers the command keys for watchers.
    (lambda t: t.replace('key_exprs: ["auv/*/depth/status"]', 'key_exprs: ["auv/**"]'),
     r"rule 'status-in' lets subject 'uplink'"),
    (lambda t: t.replace('listen: { endpoints: ["tcp/127.0.0.1:7448"] },', 'listen: { endpoints: [] },'),
     "listens nowhere"),
])
def test_commands_are_refused_without_auth_and_a_tight_acl(tmp_path, edit, match):
    with pytest.raises(ConfigError, match=match):
        DaemonConfig(_commands_setup(tmp_path, edit))


def test_commands_refused_when_the_dictionary_file_is_missing(tmp_path):
    with pytest.raises(ConfigError, match="dictionary_file .* does not exist"):
        DaemonConfig(_commands_setup(tmp_path, users=False))


def test_check_command_security_names_the_vehicle_keys():
    zc = session_config(mode="peer", listen=["tcp/127.0.0.1:7448"])
    problems = check_command_security(zc, "auv7")
    assert any("no authentication" in p for p in problems)
    assert keys("auv7")["cmd"] == "auv/auv7/depth/cmd/*"


# --- commands: the wire format ---------------------------------------------------------------
@pytest.mark.parametrize("name, payload, kind, match", [
    ("setpoint", b"{depth_m: 3}", "malformed", "not JSON"),
    ("setpoint", b"\xff\xfe", "malformed", "not JSON"),
    ("setpoint", b"[3]", "malformed", "JSON object"),
    ("setpoint", b'"3"', "malformed", "JSON object"),
    ("setpoint", b'{"depth_m": "3"}', "invalid", "must be a number"),
    ("setpoint", b'{"depth_m": true}', "invalid", "must be a number"),
    ("setpoint", b'{"depth_m": null}', "invalid", "must be a number"),
    ("setpoint", b'{"depth_m": NaN}', "malformed", "NaN is not a number"),
    ("setpoint", b'{"depth_m": 1e999}', "invalid", "not a finite number"),
    ("setpoint", b"{}", "invalid", "missing key 'depth_m'"),
    ("setpoint", b'{"depth_m": 3, "depth": 4}', "invalid", "unknown key.*'depth'"),
    ("setpoint", b'{"depth_m": 3, "schema": 2}', "invalid", "schema 2 not supported"),
    ("hold", b'{"depth_m": 3}', "invalid", "unknown key"),
    ("dive", b"{}", "unknown_command", "unknown command 'dive'"),
    ("setpoint", b'{"depth_m": 3, "pad": "' + b"x" * 2000 + b'"}', "malformed", "at most 1024"),
])
def test_bad_commands_are_refused_with_a_reason(name, payload, kind, match):
    with pytest.raises(CommandError, match=match) as e:
        parse_command(name, payload)
    assert e.value.kind == kind


def test_good_commands_parse():
    assert parse_command("setpoint", b'{"depth_m": 12}') == {"depth_m": 12.0}
    assert parse_command("setpoint", b'{"depth_m": 2.5, "schema": 1}') == {"depth_m": 2.5}
    assert parse_command("hold", b"") == {} and parse_command("resume", b"{}") == {}


# --- the record ------------------------------------------------------------------------------------
def test_telemetry_record_has_the_documented_fields_and_is_strict_json():
    out = ControlOutput(0.5, 1.2, 3e-5, 1.1, 0, 10, False)
    r = telemetry_record("auv1", 7, TickRecord(1.5, 5.0, 4.5, out, 0, 10, None, 0.02, 0.0003), 1e9)
    assert tuple(r) == TELEMETRY_FIELDS
    assert r["schema"] == 1 and r["kind"] == "telemetry" and r["seq"] == 7 and r["in_control"]
    assert r["error_m"] == 0.5 and r["pwm_cmd"] == 10 and r["failsafe"] is None
    # Not in control (failsafe, no sample): no NaN reaches the wire, error from setpoint and depth.
    r = telemetry_record("auv1", 8, TickRecord(2.0, 5.0, None, None, -1, 0, "surface", None, float("nan")), 1e9)
    text = json.dumps(r, allow_nan=False)
    assert json.loads(text)["depth_m"] is None and r["lateness_s"] is None and r["u_c_n"] is None
    assert r["failsafe"] == "surface" and not r["in_control"] and r["error_m"] is None


def test_telemetry_never_shows_minus_zero():
    """A controller output of exactly zero can come out as -0.0 (0 x a negative gain); shore reads 0.0."""
    out = ControlOutput(-0.0, -0.0, -0.0, -0.0, 0, 0, False)
    r = telemetry_record("auv1", 1, TickRecord(-0.0, 5.0, 5.0, out, 0, 0, None, -0.0, -0.0), 1e9)
    assert "-0.0" not in json.dumps(r)


def test_the_shore_doc_lists_every_record_field():
    """docs/shore.md's telemetry table has one row per field the daemon publishes, in the record's
    order, and its event record paragraph names every event field."""
    rows = re.findall(r"^\| `(\w+)` \|", doc_section("Telemetry record"), re.M)
    assert tuple(rows) == TELEMETRY_FIELDS
    named = set(re.findall(r"`(\w+)`", doc_section("Event record")))
    assert set(EVENT_FIELDS) <= named, set(EVENT_FIELDS) - named


# --- the loop thread's cost ------------------------------------------------------------------------
class _FakeEndpoint:
    """A ShoreEndpoint (bridge.transports): all the transport may use of the daemon."""

    def __init__(self):
        self.commands = []               # (name, args, t_s) as the loop thread handed them over
        self.status_calls = 0

    def shore_command(self, name, args, t_s):
        self.commands.append((name, args, t_s))
        return CommandResult(True, "ok", 4.0, args.get("depth_m"))

    def status(self):
        self.status_calls += 1
        return {"failsafe_causes": [], "mission_started": True, "autopilot": None,
                "config": {"file": "bridge.toml"}, "counters": {"loop": {"ticks": self.status_calls}}}


def test_on_tick_costs_microseconds_and_drops_oldest_when_the_publisher_is_behind(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551, zenoh={"queue_size": 64}))
    t = ZenohTransport(cfg, _FakeEndpoint())      # not started: nothing drains the queue
    out = ControlOutput(0.5, 1.2, 3e-5, 1.1, 0, 10, False)
    recs = [TickRecord(i * 0.1, 5.0, 4.5, out, 0, 10, None, 0.02, 0.0003) for i in range(20000)]
    t0 = time.perf_counter()
    for r in recs:
        t.on_tick(r)
    per_tick = (time.perf_counter() - t0) / len(recs)
    c = t.counters()
    assert c["records_queued"] == 20000 and c["records_dropped_queue"] == 20000 - 64 and c["queue_len"] == 64
    assert t._q[0][0] is recs[-64]                  # the newest 64 kept
    assert per_tick < 20e-6, f"on_tick took {per_tick * 1e6:.1f} us"
    t.close()


def test_decimation(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551, controller={"rate_hz": 50.0},
                                     zenoh={"telemetry_rate_hz": 10.0}))
    t = ZenohTransport(cfg, _FakeEndpoint())
    for i in range(100):
        t.on_tick(TickRecord(i * 0.02, 5.0, 4.5, None, 0, 0, None, 0.02, 0.0))
    assert t.counters()["records_queued"] == 20
    t.close()


# --- status and commands: queued in Zenoh's thread, answered in the loop thread ---------------------------
class _Query:
    """What ZenohTransport uses of a zenoh.Query."""

    def __init__(self, key, payload=b""):
        self.key_expr = key
        self.payload = None if payload is None else type("P", (), {"to_bytes": lambda _s: payload})()
        self.replies = []                    # (ok, reply key or None, document)
        self.dropped = 0

    def reply(self, key, text, encoding=None):
        self.replies.append((True, key, json.loads(text)))

    def reply_err(self, text, encoding=None):
        self.replies.append((False, None, json.loads(text)))

    def drop(self):
        self.dropped += 1


def _send_status_replies(t):
    while t._status_replies:                  # what the publisher thread does with a session
        t._send_status(*t._status_replies.popleft())


STATUS_KEYS = ("schema", "kind", "vehicle", "wall_time_s", "uptime_s", "state", "failsafe_causes",
               "mission_started", "autopilot", "config", "counters")


def test_status_is_answered_after_the_next_tick_from_the_daemons_document(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551, controller={"rate_hz": 50.0},
                                     zenoh={"telemetry_rate_hz": 10.0}))
    ep = _FakeEndpoint()
    t = ZenohTransport(cfg, ep)
    try:
        q1, q2 = _Query("auv/auv1/depth/status"), _Query("auv/*/depth/status")
        t._on_status(q1)
        t._on_status(q2)                       # Zenoh's thread: queued, the daemon not asked
        assert ep.status_calls == 0 and not q1.replies and not t._status_replies
        t.service(0.0)                          # before the first tick: answered there
        assert ep.status_calls == 1
        _send_status_replies(t)
        t.on_tick(TickRecord(0.0, 5.0, 4.5, None, 0, 0, "hold", 0.01, 0.0005))
        t._on_status(q3 := _Query("auv/auv1/depth/status"))
        t.service(0.02)
        assert ep.status_calls == 1 and not t._status_replies      # ticks run: answered after this one
        rec = TickRecord(0.02, 5.0, 4.5, None, 0, 0, "hold", 0.01, 0.0005)
        t.on_tick(rec)
        assert ep.status_calls == 2
        _send_status_replies(t)
        (ok, key, first), = q1.replies
        assert ok and key == "auv/auv1/depth/status" and q2.replies == q1.replies    # one document for both
        assert tuple(first) == STATUS_KEYS and first["kind"] == "status" and first["state"] is None
        (ok, key, doc), = q3.replies
        assert ok and key == "auv/auv1/depth/status" and tuple(doc) == STATUS_KEYS and q3.dropped == 1
        assert doc["schema"] == 1 and doc["vehicle"] == "auv1" and doc["mission_started"]
        assert doc["state"] == telemetry_record("auv1", 0, rec, doc["state"]["wall_time_s"])
        assert doc["state"]["t_s"] == 0.02 and doc["state"]["wall_time_s"] < doc["wall_time_s"]
        assert doc["counters"] == {"loop": {"ticks": 2}}
        # the daemon's config, then this link's section last
        assert list(doc["config"]) == ["file", "zenoh"]
        assert doc["config"]["zenoh"] == {"mode": "client", "connect": ["tcp/127.0.0.1:7447"], "listen": [],
                                          "lease_s": 2.0, "telemetry_rate_hz": 10.0, "commands": False}
        assert t.counters()["status_queries"] == 3
    finally:
        t.close()


def test_a_loop_that_stops_ticking_gets_status_queries_an_error_not_a_hang(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551))
    ep = _FakeEndpoint()
    t = ZenohTransport(cfg, ep)
    try:
        t.on_tick(TickRecord(0.05, 5.0, 4.5, None, 0, 0, None, 0.01, 0.0))
        old, young = _Query("auv/auv1/depth/status"), _Query("auv/auv1/depth/status")
        t._on_status(old)
        t._on_status(young)
        q, _ = t._status_q[0]
        t._status_q[0] = (q, time.monotonic() - t.status_wait_s - 0.1)   # it came a while ago
        t._expire_status()                       # the publisher thread
        (ok, _, doc), = old.replies
        assert not ok and doc["kind"] == "error" and doc["schema"] == 1 and old.dropped == 1
        assert "control loop did not answer" in doc["reason"] and "last tick was" in doc["reason"]
        assert not young.replies and ep.status_calls == 0
        # Full queue: refused at once.  Stopping: refused at once, and the waiting one answered.
        for _ in range(STATUS_QUEUE - 1):
            t._on_status(_Query("auv/auv1/depth/status"))
        t._on_status(extra := _Query("auv/auv1/depth/status"))
        (ok, _, doc), = extra.replies
        assert not ok and "too many status queries" in doc["reason"]
        t._stopping.set()
        t._shutdown()
        (ok, _, doc), = young.replies
        assert not ok and doc["reason"] == "the daemon is stopping" and young.dropped == 1
        assert ep.status_calls == 0
    finally:
        t.close()


def test_commands_reach_the_daemon_only_in_the_loop_thread(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551))
    ep = _FakeEndpoint()
    t = ZenohTransport(cfg, ep)
    try:
        q = _Query("auv/auv1/depth/cmd/setpoint", b'{"depth_m": 6}')
        t._on_command(q)
        assert ep.commands == [] and not q.replies          # checked and queued, nothing applied
        t.service(2.5)
        assert ep.commands == [("setpoint", {"depth_m": 6.0}, 2.5)]
        (qq, ok, doc), = t._replies
        assert qq is q and ok
        assert doc == {"schema": 1, "kind": "command_reply", "vehicle": "auv1", "command": "setpoint",
                       "accepted": True, "reason": "ok", "setpoint_m": 4.0, "requested_m": 6.0}
        assert list(doc) == ["schema", "kind", "vehicle", "command", "accepted", "reason", "setpoint_m",
                             "requested_m"]
        assert t.counters()["commands_applied"] == 1
    finally:
        t.close()


# --- the tests' own sessions (tests/support/zenoh.py) ------------------------------------------------
def test_helpers_open_loopback_sessions_only():
    """The helpers refuse anything but loopback endpoints and discovery off (they assert it)."""
    with pytest.raises(AssertionError):
        loopback("client", connect=["tcp/192.0.2.1:7447"])
    zc = loopback("router", listen=["tcp/127.0.0.1:7447"])
    assert _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_the_first_record_and_event_of_a_new_session_reach_shore(tmp_path):
    """open() returns before the router has told the new session of shore's subscriptions; the
    transport holds its first puts until its publishers match, so a connection's first record and
    its start event are not dropped.  Several connections in a row, each checked.  (In-process the
    exchange is quick and a put straight after open() mostly arrives anyway; with the router in a
    loaded process it did not: the fleet test lost seq 1 of its first daemon.)"""
    import threading
    from sim.harness import free_tcp_port, wait_for
    from tests.support.zenoh import open_router
    port = free_tcp_port()
    router = open_router(port)
    got, lock = [], threading.Lock()

    def keep(sample):
        with lock:
            got.append(json.loads(bytes(sample.payload)))
    subs = [router.declare_subscriber("auv/*/depth/telemetry", keep),
            router.declare_subscriber("auv/*/depth/events", keep)]
    try:
        for i in range(5):
            cfg = DaemonConfig(daemon_config(tmp_path, 14551, name=f"b{i}.toml",
                                             zenoh={"vehicle": f"auv{i}", "connect": [f"tcp/127.0.0.1:{port}"]}))
            t = ZenohTransport(cfg, _FakeEndpoint())
            try:
                t.start()
                t.on_event("start", "depth-bridge started", "notice")
                t.on_tick(TickRecord(0.0, 5.0, 4.5, None, 0, 0, "none", 0.01, 0.0005))

                def mine():
                    with lock:
                        return [r for r in got if r["vehicle"] == f"auv{i}"]
                assert wait_for(lambda: len(mine()) >= 2, 10.0), mine()
                kinds = sorted(r["kind"] for r in mine())
                assert kinds == ["event", "telemetry"], kinds
                assert [r["seq"] for r in mine() if r["kind"] == "telemetry"] == [1]
            finally:
                t.close()
    finally:
        for s in subs:
            s.undeclare()
        router.close()
