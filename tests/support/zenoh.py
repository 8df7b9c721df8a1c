"""Shared pieces of the Zenoh tests: loopback sessions, collectors, configs, test certificates.

Every session opened here goes through bridge.common.zenoh_config.session_config,
which disables multicast scouting and gossip and never listens on an
endpoint it was not given; every endpoint is tcp/127.0.0.1 (or tls/).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bridge.common.zenoh_config import _get, session_config
from sim import harness

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"
ZENOH_TOML = CONFIG / "bridge-zenoh.toml"
# The passwords of the test users in a commanded daemon's dictionary (conftest's `commanded`).
SHORE_PW = "shore-test-only-pw"
GUEST_PW = "guest-test-only-pw"


def loopback(mode: str, listen=(), connect=(), **kw):
    zc = session_config(mode=mode, listen=list(listen), connect=list(connect), **kw)
    assert _get(zc, "scouting/multicast/enabled") is False and _get(zc, "scouting/gossip/enabled") is False
    for ep in _get(zc, "listen/endpoints") + _get(zc, "connect/endpoints"):
        assert "/127.0.0.1:" in ep, ep
    return zc


def open_router(port: int, **kw):
    import zenoh
    return zenoh.open(loopback("router", listen=[f"tcp/127.0.0.1:{port}"], **kw))


def open_client(port: int, proto: str = "tcp", **kw):
    import zenoh
    return zenoh.open(loopback("client", connect=[f"{proto}/127.0.0.1:{port}"], **kw))


class Collector:
    """Samples of some key expressions, parsed, with their arrival (monotonic) time."""

    def __init__(self, session, *exprs: str, liveliness: str | None = None):
        self.items: list[tuple[float, str, str, object, str]] = []     # (t, key, kind, record, encoding)
        self.lock = threading.Lock()
        self.session = session            # a session nobody references is closed by the GC
        self.subs = [session.declare_subscriber(e, self._on) for e in exprs]
        if liveliness:
            self.subs.append(session.liveliness().declare_subscriber(liveliness, self._on_alive, history=True))

    def _on(self, s):
        try:
            rec = json.loads(s.payload.to_string())
        except ValueError:
            rec = None
        with self.lock:
            self.items.append((time.monotonic(), str(s.key_expr), "put", rec, str(s.encoding)))

    def _on_alive(self, s):
        import zenoh
        kind = "alive" if s.kind == zenoh.SampleKind.PUT else "gone"
        with self.lock:
            self.items.append((time.monotonic(), str(s.key_expr), kind, None, ""))

    def select(self, suffix: str = "", kind: str | None = None):
        with self.lock:
            return [i for i in self.items if i[1].endswith(suffix) and (kind is None or i[2] == kind)]

    def records(self, suffix: str):
        return [i[3] for i in self.select(suffix, "put")]

    def wait(self, pred, timeout_s: float) -> bool:
        return harness.wait_for(lambda: pred(self), timeout_s)


class Sessions:
    """Zenoh sessions a test opens, all closed at its end (one left open with a callback
    keeps the interpreter from exiting)."""

    def __init__(self):
        self.opened = []

    def _keep(self, s):
        self.opened.append(s)
        return s

    def router(self, port: int, **kw):
        return self._keep(open_router(port, **kw))

    def client(self, port: int, proto: str = "tcp", **kw):
        return self._keep(open_client(port, proto, **kw))

    def open(self, zc):
        import zenoh
        return self._keep(zenoh.open(zc))

    def close_all(self):
        for s in reversed(self.opened):
            try:
                s.close()
            except Exception:
                pass
        self.opened.clear()


def daemon_config(tmp: Path, udp_port: int, name: str = "bridge.toml", zenoh: dict | None = None, **over) -> Path:
    """A daemon config from config/bridge-zenoh.toml with the autopilot on udp_port."""
    over.setdefault("mavlink", {})["endpoint"] = f"udpout:127.0.0.1:{udp_port}"
    over.setdefault("log", {}).setdefault("summary_period_s", 5.0)
    over["zenoh"] = {"enabled": True, **(zenoh or {})}
    return harness.write_config(tmp / name, base=ZENOH_TOML, **over)


def watch_cmd(*args: str) -> list[str]:
    return ["-m", "bridge.watch", *args]


def run_watch(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bridge.watch", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def json_lines(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            out.append(json.loads(line))
    return out


def bridge_stats(log: str) -> dict:
    """The stats dict the daemon logs at exit ("stopped (...): {...}")."""
    import ast
    for line in reversed(log.splitlines()):
        if "stopped (" in line and "): {" in line:
            return ast.literal_eval(line[line.index("): {") + 3:])
    raise AssertionError("no final stats in the daemon's log:\n" + log[-2000:])


def make_certs(d: Path) -> Path:
    """A throwaway CA, a router certificate (127.0.0.1/localhost) and a vehicle client certificate.

    Generated at test time with the openssl CLI; the keys live in the test's tmp dir only.
    """
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl CLI not available")
    d.mkdir(parents=True, exist_ok=True)

    def run(*a):
        subprocess.run([openssl, *a], cwd=d, check=True, capture_output=True, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=depth-test-ca")
    (d / "router.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n")
    (d / "vehicle.ext").write_text("subjectAltName=DNS:auv1\nextendedKeyUsage=clientAuth\n")
    for name, cn in (("router", "shore-router"), ("vehicle", "auv1")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return d
