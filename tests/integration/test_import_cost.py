"""What the daemon loads: no scipy, matplotlib or numpy on its path, CAN and Zenoh libraries only when configured.

The daemon's start-up time and memory are mostly its imports (scipy.signal
alone is about 100 MB resident), so this checks behaviour, not timing
(make bench's "startup" section times it): in a fresh interpreter, import
bridge.cli and bridge.daemon, load each shipped daemon config, build and
step its controller, and look at sys.modules.  scipy, matplotlib and numpy
must never be there; cantools and can only for a config that uses CAN,
zenoh only for one that enables Zenoh.  A MAVLink connection loads
pymavlink's mavutil with one dialect, ardupilotmega, and without numpy
(which mavutil's log-analysis helpers would pull in).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bridge.daemon_config import SCHEMA

ROOT = Path(__file__).resolve().parents[2]
DAEMON_SECTIONS = {s.name for s in SCHEMA}
NEVER = ("scipy", "matplotlib")
NEVER_ON_THE_DAEMON_PATH = NEVER + ("numpy",)


def _daemon_configs() -> list[Path]:
    """config/*.toml that are daemon configs: every table one of the daemon's sections."""
    out = []
    for p in sorted((ROOT / "config").glob("*.toml")):
        with p.open("rb") as f:
            tables = set(tomllib.load(f))
        if tables and tables <= DAEMON_SECTIONS:
            out.append(p)
    return out


CONFIGS = _daemon_configs()

_PROBE = """
import json, sys
import bridge.cli, bridge.daemon, bridge.flightlog
from bridge.daemon_config import DaemonConfig
from bridge.setpoint import Setpoint
from controller import make_controller
cfg = DaemonConfig(sys.argv[1])
ctrl = make_controller(cfg.controller)
Setpoint(cfg)
for _ in range(3):
    ctrl.step(5.0, 4.0)
ctrl.retune(cfg.controller)
uses_can = cfg["depth"]["source"] == "CAN" or cfg["outputs"]["actuators"] == "can"
print(json.dumps({"modules": sorted({m.split(".")[0] for m in sys.modules}), "can": uses_can,
                  "zenoh": bool(cfg["zenoh"]["enabled"])}))
"""

# Every option beyond the paper at once (each controller class, every estimator and filter).
_PROBE_OPTIONS = """
import json, sys
import bridge.daemon
from controller import make_controller
from controller.design import ControllerParams
base = ControllerParams()
for p in (base, base.with_(allocation="thrusters-only"), base.with_(law="ardusub"),
          base.with_(law="ardusub", pwm_quantiser="sigma-delta"),
          base.with_(allocation="applied", pwm_quantiser="sigma-delta", ballast_quantiser="sigma-delta",
                     ballast_min_on_s=1.0, ballast_min_off_s=1.0, tank_design="integrating", tau_f_s=2.0,
                     feedforward="adaptive", ff_filter_s=0.5, damping_n_s_m=5.0, damping_schedule="match",
                     pi_schedule="match", depth_filter="model", depth_delay_s=0.2, preview="setpoint",
                     tank_initial_kg=0.1),
          base.with_(feedforward="model", damping_n_s_m=5.0, rate_hz=400.0)):
    c = make_controller(p)
    for _ in range(50):
        c.step(5.0, 4.0)
    c.retune(p)
print(json.dumps({"modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def _probe(code: str, *args: str) -> dict:
    r = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_the_shipped_daemon_configs_are_found():
    names = {p.name for p in CONFIGS}
    assert {"bridge.toml", "bridge-can.toml", "bridge-zenoh.toml"} <= names
    assert "vehicle.toml" not in names


@pytest.mark.parametrize("cfg", CONFIGS, ids=[p.name for p in CONFIGS])
def test_the_daemon_path_loads_no_scipy_and_no_unused_bus_library(cfg):
    r = _probe(_PROBE, str(cfg))
    mods = set(r["modules"])
    assert "bridge" in mods and "controller" in mods          # the probe did import the daemon
    for m in NEVER_ON_THE_DAEMON_PATH:
        assert m not in mods, f"{cfg.name}: {m} imported on the daemon's path"
    if not r["can"]:
        assert "cantools" not in mods and "can" not in mods, f"{cfg.name} uses no CAN but loaded its library"
    if not r["zenoh"]:
        assert "zenoh" not in mods, f"{cfg.name} has Zenoh off but loaded it"


def test_no_controller_option_loads_scipy():
    mods = set(_probe(_PROBE_OPTIONS)["modules"])
    for m in NEVER + ("cantools", "can", "zenoh"):
        assert m not in mods, f"{m} imported by building a controller"


# A connection as the daemon opens one (udpout needs no peer), then what it loaded; the two
# modules mavutil is kept from importing must still import for whoever asks.
_PROBE_CONNECT = """
import json, socket, sys
import bridge.daemon
from bridge.common import mavlink_codec
before = "pymavlink.mavutil" in sys.modules
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
conn = mavlink_codec.connect(f"udpout:127.0.0.1:{s.getsockname()[1]}", 255, 191)
conn.mav.heartbeat_send(18, 8, 0, 0, 4)
frame = s.recv(300)
mu = sys.modules["pymavlink.mavutil"]
out = {"mavutil_before_connect": before, "is_datagram": mavlink_codec.is_datagram(conn),
       "numpy": "numpy" in sys.modules,
       "dialects": sorted(m for m in sys.modules if m.startswith("pymavlink.dialects.v")),
       "same_dialect": mu.mavlink is mavlink_codec.mavlink, "mavlink2": frame[0] == 0xFD}
conn.close()
import pymavlink.quaternion
from pymavlink.dialects.v10 import all as v10_all
out["skipped_still_importable"] = hasattr(pymavlink.quaternion, "Quaternion") and hasattr(v10_all, "MAVLink")
print(json.dumps(out))
"""


@pytest.mark.parametrize("user_dialect", [None, "common"])
def test_a_mavlink_connection_loads_one_dialect_and_no_numpy(user_dialect, monkeypatch):
    for var in ("MAVLINK_DIALECT", "MAVLINK20"):
        monkeypatch.delenv(var, raising=False)
    if user_dialect:
        monkeypatch.setenv("MAVLINK_DIALECT", user_dialect)
    r = _probe(_PROBE_CONNECT)
    assert r["mavutil_before_connect"] is False          # importing the daemon does not load mavutil
    assert r["is_datagram"] and r["mavlink2"] and r["same_dialect"]
    assert r["numpy"] is False
    assert "pymavlink.dialects.v20.ardupilotmega" in r["dialects"]
    assert "pymavlink.dialects.v10.all" not in r["dialects"] and "pymavlink.dialects.v20.all" not in r["dialects"]
    # the dialect packages (v10's holds nothing) and the one dialect module; a user's own choice
    # of dialect is loaded by mavutil at import, but the connection uses ardupilotmega (same_dialect)
    assert set(r["dialects"]) == {"pymavlink.dialects.v10", "pymavlink.dialects.v20",
                                  "pymavlink.dialects.v20.ardupilotmega"} | \
        ({f"pymavlink.dialects.v20.{user_dialect}"} if user_dialect else set())
    assert r["skipped_still_importable"]
