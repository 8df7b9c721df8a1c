"""Vehicle configuration: the schema checker (bridge.common.config) and load_vehicle (sim.vehicle_config).

A bad file must be refused with a ConfigError naming the file, the key,
the value and what is allowed.  Bad files are made from the shipped
config/vehicle.toml with one change each, so every other key is valid.
"""
from __future__ import annotations

import copy
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bridge.common.config import Key, Section, validate
from bridge.common.errors import ConfigError
from sim.vehicle_config import DEFAULT_VEHICLE_FILE, load_vehicle

from sim.harness import dump_toml  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SHIPPED = tomllib.loads(DEFAULT_VEHICLE_FILE.read_text())


_dump = dump_toml          # the one TOML writer the project has (sim/harness.py)


def _write(tmp_path: Path, doc: dict, name: str = "vehicle.toml") -> Path:
    p = tmp_path / name
    p.write_text(_dump(doc))
    return p


def _variant(section: str, key: str, value=None, *, drop: bool = False) -> dict:
    doc = copy.deepcopy(SHIPPED)
    if drop:
        del doc[section][key]
    else:
        doc.setdefault(section, {})[key] = value
    return doc


def _refused(path: Path) -> str:
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    msg = str(exc.value)
    assert str(path) in msg, msg
    assert "\n" not in msg
    return msg


# --- the shipped file -------------------------------------------------------------

def test_the_dumper_round_trips_the_shipped_file(tmp_path):
    assert tomllib.loads(_dump(SHIPPED)) == SHIPPED
    assert load_vehicle(_write(tmp_path, SHIPPED)) == load_vehicle()


def test_shipped_config_loads_with_table1_values():
    vp, cp = load_vehicle()
    assert (cp.g_m_s2, cp.k_tank_1_s, cp.tau_f_s, cp.k_pi, cp.tau_pi_s) == (9.81, 8e-3, 80.8725, 0.1201, 30.0)
    assert (cp.aw_pole_1_s, cp.alpha1_kg_s, cp.alpha2_n) == (0.3, 1e-4, 0.343)       # eqs. (26), (29), (30)
    assert (cp.pwm_step_pct, cp.pwm_max_pct, cp.rate_hz, cp.allocation) == (10, 100, 10.0, "complementary")
    assert cp.force_limit_n is None                                                  # "auto"
    assert (vp.mass_inertial_kg, vp.mass_added_kg, vp.damping_n_s_m) == (31.0, 35.0, 15.8)
    assert (vp.net_buoyancy_kg, vp.rho_kg_m3, vp.g_m_s2) == (0.0, 1025.0, 9.81)
    assert (vp.tank_min_kg, vp.tank_max_kg, vp.tank_model, vp.tank_leak_1_s) == (0.0, 0.35, "leaky", 8e-3)
    assert vp.quadratic_drag is False
    assert (vp.alpha1_kg_s, vp.alpha2_n) == (cp.alpha1_kg_s, cp.alpha2_n)


def test_default_path_is_the_shipped_file():
    assert DEFAULT_VEHICLE_FILE == REPO / "config" / "vehicle.toml"
    assert load_vehicle(None) == load_vehicle(DEFAULT_VEHICLE_FILE)


# --- bad files ----------------------------------------------------------------------

def test_unknown_key(tmp_path):
    msg = _refused(_write(tmp_path, _variant("vehicle", "mass_intertial_kg", 31.0)))
    assert "[vehicle]" in msg and "unknown key 'mass_intertial_kg'" in msg
    assert "known keys:" in msg and "mass_inertial_kg" in msg


def test_unknown_section(tmp_path):
    doc = copy.deepcopy(SHIPPED)
    doc["vehicel"] = {"mass_inertial_kg": 31.0}
    msg = _refused(_write(tmp_path, doc))
    assert "unknown section [vehicel]" in msg and "[vehicle]" in msg and "[controller]" in msg


# (section, key, value, problem, repr of the value, allowed)
BAD_VALUES = [
    ("vehicle", "mass_inertial_kg", "31", "wrong type", "'31'", "a number in [1, 10000]"),
    ("vehicle", "damping_n_s_m", True, "wrong type", "True", "a number in [0, 10000]"),
    ("vehicle", "mass_inertial_kg", 1e9, "above the maximum", "1000000000.0", "a number in [1, 10000]"),
    ("vehicle", "mass_added_kg", -1.0, "below the minimum", "-1.0", "a number in [0, 10000]"),
    ("vehicle", "net_buoyancy_kg", 1.5, "above the maximum", "1.5", "a number in [-1, 1]"),
    ("vehicle", "rho_kg_m3", math.nan, "not a finite number", "nan", "a number in [990, 1050]"),
    ("vehicle", "g_m_s2", math.inf, "not a finite number", "inf", "a number in [9.7, 9.9]"),
    ("tank", "max_kg", -math.inf, "not a finite number", "-inf", "a number in [0, 100]"),
    ("tank", "model", "bucket", "not an allowed choice", "'bucket'", "one of 'leaky', 'integrating'"),
    ("tank", "model", 1, "wrong type", "1", "one of 'leaky', 'integrating'"),
    ("drag", "quadratic", 1, "wrong type", "1", "true or false"),
    ("drag", "quadratic", "yes", "wrong type", "'yes'", "true or false"),
    ("actuators", "pwm_step_pct", 10.5, "wrong type", "10.5", "an integer in [1, 100]"),
    ("actuators", "pwm_max_pct", 101, "above the maximum", "101", "an integer in [1, 100]"),
    ("actuators", "alpha2_n", 0.0, "below the minimum", "0.0", "a number in [0.0001, 100]"),
    ("controller", "rate_hz", 2000.0, "above the maximum", "2000.0", "a number in [1, 1000]"),
    ("controller", "rate_hz", 0.5, "below the minimum", "0.5", "a number in [1, 1000]"),
    ("controller", "k_pi", False, "wrong type", "False", "a number in [1e-06, 1000]"),
    ("controller", "force_limit_n", "big", "wrong type", "'big'", "a number in [0.01, 10000]"),
    ("controller", "force_limit_n", 0.0, "below the minimum", "0.0", "a number in [0.01, 10000]"),
    ("controller", "allocation", "ballast-only", "not an allowed choice", "'ballast-only'",
     "one of 'complementary', 'thrusters-only'"),
]


@pytest.mark.parametrize("section, key, value, problem, shown, allowed", BAD_VALUES,
                         ids=[f"{s}.{k}={v!r}" for s, k, v, *_ in BAD_VALUES])
def test_bad_value_is_refused_with_file_key_value_and_range(tmp_path, section, key, value, problem,
                                                            shown, allowed):
    path = _write(tmp_path, _variant(section, key, value))
    msg = _refused(path)
    assert f"[{section}] {key} = {shown}" in msg, msg
    assert problem in msg
    assert f"allowed: {allowed}" in msg, msg


def test_missing_required_key(tmp_path):
    msg = _refused(_write(tmp_path, _variant("vehicle", "mass_inertial_kg", drop=True)))
    assert "[vehicle]" in msg and "missing required key 'mass_inertial_kg'" in msg
    assert "a number in [1, 10000]" in msg


def test_missing_required_section(tmp_path):
    doc = copy.deepcopy(SHIPPED)
    del doc["vehicle"]
    msg = _refused(_write(tmp_path, doc))
    assert "missing required section [vehicle]" in msg


def test_optional_sections_take_their_defaults(tmp_path):
    doc = {"vehicle": dict(SHIPPED["vehicle"])}
    vp, cp = load_vehicle(_write(tmp_path, doc))
    ref_vp, ref_cp = load_vehicle()
    assert vp == ref_vp and cp == ref_cp        # the shipped file only states the defaults


def test_a_key_that_is_not_a_section(tmp_path):
    doc = copy.deepcopy(SHIPPED)
    del doc["drag"]
    p = tmp_path / "flat.toml"
    p.write_text("drag = 3\n" + _dump(doc))       # top-level keys precede the first table
    msg = _refused(p)
    assert "drag must be a section [drag], got 3" in msg


def test_invalid_toml_syntax(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[vehicle]\nmass_inertial_kg = = 31\n")
    msg = _refused(p)
    assert "not valid TOML" in msg and "line 2" in msg


def test_non_existent_file(tmp_path):
    p = tmp_path / "nope" / "vehicle.toml"
    msg = _refused(p)
    assert "no such config file" in msg


def test_a_directory_is_not_a_file(tmp_path):
    msg = _refused(tmp_path)
    assert "is a directory" in msg


def test_integer_is_accepted_for_a_number(tmp_path):
    vp, _ = load_vehicle(_write(tmp_path, _variant("vehicle", "mass_inertial_kg", 31)))
    assert vp.mass_inertial_kg == 31.0 and isinstance(vp.mass_inertial_kg, float)


@pytest.mark.parametrize("value, expected", [("auto", None), (12, 12.0), (0.5, 0.5)])
def test_force_limit(tmp_path, value, expected):
    _, cp = load_vehicle(_write(tmp_path, _variant("controller", "force_limit_n", value)))
    assert cp.force_limit_n == expected


def test_tank_range_must_be_non_empty(tmp_path):
    doc = _variant("tank", "max_kg", 0.1)
    doc["tank"]["min_kg"] = 0.2
    msg = _refused(_write(tmp_path, doc))
    assert "max_kg = 0.1" in msg and "min_kg = 0.2" in msg


def test_pwm_max_not_a_multiple_of_step_names_the_file(tmp_path):
    path = _write(tmp_path, _variant("actuators", "pwm_step_pct", 3))
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    msg = str(exc.value)
    assert "pwm_max_pct = 100" in msg and "pwm_step_pct = 3" in msg     # these hold today
    assert str(path) in msg                                             # this does not


def test_validate_names_the_source_for_a_generic_schema():
    schema = (Section("s", (Key("x", float, min=0.0, max=1.0), Key("n", int, 3)), required=True),)
    assert validate({"s": {"x": 0.5}}, schema, "src.toml") == {"s": {"x": 0.5, "n": 3}}
    with pytest.raises(ConfigError, match=r"^src\.toml: \[s\] x = 2\.0: above the maximum; allowed: a number in \[0, 1\]$"):
        validate({"s": {"x": 2.0}}, schema, "src.toml")


# --- the CLI ------------------------------------------------------------------------

def test_cli_bad_config_prints_one_line_and_exits_2(tmp_path):
    path = _write(tmp_path, _variant("vehicle", "mass_inertial_kg", 1e9), "bad.toml")
    res = subprocess.run([sys.executable, "-m", "sim.cli", "scenario", "--config", str(path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("depth-sim: bad config: ")
    assert str(path) in lines[0] and "mass_inertial_kg = 1000000000.0" in lines[0]
    assert "a number in [1, 10000]" in lines[0]
    assert "Traceback" not in res.stderr and res.stdout == ""


def test_cli_missing_config_file_exits_2(tmp_path, capsys):
    from sim.cli import main
    assert main(["scenario", "--config", str(tmp_path / "absent.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such config file" in err and "absent.toml" in err
