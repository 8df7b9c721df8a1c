"""The heave plant, eqs. (14)-(15) with the actuators of eqs. (27)-(30) (sim.plant)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sim.plant import HeavePlant, PlantState, VehicleParams

VP = VehicleParams()            # the shipped vehicle: M_I 31, M_A 35, beta 15.8, neutral
M_TOT = VP.mass_inertial_kg + VP.mass_added_kg


def _hold(plant: HeavePlant, seconds: float, u1: float, u2: float, dt: float = 0.1) -> list[PlantState]:
    out = []
    for _ in range(int(round(seconds / dt))):
        s = plant.advance_inputs(dt, u1, u2)
        out.append(PlantState(s.t_s, s.depth_m, s.heave_m_s, s.tank_kg))
    return out


# --- heave ------------------------------------------------------------------------

@pytest.mark.parametrize("force_n", [3.43, 34.3, -10.0])
def test_terminal_speed_is_force_over_beta(force_n):
    """Neutral, tank empty: M w' = F - beta w, so w -> F/beta with time constant M/beta = 4.2 s.

    120 s is 29 time constants (residual e^-29): the 1 % bound is met
    with orders of magnitude to spare; it is the issue's bound.
    """
    plant = HeavePlant(VP, PlantState(depth_m=200.0))
    _hold(plant, 120.0, 0.0, force_n)
    assert plant.state.heave_m_s == pytest.approx(force_n / VP.damping_n_s_m, rel=0.01)
    assert plant.state.depth_m > 0.0


def test_terminal_speed_through_the_pwm_command():
    """advance() applies u2 = alpha2 * pwm (eq. 28): PWM 50 -> 17.15 N -> 1.085 m/s."""
    plant = HeavePlant(VP, PlantState(depth_m=10.0))
    for _ in range(1200):
        plant.advance(0.1, 0, 50)
    assert plant.state.heave_m_s == pytest.approx(0.343 * 50 / 15.8, rel=0.01)
    assert plant.state.tank_kg == 0.0


def test_time_constant_is_mass_over_beta():
    """One time constant M/beta after the force is applied, w = (1 - 1/e) F/beta."""
    plant = HeavePlant(VP, PlantState(depth_m=100.0))
    tau = M_TOT / VP.damping_n_s_m
    n = 1000
    for _ in range(n):
        plant.advance_inputs(tau / n, 0.0, 10.0)
    assert plant.state.heave_m_s == pytest.approx((1 - math.exp(-1)) * 10.0 / 15.8, rel=1e-9)


@pytest.mark.parametrize("nb_kg, sign", [(0.01, -1), (-0.01, +1), (0.0, 0)])
def test_net_buoyancy_sign(nb_kg, sign):
    """Positive net buoyancy (nabla rho > M_I) floats up: depth decreases; negative sinks."""
    vp = VP.with_(net_buoyancy_kg=nb_kg)
    plant = HeavePlant(vp, PlantState(depth_m=10.0))
    plant.advance_inputs(0.5, 0.0, 0.0)
    # the buoyancy is a force F = -nb g (down positive): w = F/beta (1 - exp(-beta t / M))
    f = -nb_kg * 9.81
    assert plant.state.heave_m_s == pytest.approx(f / 15.8 * (1 - math.exp(-15.8 * 0.5 / M_TOT)),
                                                  rel=1e-7, abs=1e-15)   # RK4 truncation
    _hold(plant, 10.0, 0.0, 0.0)
    assert np.sign(plant.state.heave_m_s) == sign
    assert np.sign(plant.state.depth_m - 10.0) == sign


def test_tank_water_makes_the_vehicle_heavier():
    """Water in the tank weighs m g: 10 g in a neutral hull sinks it at 0.01 g / beta.

    The integrating tank keeps its 10 g with no command (the leaky one drains at k).
    """
    plant = HeavePlant(VP.with_(tank_model="integrating"), PlantState(depth_m=10.0, tank_kg=0.01))
    _hold(plant, 120.0, 0.0, 0.0)
    assert plant.state.heave_m_s == pytest.approx(0.01 * 9.81 / 15.8, rel=0.01)


# --- tank -------------------------------------------------------------------------

@pytest.mark.parametrize("model", ["leaky", "integrating"])
def test_tank_limits_hold(model):
    vp = VP.with_(tank_model=model)
    plant = HeavePlant(vp, PlantState(depth_m=1000.0))
    # 0.01 kg/s: the leaky tank's equilibrium would be 1.25 kg, far above 0.35
    states = _hold(plant, 500.0, 0.01, 0.0, dt=1.0)
    assert max(s.tank_kg for s in states) == vp.tank_max_kg
    assert plant.state.tank_kg == vp.tank_max_kg
    states = _hold(plant, 500.0, -0.01, 0.0, dt=1.0)
    assert min(s.tank_kg for s in states) == vp.tank_min_kg == 0.0
    assert plant.state.tank_kg == 0.0
    # with the paper's flow, through the command interface
    for _ in range(100):
        plant.advance(1.0, -1, 0)
    assert plant.state.tank_kg == 0.0


@pytest.mark.parametrize("model", ["leaky", "integrating"])
def test_tank_limits_hold_for_a_custom_range(model):
    vp = VP.with_(tank_model=model, tank_min_kg=0.05, tank_max_kg=0.1)
    plant = HeavePlant(vp, PlantState(depth_m=1000.0, tank_kg=0.07))
    states = _hold(plant, 300.0, 0.01, 0.0, dt=1.0)
    assert all(0.05 <= s.tank_kg <= 0.1 for s in states) and plant.state.tank_kg == 0.1
    states = _hold(plant, 300.0, -0.01, 0.0, dt=1.0)
    assert all(0.05 <= s.tank_kg <= 0.1 for s in states) and plant.state.tank_kg == 0.05


def test_leaky_tank_settles_at_alpha1_over_k():
    """m' = -k m + alpha1 -> alpha1 / k = 12.5 g; 2000 s is 16 time constants of 125 s."""
    plant = HeavePlant(VP, PlantState(depth_m=1000.0))
    for _ in range(2000):
        plant.advance(1.0, 1, 0)
    assert plant.state.tank_kg == pytest.approx(1e-4 / 8e-3, rel=1e-6)
    # and the first-order approach: after one time constant, (1 - 1/e) of it
    plant = HeavePlant(VP, PlantState(depth_m=1000.0))
    for _ in range(1250):
        plant.advance(0.1, 1, 0)
    assert plant.state.tank_kg == pytest.approx((1 - math.exp(-1)) * 0.0125, rel=1e-6)


def test_integrating_tank_rises_at_alpha1():
    plant = HeavePlant(VP.with_(tank_model="integrating"), PlantState(depth_m=1000.0))
    for _ in range(1000):
        plant.advance(0.1, 1, 0)
    assert plant.state.tank_kg == pytest.approx(1e-4 * 100.0, rel=1e-9)
    for _ in range(500):
        plant.advance(0.1, -1, 0)
    assert plant.state.tank_kg == pytest.approx(1e-4 * 50.0, rel=1e-9)
    for _ in range(500):
        plant.advance(0.1, 0, 0)
    assert plant.state.tank_kg == pytest.approx(1e-4 * 50.0, rel=1e-9)  # no leak


# --- surface ----------------------------------------------------------------------

def test_surface_holds_a_buoyant_vehicle():
    vp = VP.with_(net_buoyancy_kg=0.05)
    plant = HeavePlant(vp, PlantState(depth_m=0.0))
    for s in _hold(plant, 100.0, 0.0, -10.0):        # buoyant AND thrusting up
        assert s.depth_m == 0.0 and s.heave_m_s == 0.0


def test_rising_vehicle_stops_at_the_surface():
    vp = VP.with_(net_buoyancy_kg=0.05)
    plant = HeavePlant(vp, PlantState(depth_m=2.0))
    states = _hold(plant, 300.0, 0.0, -20.0)
    assert all(s.depth_m >= 0.0 for s in states)
    assert all(s.heave_m_s >= 0.0 for s in states if s.depth_m == 0.0)
    assert states[-1].depth_m == 0.0 and states[-1].heave_m_s == 0.0


def test_vehicle_leaves_the_surface_when_pushed_down():
    vp = VP.with_(net_buoyancy_kg=0.005)
    plant = HeavePlant(vp, PlantState(depth_m=0.0))
    _hold(plant, 30.0, 0.0, 10.0)                    # 10 N down beats 0.05 N of buoyancy
    assert plant.state.depth_m > 1.0 and plant.state.heave_m_s > 0.0


# --- drag -------------------------------------------------------------------------

@pytest.mark.parametrize("force_n", [5.0, 34.3])
def test_quadratic_drag_lowers_terminal_speed(force_n):
    lin = HeavePlant(VP, PlantState(depth_m=100.0))
    quad = HeavePlant(VP.with_(quadratic_drag=True), PlantState(depth_m=100.0))
    _hold(lin, 120.0, 0.0, force_n)
    _hold(quad, 120.0, 0.0, force_n)
    assert quad.state.heave_m_s < lin.state.heave_m_s
    # beta w + c w^2 = F with c = 0.5 rho Cd D L
    c = 0.5 * 1025.0 * 1.05 * 0.155 * 2.0
    assert VP.with_(quadratic_drag=True).quad_coeff_kg_m == pytest.approx(c)
    w = (-15.8 + math.sqrt(15.8 ** 2 + 4 * c * force_n)) / (2 * c)
    assert quad.state.heave_m_s == pytest.approx(w, rel=0.01)


def test_quadratic_drag_opposes_motion_both_ways():
    quad = HeavePlant(VP.with_(quadratic_drag=True), PlantState(depth_m=100.0))
    _hold(quad, 60.0, 0.0, -20.0)
    assert quad.state.heave_m_s < 0.0
    c = VP.with_(quadratic_drag=True).quad_coeff_kg_m
    w = (-15.8 + math.sqrt(15.8 ** 2 + 4 * c * 20.0)) / (2 * c)
    assert quad.state.heave_m_s == pytest.approx(-w, rel=0.01)


# --- integration ------------------------------------------------------------------

def _random_flight(substeps: int, model: str, quadratic: bool, seed: int = 0) -> PlantState:
    rng = np.random.default_rng(seed)
    vp = VP.with_(net_buoyancy_kg=0.002, tank_model=model, quadratic_drag=quadratic)
    plant = HeavePlant(vp, PlantState(depth_m=50.0, tank_kg=0.1), substeps=substeps)
    for _ in range(2000):
        plant.advance(0.1, int(rng.integers(-1, 2)), 10 * int(rng.integers(-10, 11)))
    return plant.state


@pytest.mark.parametrize("model", ["leaky", "integrating"])
@pytest.mark.parametrize("quadratic", [False, True])
def test_rk4_converges(model, quadratic):
    """5 and 50 substeps per 0.1 s tick agree over 200 s of random commands.

    The tank stays inside its limits (starts at 0.1 kg, moves at most
    0.02 kg), so the flow is smooth between ticks except for |w| w at
    w = 0.  Measured: 6e-7 m in depth with quadratic drag (the kink),
    far less without; bounds 1e-5 m, 1e-7 m/s, 1e-12 kg.  Convergence:
    1 substep is at least 10x further from 50 than 5 substeps are
    (measured ~50-100x).
    """
    ref = _random_flight(50, model, quadratic)
    five = _random_flight(5, model, quadratic)
    one = _random_flight(1, model, quadratic)
    assert abs(five.depth_m - ref.depth_m) < 1e-5
    assert abs(five.heave_m_s - ref.heave_m_s) < 1e-7
    assert abs(five.tank_kg - ref.tank_kg) < 1e-12
    assert abs(one.depth_m - ref.depth_m) > 10 * abs(five.depth_m - ref.depth_m)


def test_constructor_refuses_bad_arguments():
    with pytest.raises(ValueError, match="tank_model"):
        HeavePlant(VP.with_(tank_model="bucket"))
    with pytest.raises(ValueError, match="substeps"):
        HeavePlant(VP, substeps=0)


def test_time_advances():
    plant = HeavePlant(VP)
    for _ in range(10):
        plant.advance(0.1, 0, 0)
    assert plant.state.t_s == pytest.approx(1.0)
    assert plant.state.depth_m == 0.0      # neutral at the surface, no command: stays
