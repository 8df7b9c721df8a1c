"""depth-sim scenario never replaces the vehicle file's net buoyancy silently: the run records the
offset it flew and where it came from, and says so when the scenario's replaces the file's."""
from __future__ import annotations

import json
import tomllib

import pytest

from sim.cli import main as cli_main
from sim.scenarios import SCENARIOS, offset_note, run, scenario_offset
from sim.harness import dump_toml
from sim.vehicle_config import DEFAULT_VEHICLE_FILE, load_vehicle


def _vehicle_file(tmp_path, net_buoyancy_kg: float):
    doc = tomllib.loads(DEFAULT_VEHICLE_FILE.read_text())
    doc["vehicle"]["net_buoyancy_kg"] = net_buoyancy_kg
    path = tmp_path / "light.toml"
    path.write_text(dump_toml(doc))
    return path


def _scenario(tmp_path, capsys, *args):
    j = tmp_path / "out.json"
    assert cli_main(["scenario", *args, "--json", str(j)]) == 0
    cap = capsys.readouterr()
    return json.loads(j.read_text()), cap.out, cap.err


def test_the_scenario_offset_replaces_the_files_with_a_note_and_a_record(tmp_path, capsys):
    path = _vehicle_file(tmp_path, 0.004)
    doc, out, err = _scenario(tmp_path, capsys, "paper-neutral", "--config", str(path))
    assert "note:" in err and "net_buoyancy_kg = 0.004" in err and "paper-neutral" in err and "--offset-from" in err
    assert doc["net_buoyancy"]["paper-neutral"] == {"net_buoyancy_kg": 0.0, "source": "scenario",
                                                    "vehicle_file_kg": 0.004}
    assert "offset +0.00 g (scenario)" in out
    assert doc["vehicle"]["net_buoyancy_kg"] == 0.004            # "vehicle": the file, as it says


def test_offset_from_vehicle_flies_the_files_offset(tmp_path, capsys):
    path = _vehicle_file(tmp_path, 0.004)
    doc, out, err = _scenario(tmp_path, capsys, "paper-neutral", "--config", str(path), "--offset-from", "vehicle")
    assert err == ""
    assert doc["net_buoyancy"]["paper-neutral"]["net_buoyancy_kg"] == 0.004
    assert doc["net_buoyancy"]["paper-neutral"]["source"] == "vehicle"
    assert "offset +4.00 g (vehicle)" in out
    vp, cp = load_vehicle(path)
    light = run(SCENARIOS["paper-neutral"], vp, cp, offset_from="vehicle")
    neutral = run(SCENARIOS["paper-neutral"], vp, cp)
    assert light.vehicle.net_buoyancy_kg == 0.004 and light.net_buoyancy_source == "vehicle"
    assert neutral.vehicle.net_buoyancy_kg == 0.0 and neutral.net_buoyancy_source == "scenario"
    # 4 g of lift moves the run: the controller must take it up (tank or thrust)
    assert light.figures != neutral.figures
    assert doc["scenarios"]["paper-neutral"]["rms_error_m"] == light.figures["rms_error_m"]


def test_no_note_when_the_file_keeps_the_default_or_agrees_with_the_scenario(tmp_path, capsys):
    _, out, err = _scenario(tmp_path, capsys, "--all")
    assert err == "" and "offset +5.00 g (scenario)" in out
    trim_kg = SCENARIOS["paper-trim"].net_buoyancy_kg
    vp, _ = load_vehicle(_vehicle_file(tmp_path, trim_kg))
    assert offset_note(SCENARIOS["paper-trim"], vp) is None
    assert offset_note(SCENARIOS["paper-neutral"], vp) is not None


def test_scenario_offset_sources():
    vp, _ = load_vehicle()
    light = vp.with_(net_buoyancy_kg=0.002)
    trim = SCENARIOS["paper-trim"]
    assert scenario_offset(trim, light) == (trim.net_buoyancy_kg, "scenario")
    assert scenario_offset(trim, light, "vehicle") == (0.002, "vehicle")
    own = type(trim)(**{**trim.__dict__, "name": "mine", "net_buoyancy_kg": None})
    assert scenario_offset(own, light) == (0.002, "vehicle")         # a scenario without its own offset
    with pytest.raises(ValueError, match="offset_from 'file'"):
        scenario_offset(trim, light, "file")
