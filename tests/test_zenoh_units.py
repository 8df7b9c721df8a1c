"""Zenoh pieces without processes: config rules, command checks, record format, loop-thread cost."""
import json
import re
import shutil
import time
from pathlib import Path

import pytest

from bridge.config import ConfigError
from bridge.daemon_config import DaemonConfig
from bridge.transports import TickRecord
from bridge.zenoh_config import (CommandError, _get, check_command_security, keys, parse_command,
                                 session_config)
from bridge.zenoh_transport import EVENT_FIELDS, TELEMETRY_FIELDS, ZenohTransport, telemetry_record
from controller.complementary import ControlOutput
from sim import sitl
from tests.test_zenoh_helpers import CONFIG, ZENOH_TOML, daemon_config

SHORE_DOC = Path(__file__).resolve().parent.parent / "docs" / "shore.md"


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
class _FakeDaemon:
    def __init__(self, cfg):
        self.cfg = cfg
        self.last_setpoint_m = 5.0


def test_on_tick_costs_microseconds_and_drops_oldest_when_the_publisher_is_behind(tmp_path):
    cfg = DaemonConfig(daemon_config(tmp_path, 14551, zenoh={"queue_size": 64}))
    t = ZenohTransport(cfg, _FakeDaemon(cfg))      # not started: nothing drains the queue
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
    t = ZenohTransport(cfg, _FakeDaemon(cfg))
    for i in range(100):
        t.on_tick(TickRecord(i * 0.02, 5.0, 4.5, None, 0, 0, None, 0.02, 0.0))
    assert t.counters()["records_queued"] == 20
    t.close()
