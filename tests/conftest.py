"""Shared fixtures: real processes on 127.0.0.1 with free ports, always cleaned up."""
import os

import pytest

from sim import harness
from tests.support.zenoh import CONFIG, GUEST_PW, SHORE_PW, Collector, Sessions, daemon_config

os.environ.setdefault("MAVLINK20", "1")


class Procs(harness.Procs):
    """sim/harness.py's process harness, logs in the test's tmp dir, with the two programs' command lines."""

    def __init__(self, tmp):
        super().__init__(tmp)
        self.tmp = tmp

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
        assert self.wait_log(name, "depth-bridge:", timeout_s), self.log(name)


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


@pytest.fixture
def hub():
    """A socketcand relay on 127.0.0.1 and a free port, stopped after the test."""
    from sim.can_hub import CanHub
    h = CanHub("127.0.0.1", 0).start()
    yield h
    h.stop()


@pytest.fixture
def zs():
    """Zenoh sessions opened through tests/support/zenoh.py (loopback, discovery off), closed after the test."""
    z = Sessions()
    yield z
    z.close_all()


@pytest.fixture
def commanded(procs, tmp_path, zs):
    """A daemon taking commands (peer: listening with auth + ACL, and a client link to the test's router)."""
    pv, pr, uport = harness.free_tcp_port(), harness.free_tcp_port(), harness.free_udp_port()
    text = (CONFIG / "zenoh-vehicle-commands.json5").read_text()
    text = text.replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{pv}").replace("tcp/127.0.0.1:7447",
                                                                               f"tcp/127.0.0.1:{pr}")
    (tmp_path / "zenoh-vehicle-commands.json5").write_text(text)
    (tmp_path / "zenoh-users.txt").write_text(f"shore:{SHORE_PW}\nguest:{GUEST_PW}\n")
    (tmp_path / "zenoh-users.txt").chmod(0o600)
    (tmp_path / "shore.pw").write_text(SHORE_PW + "\n")
    (tmp_path / "wrong.pw").write_text("not-the-password\n")
    (tmp_path / "guest.pw").write_text(GUEST_PW + "\n")
    zs.router(pr)
    col = Collector(zs.client(pr), "auv/auv1/depth/telemetry", "auv/auv1/depth/events")
    procs.vehicle(uport, "--initial-depth", "3")
    cfg = daemon_config(tmp_path, uport, setpoint={"source": "zenoh", "depth_m": 3.0, "min_m": 0.0, "max_m": 8.0},
                        failsafe={"max_depth_m": 20.0},
                        zenoh={"config_file": "zenoh-vehicle-commands.json5", "commands": True,
                               "mode": None, "connect": None, "listen": None})
    b = procs.bridge(cfg)
    assert col.wait(lambda c: len(c.records("telemetry")) > 10, 10), procs.log("bridge")
    return {"pv": pv, "pr": pr, "col": col, "tmp": tmp_path, "bridge": b}
