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


def test_a_planned_setpoint_outside_the_range_is_refused_not_clamped(tmp_path):
    with pytest.raises(ConfigError, match=r"a\.toml: \[setpoint\] source = \"paper\" flies 1\.\.5 m, outside "
                                          r"min_m\.\.max_m = 0\.\.4; allowed: min_m <= 1 and max_m >= 5"):
        DaemonConfig(write_config(tmp_path / "a.toml", setpoint={"source": "paper", "max_m": 4.0}))
    with pytest.raises(ConfigError, match=r"\[setpoint\] depth_m = 12 is outside min_m\.\.max_m = 0\.\.10"):
        DaemonConfig(write_config(tmp_path / "f.toml", setpoint={"source": "fixed", "depth_m": 12.0, "max_m": 10.0},
                                  failsafe={"max_depth_m": 10.0}))
    (tmp_path / "p.csv").write_text("time_s,depth_m\n0,2\n60,8\n120,11\n")
    with pytest.raises(ConfigError, match=r"profile_file = 'p\.csv': .*p\.csv: line 4: depth 11 m is outside "
                                          r"\[setpoint\] min_m\.\.max_m = 0\.\.10"):
        DaemonConfig(write_config(tmp_path / "p.toml", setpoint={"source": "profile", "profile_file": "p.csv",
                                                                "max_m": 10.0}, failsafe={"max_depth_m": 10.0}))
    cfg = DaemonConfig(write_config(tmp_path / "ok.toml", setpoint={"source": "profile", "profile_file": "p.csv",
                                                                   "max_m": 11.0}, failsafe={"max_depth_m": 12.0}))
    sp = Setpoint(cfg)
    assert sp(120.0) == 11.0 and sp.planned_range() == (2.0, 11.0)


def test_setpoint_sources(tmp_path):
    sp = Setpoint(DaemonConfig(write_config(tmp_path / "a.toml", setpoint={"source": "paper"})))
    assert sp(0.0) == 5.0 and sp(250.0) == 1.0 and sp.planned_range() == (1.0, 5.0)
    cfg = DaemonConfig(write_config(tmp_path / "b.toml", setpoint={"source": "mavlink", "depth_m": 3.0}))
    sp = Setpoint(cfg)
    assert sp(0.0) == 3.0
    assert sp.set_external(500.0) == (100.0, True) and sp(1.0) == 100.0
