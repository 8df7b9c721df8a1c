"""The daemon's config (bridge/daemon_config.py): the shipped files load; a bad one is refused naming the
file, the key and the value; the endpoint forms; the checks between sections."""
from __future__ import annotations

from pathlib import Path

import pytest

from bridge.common.errors import ConfigError
from bridge.daemon_config import DaemonConfig, endpoint_problem
from sim import harness
from sim.harness import write_config


def test_shipped_daemon_configs_load():
    root = Path(__file__).resolve().parents[2] / "config"
    for name in ("bridge.toml", "bridge-ardusub.toml"):
        cfg = DaemonConfig(root / name)
        assert cfg.controller.k_pi == pytest.approx(0.1201)
        assert cfg["mavlink"]["component_id"] == 191


@pytest.mark.parametrize("overrides, words", [
    ({"depth": {"source": "DEPTH_PLEASE"}}, ["[depth]", "source", "DEPTH_PLEASE", "SCALED_PRESSURE2"]),
    ({"controller": {"rate_hz": 5000.0}}, ["[controller]", "rate_hz", "5000", "[1, 1000]"]),
    ({"failsafe": {"depth_action": "panic"}}, ["[failsafe]", "depth_action", "panic"]),
    ({"thrusters": {"channels": [3, 40]}}, ["[thrusters]", "channels", "item 1"]),
    ({"ballast": {"valve_relay": 1, "pump_relay": 1}}, ["[ballast]", "valve_relay"]),
    ({"setpoint": {"source": "profile"}}, ["[setpoint]", "profile_file"]),
    ({"mavlink": {"sytem_id": 3}}, ["[mavlink]", "sytem_id", "unknown key"]),
    ({"controller": {"tau_f_s": "fast"}}, ["[controller]", "tau_f_s", "'fast'", "wrong type"]),
])
def test_bad_daemon_config_is_refused_with_the_place(tmp_path, overrides, words):
    f = write_config(tmp_path / "bad.toml", **overrides)
    with pytest.raises(ConfigError) as e:
        DaemonConfig(f)
    msg = str(e.value)
    assert str(f) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_a_mavlink_depth_source_without_a_mavlink_link_is_refused(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[depth]\nsource = \"VFR_HUD\"\n")
    with pytest.raises(ConfigError, match=r"source = 'VFR_HUD' needs a MAVLink link"):
        DaemonConfig(f)


def test_actuators_on_a_bus_that_is_not_configured_are_refused(tmp_path):
    f = write_config(tmp_path / "d.toml", mavlink={"endpoint": ""}, depth={"source": "CAN"})
    with pytest.raises(ConfigError, match=r"actuators = \"mavlink\" needs a MAVLink link"):
        DaemonConfig(f)


def write(tmp: Path, name: str = "bridge.toml", **overrides) -> Path:
    overrides.setdefault("mavlink", {}).setdefault("endpoint", f"udpout:127.0.0.1:{harness.free_udp_port()}")
    return harness.write_config(tmp / name, **overrides)


# --- endpoints, and the checks between sections ------------------------------------------------------------------

@pytest.mark.parametrize("endpoint", ["udpout:127.0.0.1:14551", "udpin:0.0.0.0:14550", "udp:localhost:1",
                                      "tcp:127.0.0.1:5760", "tcpin:0.0.0.0:65535", "/dev/ttyACM0",
                                      "/dev/ttyACM0,115200"])
def test_endpoint_forms_that_pass(endpoint):
    assert endpoint_problem(endpoint) is None


@pytest.mark.parametrize("endpoint, problem", [
    ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
    ("udpin:127.0.0.1:0", "port 0 is outside [1, 65535]"),
    ("tcp:127.0.0.1:65536", "port 65536 is outside [1, 65535]"),
    ("udpout:127.0.0.1:14_551", "port '14_551' is not a number"),
    ("udpin::14550", "the host is empty"),
    ("/dev/ttyACM0,fast", "baud rate 'fast' is not a positive integer"),
    ("serial0", "not a known kind of endpoint"),
])
def test_endpoint_forms_that_are_refused(endpoint, problem):
    assert endpoint_problem(endpoint) == problem


def test_a_setpoint_range_reaching_the_failsafe_limit_exactly_is_accepted(tmp_path):
    DaemonConfig(write(tmp_path, setpoint={"max_m": 60.0}, failsafe={"max_depth_m": 60.0}))
    with pytest.raises(ConfigError, match=r"\[setpoint\] max_m = 60.5 is deeper than \[failsafe\] max_depth_m = 60"):
        DaemonConfig(write(tmp_path, "b.toml", setpoint={"max_m": 60.5}, failsafe={"max_depth_m": 60.0}))


def test_a_profile_with_a_number_that_is_not_finite_is_refused(tmp_path):
    (tmp_path / "p.csv").write_text("time_s,depth_m\n0,2\n10,nan\n")
    cfg = write(tmp_path, setpoint={"source": "profile", "profile_file": "p.csv"})
    with pytest.raises(ConfigError) as e:
        DaemonConfig(cfg)
    assert str(e.value).startswith(f"{cfg}: [setpoint] profile_file = 'p.csv': {tmp_path / 'p.csv'}: line 3: ")
    assert "not two finite numbers" in str(e.value)
