"""The ArduSub-style baseline (controller.ardusub).

What is checked is what the module documents: ArduPilot's sqrt limiter
and low-pass arithmetic, the acceleration integrator's clamp (IMAX raised
to hover throttle x 1000 = 500) and its freeze while the motors are at a
limit, the throttle-to-force mapping and the surface limit on upward
thrust, the common controller interface, and that it holds depth on the
default vehicle.  Its depth-only Kalman filter (controller.estimator) is
checked in test_estimator.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import ControlOutput, make_controller
from controller.ardusub import ArduSubDepthController, lowpass_alpha, sqrt_controller
from controller.design import ControllerParams
from sim.plant import HeavePlant, PlantState, VehicleParams
from sim.study_grid import Cell, simulate

ASUB = ControllerParams(law="ardusub")
P, A = 3.0, 100.0                       # PSC_POSZ_P, PILOT_ACCEL_Z (cm/s^2)


# --- ArduPilot arithmetic ---------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.floats(-5000.0, 5000.0))
def test_sqrt_controller_is_linear_then_square_root(e_cm):
    out = sqrt_controller(e_cm, P, A, 0.0)
    lin = A / P ** 2                                     # 11.1 cm: the linear region
    if abs(e_cm) <= lin:
        assert out == pytest.approx(P * e_cm)
    else:
        assert out == pytest.approx(math.copysign(math.sqrt(2 * A * (abs(e_cm) - lin / 2)), e_cm))
    # the output's slope never exceeds P, so |out| <= P |e|, and it is odd
    assert abs(out) <= P * abs(e_cm) + 1e-9
    assert sqrt_controller(-e_cm, P, A, 0.0) == pytest.approx(-out)


def test_sqrt_controller_is_continuous_and_never_overshoots_in_one_step():
    lin = A / P ** 2
    for x in (lin - 1e-9, lin + 1e-9):
        assert sqrt_controller(x, P, A, 0.0) == pytest.approx(P * lin, rel=1e-6)
    # with dt the rate is clamped to |e|/dt: one step cannot carry the error past zero
    for e in (0.01, 0.1, 5.0, 500.0):
        for dt in (0.0025, 0.1, 1.0):
            assert abs(sqrt_controller(e, P, A, dt)) <= e / dt + 1e-12
    assert sqrt_controller(0.2, P, A, 1.0) == pytest.approx(0.2)     # P e = 0.6 > e/dt = 0.2


def test_lowpass_alpha_is_ardupilots():
    assert lowpass_alpha(0.1, 0.0) == 1.0                           # cutoff 0: no filter
    dt, f = 0.0025, 20.0
    assert lowpass_alpha(dt, f) == pytest.approx(dt / (dt + 1.0 / (2 * math.pi * f)))
    assert 0.0 < lowpass_alpha(0.1, 2.0) < lowpass_alpha(0.1, 5.0) < lowpass_alpha(0.1, 20.0) < 1.0


# --- the integrator clamp and freeze -------------------------------------------------------

def test_imax_is_raised_to_overpower_hover_throttle():
    assert ArduSubDepthController(ASUB)._acc_imax == 500.0           # PSC_ACCZ_IMAX 100 -> 500
    assert ArduSubDepthController(ASUB.with_(ardusub_acc_imax=800.0))._acc_imax == 800.0


def test_acceleration_integrator_is_clamped_and_only_shrinks_while_limited():
    """A vehicle held 3 m too deep (the depth never changes): the cascade asks for full upward thrust.

    With P = 0 the integrator alone drives the throttle, thr = 0.5 + I/1000,
    so it reaches the throttle limit at I = 500: that is why ArduSub raises
    IMAX to hover x 1000 (the clamp and the limit then coincide).  With
    IMAX 800 the freeze is what stops it: from the tick after the motors
    reach their limit it must not grow (error of the integrator's sign),
    and it ends below the clamp.  With the default IMAX (100 -> 500) it
    never leaves +-500.
    """
    for keys, imax in ((dict(ardusub_acc_p=0.0, ardusub_acc_imax=800.0), 800.0), (dict(ardusub_acc_p=0.0), 500.0)):
        c = ArduSubDepthController(ASUB.with_(**keys))
        assert c._acc_imax == imax
        prev_i, prev_limited = 0.0, False
        grew_while_limited = 0
        for _ in range(3000):
            c.step(2.0, 5.0)
            s = c.state()
            i = s["accel_integrator"]
            assert abs(i) <= imax + 1e-9
            if prev_limited and abs(i) > abs(prev_i) + 1e-12 and i * s["accel_error_cm_s2"] > 0:
                grew_while_limited += 1
            prev_i, prev_limited = i, s["limit_lower"] or s["limit_upper"]
        assert grew_while_limited == 0
        assert prev_limited
        # frozen just past the limit (one tick's increment, ki e dt, and the 2 Hz filter's lag)
        assert 500.0 <= abs(prev_i) <= min(imax, 600.0)


# --- mapping, signs, surface ------------------------------------------------------------------

def test_too_deep_means_upward_thrust_and_the_full_range_is_the_thrusters_authority():
    c = ArduSubDepthController(ASUB)
    outs = [c.step(1.0, 5.0) for _ in range(100)]                    # 4 m too deep, nothing moves
    assert all(o.u2_n <= 0.0 and o.pwm_cmd <= 0 for o in outs)       # force positive down: up is negative
    assert outs[-1].pwm_cmd == -100 and outs[-1].u2_n == pytest.approx(-34.3)
    assert all(o.ballast_cmd == 0 and o.u1_kg_s == 0.0 for o in outs)
    c = ArduSubDepthController(ASUB)
    outs = [c.step(9.0, 5.0) for _ in range(100)]                    # too shallow: down
    assert outs[-1].pwm_cmd == 100


@pytest.mark.parametrize("depth_m", [0.0, 0.2, 0.5])
def test_upward_thrust_is_limited_near_the_surface(depth_m):
    c = ArduSubDepthController(ASUB)
    up_max = 0.1 + 0.9 * depth_m                                     # SURFACE_MAX_THR + 0.9 depth / 1 m
    for _ in range(200):
        out = c.step(-3.0, depth_m)                                  # wants to go far up
        assert -out.u2_n <= up_max * 34.3 + 1e-9
    assert out.saturated and c.state()["limit_upper"]


# --- interface -------------------------------------------------------------------------------

def test_factory_state_reset_retune_nan():
    c = make_controller(ASUB)
    assert isinstance(c, ArduSubDepthController)
    seq = [(5.0, 5.0 + 0.01 * math.sin(0.1 * i)) for i in range(300)]
    first = [c.step(*x) for x in seq]
    assert all(isinstance(o, ControlOutput) for o in first)
    c.reset()
    assert [c.step(*x) for x in seq] == first                        # reset: as new
    st_before = c.state()
    assert {"law", "throttle", "accel_integrator", "rate_hz", "force_limit_n"} <= set(st_before)
    c.retune(ASUB.with_(ardusub_vel_p=4.0))                          # live: integrators carry on
    assert c.state()["accel_integrator"] == st_before["accel_integrator"]
    assert c.params.ardusub_vel_p == 4.0
    with pytest.raises(ValueError):
        c.retune(ControllerParams())                                 # the law cannot change live
    with pytest.raises(ValueError):
        c.retune(ASUB.with_(rate_hz=20.0))
    out = c.step(5.0, math.nan)
    assert (out.pwm_cmd, out.ballast_cmd, out.u_c_n, out.saturated) == (0, 0, 0.0, True)


# --- it holds depth ------------------------------------------------------------------------------

def test_holds_depth_after_a_step_on_the_default_vehicle():
    """From 4 m to a 5 m setpoint on the default (neutral) vehicle: there within 60 s and stays.

    The bound is quantisation: the smallest thrust action is one 10 % PWM
    step for one tick, 0.343 N s, which moves the vehicle J/beta = 2.2 cm
    when it has coasted out; a hold within about two of those (5 cm) is
    what a quantised thruster can do.  The 1 m step itself is done by the
    sqrt limiter and the velocity loop, so 60 s is generous (ArduSub's
    position gain gives a ~1 s time constant once near the target).
    """
    c = ArduSubDepthController(ASUB)
    plant = HeavePlant(VehicleParams(), PlantState(depth_m=4.0))
    err = []
    for i in range(3000):
        out = c.step(5.0, plant.state.depth_m)
        err.append(5.0 - plant.state.depth_m)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
    err = np.abs(np.asarray(err))
    assert err[0] == pytest.approx(1.0)
    assert err[600:].max() < 0.05


def test_holds_the_paper_trim_offset_with_its_integrator():
    """5 g light (0.049 N up) from the surface: the acceleration integrator holds it; within 5 cm late."""
    f, _ = simulate("ardusub", Cell("trim", 66.0, 15.8, "leaky", 0.005, 0.005))
    assert f["late_max_abs_error_m"] < 0.05 and f["late_mean_abs_error_m"] < 0.01
    assert f["steady_valve_rest_fraction"] == 1.0                   # it never touches the ballast
    # it must push down 0.049 N on average: at least that mean |thrust|
    assert f["steady_mean_abs_thrust_n"] >= 0.005 * 9.81 * 0.9
