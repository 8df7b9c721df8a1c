"""Bad shore commands never raise, never move the setpoint, and are refused with a reason and counted.

Property-based (hypothesis) over what a command query can carry: random
bytes, non-UTF-8, malformed JSON, NaN/Infinity, huge numbers, wrong types,
unknown and missing keys, deep nesting, over-long payloads, unknown command
names and wildcard keys, out-of-range depths, and floods.  First the check
itself (``bridge.common.zenoh_config.parse_command``), then the daemon's command
path (``ZenohTransport._on_command`` in Zenoh's thread, ``service`` in the
loop thread) with stand-in query objects and a stand-in shore endpoint
whose policy is the Daemon's own ``shore_command`` and
``external_setpoint``, and last one flood of a real daemon's command key
over a real Zenoh session on 127.0.0.1.
"""
import json
import math
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.common.errors import CommandError
from bridge.common.ratelog import RateGate
from bridge.common.zenoh_config import COMMANDS, MAX_COMMAND_BYTES, parse_command
from bridge.daemon import SETPOINT_EVENT_S, Daemon
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.setpoint import Setpoint
from bridge.transports.zenoh import COMMAND_QUEUE, ZenohTransport
from tests.support.zenoh import CONFIG, daemon_config, loopback
from tests.support.zenoh import SHORE_PW

N_EXAMPLES = 300          # per property unless a test says otherwise
FUZZ = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                     HealthCheck.too_slow])
KINDS = {"malformed", "invalid", "unknown_command"}          # parse_command's refusal kinds
TRANSPORT_KINDS = KINDS | {"busy"}


# --- what the README says a command is, as an oracle --------------------------------------------
def _nonfinite(x) -> bool:
    if isinstance(x, float):
        return not math.isfinite(x)
    if isinstance(x, list):
        return any(_nonfinite(v) for v in x)
    if isinstance(x, dict):
        return any(_nonfinite(v) for v in x.values())
    return False


def expected(name: str, doc) -> tuple[str, float | None]:
    """('ok', depth or None) or the refusal kind, for a JSON document sent as `name`."""
    if name not in COMMANDS:
        return "unknown_command", None
    if _nonfinite(doc):                       # NaN / Infinity tokens are not JSON
        return "malformed", None
    if not isinstance(doc, dict):
        return "malformed", None
    allowed = {"schema"} | ({"depth_m"} if name == "setpoint" else set())
    if set(doc) - allowed:
        return "invalid", None
    if "schema" in doc and (isinstance(doc["schema"], bool) or doc["schema"] != 1):
        return "invalid", None
    if name != "setpoint":
        return "ok", None
    z = doc.get("depth_m")
    if isinstance(z, bool) or not isinstance(z, (int, float)):
        return "invalid", None
    try:
        z = float(z)
    except OverflowError:
        return "invalid", None
    return ("ok", z) if math.isfinite(z) else ("invalid", None)


def check(name: str, payload: bytes):
    """parse_command's answer: the arguments, or the CommandError (anything else fails the test)."""
    try:
        return parse_command(name, payload)
    except CommandError as e:
        assert e.kind in KINDS and isinstance(e.reason, str) and e.reason, e
        assert "\n" not in e.reason
        return e


# --- strategies ------------------------------------------------------------------------------------
huge_ints = st.sampled_from([10**308, 10**309, -(10**309), 10**400, 2**1024, 2**1023, -(2**1024) + 1])
numbers = st.one_of(st.integers(-10**6, 10**6), st.floats(), st.floats(-50.0, 200.0), huge_ints)
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=12))
json_values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c,
                                                                                          max_size=4),
                           max_leaves=10)
near_valid = st.fixed_dictionaries({}, optional={"depth_m": st.one_of(numbers, json_values),
                                                 "schema": st.sampled_from([1, 1.0, 2, 0, True, "1", None, [1]])})
odd_keys = st.dictionaries(st.sampled_from(["depth_m", "schema", "depth", "DEPTH_M", "depth_m ", "", "cmd"])
                           | st.text(max_size=10), json_values, max_size=4)
docs = st.one_of(near_valid, near_valid, odd_keys, json_values)
names = st.one_of(st.sampled_from(COMMANDS), st.sampled_from(["Setpoint", "set", "*", "**", "", "setpoint/x"]),
                  st.text(max_size=12))


# --- parse_command --------------------------------------------------------------------------------------
@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(name=names, doc=docs, pad=st.sampled_from(["", " ", "\n\t "]))
def test_any_json_document_is_accepted_only_as_documented(name, doc, pad):
    payload = (pad + json.dumps(doc, allow_nan=True) + pad).encode()
    got = check(name, payload)
    if len(payload) > MAX_COMMAND_BYTES and name in COMMANDS:
        assert isinstance(got, CommandError) and got.kind == "malformed" and "at most" in got.reason
        return
    want, z = expected(name, doc)
    if want == "ok":
        assert got == ({"depth_m": z} if name == "setpoint" else {}), (name, doc, got)
        if name == "setpoint":
            assert math.isfinite(got["depth_m"])
    else:
        assert isinstance(got, CommandError) and got.kind == want, (name, doc, got)


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(name=st.sampled_from(COMMANDS), payload=st.binary(max_size=2 * MAX_COMMAND_BYTES))
def test_random_bytes_are_refused_or_are_a_valid_command(name, payload):
    got = check(name, payload)
    if isinstance(got, CommandError):
        return
    # Random bytes made a command: then they are (at most 1024 bytes of) UTF-8 JSON that says so.
    assert len(payload) <= MAX_COMMAND_BYTES
    doc = json.loads(payload.decode("utf-8")) if payload.strip() else {}
    assert expected(name, doc) == ("ok", got.get("depth_m"))


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(z=st.floats(-1e6, 1e6), cut=st.integers(0, 20), junk=st.binary(min_size=1, max_size=4))
def test_non_utf8_bytes_anywhere_make_it_malformed(z, cut, junk):
    good = json.dumps({"depth_m": z}).encode()
    bad_utf8 = b"\xff" + junk if not junk.startswith(b"\xff") else junk     # 0xFF never occurs in UTF-8
    i = min(cut, len(good))
    got = check("setpoint", good[:i] + bad_utf8 + good[i:])
    assert isinstance(got, CommandError) and got.kind == "malformed"


@pytest.mark.parametrize("payload, kind, reason", [
    (b'{"depth_m": NaN}', "malformed", "not a number"),
    (b'{"depth_m": Infinity}', "malformed", "not a number"),
    (b'{"depth_m": -Infinity}', "malformed", "not a number"),
    (b'{"depth_m": 1e309}', "invalid", "not a finite number"),            # json gives inf
    (b'{"depth_m": -1e400}', "invalid", "not a finite number"),
    (b'{"depth_m": 1' + b"0" * 400 + b"}", "invalid", "not a finite number"),   # an int beyond any float
    (b'{"depth_m": 5, "schema": NaN}', "malformed", "not a number"),
    (b'{"depth_m": 5, "x": NaN}', "malformed", "not a number"),
    (b'{"depth_m": 5', "malformed", "not JSON"),
    (b'{"depth_m": 5}}', "malformed", "not JSON"),
    (b'{"depth_m": 0x10}', "malformed", "not JSON"),
    (b"{'depth_m': 5}", "malformed", "not JSON"),
    (b'{"depth_m": 5,}', "malformed", "not JSON"),
    (b'\xef\xbb\xbf{"depth_m": 5}', "malformed", "not JSON"),            # a UTF-8 BOM
    (b'{"depth_m": "5"}', "invalid", "must be a number"),
    (b'{"depth_m": [5]}', "invalid", "must be a number"),
    (b'{"depth_m": {"v": 5}}', "invalid", "must be a number"),
    (b'{"depth_m": false}', "invalid", "must be a number"),
    (b'{"schema": 1}', "invalid", "missing key 'depth_m'"),
    (b'{"depth_m": 5, "depth_m ": 5}', "invalid", "unknown key"),
    (b"null", "malformed", "JSON object"),
    (b"5", "malformed", "JSON object"),
])
def test_each_kind_of_bad_setpoint_has_its_reason(payload, kind, reason):
    got = check("setpoint", payload)
    assert isinstance(got, CommandError) and got.kind == kind and reason in got.reason, got


@settings(max_examples=100, **FUZZ)
@given(depth=st.integers(1, 600), obj=st.booleans())
def test_deep_nesting_is_refused_within_the_size_limit(depth, obj):
    body = ('{"a":' * depth + "1" + "}" * depth) if obj else ("[" * depth + "]" * depth)
    got = check("setpoint", body.encode())
    assert isinstance(got, CommandError)
    if len(body) > MAX_COMMAND_BYTES:
        assert got.kind == "malformed" and "at most" in got.reason
    else:
        assert got.kind == ("invalid" if obj else "malformed")


@settings(max_examples=100, **FUZZ)
@given(n=st.integers(MAX_COMMAND_BYTES + 1, 1 << 20), name=st.sampled_from(COMMANDS))
def test_a_payload_beyond_the_limit_is_refused_before_it_is_parsed(n, name):
    payload = b'{"depth_m": 5, "pad": "' + b"x" * n + b'"}'
    t0 = time.perf_counter()
    got = check(name, payload)
    assert isinstance(got, CommandError) and got.kind == "malformed" and f"at most {MAX_COMMAND_BYTES}" in got.reason
    assert time.perf_counter() - t0 < 0.01


# --- through the daemon's command path, without a session -------------------------------------------------
class FakeQuery:
    """What ZenohTransport uses of a zenoh.Query: key_expr, payload, reply, reply_err, drop."""

    class _Payload:
        def __init__(self, b):
            self.b = b

        def to_bytes(self):
            return self.b

    def __init__(self, key: str, payload: bytes | None):
        self.key_expr = key
        self.payload = None if payload is None else self._Payload(payload)
        self.replies = []
        self.dropped = 0

    def reply(self, key, text, encoding=None):
        self.replies.append((True, json.loads(text)))

    def reply_err(self, text, encoding=None):
        self.replies.append((False, json.loads(text)))

    def drop(self):
        self.dropped += 1


class LoopStandIn:
    """A ShoreEndpoint (bridge.transports) whose command policy is the Daemon's own: shore_command,
    external_setpoint and what they use of the daemon's state."""

    shore_command = Daemon.shore_command
    _refuse_shore = Daemon._refuse_shore
    external_setpoint = Daemon.external_setpoint
    _refuse_setpoint = Daemon._refuse_setpoint
    event = Daemon.event

    def __init__(self, cfg):
        d = cfg["depth"]
        self.cfg = cfg
        self.setpoint = Setpoint(cfg)
        self.validator = DepthValidator(d["min_m"], d["max_m"], d["max_rate_m_s"], d["timeout_s"])
        self.transports = []
        self.last_setpoint_m = cfg["setpoint"]["depth_m"]
        self.setpoints_accepted = self.setpoints_refused = 0
        self._input_gate = RateGate(SETPOINT_EVENT_S)
        self.commission = None                  # no commissioning manoeuvre (bridge/commission.py) in force

    def status(self):
        return {"config": {}, "counters": {}}


@pytest.fixture(scope="module")
def cmd_cfg(tmp_path_factory):
    """A daemon config with shore commands on (the shipped auth and ACL file beside a users file)."""
    tmp = tmp_path_factory.mktemp("fuzzzenoh")
    (tmp / "zenoh-vehicle-commands.json5").write_text((CONFIG / "zenoh-vehicle-commands.json5").read_text())
    (tmp / "zenoh-users.txt").write_text("shore:pw\n")
    return DaemonConfig(daemon_config(tmp, 14551, setpoint={"source": "zenoh", "depth_m": 3.0, "min_m": 0.0,
                                                            "max_m": 8.0},
                                      failsafe={"max_depth_m": 20.0},
                                      zenoh={"config_file": "zenoh-vehicle-commands.json5", "commands": True,
                                             "mode": None, "connect": None, "listen": None}))


def rig(cfg):
    loop = LoopStandIn(cfg)
    t = ZenohTransport(cfg, loop)             # not started: no session; replies stay queued for the publisher
    loop.transports.append(t)
    return loop, t


VALID_KEYS = {f"auv/auv1/depth/cmd/{n}" for n in COMMANDS}
keys = st.one_of(st.sampled_from(COMMANDS).map(lambda n: f"auv/auv1/depth/cmd/{n}"),
                 st.sampled_from(["auv/auv1/depth/cmd/*", "auv/auv1/depth/cmd/**", "auv/auv2/depth/cmd/setpoint",
                                  "auv/auv1/depth/cmd/dive", "auv/auv1/depth/cmd/setpoint/x",
                                  "auv/auv1/depth/cmd/setpoint\n12:00:00 INFO    forged line"]),
                 st.text(max_size=8).map(lambda n: f"auv/auv1/depth/cmd/{n}"))       # control characters too
payloads = st.one_of(docs.map(lambda d: json.dumps(d, allow_nan=True).encode()), st.binary(max_size=64),
                     st.none(), st.floats(-30.0, 40.0).map(lambda z: json.dumps({"depth_m": z}).encode()))


def _reply_of(t, q):
    """The one answer a query got: refused at once in Zenoh's thread, or queued by service()."""
    queued = [(ok, doc) for qq, ok, doc in t._replies if qq is q]
    return q.replies + queued


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(batch=st.lists(st.tuples(keys, payloads), min_size=1, max_size=COMMAND_QUEUE + 8))
def test_every_command_gets_one_answer_and_only_valid_depths_reach_the_setpoint(cmd_cfg, batch):
    loop, t = rig(cmd_cfg)
    try:
        queries = [FakeQuery(k, p) for k, p in batch]
        for q in queries:
            t._on_command(q)                  # Zenoh's thread: never raises
        t.service(1.0)                        # the loop thread: applies what was queued
        c = t.counters()
        refused = c["commands_refused"]
        assert c["commands_received"] == len(batch)
        assert set(refused) <= TRANSPORT_KINDS
        assert all(text.isprintable() for _, text, *_ in t._events), list(t._events)
        assert sum(refused.values()) + c["commands_applied"] + c["commands_refused_by_daemon"] == len(batch)
        passed = sum(1 for k, p in batch if k in VALID_KEYS and not isinstance(check(k.rsplit("/", 1)[-1], p),
                                                                                 CommandError))
        assert refused.get("busy", 0) == max(0, passed - COMMAND_QUEUE)      # the first 16 are queued
        applied = []
        for (key, payload), q in zip(batch, queries):
            answers = _reply_of(t, q)
            assert len(answers) == 1, (key, payload, answers)
            ok, doc = answers[0]
            assert doc["kind"] == "command_reply" and doc["accepted"] is ok and doc["reason"], doc
            assert doc["reason"].isprintable() and doc["command"].isprintable(), doc   # no forged log lines
            if not ok:
                continue
            name = key.rsplit("/", 1)[-1]
            assert key == f"auv/auv1/depth/cmd/{name}" and name in COMMANDS
            if name == "setpoint":
                z = doc["requested_m"]
                assert math.isfinite(z) and 0.0 <= z <= cmd_cfg["failsafe"]["max_depth_m"], doc
                assert doc["setpoint_m"] == min(max(z, 0.0), 8.0)
            applied.append(doc["setpoint_m"])
        ext = loop.setpoint.external_m
        assert ext is None if not applied else ext == applied[-1]
        if ext is not None:
            assert 0.0 <= ext <= 8.0
    finally:
        t.close()


@pytest.mark.parametrize("z, reason", [(-0.01, "above the surface"), (-1e300, "above the surface"),
                                       (20.001, "deeper than the max-depth failsafe"),
                                       (1e308, "deeper than the max-depth failsafe")])
def test_out_of_range_setpoints_are_refused_by_the_daemon_and_change_nothing(cmd_cfg, z, reason):
    loop, t = rig(cmd_cfg)
    try:
        q = FakeQuery("auv/auv1/depth/cmd/setpoint", json.dumps({"depth_m": z}).encode())
        t._on_command(q)
        t.service(1.0)
        (ok, doc), = _reply_of(t, q)
        assert not ok and reason in doc["reason"] and doc["requested_m"] == z
        assert loop.setpoint.external_m is None and t.counters()["commands_refused_by_daemon"] == 1
    finally:
        t.close()


def test_hold_takes_the_current_valid_sample_and_resume_the_configured_setpoint(cmd_cfg):
    loop, t = rig(cmd_cfg)
    try:
        q = FakeQuery("auv/auv1/depth/cmd/hold", b"")
        t._on_command(q)
        t.service(1.0)                        # no sample yet: refused by the daemon, reported by the link
        (ok, doc), = _reply_of(t, q)
        assert not ok and doc["reason"] == "no valid depth sample to hold" and "requested_m" not in doc
        assert doc["setpoint_m"] == 3.0 and loop.setpoint.external_m is None
        assert [e[0] for e in t._events] == ["command_refused"]
        assert t._events[0][1] == "command hold refused: no valid depth sample to hold"
        assert t.counters()["commands_refused_by_daemon"] == 1 and loop.setpoints_refused == 0
        loop.validator.offer(1.0, 4.25)
        for name, t_s, want in (("hold", 1.2, 4.25), ("resume", 1.3, 3.0)):
            q = FakeQuery(f"auv/auv1/depth/cmd/{name}", b"{}")
            t._on_command(q)
            t.service(t_s)
            (ok, doc), = _reply_of(t, q)
            assert ok and doc["reason"] == "ok" and doc["requested_m"] == want and doc["setpoint_m"] == want, doc
            assert loop.setpoint.external_m == want
        # a sample older than [depth] timeout_s is no depth to hold
        q = FakeQuery("auv/auv1/depth/cmd/hold", b"")
        t._on_command(q)
        t.service(1.0 + cmd_cfg["depth"]["timeout_s"] + 0.01)
        (ok, doc), = _reply_of(t, q)
        assert not ok and doc["reason"] == "no valid depth sample to hold"
        assert t.counters()["commands_applied"] == 2 and loop.setpoints_accepted == 2
    finally:
        t.close()


def test_a_flood_between_two_ticks_is_bounded_and_each_extra_command_is_refused_busy(cmd_cfg):
    loop, t = rig(cmd_cfg)
    try:
        n = 5000
        qs = [FakeQuery("auv/auv1/depth/cmd/setpoint", json.dumps({"depth_m": 1.0 + (i % 7)}).encode())
              for i in range(n)]
        t0 = time.perf_counter()
        for q in qs:
            t._on_command(q)
        per_query = (time.perf_counter() - t0) / n
        c = t.counters()
        assert c["commands_refused"] == {"busy": n - COMMAND_QUEUE}
        assert all(len(q.replies) == 1 and "too many commands" in q.replies[0][1]["reason"]
                   for q in qs[COMMAND_QUEUE:])
        assert c["events_dropped"] == n - COMMAND_QUEUE - 1024      # the event queue stays bounded too
        t.service(1.0)
        assert t.counters()["commands_applied"] == COMMAND_QUEUE
        assert loop.setpoint.external_m == 1.0 + ((COMMAND_QUEUE - 1) % 7)
        assert per_query < 1e-3, per_query
    finally:
        t.close()


# --- a real daemon, a real session ------------------------------------------------------------------------------------
FLOOD = [
    ("setpoint", b"{depth_m: 4}"), ("setpoint", b"\xff\xfe\x00"), ("setpoint", b'{"depth_m": NaN}'),
    ("setpoint", b'{"depth_m": 1e999}'), ("setpoint", b'{"depth_m": "4"}'), ("setpoint", b'{"depth": 4}'),
    ("setpoint", b"{}"), ("setpoint", b"[" * 500 + b"]" * 500), ("setpoint", b'{"pad": "' + b"x" * 5000 + b'"}'),
    ("setpoint", b'{"depth_m": 50}'), ("setpoint", b'{"depth_m": -2}'), ("dive", b"{}"), ("*", b"{}"),
    ("hold", b'{"depth_m": 3}'), ("setpoint\nFORGED-LOG-LINE", b'{"depth_m": 4}'),
]


@pytest.mark.integration
def test_a_flood_of_bad_commands_on_a_real_daemon_changes_nothing_and_is_counted(commanded, zs, procs):
    """~300 bad queries in flight at once (and two good ones), from the authenticated operator:
    every one answered, the setpoint moved only by the good ones, the daemon still ticking."""
    c = commanded
    col = c["col"]
    s = zs.open(loopback("client", connect=[f"tcp/127.0.0.1:{c['pv']}"], user="shore", password=SHORE_PW))
    time.sleep(0.3)
    sent = FLOOD * 21 + [("setpoint", b'{"depth_m": 6}')]
    handlers = [s.get(f"auv/auv1/depth/cmd/{name}", payload=p, timeout=5) for name, p in sent]
    answers = []
    for h in handlers:
        replies = list(h)
        assert len(replies) == 1
        r = replies[0]
        answers.append((True, json.loads(r.ok.payload.to_string())) if r.ok is not None
                       else (False, json.loads(r.err.payload.to_string())))
    assert all(not ok and doc["reason"] for ok, doc in answers[:-1]), [d for ok, d in answers[:-1] if ok]
    assert answers[-1][0] or "too many commands" in answers[-1][1]["reason"]
    if not answers[-1][0]:                                   # refused as busy: send it alone
        r = list(s.get("auv/auv1/depth/cmd/setpoint", payload=b'{"depth_m": 6}', timeout=5))[0]
        assert r.ok is not None
    assert col.wait(lambda cc: cc.records("telemetry")[-1]["setpoint_m"] == 6.0, 3.0)
    n_before = len(col.records("telemetry"))
    assert col.wait(lambda cc: len(cc.records("telemetry")) > n_before + 5, 3.0), "the daemon stopped ticking"
    st_ = json.loads(list(s.get("auv/auv1/depth/status", timeout=3))[0].ok.payload.to_string())
    z = st_["counters"]["transports"]["zenoh"]
    refused = z["commands_refused"]
    assert z["commands_received"] == len(answers) + (0 if answers[-1][0] else 1)
    assert sum(refused.values()) + z["commands_applied"] + z["commands_refused_by_daemon"] == z["commands_received"]
    assert z["commands_applied"] == 1 and set(refused) <= TRANSPORT_KINDS
    assert refused["malformed"] == 21 * 5 and refused["invalid"] == 21 * 5 and refused["unknown_command"] == 21 * 3
    log = procs.log("bridge")
    texts = [e.get("text", "") for e in col.records("events") if e.get("event") == "command_refused"]
    # It arrived, escaped, in the events (and in the log if it was the first of its kind) ...
    assert any("\\nFORGED-LOG-LINE" in t for t in texts), texts[-5:]
    assert not any("\nFORGED" in t for t in texts)
    assert not any(line.startswith("FORGED") for line in log.splitlines())    # ... never as a line of its own
    # A flood is logged once per kind, not once per command.
    assert log.count("refused: ") <= len(TRANSPORT_KINDS) + 2, log.count("refused: ")
    # the two out-of-range depths of each round parse, and are refused by the loop or, queue full, as busy
    assert z["commands_refused_by_daemon"] + refused.get("busy", 0) == 21 * 2 + (0 if answers[-1][0] else 1)
    assert c["bridge"].poll() is None
