"""`depth-bridge check` refuses what `depth-bridge run` would, with the same message, before any socket.

Issue 20, item 7: configs that passed `check` and then crashed `run` (a
traceback, exit 1, restarted by systemd every 2 s: only exits 2 and 3 stop
it).  Both commands now go through one path (bridge.cli.checked_config:
DaemonConfig, then daemon_config.check_run), so each case here is run
through the real CLI as both, and must give exit 2 and one line naming the
file, the key (or option) and the value.

That a refused run opened no socket is shown by its endpoint: a udpin port
this test holds.  A run that got as far as its MAVLink link would fail on
that port (exit 3, "already in use"); the control case shows it does.

The tests run as root, to whom chmod does not make a directory unwritable
(permission bits do not bind root).  An unusable flight log directory is
made instead as a path under a regular file (no directory can be made
there, for anyone) or under /proc (a pseudo file system where no file can
be made).
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sim import harness

TIMEOUT_S = 60           # a refusal takes well under this; a hang (a FIFO opened blocking) fails the test


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`depth-bridge ...` in a child, from tmp_path (a relative path the run writes lands there)."""
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=TIMEOUT_S, cwd=cwd)


def check_and_run(cfg: Path, *extra: str, cwd: Path) -> tuple[subprocess.CompletedProcess, subprocess.CompletedProcess]:
    c = cli("check", "--config", str(cfg), *extra, cwd=cwd)
    r = cli("run", "--config", str(cfg), "--duration", "1", *extra, cwd=cwd)
    return c, r


def assert_refused(r: subprocess.CompletedProcess, words: list[str], code: int = 2) -> str:
    """Exit `code`, one line on stderr with every word in it, nothing on stdout; returns the line."""
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert r.stdout == "", r.stdout
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture
def held_port():
    """A UDP port bound by this test (without SO_REUSEADDR): a daemon listening on it cannot bind."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s.getsockname()[1]
    s.close()


def write(tmp: Path, name: str = "bridge.toml", **overrides) -> Path:
    overrides.setdefault("mavlink", {}).setdefault("endpoint", f"udpout:127.0.0.1:{harness.free_udp_port()}")
    return harness.write_config(tmp / name, **overrides)


# --- the cases: (config overrides, command-line options, words the refusal must hold) ------------------
# Each takes tmp_path and returns them; the config file's path is added to the words where the
# refusal is the file's (a --trace or --stats option is not about the file).

def _log_dir_is_a_file(tmp):
    f = tmp / "flights"
    f.write_text("a file where the log directory should be\n")
    return {"log": {"dir": str(f)}}, [], ["bad config:", "[log] dir", repr(str(f)), "is a regular file, not a directory"]


def _log_dir_under_a_file(tmp):
    """Unwritable even for root: no directory can be made below a regular file."""
    f = tmp / "not-a-dir"
    f.write_text("x\n")
    d = f / "flights"
    return {"log": {"dir": str(d)}}, [], ["[log] dir", repr(str(d)), f"{f} is a regular file, not a directory"]


def _log_dir_in_proc(tmp):
    """Unwritable even for root: /proc makes no files."""
    if not os.path.isdir("/proc/1"):
        pytest.skip("no /proc")
    d = "/proc/1/depth-bridge-flights"
    return {"log": {"dir": d}}, [], ["[log] dir", repr(d), "cannot be made: files cannot be written in /proc/1"]


def _log_dir_option_under_a_file(tmp):
    f = tmp / "not-a-dir"
    f.write_text("x\n")
    d = str(f / "flights")
    return {}, ["--log-dir", d], ["bad option:", f"--log-dir {d!r}", "not a directory", "overrides [log] dir"]


def _trace_in_a_missing_directory(tmp):
    t = str(tmp / "no-such-dir" / "trace.csv")
    return {}, ["--trace", t], ["bad option:", f"--trace {t!r}", f"the directory {tmp / 'no-such-dir'} does not exist"]


def _stats_in_a_missing_directory(tmp):
    t = str(tmp / "no-such-dir" / "stats.json")
    return {}, ["--stats", t], ["bad option:", f"--stats {t!r}", "does not exist"]


def _profile_file_missing(tmp):
    return ({"setpoint": {"source": "profile", "profile_file": "missing.csv"}}, [],
            ["[setpoint] profile_file = 'missing.csv'", str(tmp / "missing.csv"), "no such setpoint profile"])


def _profile_file_not_regular(tmp):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    return ({"setpoint": {"source": "profile", "profile_file": "/dev/zero"}}, [],
            ["[setpoint] profile_file = '/dev/zero'", "is a character device, not a regular file"])


def _setpoint_deeper_than_the_failsafe(tmp):
    return ({"setpoint": {"max_m": 150.0}, "failsafe": {"max_depth_m": 100.0}}, [],
            ["[setpoint] max_m = 150", "[failsafe] max_depth_m = 100", "allowed: [setpoint] max_m <= [failsafe] max_depth_m"])


def _gcs_port_out_of_range(tmp):
    return ({"mavlink": {"gcs_endpoint": "udpin:127.0.0.1:99999"}}, [],
            ["[mavlink] gcs_endpoint = 'udpin:127.0.0.1:99999'", "port 99999 is outside [1, 65535]"])


def _trace_is_a_fifo(tmp):
    """open(FIFO, "w") blocks until a reader comes: the run hung at its start (and --stats at its exit)."""
    f = tmp / "trace.fifo"
    os.mkfifo(f)
    return {}, ["--trace", str(f)], ["bad option:", f"--trace {str(f)!r}", "it is a FIFO (named pipe)"]


def _stats_is_a_fifo(tmp):
    f = tmp / "stats.fifo"
    os.mkfifo(f)
    return {}, ["--stats", str(f)], ["bad option:", f"--stats {str(f)!r}", "it is a FIFO (named pipe)"]


def _trace_through_a_dangling_symlink(tmp):
    """A symlink to a file in a directory that does not exist: check followed it only as far as
    the link (which exists), the run's open followed it to the end (FileNotFoundError, exit 1)."""
    link = tmp / "trace.csv"
    link.symlink_to(tmp / "gone" / "trace.csv")
    return {}, ["--trace", str(link)], ["bad option:", f"--trace {str(link)!r}",
                                        f"the directory {tmp / 'gone'} does not exist"]


def _trace_and_stats_one_file(tmp):
    f = str(tmp / "out.txt")
    return {}, ["--trace", f, "--stats", f], ["bad option:", f"--stats {f!r}", "that is the --trace file"]


def _zenoh_connect_port_out_of_range(tmp):
    """Zenoh took it and retried it for ever ("no session yet"): a run that never reached shore."""
    return ({"zenoh": {"enabled": True, "connect": ["tcp/127.0.0.1:99999"]}}, [],
            ["[zenoh] connect = ['tcp/127.0.0.1:99999']", "port '99999' is outside [1, 65535]"])


CASES = [_log_dir_is_a_file, _log_dir_under_a_file, _log_dir_in_proc, _log_dir_option_under_a_file,
         _trace_in_a_missing_directory, _stats_in_a_missing_directory, _profile_file_missing,
         _profile_file_not_regular, _setpoint_deeper_than_the_failsafe, _gcs_port_out_of_range,
         _trace_is_a_fifo, _stats_is_a_fifo, _trace_through_a_dangling_symlink, _trace_and_stats_one_file,
         _zenoh_connect_port_out_of_range]
OPTION_CASES = {_trace_in_a_missing_directory, _stats_in_a_missing_directory, _trace_is_a_fifo, _stats_is_a_fifo,
                _trace_through_a_dangling_symlink, _trace_and_stats_one_file}


@pytest.mark.integration
@pytest.mark.parametrize("case", CASES, ids=[c.__name__.strip("_") for c in CASES])
def test_check_and_run_refuse_alike_before_any_socket(tmp_path, held_port, case):
    overrides, extra, words = case(tmp_path)
    overrides.setdefault("mavlink", {})["endpoint"] = f"udpin:127.0.0.1:{held_port}"
    cfg = write(tmp_path, **overrides)
    if case not in OPTION_CASES:
        words = [str(cfg), *words]
    c, r = check_and_run(cfg, *extra, cwd=tmp_path)
    line = assert_refused(c, words)
    assert assert_refused(r, words) == line                  # the same message from both
    assert "already in use" not in line                      # refused before the link's socket


@pytest.mark.integration
def test_the_held_port_would_have_stopped_a_run_that_got_to_its_sockets(tmp_path, held_port):
    """The control: without the fault, both get as far as the endpoint and are refused there (exit 3)."""
    cfg = write(tmp_path, mavlink={"endpoint": f"udpin:127.0.0.1:{held_port}"})
    c, r = check_and_run(cfg, cwd=tmp_path)
    words = [str(cfg), f"[mavlink] endpoint = 'udpin:127.0.0.1:{held_port}'", f"port {held_port} is already in use"]
    assert assert_refused(c, words, code=3) == assert_refused(r, words, code=3)


@pytest.mark.integration
def test_an_endpoint_port_out_of_range_is_a_bad_config_naming_file_key_and_range(tmp_path):
    cfg = write(tmp_path, mavlink={"endpoint": "udpout:127.0.0.1:99999"})
    c, r = check_and_run(cfg, cwd=tmp_path)
    words = [f"bad config: {cfg}: [mavlink] endpoint = 'udpout:127.0.0.1:99999'", "port 99999 is outside [1, 65535]",
             "allowed: udpin:HOST:PORT"]
    assert assert_refused(c, words) == assert_refused(r, words)


# --- the config file itself: what it is, not what it says ------------------------------------------------

def _fifo(tmp):
    p = tmp / "bridge.fifo"
    os.mkfifo(p)                 # opened blocking, this would wait for a writer for ever
    return p, ["is a FIFO (named pipe), not a regular file"]


def _dev_zero(tmp):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    return Path("/dev/zero"), ["is a character device, not a regular file"]     # read whole: endless


def _too_big(tmp):
    p = tmp / "big.toml"
    p.write_bytes(b"# padding\n" * 110_000)
    return p, [f"is {p.stat().st_size} bytes", "at most 1048576 bytes"]


def _empty(tmp):
    p = tmp / "empty.toml"
    p.write_bytes(b"")
    return p, ["the file is empty (0 bytes)", "[mavlink] endpoint"]


def _only_comments(tmp):
    p = tmp / "comments.toml"
    p.write_text("# a config, one day\n\n")
    return p, ["holds no sections or keys (only comments and blank lines)"]


def _byte_order_mark(tmp):
    p = write(tmp, "bom.toml")
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())        # as some editors save it
    return p, ["starts with a byte-order mark (EF BB BF)", "UTF-8 without a BOM"]


FILE_CASES = [_fifo, _dev_zero, _too_big, _empty, _only_comments, _byte_order_mark]


@pytest.mark.integration
@pytest.mark.parametrize("case", FILE_CASES, ids=[c.__name__.strip("_") for c in FILE_CASES])
def test_a_config_that_is_no_usable_file_is_refused_by_both(tmp_path, case):
    path, words = case(tmp_path)
    c, r = check_and_run(path, cwd=tmp_path)
    words = [f"bad config: {path}: ", *words]
    line = assert_refused(c, words)
    assert assert_refused(r, words) == line
    assert "needs a MAVLink link" not in line


@pytest.mark.integration
def test_a_dbc_that_is_a_device_is_refused_not_read_for_ever(tmp_path):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    from bridge.common.config import CONFIG_DIR
    cfg = harness.write_config(tmp_path / "can.toml", base=CONFIG_DIR / "bridge-can.toml", can={"dbc_file": "/dev/zero"})
    c, r = check_and_run(cfg, cwd=tmp_path)
    words = [f"bad config: {cfg}: [can] dbc_file = '/dev/zero'", "is a character device, not a regular file"]
    assert assert_refused(c, words) == assert_refused(r, words)


# --- command-line options ------------------------------------------------------------------------------------

@pytest.mark.integration
@pytest.mark.parametrize("option, value", [("--speedup", "0"), ("--speedup", "-2"), ("--speedup", "nan"),
                                           ("--speedup", "fast"), ("--duration", "0"), ("--duration", "inf")])
@pytest.mark.parametrize("cmd", ["check", "run"])
def test_a_bad_option_is_named_as_an_option_with_its_range(tmp_path, cmd, option, value):
    cfg = write(tmp_path)
    r = cli(cmd, "--config", str(cfg), option, value, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout, r.stderr)
    last = r.stderr.strip().splitlines()[-1]                # argparse: the usage, then the error
    assert f"depth-bridge {cmd}: error: argument {option}: " in last and value in last, last
    assert "allowed: a finite number > 0" in last and "bad config" not in r.stderr, last


# --- what passes ---------------------------------------------------------------------------------------------------

@pytest.mark.integration
def test_a_log_directory_to_be_made_passes_check_which_makes_nothing_and_run_makes_it(tmp_path):
    logdir = tmp_path / "logs" / "flights"                 # neither exists yet: made by the run
    cfg = write(tmp_path, log={"dir": str(logdir)})
    trace = tmp_path / "trace.csv"
    c = cli("check", "--config", str(cfg), "--trace", str(trace), cwd=tmp_path)
    assert c.returncode == 0 and f"{cfg}: ok" in c.stdout, c.stderr
    assert not (tmp_path / "logs").exists() and not trace.exists()
    r = cli("run", "--config", str(cfg), "--trace", str(trace), "--duration", "0.5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(logdir.glob("flight-*.jsonl")) and trace.read_text().startswith("t_s,")


@pytest.mark.integration
@pytest.mark.parametrize("option", ["--trace", "--stats"])
def test_a_trace_or_stats_that_is_the_config_is_refused_and_the_config_kept(tmp_path, option):
    """`--trace bridge.toml` (a slip of the shell) passed check, and the run replaced the config
    with its CSV."""
    cfg = write(tmp_path)
    before = cfg.read_bytes()
    c, r = check_and_run(cfg, option, str(cfg), cwd=tmp_path)
    words = ["bad option:", f"{option} {str(cfg)!r}", f"that is the config file {cfg}, which the run would overwrite"]
    assert assert_refused(c, words) == assert_refused(r, words)
    assert cfg.read_bytes() == before


@pytest.mark.integration
def test_a_missing_serial_device_is_refused_alike_naming_file_and_key(tmp_path):
    """check passed it (no look at the device), the run exited 3 with neither file nor key."""
    dev = "/dev/ttyDEPTHBRIDGE-NONE"
    cfg = write(tmp_path, mavlink={"endpoint": f"{dev},57600"})
    c, r = check_and_run(cfg, cwd=tmp_path)
    words = [f"{cfg}: [mavlink] endpoint = '{dev},57600'", f"{dev}: No such file or directory"]
    assert assert_refused(c, words, code=3) == assert_refused(r, words, code=3)


@pytest.mark.integration
def test_a_tcp_peer_that_refuses_is_named_with_file_and_key(tmp_path):
    """check does not connect (the peer's state, not the file's); the run's refusal names the key."""
    port = harness.free_tcp_port()
    cfg = write(tmp_path, mavlink={"endpoint": f"tcp:127.0.0.1:{port}"})
    r = cli("run", "--config", str(cfg), "--duration", "1", cwd=tmp_path)
    r.stdout = ""                  # pymavlink's own retries print "Connection refused sleeping" there
    assert_refused(r, [f"{cfg}: [mavlink] endpoint = 'tcp:127.0.0.1:{port}'", "Connection refused"], code=3)


@pytest.mark.integration
def test_an_unreachable_can_hub_is_named_with_file_and_keys(tmp_path):
    from bridge.common.config import CONFIG_DIR
    port = harness.free_tcp_port()                      # nothing listens: refused
    cfg = harness.write_config(tmp_path / "can.toml", base=CONFIG_DIR / "bridge-can.toml",
                               can={"port": port, "open_timeout_s": 0.2})
    c, r = check_and_run(cfg, cwd=tmp_path)
    words = [f"{cfg}: [can] host = '127.0.0.1', port = {port}: socketcand hub 127.0.0.1:{port} is unreachable"]
    assert_refused(c, words, code=3)
    assert_refused(r, words, code=3)


@pytest.mark.integration
def test_a_log_directory_through_a_dangling_symlink_passes_and_run_makes_its_target(tmp_path):
    """check passed it (it looked at the link's parent), the run's mkdir -p found the link in the
    way: FileExistsError, exit 1.  Both now follow the link: its target is made."""
    link = tmp_path / "flights"
    target = tmp_path / "store" / "flights"
    link.symlink_to(target)
    cfg = write(tmp_path, log={"dir": str(link)})
    c = cli("check", "--config", str(cfg), cwd=tmp_path)
    assert c.returncode == 0 and f"{cfg}: ok" in c.stdout, c.stderr
    r = cli("run", "--config", str(cfg), "--duration", "0.5", cwd=tmp_path)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert list(target.glob("flight-*.jsonl"))
