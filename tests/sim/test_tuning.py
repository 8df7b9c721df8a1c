"""depth-sim design (sim/tuning.py): each rule's defining property, measured on the loop as built;
the section it writes loads in the daemon; the gains fly better where Table 1's fail."""
import math
import re
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main as bridge_main
from bridge.daemon_config import DaemonConfig
from controller.design import design
from sim.plant import VehicleParams
from sim.study_grid import Cell
from sim.tuning import (TABLE1, LoopModel, Rules, cell_label, compare, controller_toml, loop_response, margins,
                        markdown, plot, tune)

ROOT = Path(__file__).resolve().parents[2]
VEHICLES = [
    (VehicleParams(), 0.0),
    (VehicleParams(mass_inertial_kg=20.0, mass_added_kg=20.0, damping_n_s_m=5.0, alpha2_n=0.2), 0.0),
    (VehicleParams(mass_inertial_kg=40.0, mass_added_kg=80.0, damping_n_s_m=40.0, alpha2_n=0.6,
                   thruster_lag_s=0.3), 0.2),
    (VehicleParams(mass_inertial_kg=120.0, mass_added_kg=130.0, damping_n_s_m=40.0, thruster_lag_s=0.4), 1.0),
]


@pytest.mark.parametrize("vp,delay", VEHICLES)
@pytest.mark.parametrize("pm", [35.0, 45.0, 60.0])
def test_the_achieved_phase_margin_is_the_requested_one(vp, delay, pm):
    t = tune(vp, rules=Rules(phase_margin_deg=pm), sensor_delay_s=delay)
    m = t.margins
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    assert m.crossover_rad_s * t.params.tau_pi_s == pytest.approx(5.0, rel=1e-6)    # the zero 5x below
    # measured independently: |L| = 1 and the phase there, at the crossover found
    L = loop_response(t.model, t.params.k_pi, t.params.tau_pi_s, [m.crossover_rad_s])[0]
    assert abs(L) == pytest.approx(1.0, abs=1e-9)
    assert 180.0 + math.degrees(np.angle(L)) == pytest.approx(pm, abs=1e-6)


@pytest.mark.parametrize("vp,delay", VEHICLES)
def test_a_given_crossover_is_achieved_with_the_margin(vp, delay):
    pole = vp.damping_n_s_m / (vp.mass_inertial_kg + vp.mass_added_kg)
    wc = 0.5 * pole
    t = tune(vp, rules=Rules(phase_margin_deg=40.0, crossover_rad_s=wc), sensor_delay_s=delay)
    assert t.margins.crossover_rad_s == pytest.approx(wc, rel=1e-9)
    assert t.margins.phase_margin_deg == pytest.approx(40.0, abs=1e-6)


def test_a_margin_out_of_reach_is_refused_with_the_reason():
    vp = VehicleParams()
    with pytest.raises(ValueError, match="already take"):
        tune(vp, rules=Rules(phase_margin_deg=60.0, crossover_rad_s=2.0))
    with pytest.raises(ValueError, match="outside"):
        tune(vp, rules=Rules(phase_margin_deg=95.0))


def test_margins_agree_with_the_closed_form_without_delay():
    """PI on 1/(s (M s + beta)): phase margin atan(w tau) - atan(w M/beta) at |L| = 1."""
    model = LoopModel(66.0, 15.8)
    m = margins(model, 0.1201, 30.0)
    w = m.crossover_rad_s
    mag = 0.1201 * math.hypot(1.0, 30.0 * w) / (w * w * math.hypot(15.8, 66.0 * w))
    assert mag == pytest.approx(1.0, abs=1e-9)
    assert m.phase_margin_deg == pytest.approx(math.degrees(math.atan(30.0 * w) - math.atan(w * 66.0 / 15.8)), abs=1e-6)
    assert math.isinf(m.gain_margin_db)          # the phase never reaches -180 deg without a delay


@pytest.mark.parametrize("vp,delay", VEHICLES)
def test_split_and_anti_windup_rules(vp, delay):
    t = tune(vp, sensor_delay_s=delay)
    p, m = t.params, t.margins
    w_split = 1.0 / p.tau_f_s
    w_loop = m.crossover_rad_s / 10.0
    w_flow = vp.alpha1_kg_s / (2.0 * max(0.005, abs(vp.net_buoyancy_kg)))
    assert w_split == pytest.approx(min(w_loop, w_flow), rel=1e-12)
    # the ballast's first flow for a 5 g step of force is at most the valve's flow: P1's gain at
    # high frequency is 2/(g tau_f)
    d = design(p)
    p1_hf = abs(d.P1.freq_list([1e6])[0])
    assert p1_hf * 0.005 * p.g_m_s2 <= vp.alpha1_kg_s * (1 + 1e-6)
    # the anti-windup pole is where the closed loop is 3 dB down
    L = loop_response(t.model, p.k_pi, p.tau_pi_s, [p.aw_pole_1_s])[0]
    assert abs(L / (1 + L)) == pytest.approx(1 / math.sqrt(2), rel=1e-3)
    assert t.complementary_residual < 1e-12


def test_default_vehicle_gets_gains_of_the_order_of_table_1():
    """On the paper's vehicle the rules land within 30 % of each Table 1 value."""
    t = tune(VehicleParams())
    for k, v in TABLE1.items():
        assert 0.7 < getattr(t.params, k) / v < 1.3, (k, getattr(t.params, k), v)


def _with_sections(base: str, toml: str) -> str:
    """base's text with its [controller] and [actuators] sections replaced by toml's."""
    out, skip = [], False
    for line in base.splitlines():
        m = re.match(r"\[(\w+)\]", line)
        if m:
            skip = m.group(1) in ("controller", "actuators")
        if not skip:
            out.append(line)
    return "\n".join(out) + "\n" + toml


def test_the_section_written_loads_in_the_daemons_config_checker(tmp_path):
    vp = VehicleParams(mass_inertial_kg=40.0, mass_added_kg=80.0, damping_n_s_m=40.0, alpha2_n=0.6)
    t = tune(vp, sensor_delay_s=0.2)
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(_with_sections((ROOT / "config" / "bridge.toml").read_text(), controller_toml(t, "test")))
    c = DaemonConfig(cfg)
    assert c["controller"]["k_pi"] == pytest.approx(t.params.k_pi, rel=1e-5)
    assert c["controller"]["tau_f_s"] == pytest.approx(t.params.tau_f_s, rel=1e-5)
    assert c["actuators"]["alpha2_n"] == 0.6
    assert bridge_main(["check", "--config", str(cfg)]) == 0


def test_designed_gains_meet_the_goals_where_table_1_does_not():
    """A heavy, well-damped vehicle with strong thrusters (M 120 kg, beta 40 N s/m, 0.6 N per %):
    on the study's profile cell Table 1's gains leave it off its track at the end (the study's
    stability rule fails); the designed ones hold it, halve Table 1's rms error and use no more
    thruster impulse than the same gains with every force on the thrusters."""
    vp = VehicleParams(mass_inertial_kg=40.0, mass_added_kg=80.0, damping_n_s_m=40.0, alpha2_n=0.6)
    t = tune(vp)
    res = compare(vp, t.params, cells=[Cell("profile", 66.0, 15.8, "leaky")], scenarios=[])
    (row,) = res["rows"]
    assert not all(row["checks"]["table1"].values())
    assert row["checks"]["table1"]["stable"] is False
    assert row["checks"]["designed"] == {"stable": True, "rms <= 0.5 Table 1": True,
                                         "impulse <= thrusters-only": True}


def test_the_report_puts_both_side_by_side(tmp_path):
    vp = VehicleParams()
    t = tune(vp)
    cell = Cell("trim", 66.0, 15.8, "leaky", 0.005, 0.005)
    res = compare(vp, t.params, cells=[cell], scenarios=["paper-neutral"], duration_s=120.0)
    md = markdown(res, t)
    assert "| Table 1 | 0.1201 | 30 | 80.8725 | 0.3 |" in md
    assert f"| {cell_label(cell)} |" in md and "| paper-neutral (offset +0 g, scenario) |" in md
    for r in res["rows"]:
        assert r["table1"]["rms_error_m"] != r["designed"]["rms_error_m"]      # two different runs
    plot(res, tmp_path / "design.png")
    assert (tmp_path / "design.png").stat().st_size > 10_000


def test_design_command_prints_the_margins_and_writes_the_section(tmp_path, capsys):
    from sim.cli import main
    from sim.vehicle_config import load_vehicle
    assert main(["design", "--out", str(tmp_path), "--no-fly"]) == 0
    out = capsys.readouterr().out
    assert "margins: phase 45.00 deg" in out and "closed-loop bandwidth" in out and "complementary residual" in out
    text = (tmp_path / "controller.toml").read_text()
    # the section loads in a vehicle file too (the simulator's loader checks the design)
    vfile = tmp_path / "vehicle.toml"
    vfile.write_text(_with_sections((ROOT / "config" / "vehicle.toml").read_text(), text))
    _, cp = load_vehicle(vfile)
    assert cp.tau_pi_s == pytest.approx(tune(VehicleParams()).params.tau_pi_s, rel=1e-5)
