"""Bad CAN input never raises, never reaches the controller or the jets, and is counted by name.

Property-based (hypothesis) over what arrives on the bus, checked by the
frame checker both ends use (bridge.common.dbc.RxChecker) and by the daemon's
CAN transport (bridge.transports.can.CanTransport.service): unknown and
extended IDs, every DLC, random payloads, mutated valid frames, signals
outside the DBC's ranges, error and remote frames, counter faults (lost,
repeated, stale, frozen) and floods.  The frames and ranges are read from
config/auv.dbc, not written here.  No sockets: python-can's in-process
``virtual`` interface stands in for the bus.
"""
import itertools
import logging
import math
import os
import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.common.config import CONFIG_DIR, validate
from bridge.common.dbc import CAN, CanMap, Encoder, RxChecker, clamp_to_signal
from bridge.common.errors import BadFrame
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from sim import harness

N_EXAMPLES = 300          # per property unless a test says otherwise
FUZZ = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                     HealthCheck.too_slow])

# The reasons RxChecker documents; a refusal must carry one of them.
REASONS = {"error_frame", "remote_frame", "unknown_id", "foreign_sender", "dlc", "decode", "range",
           "counter_repeat", "counter_stale"}
ROLES = ("depth", "ballast", "thruster", "status", "heartbeat")
# (rx roles, tx roles) of each end with depth and the commands both on CAN: bridge/transports/can.py and
# sim/vehicle_can.py build their checkers from these, leaving out the roles a config does not put on the bus.
PERSPECTIVES = {"daemon": (("status", "depth"), ("heartbeat", "ballast", "thruster")),
                "vehicle": (("heartbeat", "ballast", "thruster"), ("status", "depth"))}
DLCS = list(range(0, 9)) + [12, 16, 20, 24, 32, 48, 64]      # classic, and CAN FD lengths beyond 8
CHANNEL = f"fuzz-can-{os.getpid()}"

DBC_TEXT = (CONFIG_DIR / "auv.dbc").read_text()
CMAP = CanMap.from_config(validate({"can": {}}, (CAN,), "test")["can"], "test: [can] ")
DB = CMAP.db
MESSAGES = sorted(DB.messages, key=lambda m: m.frame_id)
BY_KEY = {(m.frame_id, bool(m.is_extended_frame)): m for m in MESSAGES}


# --- what the DBC says, as an oracle -------------------------------------------------------
def raw_bounds(s) -> tuple[int, int]:
    """The raw integers a signal's bits can carry."""
    return (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)


def dbc_raw_range(s) -> tuple[int, int]:
    """The raw integers whose scaled value is inside the DBC's [min|max]."""
    lo, hi = raw_bounds(s)
    rmin = math.ceil((s.minimum - s.offset) / s.scale - 1e-9) if s.minimum is not None else lo
    rmax = math.floor((s.maximum - s.offset) / s.scale + 1e-9) if s.maximum is not None else hi
    return max(lo, rmin), min(hi, rmax)


def in_dbc_range(m, values: dict) -> bool:
    for s in m.signals:
        v = values[s.name]
        tol = abs(s.scale) / 2
        if not math.isfinite(v):
            return False
        if s.minimum is not None and v < s.minimum - tol or s.maximum is not None and v > s.maximum + tol:
            return False
        if s.choices and int(v) not in s.choices:
            return False
    return True


def checker(perspective: str = "all", resync_s: float = 1.0) -> RxChecker:
    rx, tx = PERSPECTIVES.get(perspective, (ROLES, ()))
    return RxChecker(CMAP, rx, tx, resync_s)


def message(ident, data, ext=False, error=False, remote=False):
    return can.Message(arbitration_id=ident, data=bytes(data), is_extended_id=ext, dlc=len(data),
                       is_error_frame=error, is_remote_frame=remote)


def valid_values(draw, m) -> dict:
    """Values of every non-counter signal of a DBC message, inside its range (and choices)."""
    out = {}
    for s in m.signals:
        if s.name == "Counter":
            continue
        if s.choices:
            out[s.name] = draw(st.sampled_from(sorted(s.choices)))
        else:
            lo, hi = dbc_raw_range(s)
            raw = draw(st.integers(lo, hi))
            out[s.name] = clamp_to_signal(s, raw * s.scale + s.offset)
    return out


# --- strategies --------------------------------------------------------------------------
ids = st.one_of(st.sampled_from([m.frame_id for m in MESSAGES]), st.integers(0, 0x7FF),
                st.integers(0, 0x1FFFFFFF))


@st.composite
def raw_frames(draw):
    """Anything a bus can deliver: any ID (standard, extended, or a 29-bit number flagged standard),
    any length up to 64, error and remote frames."""
    ident = draw(ids)
    ext = draw(st.sampled_from([False, False, False, True]))
    kind = draw(st.sampled_from(["data"] * 6 + ["error", "remote"]))
    m = BY_KEY.get((ident, ext))
    n = m.length if m is not None and draw(st.booleans()) else draw(st.sampled_from(DLCS))
    return message(ident, draw(st.binary(min_size=n, max_size=n)), ext, kind == "error", kind == "remote")


@st.composite
def mutated_frames(draw):
    """A valid frame of a random DBC message with some bits flipped (often still in range)."""
    m = draw(st.sampled_from(MESSAGES))
    vals = valid_values(draw, m)
    vals["Counter"] = draw(st.integers(0, 15))
    data = bytearray(m.encode(vals, scaling=True, strict=True))
    for bit in draw(st.lists(st.integers(0, 8 * len(data) - 1), max_size=3)):
        data[bit // 8] ^= 1 << (bit % 8)
    return message(m.frame_id, data)


any_frames = st.one_of(raw_frames(), mutated_frames())


def outcome(chk: RxChecker, msg, t: float):
    """(role, values, lost) or the BadFrame; anything else raised fails the test."""
    try:
        return chk.check(msg, t)
    except BadFrame as e:
        return e


def expected_early_reason(perspective: str, msg) -> str | None:
    """The reason the checker must give before it decodes anything (None: it gets to decoding)."""
    rx, tx = PERSPECTIVES.get(perspective, (ROLES, ()))
    if msg.is_error_frame:
        return "error_frame"
    if msg.is_remote_frame:
        return "remote_frame"
    m = BY_KEY.get((msg.arbitration_id, bool(msg.is_extended_id)))
    if m is None:
        return "unknown_id"
    if any(CMAP.get(r) is not None and CMAP.get(r).msg is m for r in tx):
        return "foreign_sender"
    if len(msg.data) != m.length:
        return "dlc"
    return None


def assert_accepted_or_named(perspective: str, msg, got) -> None:
    rx, _ = PERSPECTIVES.get(perspective, (ROLES, ()))
    early = expected_early_reason(perspective, msg)
    if isinstance(got, BadFrame):
        assert got.reason in REASONS and got.detail and isinstance(got.detail, str), got
        if early is not None:
            assert got.reason == early, (got, msg)
            return
        assert got.reason in ("decode", "range"), (got, msg)      # a first frame: no counter history
        if got.reason == "range":
            m = BY_KEY[(msg.arbitration_id, bool(msg.is_extended_id))]
            assert not in_dbc_range(m, m.decode(bytes(msg.data), decode_choices=False, scaling=True)), got
        return
    assert early is None, (early, msg)
    role, values, lost = got
    assert lost == 0
    m = BY_KEY[(msg.arbitration_id, bool(msg.is_extended_id))]
    if role is None:                                  # a DBC frame this end does not use: not range-checked
        assert all(CMAP.get(r) is None or CMAP.get(r).msg is not m for r in rx)
        return
    assert role in rx and CMAP.get(role).msg is m
    assert in_dbc_range(m, values), (role, values)    # never an out-of-range value to the controller or jets


# --- the checker: any frame --------------------------------------------------------------
@pytest.mark.parametrize("perspective", sorted(PERSPECTIVES))
@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(msg=any_frames)
def test_any_frame_is_accepted_only_when_valid_else_refused_by_name(perspective, msg):
    assert_accepted_or_named(perspective, msg, outcome(checker(perspective), msg, 0.0))


@pytest.mark.parametrize("dlc", DLCS)
@settings(max_examples=20, **FUZZ)
@given(m=st.sampled_from(MESSAGES), data=st.data())
def test_every_dlc_of_every_frame(dlc, m, data):
    payload = data.draw(st.binary(min_size=dlc, max_size=dlc))
    got = outcome(checker(), message(m.frame_id, payload), 0.0)
    if dlc != m.length:
        assert isinstance(got, BadFrame) and got.reason == "dlc", got
        assert f"with {dlc} data bytes, the DBC says {m.length}" in got.detail
    else:
        assert_accepted_or_named("all", message(m.frame_id, payload), got)


@settings(max_examples=100, **FUZZ)
@given(ident=st.integers(0, 0x1FFFFFFF), ext=st.booleans(), data=st.binary(max_size=64),
       kind=st.sampled_from(["error", "remote", "both"]))
def test_error_and_remote_frames_are_refused_whatever_they_carry(ident, ext, data, kind):
    msg = message(ident, data, ext, error=kind != "remote", remote=kind != "error")
    got = outcome(checker("daemon"), msg, 0.0)
    assert isinstance(got, BadFrame) and got.reason == ("remote_frame" if kind == "remote" else "error_frame")


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(ident=st.integers(0, 0x1FFFFFFF), ext=st.booleans(), data=st.binary(max_size=8))
def test_ids_not_in_the_dbc_and_extended_twins_are_unknown(ident, ext, data):
    msg = message(ident, data, ext)
    got = outcome(checker("daemon"), msg, 0.0)
    if (ident, ext) not in BY_KEY:                   # also 0x110 as an extended ID: not the DEPTH frame
        assert isinstance(got, BadFrame) and got.reason == "unknown_id"
        assert ("extended" if ext else "standard") in got.detail and "auv.dbc" in got.detail
    else:
        assert not isinstance(got, BadFrame) or got.reason != "unknown_id"


# --- out-of-range signals -------------------------------------------------------------------
OUT_OF_RANGE = [(m, s) for m in MESSAGES for s in m.signals
                if raw_bounds(s)[0] < dbc_raw_range(s)[0] or dbc_raw_range(s)[1] < raw_bounds(s)[1]]


def test_the_dbc_has_signals_whose_bits_can_leave_their_range():
    names = {f"{m.name}.{s.name}" for m, s in OUT_OF_RANGE}
    assert {"DEPTH.Depth", "DEPTH.Status", "BALLAST_CMD.Ballast", "THRUSTER_CMD.Bow"} <= names


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(pair=st.sampled_from(OUT_OF_RANGE), data=st.data())
def test_a_signal_outside_its_dbc_range_is_refused_as_range(pair, data):
    m, bad = pair
    lo, hi = raw_bounds(bad)
    rmin, rmax = dbc_raw_range(bad)
    choices = [st.integers(lo, rmin - 1)] if lo < rmin else []
    choices += [st.integers(rmax + 1, hi)] if rmax < hi else []
    raw = {s.name: round((v - s.offset) / s.scale) for s, v in
           ((m.get_signal_by_name(k), v) for k, v in valid_values(data.draw, m).items())}
    raw[bad.name] = data.draw(st.one_of(*choices))
    raw["Counter"] = 0
    frame = message(m.frame_id, m.encode(raw, scaling=False, strict=False))
    for perspective in ("all", "daemon", "vehicle"):
        got = outcome(checker(perspective), frame, 0.0)
        rx, tx = PERSPECTIVES.get(perspective, (ROLES, ()))
        role = next((r for r in ROLES if CMAP.get(r).msg is m), None)
        if role in rx:
            assert isinstance(got, BadFrame) and got.reason == "range" and got.role == role, got
            assert f"{m.name}.{bad.name}" in got.detail
        else:
            assert_accepted_or_named(perspective, frame, got)


@pytest.fixture(scope="module")
def holey_map(tmp_path_factory):
    """config/auv.dbc with DEPTH.Status's choices thinned to 0 OK and 2 FAULT: 1 and 3 are in its
    [0|3] range but are no choice (the shipped DBC's choices fill their ranges, so this is needed)."""
    text = DBC_TEXT.replace('VAL_ 272 Status 0 "OK" 1 "INIT" 2 "FAULT" 3 "OVERRANGE" ;', 'VAL_ 272 Status 0 "OK" 2 "FAULT" ;')
    assert text != DBC_TEXT
    path = tmp_path_factory.mktemp("dbc") / "holey.dbc"
    path.write_text(text)
    return CanMap.from_config(validate({"can": {"dbc_file": str(path)}}, (CAN,), "test")["can"], "test: [can] ")


@settings(max_examples=100, **FUZZ)
@given(status=st.integers(0, 15), z=st.floats(-100.0, 11000.0))
def test_a_value_between_the_choices_is_refused(holey_map, status, z):
    m = holey_map.get("depth").msg
    frame = message(m.frame_id, m.encode({"Depth": round(z, 4), "Status": status, "Counter": 0}, strict=False))
    got = outcome(RxChecker(holey_map, ("depth",), ()), frame, 0.0)
    if status in (0, 2):
        assert got[0] == "depth" and got[1]["Status"] == status
    else:
        assert isinstance(got, BadFrame) and got.reason == "range" and "DEPTH.Status" in got.detail
        assert ("none of its choices" in got.detail) == (status in (1, 3))


# --- the codec round trip ------------------------------------------------------------------------
@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(role=st.sampled_from(ROLES), n=st.integers(1, 4), data=st.data())
def test_frames_encoded_from_valid_values_round_trip(role, n, data):
    spec = CMAP.get(role)
    enc, chk = Encoder(), checker()
    for i in range(n):
        vals = valid_values(data.draw, spec.msg)
        msg = enc.message(spec, vals)
        assert msg.arbitration_id == spec.frame_id and not msg.is_extended_id and len(msg.data) == spec.msg.length
        got_role, got, lost = chk.check(msg, 0.01 * i)
        assert got_role == role and lost == 0 and got["Counter"] == i
        for k, v in vals.items():
            assert got[k] == pytest.approx(v, abs=spec.msg.get_signal_by_name(k).scale / 2), (role, k)


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(pair=st.sampled_from([(m, s) for m, s in OUT_OF_RANGE if s.name != "Counter"
                            and any(CMAP.get(r).msg is m for r in ROLES)]),
       beyond=st.one_of(st.floats(1.0, 1e12), st.just(math.inf)), below=st.booleans())
def test_the_encoder_never_sends_a_value_outside_the_dbc(pair, beyond, below):
    m, bad = pair
    spec = next(CMAP.get(r) for r in ROLES if CMAP.get(r).msg is m)
    v = (bad.minimum - beyond * bad.scale) if below else (bad.maximum + beyond * bad.scale)
    enc = Encoder()
    enc.message(spec, {})                                                 # counter 0 goes out
    with pytest.raises(Exception):
        enc.message(spec, {bad.name: v})
    # ... and the refused frame used no counter value: the receiver sees no gap
    assert enc.message(spec, {}).data == spec.msg.encode(
        {**{s.name: clamp_to_signal(s, 0) for s in m.signals}, "Counter": 1}, scaling=True, strict=True)


# --- counters ------------------------------------------------------------------------------------------
def counter_model(events, resync_s=1.0):
    """What docs/can.md ("Checks") and RxChecker's docstring say, per frame: 'ok' and lost frames, or the reason."""
    last: dict[str, tuple[int, float]] = {}
    out = []
    for role, c, t in events:
        prev = last.get(role)
        if prev is None or t - prev[1] > resync_s:
            last[role] = (c, t)
            out.append(("ok", 0))
            continue
        step = (c - prev[0]) % 16
        if step == 0:
            last[role] = (prev[0], t)
            out.append(("counter_repeat", 0))
        elif step > 8:
            last[role] = (prev[0], t)
            out.append(("counter_stale", 0))
        else:
            last[role] = (c, t)
            out.append(("ok", step - 1))
    return out


steps = st.one_of(st.just(0), st.just(1), st.integers(2, 8), st.integers(9, 15))
gaps = st.sampled_from([0.001, 0.05, 0.3, 0.99, 1.5, 5.0])


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(seq=st.lists(st.tuples(st.sampled_from(["depth", "status"]), steps, gaps), min_size=1, max_size=60),
       start=st.integers(0, 15))
def test_counter_faults_are_lost_repeat_stale_or_frozen_as_documented(seq, start):
    """Two interleaved streams; each frame's step, not its value, is drawn: 0 repeats (a run of
    zeros is a frozen counter), 2..8 lose frames, 9..15 go back (stale), a gap > resync_s resyncs."""
    chk = checker("daemon")
    enc_vals = {"depth": {"Depth": 5.0, "Status": 0},
                "status": {"TankWater": 0.1, "Ballast": 0, "Bow": 0, "Stern": 0, "TimedOut": 0}}
    counter = {"depth": start, "status": start}
    t, events, got = 0.0, [], []
    for role, step, gap in seq:
        t += gap
        counter[role] = (counter[role] + step) % 16
        spec = CMAP.get(role)
        msg = message(spec.frame_id, spec.msg.encode({**enc_vals[role], "Counter": counter[role]}))
        events.append((role, counter[role], t))
        r = outcome(chk, msg, t)
        if isinstance(r, BadFrame):
            assert r.role == role
            got.append((r.reason, 0))
        else:
            assert r[0] == role
            got.append(("ok", r[2]))
    assert got == counter_model(events)


def test_a_frozen_counter_stays_refused_and_recovers_when_it_moves():
    chk = checker("daemon")
    spec = CMAP.get("depth")
    frozen = message(spec.frame_id, spec.msg.encode({"Depth": 5.0, "Status": 0, "Counter": 7}))
    assert chk.check(frozen, 0.0)[0] == "depth"
    reasons = {outcome(chk, frozen, 0.1 * k).reason for k in range(1, 500)}     # 50 s, never a resync
    assert reasons == {"counter_repeat"}
    moved = message(spec.frame_id, spec.msg.encode({"Depth": 5.0, "Status": 0, "Counter": 8}))
    assert chk.check(moved, 50.0)[2] == 0


# --- through the daemon's CAN transport ------------------------------------------------------------------
@pytest.fixture(scope="module")
def can_cfg(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzzcan")
    return DaemonConfig(harness.write_config(tmp / "can.toml", mavlink={"endpoint": ""},
                                          depth={"source": "CAN", "min_m": -1.0, "max_m": 300.0},
                                          outputs={"actuators": "can"},
                                          can={"interface": "virtual", "channel": CHANNEL}))


class Rig:
    """A CanTransport on the virtual bus, its receive thread not started: the test hands frames over
    through the link's queue as that thread would, and calls service() as the loop does."""

    def __init__(self, cfg):
        from bridge.transports.can import CanTransport
        d = cfg["depth"]
        self.val = DepthValidator(d["min_m"], d["max_m"], d["max_rate_m_s"], d["timeout_s"])
        self.tr = CanTransport(cfg, self.val, time.monotonic)

    def feed(self, frames, t0=0.0, dt=0.01):
        for i, f in enumerate(frames):
            self.tr.link._rxq.append((t0 + i * dt, f))

    def close(self):
        self.tr.close()


def handled(c: dict) -> int:
    """Frames service() took a decision on: each lands in exactly one of these counters."""
    return (sum(v for k, v in c.items() if k.startswith("bad_") and k != "bad_sensor_status")
            + c.get("rx_depth", 0) + c.get("rx_status", 0) + c.get("rx_other", 0))


@st.composite
def daemon_streams(draw):
    """Valid depth and status frames (with their own counters) mixed with anything else."""
    enc = Encoder()
    out = []
    for kind in draw(st.lists(st.sampled_from(["depth", "status", "junk", "junk"]), min_size=1, max_size=40)):
        if kind == "junk":
            out.append(draw(any_frames))
        else:
            spec = CMAP.get(kind)
            vals = valid_values(draw, spec.msg)
            if kind == "depth":
                vals["Depth"] = draw(st.floats(-100.0, 11000.0).map(lambda z: round(z, 4)))
            out.append(enc.message(spec, vals))
    return out


@settings(max_examples=200, **FUZZ)
@given(frames=daemon_streams())
def test_the_transport_counts_every_frame_once_and_only_valid_depth_reaches_the_validator(can_cfg, frames):
    rig = Rig(can_cfg)
    try:
        rig.feed(frames)
        rig.tr.service(1.0)
        c = rig.tr.counters()
        assert handled(c) == len(frames), c
        assert "bad_handler_error" not in c, c                  # nothing but BadFrame left the checker
        assert set(k[4:] for k in c if k.startswith("bad_")) <= REASONS | {"sensor_status"}
        offered = c.get("rx_depth", 0) - c.get("bad_sensor_status", 0)
        v = rig.val
        assert v.accepted + sum(v.rejected.values()) == offered
        if v.latest is not None:
            assert math.isfinite(v.latest.depth_m) and -1.0 <= v.latest.depth_m <= 300.0
        assert not rig.tr.link._txq and "tx" not in c           # receiving never sends a command
    finally:
        rig.close()


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(ballast=st.integers(-2**40, 2**40) | st.integers(-3, 3), pwm=st.integers(-2**40, 2**40) | st.integers(-120, 120))
def test_only_commands_inside_the_dbc_go_on_the_bus(can_cfg, ballast, pwm):
    rig = Rig(can_cfg)
    try:
        rig.tr.send_commands(ballast, pwm, 0.0)
        sent = list(rig.tr.link._txq)
        ok_b, ok_p = -1 <= ballast <= 1, -100 <= pwm <= 100
        assert len(sent) == ok_b + ok_p
        assert rig.tr.counters().get("encode_errors", 0) == 2 - len(sent)
        for f in sent:
            m = DB.get_message_by_frame_id(f.arbitration_id)
            assert in_dbc_range(m, m.decode(bytes(f.data), decode_choices=False))
    finally:
        rig.close()


def test_a_flood_is_bounded_per_tick_counted_and_logged_once_per_kind(can_cfg, caplog):
    """20,000 frames, half of them junk, through a real (virtual) bus and the link's receive thread:
    the queue keeps the newest rx_queue frames, service() takes at most DRAIN_MAX a tick, and every
    kind of bad frame is logged once however many arrive."""
    from bridge.transports.can import DRAIN_MAX
    rig = Rig(can_cfg)
    src = can.Bus(interface="virtual", channel=CHANNEL, receive_own_messages=False)
    n = 20_000
    enc = Encoder()
    spec = CMAP.get("depth")
    junk = itertools.cycle([message(0x555, b"\1\2"), message(0x110, b"\0" * 5, ext=True), message(0x110, b"\0"),
                            message(0x110, b"\xff\xff\xff\x7f\x10"), message(0x7FF, b"", remote=True),
                            message(0x1, b"", error=True)])
    try:
        with caplog.at_level(logging.WARNING, logger="depth-bridge"):
            rig.tr.start()
            for i in range(n):
                src.send(enc.message(spec, {"Depth": 5.0, "Status": 0}) if i % 2 else next(junk))
            assert harness.wait_for(lambda: rig.tr.link.counters.get("rx", 0) >= n, 10.0), rig.tr.link.counters
            qmax = can_cfg["can"]["rx_queue"]
            lc = rig.tr.link.counters
            assert lc["rx"] == n and lc.get("rx_dropped_queue_full", 0) == n - qmax
            t0 = time.perf_counter()
            rig.tr.service(0.0)
            first_pass_s = time.perf_counter() - t0
            assert handled(rig.tr.counters()) == DRAIN_MAX
            passes = 1
            while rig.tr.link._rxq:
                rig.tr.service(0.0)
                passes += 1
        c = rig.tr.counters()
        assert handled(c) == qmax and passes == math.ceil(qmax / DRAIN_MAX)
        assert first_pass_s < 0.5, first_pass_s                    # a flood cannot hold a tick for long
        # the newest qmax frames were kept: frame i is junk kind (i // 2) % 6 when i is even
        junk_kinds = ["unknown_id", "unknown_id", "dlc", "range", "remote_frame", "error_frame"]
        want = {}
        for i in range(n - qmax, n):
            if i % 2 == 0:
                want[junk_kinds[(i // 2) % 6]] = want.get(junk_kinds[(i // 2) % 6], 0) + 1
        assert {k[4:]: v for k, v in c.items() if k.startswith("bad_")} == want
        assert c["rx_depth"] == qmax // 2 and rig.val.accepted == qmax // 2
        assert c.get("tx", 0) == 0
        logged = [r.getMessage() for r in caplog.records if "ignored frame" in r.getMessage()]
        kinds = [x.split("(")[1].split(")")[0] for x in logged]
        assert sorted(kinds) == sorted(set(kinds)) and {"unknown_id", "dlc", "range", "remote_frame",
                                                        "error_frame"} <= set(kinds)
    finally:
        src.shutdown()
        rig.close()
