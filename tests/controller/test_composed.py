"""The options beyond the paper (controller/composed.py, controller/parts/, controller/identify.py).

Each option's defining property, with bounds argued from the physics (not
fitted to one run).  The paper's controller must stay the default and exact:
that is the first group.  The study's figures are in tests/sim/test_study.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.common.config import ACTUATORS, CONTROLLER, check_design, validate
from bridge.common.errors import ConfigError
from controller import make_controller
from controller.complementary import ComplementaryController
from controller.composed import ComposedController
from controller.design import (ControllerParams, check_complementary, complementary_residual, design, make_discrete,
                               split_weights)
from controller.identify import HeaveIdentifier
from controller.parts.quantisers import BallastQuantiser, SigmaDeltaPWM
from controller.presets import preset_params
from sim.plant import HeavePlant, PlantState, VehicleParams
from sim.study_grid import Cell, simulate

TABLE1 = ControllerParams()
UNIT_N = 0.343 * 10                      # one PWM level
G = 9.81


def _errors(n, scale=1.0, seed=7):
    rng = np.random.default_rng(seed)
    return list(scale * (np.cumsum(0.05 * rng.standard_normal(n)) + 0.2 * rng.standard_normal(n)))


# --- the paper stays the default and exact ----------------------------------------------

def test_the_factory_gives_the_papers_controller_by_default():
    assert type(make_controller()) is ComplementaryController
    assert type(make_controller(TABLE1.with_(allocation="thrusters-only"))) is ComplementaryController
    assert type(make_controller(TABLE1.with_(allocation="applied"))) is ComposedController
    assert TABLE1.is_paper and not TABLE1.with_(pwm_quantiser="sigma-delta").is_paper


def test_the_papers_class_refuses_options_it_would_ignore():
    with pytest.raises(ValueError, match="make_controller"):
        ComplementaryController(TABLE1.with_(feedforward="model"))
    c = ComplementaryController()
    before = c.state()
    with pytest.raises(ValueError):
        c.retune(TABLE1.with_(law="ardusub"))
    assert c.state() == before


@pytest.mark.parametrize("allocation", ["complementary", "thrusters-only"])
def test_the_composed_class_with_no_option_is_the_paper_bit_for_bit(allocation):
    """Same arithmetic in the same order: the options are additions, not a rewrite of the paper's path."""
    p = TABLE1.with_(allocation=allocation)
    a, b = ComplementaryController(p), ComposedController(p)
    for e in _errors(3000, 3.0):
        assert a.step(e, 0.0) == b.step(e, 0.0)


def test_config_defaults_are_the_paper_and_bad_options_are_refused_with_the_place():
    cfg = validate({}, (CONTROLLER, ACTUATORS), "f.toml")
    assert check_design(cfg, "f.toml") == TABLE1
    bad = [("controller", "law", "pid", "not an allowed choice"),
           ("controller", "allocation", "greedy", "not an allowed choice"),
           ("controller", "ballast_min_on_s", -1.0, "below the minimum"),
           ("controller", "pwm_quantiser", "dither", "not an allowed choice"),
           ("controller", "tank_design", "bucket", "not an allowed choice"),
           ("controller", "feedforward", "yes", "not an allowed choice")]
    for sec, key, val, why in bad:
        with pytest.raises(ConfigError) as exc:
            validate({sec: {key: val}}, (CONTROLLER, ACTUATORS), "f.toml")
        assert f"f.toml: [{sec}] {key} = {val!r}" in str(exc.value) and why in str(exc.value)
    cfg = validate({"actuators": {"tank_initial_kg": 0.5}}, (CONTROLLER, ACTUATORS), "f.toml")
    with pytest.raises(ConfigError, match=r"f.toml: \[actuators\] tank_initial_kg = 0.5 is outside"):
        check_design(cfg, "f.toml")
    cfg = validate({"controller": {"allocation": "applied", "feedforward": "adaptive", "tank_design": "integrating",
                                   "pwm_quantiser": "sigma-delta", "ballast_quantiser": "sigma-delta",
                                   "tau_f_s": 2.0, "ballast_min_on_s": 2.0}}, (CONTROLLER, ACTUATORS), "f.toml")
    p = check_design(cfg, "f.toml")
    assert (p.allocation, p.feedforward, p.tank_design, p.tau_f_s, p.ballast_min_on_s) == \
        ("applied", "adaptive", "integrating", 2.0, 2.0)
    assert type(make_controller(p)) is ComposedController


# --- (a) the applied allocation ------------------------------------------------------------

def _fly(p, vp, setpoint, n, z0=5.0, m0=0.0):
    c = make_controller(p)
    plant = HeavePlant(vp, PlantState(depth_m=z0, tank_kg=m0))
    rows = []
    for i in range(n):
        m_before = plant.state.tank_kg
        out = c.step(setpoint(i * 0.1), plant.state.depth_m)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
        rows.append((out, m_before, plant.state.tank_kg, c.state()))
    return rows


@pytest.mark.parametrize("tank", ["leaky", "integrating"])
def test_applied_allocation_sums_to_the_demand_within_one_quantisation_step(tank):
    """What was applied, ballast force through C1 plus thrust, is u_c to within one PWM level.

    The tank model is the plant's (same k, same limits), so the ballast
    force the controller subtracts, g times the mean water over the tick, is
    the plant's to integration accuracy; the thrust is the quantised
    remainder: nearest rounding leaves at most half a level, the
    sigma-delta at most one (its error is clamped to half a level, added to
    half a level of rounding).  Checked over a busy 20-minute run that
    fills and empties the tank, with the thrusters unsaturated.
    """
    vp = VehicleParams(tank_model=tank, net_buoyancy_kg=0.004)
    sp = lambda t: 5.0 + 2.0 * math.sin(2 * math.pi * t / 400.0)  # noqa: E731
    for pq, bound in (("nearest", 0.5 * UNIT_N), ("sigma-delta", UNIT_N)):
        p = TABLE1.with_(allocation="applied", pwm_quantiser=pq, ballast_quantiser="sigma-delta",
                         tank_design=tank, tau_f_s=20.0)
        rows = _fly(p, vp, sp, 12000, m0=0.0)
        worst, used = 0.0, 0
        for out, m0_, m1_, st in rows:
            if abs(out.u2_n) >= 34.3 - UNIT_N:
                continue
            applied = G * 0.5 * (m0_ + m1_) + 0.343 * out.pwm_cmd
            worst = max(worst, abs(applied - out.u_c_n))
            used += 1
        assert used > 10000
        assert worst <= bound + 1e-3 and np.ptp([r[2] for r in rows]) > 0.002      # the tank really moved


def test_the_thrusters_take_what_an_empty_tank_cannot_eject():
    """Paper profile, empty tank, climbing: the paper's split loses the low frequencies, applied does not."""
    rows = _fly(TABLE1.with_(allocation="applied", ballast_quantiser="sigma-delta"), VehicleParams(),
                lambda t: 5.0 if t < 100 else max(1.0, 5.0 - 0.04 * (t - 100)), 3000)
    climbing = [(o, st) for o, _, _, st in rows if o.u_c_n < 0.0]
    assert climbing
    for o, st in climbing:
        assert st["tank_model_kg"] == 0.0 and o.ballast_cmd != -1            # never pumps an empty tank
        assert o.u2_n == pytest.approx(o.u_c_n, abs=1e-12)                   # thrusters take all of it


# --- (b) quantisers with memory -------------------------------------------------------------

@pytest.mark.parametrize("demand_n", [0.01, 0.1, 0.63, 1.0, 1.7, 5.0, -2.3, 33.0])
def test_sigma_delta_mean_tracks_a_constant_demand(demand_n):
    """Without leak the sum of (demand - applied) is the change of the error, |e| <= half a level."""
    sd = SigmaDeltaPWM(0.343, 10, 100, 0.0, 10.0)
    n = 20000
    applied = sum(0.343 * sd.step(demand_n) for _ in range(n))
    assert abs(applied / n - demand_n) <= 0.5 * UNIT_N / n + 1e-12
    # and the paper's quantiser rounds any demand under half a level to nothing
    from controller.quantise import quantise_pwm
    if abs(demand_n) < 0.5 * UNIT_N:
        assert quantise_pwm(demand_n, 0.343) == 0


def test_sigma_delta_with_leak_has_a_small_dead_zone_and_tracks_above_it():
    """e <- lam (e + d - a): a demand under h (1 - lam)/lam never fires; above, mean error <= (1 - lam) h."""
    leak_s, rate = 3.0, 10.0
    lam = math.exp(-1.0 / (leak_s * rate))
    h = 0.5 * UNIT_N
    dead = h * (1 - lam) / lam                   # 0.058 N here, against the paper's 1.715 N
    sd = SigmaDeltaPWM(0.343, 10, 100, leak_s, rate)
    assert all(sd.step(0.95 * dead) == 0 for _ in range(5000))
    n = 20000
    for d in (1.5 * dead, 0.3, 1.0, 4.0):
        sd.reset()
        applied = sum(0.343 * sd.step(d) for _ in range(n))
        assert abs(applied / n - d) <= (1 - lam) * h + 2 * h / n


def test_ballast_dwell_times_hold():
    """Random targets: every inject or eject lasts min_on (unless a tank limit stops it), every stop min_off."""
    rng = np.random.default_rng(3)
    for mode in ("nearest", "sigma-delta"):
        b = BallastQuantiser(1e-4, 10.0, mode, min_on_s=2.0, min_off_s=3.0, k_model_1_s=8e-3,
                             tank_min_kg=0.0, tank_max_kg=0.35)
        targets = np.repeat(rng.uniform(0.0, 0.02, 400), 37)
        flows = np.repeat(rng.uniform(-2e-4, 2e-4, 400), 37)
        cmds, ms = [], []
        for t, u in zip(targets, flows):
            cmds.append(b.step(u, t))
            ms.append(b.m)
        runs = []
        start = 0
        for i in range(1, len(cmds) + 1):
            if i == len(cmds) or cmds[i] != cmds[start]:
                runs.append((cmds[start], start, i))
                start = i
        assert len(runs) > 50
        for c, i0, i1 in runs[1:-1]:                       # interior runs
            n = i1 - i0
            if c == 0:
                assert n >= 30
            else:
                at_limit = ms[i1 - 1] in (0.0, 0.35)
                assert n >= 20 or at_limit


def test_ballast_sigma_delta_holds_a_leaky_tank_on_average_with_a_symmetric_band():
    """Holding 5 g against the leak needs a 40 % duty; the mass swings symmetrically about the target."""
    for on in (0.0, 2.0, 5.0):
        b = BallastQuantiser(1e-4, 10.0, "sigma-delta", on, on, 8e-3, 0.0, 0.35, 0.005)
        cmds, ms = [], []
        for _ in range(36000):
            cmds.append(b.step(0.0, 0.005))
            ms.append(b.m)
        assert np.mean(ms) == pytest.approx(0.005, abs=0.05e-3)                 # within 1 % of 5 g
        assert np.mean(np.asarray(cmds) == 1) == pytest.approx(8e-3 * 0.005 / 1e-4, abs=0.01)
        assert np.ptp(ms[1000:]) <= 1e-4 * max(on, 0.1) + 1e-6                  # one minimum pulse


def test_integrating_tank_holds_without_flow_once_trimmed():
    b = BallastQuantiser(1e-4, 10.0, "sigma-delta", 0.0, 0.0, 0.0, 0.0, 0.35, 0.0)
    cmds = [b.step(0.0, 0.0123) for _ in range(3000)]
    # 12.3 g at 1e-5 kg per tick: 1230 ticks of inject, then nothing, ever
    assert b.m == pytest.approx(0.0123, abs=0.5e-5) and all(c == 0 for c in cmds[1231:])
    assert sum(cmds) == 1230


# --- (c) the integrating-tank design -----------------------------------------------------------

def test_integrating_tank_design_is_complementary():
    d = design(TABLE1.with_(tank_design="integrating"))
    assert check_complementary(d) < 1e-12
    res, _ = complementary_residual(d, np.logspace(-6, 2, 2000))
    assert res < 1e-12
    # C1 = g/s, and P1 asks for no flow at DC (the tank holds what it has)
    assert d.C1.zpk[1] == (0.0,) and 0.0 in d.P1.zpk[0]
    dd = make_discrete(TABLE1.with_(tank_design="integrating"))
    assert abs(dd.P1.freq(np.array([1e-9]), 10.0)[0]) < 1e-9
    # the leaky design is the paper's eq. (25) exactly
    C1, P1, P2 = split_weights(80.8725, 8e-3, 9.81, "leaky")
    d0 = design(TABLE1)
    assert (C1, P1, P2) == (d0.C1, d0.P1, d0.P2)


def test_papers_leaky_design_loses_the_vehicle_on_an_integrating_tank_and_the_matched_one_does_not():
    """P1 of eq. (25) has DC gain k/g: a steady force command is a steady flow, which a tank that holds its
    water integrates to a limit.  100 g of trim, heavy by 50 g at the start: the paper's controller runs the
    tank to a limit and the vehicle away; with tank_design = "integrating" it trims.
    """
    cell = Cell("trim", 66.0, 15.8, "integrating", 0.1, -0.05)
    paper, _ = simulate("paper", cell)
    matched, _ = simulate("applied+sd+tank", cell)
    assert paper["late_max_abs_error_m"] > 1.5
    assert matched["late_max_abs_error_m"] < 0.1 and abs(matched["tank_error_kg"]) < 0.002


# --- (d) reference/feedforward and identification ----------------------------------------------

def test_identifier_recovers_mass_and_damping_from_applied_force():
    """Newton on two consecutive 2 s window means: M dv + beta dz - b W = dI.  Depth only, no velocity."""
    for m_true, b_true in ((50.0, 50.0), (100.0, 5.0)):
        idf = HeaveIdentifier(10.0, 66.0, 15.8)
        vp = VehicleParams(mass_added_kg=m_true - 31.0, damping_n_s_m=b_true, net_buoyancy_kg=0.002)
        plant = HeavePlant(vp, PlantState(depth_m=5.0))
        for i in range(6000):
            u = 3.43 * (1 if math.sin(2 * math.pi * i * 0.1 / 60.0) > 0 else -1) * (i % 7 < 3)
            idf.update(plant.state.depth_m, u)
            plant.advance_inputs(0.1, 0.0, u)
        assert idf.mass_kg == pytest.approx(m_true, rel=0.02)
        assert idf.damping_n_s_m == pytest.approx(b_true, rel=0.02)
        assert idf.offset_n == pytest.approx(-0.002 * 9.81, abs=0.003)    # 2 g light: b = -g nb


def _noisy_identification(gate_sigmas: float, seed: int = 5):
    """The default vehicle through a 2 mm sensor: 10 minutes excited, then 40 minutes of hold."""
    idf = HeaveIdentifier(10.0, 66.0, 15.8, excite_sigmas=gate_sigmas)
    plant = HeavePlant(VehicleParams(), PlantState(depth_m=5.0))
    rng = np.random.default_rng(seed)
    after_excitation = None
    for i in range(30000):
        u = 3.43 * (1 if math.sin(2 * math.pi * i * 0.1 / 60.0) > 0 else -1) * (i % 7 < 3) if i < 6000 else 0.0
        if i == 6000:
            after_excitation = (idf.mass_kg, idf.damping_n_s_m)
        idf.update(plant.state.depth_m + 0.002 * rng.standard_normal(), u)
        plant.advance_inputs(0.1, 0.0, u)
    return after_excitation, (idf.mass_kg, idf.damping_n_s_m)


def test_identifier_keeps_what_it_learnt_through_a_noisy_hold():
    """With the sensor's noise, a long hold has nothing to teach: the gate keeps M and beta where the
    excitation left them (within 10 % of the vehicle's 66 kg, 15.8 N s/m); without it least squares
    on pure noise drifts towards a lighter, less damped vehicle (to the 20 kg bound, as the study's
    noisy holds did with the velocity-based regressor).
    """
    (m1, b1), (m2, b2) = _noisy_identification(3.0)
    assert m1 == pytest.approx(66.0, rel=0.1) and b1 == pytest.approx(15.8, rel=0.1)
    assert m2 == pytest.approx(66.0, rel=0.1) and b2 == pytest.approx(15.8, rel=0.1)
    _, (m_open, b_open) = _noisy_identification(0.0)
    assert m_open < 0.8 * 66.0 or b_open < 0.8 * 15.8


def test_reference_feedforward_climbs_with_the_minimum_impulse():
    """With T = M/beta the reference coasts like the vehicle: the climb's thrust stays one-signed.

    Neutral default vehicle, empty tank, the paper's profile, model = plant:
    signed impulse = beta dz + M dw (momentum), so with no braking the
    total |impulse| is beta times the 4 m climb (63.2 N s) plus what the
    quantised hold at 1 m spends; one PWM pulse pair (0.7 N s) is allowed.
    """
    f, tr = simulate("model-ff", Cell("profile", 66.0, 15.8, "leaky"), keep_trace=True)
    assert f["thruster_impulse_n_s"] <= 15.8 * 4.0 + 2 * 0.343 + 0.1
    climb = tr["pwm_cmd"][(tr["t_s"] >= 100) & (tr["t_s"] < 200)]
    assert np.all(climb <= 0)                                     # no braking pulse during the climb
    # and it lags the ramp by about v (T + T2) = 0.04 (4.18 + 0.5) = 0.19 m, no more
    assert f["max_abs_error_m"] < 0.25


# --- (e) damping scheduled on the identified vehicle ---------------------------------------------

def _phase_margin_deg(m_kg, beta, k=TABLE1.k_pi, tau=TABLE1.tau_pi_s):
    """Of L(s) = K (tau s + 1) / (s^2 (M s + beta)): the PI on the heave dynamics, eq. (23)."""
    w = np.logspace(-4, 2, 200_000)
    s = 1j * w
    L = k * (tau * s + 1) / (s ** 2 * (m_kg * s + beta))
    return 180.0 + float(np.degrees(np.angle(L[np.argmin(np.abs(np.abs(L) - 1.0))])))


@pytest.mark.parametrize("m_kg,beta", [(66.0, 5.0), (100.0, 5.0), (50.0, 5.0), (100.0, 15.8), (66.0, 50.0)])
def test_matched_damping_gives_the_vehicle_the_design_models_time_constant(m_kg, beta):
    """After the descent of a trim run the identifier knows M and beta, and D = M beta_m / M_m - beta
    (never negative).  The vehicle plus D has the design model's M/beta, and the PI loop's phase
    margin is back near the design's 42 degrees (38-47 over the grid's masses) where beta = 5 alone
    leaves 5-14.
    """
    cell = Cell("trim", m_kg, beta, "integrating", 0.005, 0.005)
    cp = preset_params("matched", "integrating", cell.initial_tank_kg)
    ctrl = make_controller(cp)
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=0.0, tank_kg=cell.initial_tank_kg))
    for i in range(3000):                                    # 300 s: the descent and some hold
        out = ctrl.step(cell.setpoint(i * 0.1), plant.state.depth_m)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
    st = ctrl.state()
    want = max(0.0, st["model_mass_kg"] * TABLE1.model_damping_n_s_m / TABLE1.model_mass_kg
               - st["model_damping_n_s_m"])
    assert st["damping_n_s_m"] == pytest.approx(want, abs=1e-9)
    true_want = max(0.0, m_kg * 15.8 / 66.0 - beta)
    assert st["damping_n_s_m"] == pytest.approx(true_want, rel=0.15, abs=0.5)
    design_pm = _phase_margin_deg(66.0, 15.8)
    assert 41.0 < design_pm < 43.0
    got = _phase_margin_deg(m_kg, beta + st["damping_n_s_m"])
    assert got >= design_pm - 5.0 or got >= _phase_margin_deg(m_kg, beta)    # never less than the bare loop's
    if beta < 15.8:
        assert _phase_margin_deg(m_kg, beta) < 15.0                          # what the schedule repairs


def test_matched_damping_trims_a_lightly_damped_vehicle_the_adaptive_set_cannot():
    """beta = 5 (Table 1's PI: 5-14 degrees of margin on the quantised loop): the adaptive set keeps a
    limit cycle that the thrusters hold (tens of mN for ever); with the damping scheduled the vehicle
    settles within 2 cm, the thrusters stop and the integrating tank's valve rests.
    """
    cell = Cell("trim", 100.0, 5.0, "integrating", 0.005, 0.005)
    adaptive, _ = simulate("adaptive", cell)
    matched, _ = simulate("matched", cell)
    assert adaptive["steady_mean_abs_thrust_n"] > 0.01 and adaptive["steady_valve_rest_fraction"] < 0.1
    assert matched["settle_time_s"] is not None and matched["settle_time_s"] < 300
    assert matched["steady_mean_abs_thrust_n"] <= 0.005 and matched["steady_valve_rest_fraction"] >= 0.9
