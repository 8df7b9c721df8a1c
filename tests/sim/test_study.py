"""The study (sim/study_grid.py, sim/study_goal.py): the grid's shape, a regression on its headline
figures with bounds argued from the physics (not fitted to one run), and the recommended set
(controller/presets.py) meeting the goal on the default grid, as the README gives it.
"""
from __future__ import annotations

import pytest

from controller import make_controller
from controller.presets import PRESETS, RECOMMENDED, preset_params
from sim.study_goal import goal_checks, paper_stability
from sim.study_grid import Cell, make_grid, run_grid

G = 9.81


# --- the study: regression on its headline figures --------------------------------------------

@pytest.fixture(scope="module")
def headline():
    cells = [Cell("profile", 66.0, 15.8, "leaky"), Cell("profile", 66.0, 15.8, "integrating"),
             Cell("trim", 66.0, 15.8, "leaky", 0.005, 0.005), Cell("trim", 66.0, 15.8, "integrating", 0.005, 0.005),
             Cell("trim", 66.0, 15.8, "integrating", 0.1, 0.05)]
    names = ["paper", "thrusters-only", "ardusub", "model-ff", "adaptive", "matched", "filtered", "scheduled",
             "preview"]
    # Only the runs the two tests read: the paper's hold on the leaky tank, the thrusters' on the
    # integrating one at 5 g (trims are 2400 s each, most of the work).
    read = {"paper": "trim/leaky/M66/b15.8/trim5g/off+5g", "thrusters-only": "trim/integrating/M66/b15.8/trim5g/off+5g",
            "ardusub": "trim/integrating/M66/b15.8/trim5g/off+5g"}

    def needs(name, c):
        return c.scenario == "profile" or name not in read or c.key.startswith(read[name])
    return run_grid(cells, names, workers=2, keep_traces=lambda c: False, needs=needs)["results"]


def _f(results, name, key_start):
    return next(r["figures"] for r in results if r["controller"] == name and r["cell"]["key"].startswith(key_start))


def test_headline_profile(headline):
    """The paper's profile on the default vehicle (both tank models: the tank stays empty, same figures).

    paper: the empty tank cannot eject and P2 has no DC gain, so it ends
    0.37 m deep of 1 m; RMS over 300 s between 0.25 and 0.40 m.
    thrusters-only: dead zone 0.48 m, RMS between 0.08 and 0.2 m; its impulse
    is the climb's, beta * (4 m + its 0.15 m overshoot) = 65.5 N s, +- 3 N s.
    model-ff / adaptive: the goal, RMS <= half the paper's and impulse <=
    thrusters-only's; and the climb itself needs beta * 4 m = 63.2 N s.
    ArduSub: a stiff cascade: RMS under 3 cm, but more impulse than
    thrusters-only (it brakes at the end of the ramp).
    """
    for tank in ("leaky", "integrating"):
        k = f"profile/{tank}/M66/b15.8"
        paper, thr = _f(headline, "paper", k), _f(headline, "thrusters-only", k)
        assert 0.25 < paper["rms_error_m"] < 0.40 and paper["final_error_m"] < -0.3
        assert 0.08 < thr["rms_error_m"] < 0.2 and abs(thr["thruster_impulse_n_s"] - 65.5) < 3.0
        for name in ("model-ff", "adaptive", "matched", "filtered", "scheduled", "preview"):
            f = _f(headline, name, k)
            assert f["rms_error_m"] <= 0.5 * paper["rms_error_m"]
            assert 15.8 * 4.0 - 1.0 <= f["thruster_impulse_n_s"] <= thr["thruster_impulse_n_s"]
        asub = _f(headline, "ardusub", k)
        assert asub["rms_error_m"] < 0.03 and asub["thruster_impulse_n_s"] > thr["thruster_impulse_n_s"]


def test_headline_trim(headline):
    """The long hold: the paper's controller limit-cycles; the recommended set trims and rests.

    paper, leaky, 5 g: the flow that holds 5 g against the leak (4e-5 kg/s)
    is under half of alpha1, so it rounds to stop: a limit cycle of tens of
    cm (the README reports 0.43 m p2p), the tank's mean near 5 g.
    model-ff / adaptive: settle within 2 cm, no steady thrust, the tank's
    mean within 0.5 g (5 mN) of the trim; the integrating tank's valve at
    rest >= 90 % (it holds its water), the leaky one's at most the 60 % the
    leak allows at 5 g (1 - k m / alpha1) and at least half.
    thrusters-only and ArduSub hold the offset with the thrusters: mean
    |thrust| at least the 0.049 N of 5 g.
    """
    k_l, k_i = "trim/leaky/M66/b15.8/trim5g/off+5g", "trim/integrating/M66/b15.8/trim5g/off+5g"
    paper = _f(headline, "paper", k_l)
    assert paper["steady_depth_p2p_m"] > 0.1 and abs(paper["tank_error_kg"]) < 0.002
    for name in ("model-ff", "adaptive", "matched", "filtered", "scheduled", "preview"):
        for key, rest in ((k_l, (0.5, 0.61)), (k_i, (0.9, 1.0)), ("trim/integrating/M66/b15.8/trim100g/off+50g",
                                                                  (0.9, 1.0))):
            f = _f(headline, name, key)
            assert f["settle_time_s"] is not None and f["settle_time_s"] < 600
            assert f["steady_mean_abs_thrust_n"] <= 0.005
            assert abs(f["tank_error_kg"]) < 0.0005
            assert rest[0] <= f["steady_valve_rest_fraction"] <= rest[1]
    for name in ("thrusters-only", "ardusub"):
        assert _f(headline, name, k_i)["steady_mean_abs_thrust_n"] >= 0.9 * 0.005 * G


def test_goal_checks_and_grid_shape():
    cells = make_grid()
    assert {c.scenario for c in cells} == {"profile", "trim"}
    assert {c.tank_model for c in cells} == {"leaky", "integrating"}
    assert {c.mass_kg for c in cells} == {50.0, 66.0, 100.0} and {c.damping_n_s_m for c in cells} == {5.0, 15.8, 50.0}
    assert any(c.offset_kg < 0 for c in cells) and any(c.offset_kg > 0 for c in cells)
    assert any(c.noise_m > 0 and c.delay_s > 0 for c in cells)
    assert all(0.0 <= c.initial_tank_kg <= 0.35 for c in cells)
    # every named option set builds for both tanks, and the tank-matched ones match
    for name in PRESETS:
        for tank in ("leaky", "integrating"):
            p = preset_params(name, tank)
            make_controller(p)
            if PRESETS[name][2]:
                assert p.tank_design == tank


# --- the study's goal ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def default_grid():
    cells = make_grid()
    # thrusters-only is the reference on the profile alone (goal_checks): not flown in trim cells,
    # which are 2400 s each and most of the work.
    return cells, run_grid(cells, ["paper", "thrusters-only", RECOMMENDED], workers=2,
                           keep_traces=lambda c: False,
                           needs=lambda name, c: name != "thrusters-only" or c.scenario == "profile")["results"]


def test_the_recommended_set_meets_the_goal_on_the_default_grid(default_grid):
    """Wherever the paper's controller is stable on the default grid (78 cells, both tanks, the
    noisy sensor on the default vehicle): the profile at no more than half the paper's RMS and no
    more thruster impulse than thrusters-only; the trim settled within 2 cm, steady thrust near
    zero and the valve at rest most of the time (sim.compare.goal_checks)."""
    cells, results = default_grid
    assert RECOMMENDED == "preview"
    rows = [r for r in goal_checks(results, RECOMMENDED) if r["paper_stable"]]
    stable = paper_stability(results)
    assert len(rows) == sum(stable.get(c.key, True) for c in cells) >= 60
    failed = [(r["key"], [k for k, ok in r["checks"].items() if not ok]) for r in rows if not r["pass"]]
    assert not failed, failed


def test_the_readme_gives_the_recommended_set_as_config():
    """The README's [controller] snippet for an integrator is, key for key, the study's recommended
    set (`preview`) on a leaky tank, and the daemon's config checker accepts it."""
    import tomllib
    from pathlib import Path

    from bridge.common.config import ACTUATORS, CONTROLLER, controller_params, validate
    from controller.presets import preset_keys

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = text.split(f"For a vehicle of your own, `{RECOMMENDED}`")[1].split("```toml\n")[1].split("```")[0]
    cfg = validate({**tomllib.loads(block), "actuators": {}}, (CONTROLLER, ACTUATORS), "README.md")
    cp = controller_params(cfg)
    make_controller(cp)
    want = preset_keys(RECOMMENDED, "leaky")
    assert {k: getattr(cp, k) for k in want} == want
