"""Start the simulated vehicle and the daemon as real processes on loopback.

The one process harness (free ports, configs, start with a log, wait for,
stop, traces) of ``make demo``, the integration tests and the benchmarks,
so all three run the programs exactly as a user would.
"""
from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from bridge.common.config import CONFIG_DIR

DEFAULT_BRIDGE_FILE = CONFIG_DIR / "bridge.toml"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        return '"auto"'
    raise TypeError(f"cannot write {v!r} as TOML")


def dump_toml(doc: dict[str, dict]) -> str:
    out = []
    for sec, keys in doc.items():
        out.append(f"[{sec}]")
        out += [f"{k} = {_toml_value(v)}" for k, v in keys.items()]
        out.append("")
    return "\n".join(out)


def write_config(path: Path, base: Path = DEFAULT_BRIDGE_FILE, **overrides: dict) -> Path:
    """A copy of a config file with some keys changed: overrides are {section: {key: value}}."""
    with open(base, "rb") as f:
        doc = tomllib.load(f)
    for sec, keys in overrides.items():
        doc.setdefault(sec, {}).update(keys)
    Path(path).write_text(dump_toml(doc))
    return Path(path)


def start(args: list[str], log_path: Path | None = None, extra_env: dict | None = None, name: str | None = None,
          program: str = sys.executable, env: dict | None = None, **kw) -> subprocess.Popen:
    """Start `python -m MODULE ...` (or `program ARGS...`) with output to a log file (or inherited).

    The environment is `env` (default: this process's) with `extra_env` and PYTHONUNBUFFERED=1 added.

    The process carries its name (`p.name`: `name`, else the log's stem) and its log (`p.log`, a
    Path or None). With ``start_new_session=True`` it leads its own session and process group:
    signals from the terminal do not reach it, and stop() signals the whole group, so a child it
    started goes with it.
    """
    out = open(log_path, "w") if log_path else None
    env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1", **(extra_env or {}))
    p = subprocess.Popen([program, *args], stdout=out or None, stderr=subprocess.STDOUT if out else None,
                         env=env, **kw)
    p._log_file = out  # closed by stop()
    p._own_group = bool(kw.get("start_new_session"))
    p.log = Path(log_path) if log_path else None
    p.name = name or (p.log.stem if p.log else " ".join(args[:2]))
    return p


def send(p: subprocess.Popen, sig: int) -> None:
    """Send a signal to a running process (to its process group if it leads one); none to one that exited."""
    if p.poll() is not None:
        return
    try:
        if getattr(p, "_own_group", False):
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
    except ProcessLookupError:
        pass


def _end(p: subprocess.Popen, sig: int) -> None:
    """`sig`, then SIGCONT: a process a test froze (SIGSTOP) acts on a signal only once it runs again."""
    send(p, sig)
    send(p, signal.SIGCONT)


def _close_log(p: subprocess.Popen) -> None:
    f = getattr(p, "_log_file", None)
    if f and not f.closed:
        f.close()


def stop(p: subprocess.Popen, timeout_s: float = 5.0, sig: int = signal.SIGTERM) -> int:
    """`sig` (SIGTERM), wait, then SIGKILL if need be; returns the exit code."""
    _end(p, sig)
    try:
        p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        send(p, signal.SIGKILL)
        p.wait()
    _close_log(p)
    return p.returncode


def stop_all(procs: list[subprocess.Popen], timeout_s: float = 5.0, sig: int = signal.SIGTERM) -> dict[str, int | None]:
    """`sig` to every one at once, wait for all up to timeout_s together, SIGKILL what is left.

    Returns each process's exit code by name, None for one that had to be killed (not a clean exit).
    """
    for p in procs:
        _end(p, sig)
    deadline = time.monotonic() + timeout_s
    codes: dict[str, int | None] = {}
    for p in procs:
        try:
            codes[p.name] = p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            send(p, signal.SIGKILL)
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
            codes[p.name] = None
        _close_log(p)
    return codes


class Procs:
    """Named processes with their logs in one directory (NAME.log), all stopped together at the end."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], name: str, **kw) -> subprocess.Popen:
        p = start(args, log_path=self.log_dir / f"{name}.log", name=name, **kw)
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        """What the process of that name has written so far ("" before it starts writing)."""
        p = self.log_dir / f"{name}.log"
        return p.read_text() if p.exists() else ""

    def wait_log(self, name: str, text: str, timeout_s: float) -> bool:
        """Until `text` appears in the process's log; False after timeout_s."""
        return wait_for(lambda: text in self.log(name), timeout_s)

    def stop_all(self, timeout_s: float = 5.0, sig: int = signal.SIGTERM) -> dict[str, int | None]:
        """Stop every process, the last started first; see stop_all()."""
        return stop_all(list(reversed(self.procs)), timeout_s, sig)


def wait_for(pred, timeout_s: float, interval_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval_s)
    return pred()


def read_trace(path: Path) -> dict[str, np.ndarray]:
    """A CSV trace (daemon's or vehicle's) as columns of floats."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    cols = {h: np.array([float(r[i]) for r in body]) for i, h in enumerate(head)}
    for k in ("ballast_cmd", "pwm_cmd", "failsafe"):
        if k in cols:
            cols[k] = cols[k].astype(int)
    if "saturated" in cols:
        cols["saturated"] = cols["saturated"].astype(bool)
    return cols


def from_first_control(trace: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The daemon's trace from its first tick in control (its force command computed) on.

    Started beside the vehicle, the daemon ticks (neutral) until it has a valid
    sample, the depth source checked and the vehicle armed in a direct-heave mode;
    the mission, and the setpoint profile, start at that tick.
    """
    ok = np.flatnonzero(np.isfinite(trace["u_c_n"]))
    i = int(ok[0]) if ok.size else len(trace["u_c_n"])
    return {k: v[i:] for k, v in trace.items()}
