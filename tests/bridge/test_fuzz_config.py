"""Every bad config is refused with one ConfigError line naming the file, the key, the value and what is allowed.

The keys are enumerated from the schema objects themselves (bridge.daemon_config.SCHEMA and
sim.vehicle_config.SCHEMA), so a key added to a schema is covered without touching this file:

* every key: every TOML type it does not take (deterministic), then random wrong-typed values
  (hypothesis) and, where the schema gives a range or choices, values outside it;
* required keys and sections left out; unknown keys and sections; broken TOML (truncated,
  bit-flipped, random bytes, not UTF-8);
* the DBC a [can] section names: truncated, garbage, bit-flipped, or without the frames named;
* the Zenoh json5 file [zenoh] config_file names: truncated, garbage, wrong types, unknown keys,
  nested deeper than Zenoh's parser survives.

Each file is written to disk and loaded as the programs load it (DaemonConfig, load_vehicle).
"""
from __future__ import annotations

import copy
import datetime as dt
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from bridge import daemon_config as dc
from bridge.common.config import CONFIG_DIR, REQUIRED, Key
from bridge.common.errors import ConfigError
from sim import harness
from sim import vehicle_config as vc

N_EXAMPLES = 300          # per random property unless a test says otherwise
FUZZ = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                     HealthCheck.too_slow])
ROOT = Path(__file__).resolve().parents[2]

# program -> (schema, shipped base file, loader)
PROGRAMS = {
    "daemon": (dc.SCHEMA, dc.DEFAULT_FILE, dc.DaemonConfig),
    "vehicle": (vc.SCHEMA, vc.DEFAULT_VEHICLE_FILE, vc.load_vehicle),
}
BASE = {p: tomllib.loads(f.read_text()) for p, (_, f, _) in PROGRAMS.items()}
KEYS = [(p, sec, k) for p, (schema, _, _) in PROGRAMS.items() for sec in schema for k in sec.keys]


def _types(k: Key) -> tuple:
    return k.type if isinstance(k.type, tuple) else (k.type,)


def _ranged(k: Key) -> bool:
    """A key with choices, or a number (or list of numbers) with a minimum or maximum."""
    numeric = any(t in _types(k) for t in (int, float, list))
    return k.choices is not None or numeric and (k.min is not None or k.max is not None)


RANGED = [(p, sec, k) for p, sec, k in KEYS if _ranged(k)]


def _id(item) -> str:
    p, sec, k = item
    return f"{p}:{sec.name}.{k.name}"


# --- writing TOML --------------------------------------------------------------------------------------
def _toml(v) -> str:
    """sim.harness's TOML value writer, plus the two kinds it has no use for: inline tables and dates."""
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return harness._toml_value(v)


def dump(doc: dict) -> str:
    out = []
    for sec, keys in doc.items():
        out.append(f"[{sec}]")
        out += [f"{json.dumps(k)} = {_toml(v)}" for k, v in keys.items()]
        out.append("")
    return "\n".join(out)


def write(tmp: Path, text: str | bytes, name: str = "cfg.toml") -> Path:
    p = tmp / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def variant(program: str, sec: str, key: str, value) -> dict:
    doc = copy.deepcopy(BASE[program])
    doc.setdefault(sec, {})[key] = value
    return doc


def refused(program: str, path: Path) -> str:
    """The one-line ConfigError message loading `path` gives (anything else raised fails the test)."""
    with pytest.raises(ConfigError) as e:
        PROGRAMS[program][2](path)
    msg = str(e.value)
    assert str(path) in msg, msg
    assert "\n" not in msg, msg
    return msg


def loads_or_refused(program: str, path: Path) -> str | None:
    """None if the file loads, else the ConfigError line; never another exception."""
    try:
        PROGRAMS[program][2](path)
        return None
    except ConfigError as e:
        msg = str(e)
        assert str(path) in msg and "\n" not in msg, msg
        return msg


def assert_names(msg: str, path: Path, sec: str, k: Key, shown: str, problem: str | None = None) -> None:
    assert msg.startswith(f"{path}: [{sec}] {k.name} = {shown}: "), msg
    assert msg.endswith(f"; allowed: {k.allowed()}"), msg
    if problem:
        assert problem in msg, msg


# --- which TOML values a key does not take ------------------------------------------------------------
def takes_type(k: Key, v) -> bool:
    """Whether `v` is of a type the key takes (its range aside), by the schema's documented rules:
    integers pass for numbers, booleans never pass as numbers, "auto" is none for a nullable key."""
    want = _types(k)
    if isinstance(v, bool):
        return bool in want
    if isinstance(v, int):
        return int in want or float in want
    if isinstance(v, float):
        return float in want
    if isinstance(v, str):
        return str in want or (k.nullable and v == "auto")
    if isinstance(v, list):
        return list in want and (k.item_type is None or all(not isinstance(x, bool) and isinstance(x, k.item_type)
                                                            for x in v))
    if isinstance(v, dict):
        return dict in want
    return False                      # dates and times: no key takes them


def wrong_type_problem(k: Key, v) -> str:
    return "item " if isinstance(v, list) and list in _types(k) else "wrong type"


REPRESENTATIVES = [True, False, 7, -3, 2.5, "seven", "", [], [1, "x"], [True], [1.5], ["a"], [1],
                   {"a": 1}, {}, dt.datetime(1979, 5, 27, 7, 32), dt.date(1979, 5, 27), dt.time(7, 32)]

printable = st.text(st.characters(min_codepoint=32, max_codepoint=0x24F, blacklist_characters="\x7f"), max_size=16)
scalars = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(), printable,
                    st.datetimes(min_value=dt.datetime(1, 1, 1), allow_imaginary=False).map(
                        lambda d: d.replace(microsecond=0)), st.dates())
toml_values = st.one_of(scalars, st.lists(scalars, max_size=3),
                        st.dictionaries(st.from_regex(r"[a-z_]{1,6}", fullmatch=True), scalars, max_size=3))


# --- every key, every wrong type --------------------------------------------------------------------------
def test_the_schemas_are_enumerated_not_hand_typed():
    assert len(KEYS) == sum(len(s.keys) for p in PROGRAMS for s in PROGRAMS[p][0]) > 150
    assert {"daemon:controller.k_pi", "daemon:can.dbc_file", "daemon:zenoh.lease_s", "vehicle:sitl.seed"} <= \
        {_id(x) for x in KEYS}
    assert len(RANGED) > 100


@pytest.mark.parametrize("item", KEYS, ids=[_id(x) for x in KEYS])
def test_every_key_refuses_every_toml_type_it_does_not_take(tmp_path, item):
    program, sec, k = item
    n = 0
    for v in REPRESENTATIVES:
        if takes_type(k, v):
            continue
        path = write(tmp_path, dump(variant(program, sec.name, k.name, v)))
        shown = repr(tomllib.loads(path.read_text())[sec.name][k.name])
        assert_names(refused(program, path), path, sec.name, k, shown, wrong_type_problem(k, v))
        n += 1
    assert n >= 8                       # every key refuses most kinds of value


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(item=st.sampled_from(KEYS), v=toml_values)
def test_random_wrong_typed_values_are_refused_naming_file_key_value_and_type(tmp_path, item, v):
    program, sec, k = item
    assume(not takes_type(k, v))
    path = write(tmp_path, dump(variant(program, sec.name, k.name, v)))
    shown = repr(tomllib.loads(path.read_text())[sec.name][k.name])
    assert_names(refused(program, path), path, sec.name, k, shown, wrong_type_problem(k, v))


# --- every key with a range or choices, outside it --------------------------------------------------------
def edge_values(k: Key) -> list[tuple[object, str]]:
    """(value, problem) just and far outside the key's range, and the non-finite numbers."""
    want = _types(k)
    out = []
    if k.choices is not None:
        out += [("no-such-choice", "not an allowed choice"), (str(k.choices[0]).upper() + "x", "not an allowed choice")]
        return out
    if list in want:
        lo = k.min if k.min is not None else 0
        hi = k.max if k.max is not None else 0
        if k.min is not None:
            out.append(([int(lo) - 1], "item 0 out of range"))
        if k.max is not None:
            out.append(([int(hi), int(hi) + 1], "item 1 out of range"))
        return out
    if float in want:
        if k.min is not None:
            out += [(math.nextafter(k.min, -math.inf), "below the minimum"),
                    (k.min - max(1.0, abs(k.min)), "below the minimum"), (-1e308, "below the minimum")]
        if k.max is not None:
            out += [(math.nextafter(k.max, math.inf), "above the maximum"), (1e308, "above the maximum")]
        out += [(math.nan, "not a finite number"), (math.inf, "not a finite number"),
                (-math.inf, "not a finite number"), (10**400, "not a finite number"),
                (-(10**400), "not a finite number")]
        return out
    if k.min is not None:
        out += [(int(k.min) - 1, "below the minimum"), (-(10**30), "below the minimum")]
    if k.max is not None:
        out += [(int(k.max) + 1, "above the maximum"), (10**30, "above the maximum")]
    return out


@pytest.mark.parametrize("item", RANGED, ids=[_id(x) for x in RANGED])
def test_every_key_refuses_values_outside_its_range(tmp_path, item):
    program, sec, k = item
    cases = edge_values(k)
    assert cases
    for v, problem in cases:
        path = write(tmp_path, dump(variant(program, sec.name, k.name, v)))
        read = tomllib.loads(path.read_text())[sec.name][k.name]
        shown = repr(float(read)) if float in _types(k) and isinstance(read, int) and abs(read) < 1e300 else repr(read)
        assert_names(refused(program, path), path, sec.name, k, shown, problem)


def out_of_range(k: Key):
    """A strategy of values of the key's own type outside its range (or choices)."""
    want = _types(k)
    if k.choices is not None:
        return printable.filter(lambda s: s not in k.choices and not (k.nullable and s == "auto"))
    parts = []
    if list in want:
        item = []
        if k.min is not None:
            item.append(st.integers(max_value=int(k.min) - 1))
        if k.max is not None:
            item.append(st.integers(min_value=int(k.max) + 1))
        lo = int(k.min) if k.min is not None else int(k.max) - 10
        ok = st.integers(lo, int(k.max) if k.max is not None else lo + 10)
        return st.tuples(st.lists(ok, max_size=2), st.one_of(*item)).map(lambda t: t[0] + [t[1]])
    if float in want:
        if k.min is not None:
            parts.append(st.floats(max_value=k.min, exclude_max=True, allow_nan=False, allow_infinity=False))
        if k.max is not None:
            parts.append(st.floats(min_value=k.max, exclude_min=True, allow_nan=False, allow_infinity=False))
        parts.append(st.sampled_from([math.nan, math.inf, -math.inf]))
    else:
        if k.min is not None:
            parts.append(st.integers(-2**63, int(k.min) - 1))
        if k.max is not None:
            parts.append(st.integers(int(k.max) + 1, 2**63 - 1))
    return st.one_of(*parts)


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(item=st.sampled_from(RANGED), data=st.data())
def test_random_out_of_range_values_are_refused_naming_the_range(tmp_path, item, data):
    program, sec, k = item
    v = data.draw(out_of_range(k))
    path = write(tmp_path, dump(variant(program, sec.name, k.name, v)))
    msg = refused(program, path)
    assert_names(msg, path, sec.name, k, repr(tomllib.loads(path.read_text())[sec.name][k.name]))
    assert re.search(r": (below the minimum|above the maximum|not a finite number|not an allowed choice|"
                     r"item \d+ out of range); allowed: ", msg), msg


# --- sections and keys: missing, unknown ---------------------------------------------------------------------
SECTIONS = [(p, sec) for p, (schema, _, _) in PROGRAMS.items() for sec in schema]


@pytest.mark.parametrize("item", SECTIONS, ids=[f"{p}:{s.name}" for p, s in SECTIONS])
def test_a_missing_section_is_refused_when_required_and_never_crashes(tmp_path, item):
    program, sec = item
    doc = copy.deepcopy(BASE[program])
    doc.pop(sec.name, None)
    path = write(tmp_path, dump(doc))
    msg = loads_or_refused(program, path)
    if sec.required:
        assert msg == f"{path}: missing required section [{sec.name}]"
    for k in sec.keys:                                  # each required key of a present section, left out
        if k.default is REQUIRED and sec.name in BASE[program]:
            doc = copy.deepcopy(BASE[program])
            del doc[sec.name][k.name]
            path = write(tmp_path, dump(doc), "req.toml")
            assert refused(program, path) == f"{path}: [{sec.name}] missing required key {k.name!r} ({k.allowed()})"


@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(item=st.sampled_from(SECTIONS), name=st.from_regex(r"[A-Za-z0-9_-]{1,20}", fullmatch=True), v=toml_values)
def test_unknown_keys_are_refused_with_the_known_ones(tmp_path, item, name, v):
    program, sec = item
    assume(name not in {k.name for k in sec.keys})
    path = write(tmp_path, dump(variant(program, sec.name, name, v)))
    msg = refused(program, path)
    assert msg.startswith(f"{path}: [{sec.name}] unknown key {name!r}; known keys: "), msg
    assert all(k.name in msg for k in sec.keys)


@settings(max_examples=100, **FUZZ)
@given(program=st.sampled_from(sorted(PROGRAMS)), name=st.from_regex(r"[A-Za-z0-9_-]{1,20}", fullmatch=True))
def test_unknown_sections_are_refused_with_the_known_ones(tmp_path, program, name):
    schema = PROGRAMS[program][0]
    assume(name not in {s.name for s in schema})
    doc = copy.deepcopy(BASE[program])
    doc[name] = {"x": 1}
    path = write(tmp_path, dump(doc))
    msg = refused(program, path)
    assert msg.startswith(f"{path}: unknown section [{name}]; known sections: ") and all(
        f"[{s.name}]" in msg for s in schema), msg


# --- broken TOML ------------------------------------------------------------------------------------------------
@settings(max_examples=N_EXAMPLES, **FUZZ)
@given(program=st.sampled_from(sorted(PROGRAMS)), cut=st.integers(0, 10**6),
       flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4),
       junk=st.one_of(st.just(b""), st.binary(max_size=40)))
def test_broken_toml_loads_or_is_refused_never_crashes(tmp_path, program, cut, flips, junk):
    text = bytearray(PROGRAMS[program][1].read_bytes())
    text = text[:cut % (len(text) + 1)]
    for i, b in flips:
        if text:
            text[i % len(text)] = b
    path = write(tmp_path, bytes(text) + junk)
    loads_or_refused(program, path)


@pytest.mark.parametrize("data, what", [
    (b'[controller]\nk_pi = "\xff"\n', "not UTF-8"),
    (b"\xff\xfe[\x00c\x00", "not UTF-8"),
    (b"[controller]\nk_pi = 1\nk_pi = 2\n", "not valid TOML"),
    (b"[controller\n", "not valid TOML"),
    (b"[[controller]]\nk_pi = 1\n", "must be a section"),
    (b"controller = 1\n", "must be a section"),
    (b"[controller.k_pi]\n", "k_pi = {}: wrong type"),
    (b"[controller]\nk_pi = 1" + b"0" * 400 + b"\n", "not a finite number"),
])
@pytest.mark.parametrize("program", sorted(PROGRAMS))
def test_each_kind_of_broken_file_has_its_reason(tmp_path, program, data, what):
    required = {s.name: BASE[program][s.name] for s in PROGRAMS[program][0] if s.required}
    path = write(tmp_path, data + b"\n" + dump(required).encode())       # the rest of the file is good
    assert what in refused(program, path)


# --- the DBC the [can] section names -------------------------------------------------------------------------------
DBC = (CONFIG_DIR / "auv.dbc").read_bytes()


def can_config(tmp: Path, dbc: bytes | None = None, **can) -> Path:
    if dbc is not None:
        (tmp / "bus.dbc").write_bytes(dbc)
        can.setdefault("dbc_file", "bus.dbc")
    return harness.write_config(tmp / "can.toml", base=CONFIG_DIR / "bridge-can.toml", can=can)


def without_frame(frame_id: int) -> bytes:
    """config/auv.dbc without one frame: its BO_ block and the comments and choices naming it."""
    text = re.sub(rb"BO_ %d \w+:.*?\n\n" % frame_id, b"", DBC, flags=re.S)
    text = re.sub(rb"(?m)^(CM_ (BO_|SG_)|VAL_) %d .*\n" % frame_id, b"", text)
    assert b" %d " % frame_id not in text
    return text


def _dbc_refused(path: Path) -> str:
    msg = refused("daemon", path)
    assert f"{path}: [can] " in msg, msg
    return msg


@settings(max_examples=60, **FUZZ)
@given(cut=st.integers(0, len(DBC)), flips=st.lists(st.tuples(st.integers(0, len(DBC) - 1),
                                                                st.integers(0, 255)), max_size=3))
def test_a_truncated_or_bit_flipped_dbc_loads_or_is_refused_naming_the_key(tmp_path, cut, flips):
    data = bytearray(DBC[:cut])
    for i, b in flips:
        if data:
            data[i % len(data)] = b
    path = can_config(tmp_path, bytes(data))
    msg = loads_or_refused("daemon", path)
    assert msg is None or f"{path}: [can] " in msg, msg


@pytest.mark.parametrize("dbc, want", [
    (b"", "dbc_file = 'bus.dbc'"),
    (b"\x00\xff garbage \x01", "not a valid DBC file"),
    (DBC[: len(DBC) // 3], "dbc_file = 'bus.dbc'"),
    (without_frame(272), "depth_frame = 'DEPTH': no such frame"),
    (without_frame(256), "ballast_frame = 'BALLAST_CMD': no such frame"),
    (without_frame(288), "status_frame = 'VEHICLE_STATUS': no such frame"),
    (DBC.replace(b"SG_ Counter : 36|4@1+", b"SG_ Count : 36|4@1+"), "counter_signal = 'Counter'"),
    (DBC.replace(b'[-100|11000] "m"', b'[-100|11000] "ft"'), "its unit"),
])
def test_a_bad_dbc_is_refused_naming_the_config_file_and_key(tmp_path, dbc, want):
    assert want in _dbc_refused(can_config(tmp_path, dbc))


@pytest.mark.parametrize("name", ["", ".", "missing.dbc", "/nonexistent/bus.dbc"])
def test_a_dbc_path_that_is_no_file_is_refused(tmp_path, name):
    msg = _dbc_refused(can_config(tmp_path, None, dbc_file=name))
    assert f"dbc_file = {name!r}" in msg and ("no such DBC file" in msg or "cannot read the DBC file" in msg), msg


# --- the Zenoh json5 file [zenoh] config_file names -----------------------------------------------------------------
JSON5 = (CONFIG_DIR / "zenoh-vehicle-commands.json5").read_bytes()


def zenoh_config(tmp: Path, text: bytes, commands: bool = False) -> Path:
    (tmp / "z.json5").write_bytes(text)
    (tmp / "zenoh-users.txt").write_text("shore:pw\n")
    over = {"config_file": "z.json5", "mode": None, "connect": None, "listen": None, "commands": commands}
    return harness.write_config(tmp / "z.toml", base=CONFIG_DIR / "bridge-zenoh.toml", zenoh={"enabled": True, **over},
                             setpoint={"source": "zenoh" if commands else "fixed"})


def _zenoh_msg_ok(path: Path, msg: str | None) -> None:
    assert msg is None or msg.startswith(f"{path}: [zenoh]"), msg


@settings(max_examples=100, **FUZZ)
@given(cut=st.integers(0, len(JSON5)), flips=st.lists(st.tuples(st.integers(0, len(JSON5) - 1),
                                                                  st.integers(0, 255)), max_size=3),
       commands=st.booleans())
def test_a_truncated_or_bit_flipped_zenoh_file_loads_or_is_refused(tmp_path, cut, flips, commands):
    data = bytearray(JSON5[:cut])
    for i, b in flips:
        if data:
            data[i % len(data)] = b
    path = zenoh_config(tmp_path, bytes(data), commands)
    _zenoh_msg_ok(path, loads_or_refused("daemon", path))


@pytest.mark.parametrize("text, want", [
    (b"", "Empty config file"),
    (b"\x00\xff garbage {{", "UTF-8"),
    (b"\x00 garbage {{", "expected"),
    (b'{mode: "peer"', "expected"),
    (b'{mode: "\xff\xfe"}', "UTF-8"),
    (b"[1, 2]", "z.json5"),
    (b"{mode: 5}", "invalid type"),
    (b'{mode: "server"}', "unknown variant"),
    (b'{listen: {endpoints: "tcp/127.0.0.1:7448"}}', "invalid type"),
    (b'{connect: {endpoints: ["garbage"]}}', "Endpoints must be of the form"),
    (b'{transport: {link: {tx: {lease: "long"}}}}', "error parsing number"),
    (b'{scouting: {multicast: {enabled: "yes"}}}', "invalid type"),
    (b"{nosuchkey: 1}", "unknown field `nosuchkey`"),
    (b"{access_control: {enabled: true, nosuch: 1}}", "unknown field"),
    # deeper than the check allows, but not so deep that Zenoh's parser would crash this process
    (b"{metadata: " + b"[" * 128 + b"]" * 128 + b"}", "nested 129 deep; at most 128"),
    (b"{metadata: " + b"{a: " * 5000 + b"1" + b"}" * 5000 + b"}", "nested 5001 deep; at most 128"),
])
def test_a_bad_zenoh_file_is_refused_in_one_line_naming_both_files(tmp_path, text, want):
    path = zenoh_config(tmp_path, text)
    msg = refused("daemon", path)
    assert msg.startswith(f"{path}: [zenoh]: Zenoh config file {tmp_path / 'z.json5'}: ") and want in msg, msg


def test_a_zenoh_file_nested_too_deep_never_crashes_the_process(tmp_path):
    """Zenoh's json5 parser overflows its stack (SIGSEGV, the whole process) at some 10^4 levels;
    the check before it must refuse the file.  Run in a child so a crash is a failure, not the end."""
    path = zenoh_config(tmp_path, b"{metadata: " + b"[" * 200_000 + b"]" * 200_000 + b"}")
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "check", "--config", str(path)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "deep; at most 128" in r.stderr, (r.returncode, r.stderr[-500:])
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_zenoh_file_nested_to_the_limit_passes_the_depth_check(tmp_path):
    path = zenoh_config(tmp_path, b'{metadata: {name: "' + b"[" * 500 + b'"}, x: ' + b"[" * 126 + b"]" * 126 + b"}")
    msg = refused("daemon", path)                        # zenoh itself refuses the unknown key x, not the depth
    assert "unknown field `x`" in msg and "deep" not in msg, msg
