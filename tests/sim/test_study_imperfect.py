"""The study's cells with imperfect actuators (sim/study_grid.py imperfect_cells): they are the default
vehicle's cells with the plant's imperfections, each read against an ideal counterpart of the grid,
and the report judges them apart, leaving what it says of the ideal grid as it was."""
from __future__ import annotations

import pytest

from sim.plant import VehicleParams
from sim.study_grid import ACTUATOR_SETS, Cell, cell_sensor, imperfect_cells, make_grid, run_grid
from sim.study_report import write_report


def test_every_imperfect_cell_has_its_ideal_counterpart_in_both_grids():
    cells = imperfect_cells()
    assert {c.actuators for c in cells} == set(ACTUATOR_SETS) - {"ideal"}
    assert len({c.key for c in cells}) == len(cells)
    for full in (False, True):
        grid = {c.key for c in make_grid(full=full)}
        for c in cells:
            assert c.ideal_counterpart.key in grid, (full, c.key)
            assert c.key not in grid
    assert any(c.noise_m > 0 for c in cells if c.actuators == "all")


def test_ideal_cells_keep_their_keys_and_plants():
    c = Cell("trim", 66.0, 15.8, "leaky", 0.005, 0.005)
    assert "/a-" not in c.key and c.actuators == "ideal"
    assert c.vehicle().ideal_actuators
    assert c.vehicle() == VehicleParams(mass_added_kg=35.0, net_buoyancy_kg=0.005)
    for name, changes in ACTUATOR_SETS.items():
        vp = Cell("trim", 66.0, 15.8, "leaky", 0.005, 0.005, actuators=name).vehicle()
        assert all(getattr(vp, k) == v for k, v in changes.items())
        assert vp.ideal_actuators == (name == "ideal")
        assert vp.with_(**{k: getattr(VehicleParams(), k) for k in changes}) == c.vehicle()


def test_an_imperfect_cell_reads_the_noise_of_its_ideal_counterpart():
    noisy = next(c for c in imperfect_cells() if c.noise_m > 0)
    a, b = cell_sensor(noisy, 200, 10.0), cell_sensor(noisy.ideal_counterpart, 200, 10.0)
    assert [a(i, 5.0) for i in range(200)] == [b(i, 5.0) for i in range(200)]


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """Two profile cells, ideal and with a thruster dead band, three controllers; reported with and without
    the imperfect cell."""
    ideal = Cell("profile", 66.0, 15.8, "leaky")
    imperfect = Cell("profile", 66.0, 15.8, "leaky", actuators="dead-band")
    names = ["paper", "thrusters-only", "preview"]
    grid = run_grid([ideal, imperfect], names, workers=1, keep_traces=lambda c: False)
    both, alone = tmp_path_factory.mktemp("both"), tmp_path_factory.mktemp("alone")
    write_report(both, grid, names, [ideal, imperfect], full=False, plots=False)
    only = {"results": [r for r in grid["results"] if r["cell"]["actuators"] == "ideal"], "traces": {}}
    write_report(alone, only, names, [ideal], full=False, plots=False)
    return grid, both, alone


def test_the_imperfection_changes_the_run(small_study):
    grid, _, _ = small_study
    by = {(r["controller"], r["cell"]["actuators"]): r["figures"] for r in grid["results"]}
    for name in ("paper", "thrusters-only", "preview"):
        assert by[(name, "dead-band")] != by[(name, "ideal")], name


def test_the_report_judges_imperfect_cells_apart(small_study):
    _, both, alone = small_study
    for name in ("profile.md", "trim.md"):
        assert (both / name).read_bytes() == (alone / name).read_bytes(), name
    rep, rep_alone = (both / "report.md").read_text(), (alone / "report.md").read_text()
    goal = rep.split("## Goal\n")[1].split("\n## ")[0]
    assert goal == rep_alone.split("## Goal\n")[1].split("\n## ")[0]          # the ideal grid's goal, unchanged
    assert "## Imperfect actuators" in rep and "## Imperfect actuators" not in rep_alone
    section = rep.split("## Imperfect actuators\n")[1]
    header = next(line for line in section.splitlines() if line.startswith("| option set |"))
    assert header == "| option set | ideal | dead-band |"
    assert "| preview | " in section
    assert "(imperfect.md)" in section
    cost = (both / "imperfect.md").read_text()
    assert "**profile, leaky tank** (RMS m / impulse N s)" in cost
    rows = [line for line in cost.splitlines() if line.startswith("| preview |")]
    assert len(rows) == 1 and rows[0].count(" / ") == 2             # ideal and dead-band: RMS / impulse each
    assert not (alone / "imperfect.md").exists()
