"""The plant's actuator imperfections (sim.plant, [actuators] of vehicle.toml): each does what its
key says, all off is the paper's plant, and a vehicle file's values reach the simulated vehicle."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.common.errors import ConfigError
from sim.plant import ACTUATOR_IMPERFECTIONS, THRUST_TABLE_PWM_PCT, HeavePlant, PlantState, VehicleParams
from sim.harness import dump_toml
from sim.vehicle_config import DEFAULT_VEHICLE_FILE, PLANT_ACTUATOR_KEYS, load_vehicle

import tomllib

VP = VehicleParams()                    # the shipped vehicle: neutral, alpha1 1e-4 kg/s, alpha2 0.343 N/%
M_TOT = VP.mass_inertial_kg + VP.mass_added_kg
# A vehicle that barely moves (neutral with 100 g in its tank, heavily damped, within RK4's
# stability at the 20 ms substep): the tank's flow can be read at a fixed depth.
STILL = VP.with_(damping_n_s_m=2000.0, tank_model="integrating", net_buoyancy_kg=0.1)


def _terminal_speed(vp: VehicleParams, pwm: float, seconds: float = 120.0) -> float:
    plant = HeavePlant(vp, PlantState(depth_m=500.0))
    for _ in range(int(seconds * 10)):
        plant.advance(0.1, 0, pwm)
    return plant.state.heave_m_s


# --- all off: the paper's plant -----------------------------------------------------------------

def test_every_imperfection_is_off_by_default_in_the_dataclass_and_the_shipped_file():
    vp, _ = load_vehicle(DEFAULT_VEHICLE_FILE)
    assert VP.ideal_actuators and vp.ideal_actuators
    assert {k.name for k in PLANT_ACTUATOR_KEYS} == set(ACTUATOR_IMPERFECTIONS)
    for name in ACTUATOR_IMPERFECTIONS:
        assert not VP.with_(**{name: 21 * (1.0,) if name == "thrust_table_n" else 0.5}).ideal_actuators, name


def test_all_off_advance_is_eqs_27_28_bit_for_bit():
    """advance(b, pwm) with every imperfection off is advance_inputs(alpha1 b, alpha2 pwm), exactly."""
    rng = np.random.default_rng(3)
    a = HeavePlant(VP.with_(net_buoyancy_kg=0.004), PlantState(depth_m=3.0, tank_kg=0.01))
    b = HeavePlant(VP.with_(net_buoyancy_kg=0.004), PlantState(depth_m=3.0, tank_kg=0.01))
    for _ in range(500):
        ballast, pwm = int(rng.integers(-1, 2)), 10 * int(rng.integers(-10, 11))
        sa = a.advance(0.1, ballast, pwm)
        sb = b.advance_inputs(0.1, VP.alpha1_kg_s * ballast, VP.alpha2_n * pwm)
        assert (sa.depth_m, sa.heave_m_s, sa.tank_kg) == (sb.depth_m, sb.heave_m_s, sb.tank_kg)
    assert a.state.thrust_n == VP.alpha2_n * pwm


def test_the_actuator_models_set_to_the_ideal_values_fly_as_the_ideal_plant():
    """Gains and flows stated equal to alpha2 and alpha1 take the actuator models' code path
    (no longer 'all off') and must give the same motion to rounding."""
    same = VP.with_(thrust_up_n_per_pct=VP.alpha2_n, thrust_down_n_per_pct=VP.alpha2_n,
                    ballast_inflow_kg_s=VP.alpha1_kg_s, ballast_outflow_kg_s=VP.alpha1_kg_s)
    assert not same.ideal_actuators
    rng = np.random.default_rng(5)
    a = HeavePlant(VP, PlantState(depth_m=3.0, tank_kg=0.01))
    b = HeavePlant(same, PlantState(depth_m=3.0, tank_kg=0.01))
    for _ in range(2000):
        ballast, pwm = int(rng.integers(-1, 2)), 10 * int(rng.integers(-10, 11))
        a.advance(0.1, ballast, pwm)
        b.advance(0.1, ballast, pwm)
    assert b.state.depth_m == pytest.approx(a.state.depth_m, abs=1e-9)
    assert b.state.heave_m_s == pytest.approx(a.state.heave_m_s, abs=1e-9)
    assert b.state.tank_kg == pytest.approx(a.state.tank_kg, abs=1e-12)


# --- the thrusters --------------------------------------------------------------------------------

def test_dead_band_gives_no_force_at_or_below_it_and_the_gain_times_pwm_above():
    vp = VP.with_(thruster_dead_band_pct=15.0)
    for pwm in (-15.0, -10.0, 0.0, 10.0, 15.0):
        plant = HeavePlant(vp, PlantState(depth_m=10.0))
        for _ in range(50):
            plant.advance(0.1, 0, pwm)
        assert plant.state.thrust_n == 0.0 and plant.state.heave_m_s == 0.0, pwm
    assert _terminal_speed(vp, 20.0) == pytest.approx(VP.alpha2_n * 20.0 / VP.damping_n_s_m, rel=1e-6)
    assert _terminal_speed(vp, -30.0) == pytest.approx(VP.alpha2_n * -30.0 / VP.damping_n_s_m, rel=1e-6)


def test_up_and_down_gains_differ_and_zero_means_alpha2():
    vp = VP.with_(thrust_up_n_per_pct=0.7 * VP.alpha2_n)
    up, down = _terminal_speed(vp, -50.0), _terminal_speed(vp, 50.0)
    assert up == pytest.approx(-0.7 * VP.alpha2_n * 50.0 / VP.damping_n_s_m, rel=1e-6)
    assert down == pytest.approx(VP.alpha2_n * 50.0 / VP.damping_n_s_m, rel=1e-6)
    vp = VP.with_(thrust_down_n_per_pct=0.2)
    assert _terminal_speed(vp, 40.0) == pytest.approx(0.2 * 40.0 / VP.damping_n_s_m, rel=1e-6)
    assert _terminal_speed(vp, -40.0) == pytest.approx(-VP.alpha2_n * 40.0 / VP.damping_n_s_m, rel=1e-6)


def test_a_thrust_table_replaces_gains_and_dead_band_and_is_linear_between_steps():
    table = [-0.2 * p if p < 0 else 0.3 * p for p in THRUST_TABLE_PWM_PCT]
    table[10] = 0.0
    vp = VP.with_(thrust_table_n=table, thruster_dead_band_pct=40.0, thrust_up_n_per_pct=5.0)
    assert vp.thrust_table_n == tuple(float(f) for f in table)        # stored as a tuple: the params stay hashable
    assert _terminal_speed(vp, 30.0) == pytest.approx(0.3 * 30.0 / VP.damping_n_s_m, rel=1e-6)
    assert _terminal_speed(vp, -20.0) == pytest.approx(0.2 * 20.0 / VP.damping_n_s_m, rel=1e-6)
    # between steps -70 and -60: halfway
    assert vp.thrust_n(-65.0) == pytest.approx(0.5 * (table[3] + table[4]))
    assert vp.thrust_n(150.0) == table[-1] and vp.thrust_n(-150.0) == table[0]


def test_thruster_lag_is_first_order_with_its_time_constant():
    tau = 0.3
    vp = VP.with_(thruster_lag_s=tau)
    plant = HeavePlant(vp, PlantState(depth_m=10.0))
    target = VP.alpha2_n * 60.0
    seen = []
    for _ in range(30):
        plant.advance(0.01, 0, 60)
        seen.append(plant.state.thrust_n)
    t = 0.01 * np.arange(1, 31)
    assert np.allclose(seen, target * (1.0 - np.exp(-t / tau)), rtol=1e-6)
    # and the vehicle feels the lagged force: slower off the mark than without the lag
    fast = HeavePlant(VP, PlantState(depth_m=10.0))
    for _ in range(30):
        fast.advance(0.01, 0, 60)
    assert 0.0 < plant.state.heave_m_s < fast.state.heave_m_s
    for _ in range(300):
        plant.advance(0.01, 0, 0)
    assert abs(plant.state.thrust_n) < target * math.exp(-2.9 / tau) * 1.01


# --- the ballast ----------------------------------------------------------------------------------

def _fill(vp: VehicleParams, depth_m: float, cmd: int, seconds: float, tank_kg: float = 0.1, dt: float = 0.1):
    plant = HeavePlant(vp, PlantState(depth_m=depth_m, tank_kg=tank_kg))
    for _ in range(int(round(seconds / dt))):
        plant.advance(dt, cmd, 0)
    return plant.state.tank_kg - tank_kg, plant.state.depth_m


def test_inflow_grows_and_outflow_falls_with_depth():
    vp = STILL.with_(ballast_inflow_kg_s=2e-4, inflow_gain_1_m=0.1, ballast_outflow_kg_s=1.5e-4,
                     outflow_loss_1_m=0.05)
    for z in (0.0, 4.0, 10.0):
        gained, depth = _fill(vp, z, +1, 10.0)
        assert depth == pytest.approx(z, abs=1e-3)
        assert gained == pytest.approx(2e-4 * (1 + 0.1 * z) * 10.0, rel=1e-4), z
        lost, _ = _fill(vp, z, -1, 10.0)
        assert -lost == pytest.approx(1.5e-4 * (1 - 0.05 * z) * 10.0, rel=1e-4), z
    lost, _ = _fill(vp, 25.0, -1, 10.0)             # below 1 / outflow_loss_1_m the pump moves nothing
    assert lost == 0.0


def test_flows_default_to_alpha1():
    gained, _ = _fill(STILL.with_(inflow_gain_1_m=0.1), 0.0, +1, 10.0)
    assert gained == pytest.approx(STILL.alpha1_kg_s * 10.0, rel=1e-4)
    lost, _ = _fill(STILL.with_(pump_delay_s=1e-9), 0.0, -1, 10.0)
    assert -lost == pytest.approx(STILL.alpha1_kg_s * 10.0, rel=1e-4)


def test_pump_moves_no_water_for_its_delay_after_each_change_to_eject():
    delay = 0.25                                    # not a multiple of the 0.1 s step: the step is split
    vp = STILL.with_(pump_delay_s=delay)
    plant = HeavePlant(vp, PlantState(depth_m=0.0, tank_kg=0.1))
    m0 = plant.state.tank_kg
    for _ in range(2):
        plant.advance(0.1, -1, 0)
    assert plant.state.tank_kg == m0                 # 0.2 s: still waiting
    plant.advance(0.1, -1, 0)                        # 0.3 s: 0.05 s of pumping
    assert m0 - plant.state.tank_kg == pytest.approx(vp.alpha1_kg_s * 0.05, rel=1e-4)
    m1 = plant.state.tank_kg
    plant.advance(1.0, -1, 0)                        # held at -1: the pump keeps running
    assert m1 - plant.state.tank_kg == pytest.approx(vp.alpha1_kg_s * 1.0, rel=1e-4)
    for before in (0, +1):                           # a new change to -1 waits again
        plant.advance(0.1, before, 0)
        m2 = plant.state.tank_kg
        plant.advance(0.2, -1, 0)
        assert plant.state.tank_kg == m2, before
        plant.advance(0.1, -1, 0)
        assert m2 - plant.state.tank_kg == pytest.approx(vp.alpha1_kg_s * 0.05, rel=1e-4)


def test_the_leaky_tank_leaks_while_the_pump_waits():
    vp = VP.with_(damping_n_s_m=2000.0, net_buoyancy_kg=0.01, pump_delay_s=5.0)
    plant = HeavePlant(vp, PlantState(depth_m=0.0, tank_kg=0.01))
    for _ in range(10):
        plant.advance(0.1, -1, 0)
    assert plant.state.tank_kg == pytest.approx(0.01 * math.exp(-vp.tank_leak_1_s * 1.0), rel=1e-6)


# --- bad values -----------------------------------------------------------------------------------

def test_bad_values_are_refused_by_the_dataclass():
    with pytest.raises(ValueError, match="thrust_table_n has 3 values; it needs 21"):
        VP.with_(thrust_table_n=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="thruster_lag_s = -0.1 must be >= 0"):
        VP.with_(thruster_lag_s=-0.1)


def _vehicle_file(tmp_path, **actuators):
    doc = tomllib.loads(DEFAULT_VEHICLE_FILE.read_text())
    doc["actuators"].update(actuators)
    path = tmp_path / "vehicle.toml"
    path.write_text(dump_toml(doc))
    return path


def test_the_vehicle_file_keys_reach_vehicle_params(tmp_path):
    table = [float(p) * 0.3 for p in THRUST_TABLE_PWM_PCT]
    table[3] = -21                                   # an integer is a number
    given = dict(thruster_dead_band_pct=12.0, thrust_up_n_per_pct=0.25, thrust_down_n_per_pct=0.36,
                 thrust_table_n=table, thruster_lag_s=0.3, ballast_inflow_kg_s=1.2e-4, inflow_gain_1_m=0.08,
                 ballast_outflow_kg_s=0.9e-4, outflow_loss_1_m=0.05, pump_delay_s=2.0)
    vp, _ = load_vehicle(_vehicle_file(tmp_path, **given))
    for name, value in given.items():
        want = tuple(float(v) for v in value) if name == "thrust_table_n" else value
        assert getattr(vp, name) == want, name


@pytest.mark.parametrize("key, value, problem", [
    ("thrust_table_n", [1.0] * 20, "thrust_table_n has 20 values; allowed: none, or 21"),
    ("thrust_table_n", [1.0] * 20 + ["x"], "item 20 is not"),
    ("thruster_dead_band_pct", 60.0, "above the maximum"),
    ("pump_delay_s", -1.0, "below the minimum"),
    ("outflow_loss_1_m", "steep", "wrong type"),
])
def test_a_bad_key_is_refused_with_the_file_and_the_key(tmp_path, key, value, problem):
    path = _vehicle_file(tmp_path, **{key: value})
    with pytest.raises(ConfigError) as e:
        load_vehicle(path)
    assert str(path) in str(e.value) and key in str(e.value) and problem in str(e.value)


# --- the simulated vehicle --------------------------------------------------------------------

def test_the_simulated_vehicle_builds_its_plant_with_the_files_imperfections(tmp_path):
    """sim/vehicle_cli.py's path: load_vehicle(file, with_sitl=True) -> SimVehicle(vp, sitl): its
    plant has the file's imperfections (a command inside the dead band moves nothing, one above
    it goes with the lag; the pump waits)."""
    from sim.vehicle import SimVehicle
    vp, _cp, sitl = load_vehicle(_vehicle_file(tmp_path, thruster_dead_band_pct=15.0, thruster_lag_s=0.5,
                                               pump_delay_s=3.0), with_sitl=True)
    veh = SimVehicle(vp, sitl)
    plant = veh.plant
    assert plant.vp == vp and not plant.vp.ideal_actuators
    plant.state.depth_m = z0 = 2.0
    for _ in range(100):
        plant.advance(0.01, 0, 10.0)
    assert plant.state.thrust_n == 0.0 and plant.state.depth_m == z0
    for _ in range(50):
        plant.advance(0.01, 0, 40.0)
    assert plant.state.thrust_n == pytest.approx(vp.alpha2_n * 40.0 * (1 - math.exp(-1.0)), rel=1e-4)
    plant.state.tank_kg = m0 = 0.05
    plant.advance(2.9, -1, 0.0)
    leaked = m0 * math.exp(-vp.tank_leak_1_s * 2.9)
    assert plant.state.tank_kg == pytest.approx(leaked, rel=1e-6)     # the leak only: the pump still waits
