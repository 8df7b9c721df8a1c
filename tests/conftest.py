"""Shared fixtures: real processes on 127.0.0.1 with free ports, always cleaned up."""
import os
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sim import sitl  # noqa: E402


class Procs:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs = []

    def start(self, args, name):
        log = self.tmp / f"{name}.log"
        p = sitl.start(args, log_path=log)
        p.name, p.log = name, log
        self.procs.append(p)
        return p

    def vehicle(self, port, *extra, name="vehicle"):
        return self.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}",
                           "--json", str(self.tmp / f"{name}.json"), "--trace", str(self.tmp / f"{name}.csv"),
                           *extra], name)

    def bridge(self, cfg, *extra, name="bridge"):
        return self.start(["-m", "bridge.cli", "run", "--config", str(cfg),
                           "--trace", str(self.tmp / f"{name}.csv"), *extra], name)

    def wait_running(self, name="bridge", timeout_s=20.0):
        """Until the daemon has logged its start (it then ticks): fault windows count from the
        vehicle's start, so a test that times a fault starts the daemon first and the vehicle
        after this, wherever the machine's load puts the daemon's own start."""
        assert sitl.wait_for(lambda: "depth-bridge:" in self.log(name), timeout_s), self.log(name)

    def log(self, name):
        p = self.tmp / f"{name}.log"
        return p.read_text() if p.exists() else ""

    def stop_all(self):
        for p in reversed(self.procs):
            sitl.stop(p)


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.stop_all()


@pytest.fixture
def mav_client():
    """Make pymavlink connections that are closed after the test."""
    from bridge.common.mavlink_codec import connect
    conns = []

    def make(endpoint, sysid=255, compid=190):
        c = connect(endpoint, sysid, compid)
        conns.append(c)
        return c
    yield make
    for c in conns:
        c.close()


def recv_until(conn, pred, timeout_s):
    """Receive until pred(msg) is true; returns the message or None."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() != "BAD_DATA" and pred(m):
            return m
    return None


@pytest.fixture
def hub():
    """A socketcand relay on 127.0.0.1 and a free port, stopped after the test."""
    from sim.can_hub import CanHub
    h = CanHub("127.0.0.1", 0).start()
    yield h
    h.stop()
