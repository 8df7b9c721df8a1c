"""Start the simulated vehicle and the daemon as real processes on loopback.

Used by ``make demo``, the integration tests and the benchmarks, so all
three run the programs exactly as a user would.
"""
from __future__ import annotations

import csv
import math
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


def start(args: list[str], log_path: Path | None = None, extra_env: dict | None = None, **kw) -> subprocess.Popen:
    """Start `python -m MODULE ...` with output to a log file (or inherited)."""
    out = open(log_path, "w") if log_path else None
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    p = subprocess.Popen([sys.executable, *args], stdout=out or None, stderr=subprocess.STDOUT if out else None,
                         env=env, **kw)
    p._log_file = out  # closed by stop()
    return p


def stop(p: subprocess.Popen, timeout_s: float = 5.0) -> int:
    """SIGTERM, wait, then SIGKILL if need be; returns the exit code."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    f = getattr(p, "_log_file", None)
    if f:
        f.close()
    return p.returncode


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
