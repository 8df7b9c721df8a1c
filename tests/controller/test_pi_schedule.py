"""pi_schedule = "match": Table 1's PI slowed to the identified vehicle's time constant M/beta."""
from __future__ import annotations

import pytest

from controller import make_controller
from controller.design import ControllerParams, design, discretise
from controller.parts.pi_schedule import PI_SLOW_MAX
from controller.presets import preset_params
from sim.plant import HeavePlant, PlantState
from sim.study_grid import Cell, simulate

TABLE1 = ControllerParams()


def _fly(name, cell, seconds):
    cp = preset_params(name, cell.tank_model, cell.initial_tank_kg)
    ctrl = make_controller(cp)
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=0.0, tank_kg=cell.initial_tank_kg))
    for i in range(int(seconds * 10)):
        out = ctrl.step(cell.setpoint(i * 0.1), plant.state.depth_m)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
    return ctrl, cp


@pytest.mark.parametrize("m_kg,beta", [(66.0, 5.0), (100.0, 15.8), (100.0, 5.0), (66.0, 50.0)])
def test_the_pi_follows_the_identified_time_constant_and_is_the_scipy_design(m_kg, beta):
    """After a trim run's descent the identifier knows M and beta; the PI is then
    tau' = r tau_m, K' = K_m / r^2 with r = (M/beta)/(M_m/beta_m) in [1, 3] (to within the 5 %
    re-design band), and its A(s) of eq. (26) is, to 1e-12, what controller.design.discretise
    (scipy, Tustin) makes of it.  The identified r is within 25 % of the true one (at 66 kg and
    beta 5 it finds 57 kg and 5.6 N s/m: r 2.4 of 3).
    """
    cell = Cell("trim", m_kg, beta, "integrating", 0.005, 0.005)
    ctrl, cp = _fly("scheduled", cell, 300.0)
    st = ctrl.state()
    t_m = TABLE1.model_mass_kg / TABLE1.model_damping_n_s_m
    r_hat = min(max(1.0, st["model_mass_kg"] / st["model_damping_n_s_m"] / t_m), PI_SLOW_MAX)
    r_true = min(max(1.0, m_kg / beta / t_m), PI_SLOW_MAX)
    r_got = st["pi_tau_s"] / TABLE1.tau_pi_s
    assert r_got == pytest.approx(r_hat, rel=0.051)
    assert r_hat == pytest.approx(r_true, rel=0.25)
    assert st["pi_k_n_m_s"] == pytest.approx(TABLE1.k_pi / r_got ** 2, rel=1e-12)
    A = discretise(design(cp.with_(k_pi=st["pi_k_n_m_s"], tau_pi_s=st["pi_tau_s"])).A, cp.rate_hz).sections[0]
    assert (ctrl._a_b0, ctrl._a_b1, ctrl._a_a1) == pytest.approx((A.b0, A.b1, A.a1), rel=1e-12, abs=1e-15)


def test_rescheduling_is_bumpless():
    """The A section is re-seated: for the same input its next output is the old design's."""
    ctrl = make_controller(preset_params("scheduled", "integrating", 0.005))
    for i in range(50):
        ctrl.step(5.0, 4.9 + 0.001 * i)
    e = ctrl._last_e
    before = ctrl._a_b0 * e + ctrl._sa
    schedule = ctrl.parts.pi_schedule
    ctrl.redesign_pi(*schedule.follow(66.0, 5.0))   # as if the identifier had just found beta = 5
    assert schedule.tau_s > 2.9 * TABLE1.tau_pi_s
    assert ctrl._a_b0 * e + ctrl._sa == pytest.approx(before, rel=1e-12, abs=1e-15)
    k, tau = schedule.k, schedule.tau_s
    assert schedule.follow(66.0, 5.0 * 1.02) is None  # a 2 % change: inside the 5 % band, no re-design
    assert (schedule.k, schedule.tau_s) == (k, tau)


@pytest.mark.parametrize("cell", [Cell("trim", 50.0, 5.0, "leaky", 0.005, -0.005),
                                  Cell("trim", 66.0, 5.0, "integrating", 0.005, 0.005, 0.002, 0.2)])
def test_a_lightly_damped_vehicle_trims_with_the_pi_scheduled(cell):
    """beta = 5: with only D scheduled ('filtered') the thrusters keep feeding a limit cycle that the
    tank cannot settle (11-18 mN in these two cells on the 2026-12-14 grid); with the PI slowed as
    well the vehicle settles within 2 cm, the thrusters rest and the valve rests as much as the
    tank allows.
    """
    filtered, _ = simulate("filtered", cell)
    scheduled, _ = simulate("scheduled", cell)
    assert filtered["steady_mean_abs_thrust_n"] > 0.008
    assert scheduled["settle_time_s"] is not None and scheduled["settle_time_s"] < 1200
    assert scheduled["steady_mean_abs_thrust_n"] <= 0.005
    assert scheduled["steady_valve_rest_fraction"] >= 0.5
