"""The daemon's setpoint (bridge/setpoint.py): its sources, the profile file, the clamp to the range."""
import pytest

from bridge.common.errors import ConfigError
from bridge.daemon_config import DaemonConfig
from bridge.setpoint import Setpoint, load_profile_csv
from sim.harness import write_config


def test_profile_csv(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("time_s,depth_m\n0,2\n10,4\n")
    prof = load_profile_csv(f)
    assert prof(5.0) == 3.0 and prof(100.0) == 4.0
    f.write_text("time_s,depth_m\n0,2\nten,4\n")
    with pytest.raises(ConfigError, match="line 3"):
        load_profile_csv(f)
    f.write_text("t,z\n0,2\n")
    with pytest.raises(ConfigError, match="header"):
        load_profile_csv(f)


def test_setpoint_sources_and_clamping(tmp_path):
    cfg = DaemonConfig(write_config(tmp_path / "a.toml", setpoint={"source": "paper", "max_m": 4.0}))
    sp = Setpoint(cfg)
    assert sp(0.0) == 4.0 and sp(250.0) == 1.0
    cfg = DaemonConfig(write_config(tmp_path / "b.toml", setpoint={"source": "mavlink", "depth_m": 3.0}))
    sp = Setpoint(cfg)
    assert sp(0.0) == 3.0
    assert sp.set_external(500.0) == (100.0, True) and sp(1.0) == 100.0
