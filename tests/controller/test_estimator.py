"""The depth estimators (controller/estimator.py).

DepthKalman, the depth-only filter of the ArduSub baseline: its gains are
the steady state of the Riccati recursion, scipy's and a 50-digit
solution's; it tracks ramps and parabolas without bias.

depth_filter = "model", the loop on depth filtered through the heave model
and the force applied: the step is the exact discretisation of the heave
model; the covariance is the Kalman filter's; with the right model it learns
an unknown steady force and takes out most of the sensor's noise; and, in
the study, it is what lets the valve rest with a noisy sensor.

A depth message slower than the loop: ArduSub streams SCALED_PRESSURE2 at
2 Hz unless asked; the daemon's loop runs at 10 Hz and holds the last sample
between messages.  ``step(..., fresh=False)`` says the sample is one already
stepped on: an estimator predicts instead of folding it in again, and the
sample that comes is folded in with the gain for the period it came after.
"""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from controller import make_controller
from controller.design import ControllerParams
from controller.estimator import DepthKalman, ModelKalman, kalman_gains
from controller.presets import preset_params
from sim.plant import HeavePlant, PlantState, VehicleParams
from sim.study_grid import Cell, simulate
from tests.support.closed_forms import CF_RATES_HZ, rel_err

TABLE1 = ControllerParams()
G = 9.81


@pytest.mark.parametrize("m_kg,beta", [(66.0, 15.8), (50.0, 5.0), (100.0, 50.0)])
def test_step_is_the_exact_discretisation_of_the_heave_model(m_kg, beta):
    kf = ModelKalman(10.0, m_kg, beta, 0.002, 1e-4)
    A = np.array([[0.0, 1.0, 0.0], [0.0, -beta / m_kg, 1.0 / m_kg], [0.0, 0.0, 0.0]])
    B = np.array([[0.0], [1.0 / m_kg], [0.0]])
    F, Gd, *_ = signal.cont2discrete((A, B, np.eye(3), np.zeros((3, 1))), 0.1, method="zoh")
    mine_F = np.array([[1.0, kf.f_zw, kf.g_z], [0.0, kf.f_ww, kf.g_w], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(mine_F, F, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose([kf.g_z, kf.g_w, 0.0], Gd[:, 0], rtol=1e-12, atol=1e-15)


def test_covariance_and_state_follow_the_kalman_recursion():
    """Forty ticks of correct/predict against the textbook matrix form (numpy); consistency check off."""
    rng = np.random.default_rng(7)
    m_kg, beta, R, walk = 66.0, 15.8, 0.002 ** 2, 1e-3
    kf = ModelKalman(10.0, m_kg, beta, 0.002, walk, force_sd_n=0.5, nis_max=0.0)
    F = np.array([[1.0, kf.f_zw, kf.g_z], [0.0, kf.f_ww, kf.g_w], [0.0, 0.0, 1.0]])
    Gv = np.array([kf.g_z, kf.g_w, 0.0])
    Q = np.diag([0.0, 0.0, walk * walk * 0.1])
    H = np.array([[1.0, 0.0, 0.0]])
    y = 5.0 + 0.01 * rng.standard_normal(40)
    u = rng.uniform(-3.0, 3.0, 40)
    x = np.array([y[0], 0.0, 0.0])
    P = np.diag([R, 0.0, 0.25])
    kf.correct(y[0])
    kf.predict(u[0])
    x = F @ x + Gv * u[0]
    P = F @ P @ F.T + Q
    for k in range(1, 40):
        K = P @ H.T / (H @ P @ H.T + R)
        x = x + K[:, 0] * (y[k] - x[0])
        P = (np.eye(3) - K @ H) @ P
        assert kf.correct(y[k]) == pytest.approx(x[0], abs=1e-12)
        kf.predict(u[k])
        x = F @ x + Gv * u[k]
        P = F @ P @ F.T + Q
        mine = np.array([[kf.p00, kf.p01, kf.p02], [kf.p01, kf.p11, kf.p12], [kf.p02, kf.p12, kf.p22]])
        np.testing.assert_allclose(mine, P, rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose([kf.z, kf.w, kf.d], x, rtol=1e-9, atol=1e-12)


def test_learns_an_unknown_force_and_takes_out_most_of_the_noise():
    """A vehicle 5 g light, pushed by a known thrust schedule, seen through 2 mm of white noise.

    The filter (right model, linear drag) learns the 49 mN it was not told
    of to within 10 %, and its depth error is under a fifth of the sensor's
    noise (0.11 when written).  With a force walk of 1e-4 N/sqrt(s) it
    corrects the model at about 0.03 Hz: below that it passes the sensor as
    it is, at 0.03-0.1 Hz (where the tank's target moved most in the study)
    it keeps under half of the noise (0.42), above 0.1 Hz under a fifth.
    """
    vp = VehicleParams(net_buoyancy_kg=0.005, quadratic_drag=False)
    plant = HeavePlant(vp, PlantState(depth_m=5.0, tank_kg=0.0))
    kf = ModelKalman(10.0, vp.mass_inertial_kg + vp.mass_added_kg, vp.damping_n_s_m, 0.002, 1e-4)
    rng = np.random.default_rng(3)
    n = 12000
    err_f, err_raw = np.zeros(n), np.zeros(n)
    for i in range(n):
        z = plant.state.depth_m
        y = z + 0.002 * rng.standard_normal()
        zf = kf.correct(y)
        err_f[i], err_raw[i] = zf - z, y - z
        pwm = 10 * int(np.sign(np.sin(2 * np.pi * i / 600.0))) if (i // 300) % 4 == 0 else 0
        kf.predict(0.343 * pwm)
        plant.advance(0.1, 0, pwm)
    true_d = -0.005 * G                       # light: an upward (negative) force
    assert kf.d == pytest.approx(true_d, rel=0.10)
    late_f, late_raw = err_f[n // 2:], err_raw[n // 2:]
    assert np.std(late_f) < np.std(late_raw) / 5.0

    def band(e, lo, hi):
        spec = np.abs(np.fft.rfft(e - e.mean())) ** 2
        f = np.fft.rfftfreq(len(e), 0.1)
        return np.sqrt(spec[(f >= lo) & (f < hi)].sum())
    assert band(late_f, 0.03, 0.1) < 0.5 * band(late_raw, 0.03, 0.1)
    assert band(late_f, 0.1, 5.0) < 0.2 * band(late_raw, 0.1, 5.0)
    assert band(late_f, 0.001, 0.01) > 0.5 * band(late_raw, 0.001, 0.01)     # slow: the sensor is believed


def test_option_is_checked_and_retune_keeps_what_the_filter_knows():
    with pytest.raises(ValueError, match="depth_filter"):
        make_controller(TABLE1.with_(depth_filter="kalman"))
    with pytest.raises(ValueError, match="depth_filter_force_walk_n"):
        make_controller(TABLE1.with_(depth_filter="model", depth_filter_force_walk_n=0.0))
    assert not TABLE1.with_(depth_filter="model").is_paper
    p = TABLE1.with_(allocation="applied", depth_filter="model")
    c = make_controller(p)
    for i in range(200):
        c.step(5.0, 5.0 + 0.001 * (i % 3))
    kf = c.parts.depth.filter
    before = (kf.z, kf.w, kf.d, kf.p22)
    c.retune(p.with_(k_pi=0.2))
    kf = c.parts.depth.filter                 # the retuned controller's own filter
    assert (kf.z, kf.w, kf.d, kf.p22) == before
    # the output's error stays the raw z_d - z, not the filtered one
    assert c.step(5.0, 5.5).error_m == pytest.approx(-0.5)


def _track_with_a_wrong_model(nis_max):
    """A 66 kg, beta 5 vehicle climbing 2 m on a thrust schedule; the filter believes 20 kg, beta 2."""
    vp = VehicleParams(mass_added_kg=35.0, damping_n_s_m=5.0)
    plant = HeavePlant(vp, PlantState(depth_m=5.0))
    kf = ModelKalman(10.0, 20.0, 2.0, 0.002, 1e-4, nis_max=nis_max)
    rng = np.random.default_rng(11)
    err, nis = [], []
    for i in range(1500):
        z = plant.state.depth_m
        zf = kf.correct(z + 0.002 * rng.standard_normal())
        err.append(abs(zf - z))
        nis.append(kf.nis)
        u = -3.43 if (i // 50) % 3 == 0 else 0.0
        kf.predict(u)
        plant.advance_inputs(0.1, 0.0, u)
    return np.array(err), np.array(nis)


def test_an_inconsistent_model_lets_the_unknown_force_move():
    """The consistency check (normalised innovation squared over 5 s above 4) doubles the unknown
    force's variance while the model does not explain the depth: the filtered depth then stays
    4 mm from the truth on average (when written) where, with the check off, the wrong model is
    believed and the estimate is 0.32 m off.  With the right model the check stays quiet (NIS
    near 1).
    """
    err_on, nis_on = _track_with_a_wrong_model(4.0)
    err_off, _ = _track_with_a_wrong_model(0.0)
    assert np.max(nis_on) > 4.0
    assert np.mean(err_on) < 0.5 * np.mean(err_off)
    vp = VehicleParams(quadratic_drag=False)
    plant = HeavePlant(vp, PlantState(depth_m=5.0))
    kf = ModelKalman(10.0, 66.0, 15.8, 0.002, 1e-4)
    rng = np.random.default_rng(2)
    late = []
    for i in range(6000):
        kf.correct(plant.state.depth_m + 0.002 * rng.standard_normal())
        u = 3.43 if i % 300 < 10 else 0.0
        kf.predict(u)
        plant.advance_inputs(0.1, 0.0, u)
        if i > 600:
            late.append(kf.nis)
    assert 0.5 < np.mean(late) < 2.0 and np.max(late) < 4.0


@pytest.mark.parametrize("tank", ["integrating", "leaky"])
def test_the_valve_rests_with_a_noisy_sensor(tank):
    """The study's noisy, delayed sensor (2 mm, 0.2 s) on the default vehicle, 5 g light, from the surface.

    matched: the vehicle settles but the sensor's noise, inside the loop's
    bandwidth, keeps the valve working (at rest 11-14 % of the steady window
    in the 2026-12-14 grid).  filtered: the valve rests at least half the
    time, the thrusters rest, and the depth still settles within 2 cm.
    """
    cell = Cell("trim", 66.0, 15.8, tank, 0.005, 0.005, 0.002, 0.2)
    matched, _ = simulate("matched", cell)
    filtered, _ = simulate("filtered", cell)
    assert matched["steady_valve_rest_fraction"] < 0.3
    assert filtered["steady_valve_rest_fraction"] >= 0.5
    assert filtered["settle_time_s"] is not None and filtered["settle_time_s"] < 600
    assert filtered["steady_mean_abs_thrust_n"] <= 0.005
    assert abs(filtered["tank_error_kg"]) < 0.0005


# --- depth_delay_s: a sensor that reports late ----------------------------------------------

def test_ahead_is_the_predict_step_repeated_on_a_copy():
    kf = ModelKalman(10.0, 66.0, 15.8, 0.002, 1e-4)
    kf.correct(5.0)
    kf.predict(-3.0)
    kf.correct(4.999)
    kf.d = 0.05
    z, w = kf.ahead([-3.43, 0.0, 1.2])
    before = (kf.z, kf.w, kf.d, kf.p00)
    twin = ModelKalman(10.0, 66.0, 15.8, 0.002, 1e-4)
    twin.carry_state(kf)
    for f in (-3.43, 0.0, 1.2):
        twin.predict(f)
    assert (z, w) == pytest.approx((twin.z, twin.w), abs=1e-15)
    assert (kf.z, kf.w, kf.d, kf.p00) == before                  # the estimate itself is not moved
    assert kf.ahead([]) == (kf.z, kf.w)


def _climb_with_delay(delay_told_s, true_delay_s=0.2, seconds=200.0):
    """The default vehicle climbing at 0.04 m/s under the `preview` keys, its depth sensor
    true_delay_s late (no noise): per tick, the true depth and the depth the loop ran on."""
    from controller.presets import PRESETS, preset_keys
    keys = preset_keys("preview", "integrating", delay_told_s)
    ctrl = make_controller(TABLE1.with_(**keys))
    plant = HeavePlant(VehicleParams(), PlantState(depth_m=5.0))
    lag = int(round(true_delay_s * 10))
    past = [5.0] * (lag + 1)
    prof = lambda t: 5.0 if t < 20.0 else max(1.0, 5.0 - 0.04 * (t - 20.0))    # noqa: E731
    true_z, loop_z = [], []
    for i in range(int(seconds * 10)):
        past[i % (lag + 1)] = plant.state.depth_m
        zm = past[(i + 1) % (lag + 1)] if i >= lag else 5.0
        t = i * 0.1
        r_before = ctrl.parts.reference.r2
        out = ctrl.step(prof(t), zm, prof(t + ctrl.preview_s))
        true_z.append(plant.state.depth_m)
        loop_z.append(r_before - ctrl._last_e)              # the loop's depth: the PI's e = r - z
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
    assert "X" not in PRESETS
    return np.array(true_z), np.array(loop_z), ctrl


def test_a_late_sensor_told_to_the_filter_gives_the_loop_todays_depth():
    """0.2 s late on a 0.04 m/s climb is 8 mm behind.  Told the delay, the model filter runs two ticks
    behind and predicts to now: the loop's depth is within 0.5 mm of the true one along the climb
    (0.07 mm measured; 8.3 mm behind without it), and the identifier, pairing each depth with the
    force of its own time, finds the vehicle's 66 kg within 5 % (66.0; without, 69.0: M + beta tau)."""
    z, zl, ctrl = _climb_with_delay(0.2)
    climb = slice(400, 1100)                                   # 40-110 s: on the ramp
    assert np.max(np.abs(zl[climb] - z[climb])) < 0.0005
    z0, zl0, ctrl0 = _climb_with_delay(0.0)
    assert np.median(zl0[climb] - z0[climb]) > 0.006           # the loop sees the vehicle 8 mm deeper
    assert ctrl.state()["model_mass_kg"] == pytest.approx(66.0, rel=0.05)
    assert ctrl0.state()["model_mass_kg"] > ctrl.state()["model_mass_kg"]


def _fly(name: str, tell: bool, hold: int = 5, noise_m: float = 0.005, seed: int = 1) -> float:
    """RMS depth error of a paper-profile flight with one sample every `hold` ticks."""
    cell = Cell("profile", 100.0, 15.8, "integrating", 0.0, 0.0, noise_m)
    ctrl = make_controller(preset_params(name, cell.tank_model, cell.initial_tank_kg))
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=cell.initial_depth_m, tank_kg=cell.initial_tank_kg))
    rng = random.Random(seed)
    se, n, z = 0.0, 0, 0.0
    for i in range(int(cell.duration_s * 10)):
        fresh = i % hold == 0
        if fresh:
            z = plant.state.depth_m + rng.gauss(0.0, noise_m)
        zd = cell.setpoint(i * 0.1)
        out = ctrl.step(zd, z, None, fresh or not tell)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
        if i >= 100:
            se += (zd - plant.state.depth_m) ** 2
            n += 1
    return math.sqrt(se / n)


@pytest.mark.parametrize("name", ["ardusub", "matched", "filtered", "preview"])
def test_telling_the_controller_which_samples_are_new_is_no_worse_at_2_hz(name):
    told, untold = _fly(name, True), _fly(name, False)
    assert told <= untold * 1.02, (told, untold)
    assert told < 0.2, told


def test_the_ardusub_cascade_fed_held_samples_as_new_is_far_worse():
    # Its velocity estimate collapses to zero on every held sample and jumps on the next.
    assert _fly("ardusub", True) * 3 < _fly("ardusub", False)


def test_a_held_sample_only_predicts_and_the_next_takes_the_gain_for_its_period():
    k = DepthKalman(10.0, 0.002, 0.5)
    k.update(1.0)
    for _ in range(3):
        k.update(1.0)                                 # settle on a still vehicle
    k.w = 0.2                                         # now say it moves down at 0.2 m/s
    z0 = k.z
    for _ in range(4):
        k.update(1.0, fresh=False)                   # the same sample, held: prediction only
    assert k.w == 0.2 and k.z == pytest.approx(z0 + 4 * 0.1 * 0.2)
    assert k.ticks_since_sample == 4
    pred_z = k.z + 0.1 * k.w + k.T2 * k.a
    k.update(1.1)
    kz = kalman_gains(2.0, 0.002, 0.5)[1][0]          # five ticks at 10 Hz: the 2 Hz gain
    assert k.z == pytest.approx(pred_z + kz * (1.1 - pred_z), rel=1e-12)
    assert k.ticks_since_sample == 0
    assert kz > kalman_gains(10.0, 0.002, 0.5)[1][0]  # rarer samples are trusted more each


# --- the Kalman gains against scipy ------------------------------------------------------------
#
# The depth-only Kalman filter (controller/estimator.py): F and Q of the white-jerk model are
# closed form; the Riccati equation is solved by doubling in plain floats.

def _scipy_kalman(rate_hz, noise_m, jerk):
    """The gains as scipy gives them: cont2discrete (ZOH) and solve_discrete_are."""
    from scipy import linalg
    T = 1.0 / rate_hz
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    F = signal.cont2discrete((A, np.array([[0.0], [0.0], [1.0]]), np.eye(3), np.zeros((3, 1))), T, method="zoh")[0]
    Q = jerk * jerk * np.array([[T ** 5 / 20, T ** 4 / 8, T ** 3 / 6], [T ** 4 / 8, T ** 3 / 3, T ** 2 / 2],
                                [T ** 3 / 6, T ** 2 / 2, T]])
    H, R = np.array([[1.0, 0.0, 0.0]]), np.array([[noise_m * noise_m]])
    P = linalg.solve_discrete_are(F.T, H.T, Q, R)
    return F, (P @ H.T / (H @ P @ H.T + R))[:, 0]


def _exact_kalman(rate_hz, noise_m, jerk, digits=50, tol=1e-30):
    """The steady-state gain in 50-digit decimals: the plain Riccati recursion run until it stops moving
    (a different algorithm from the doubling, so an independent reference)."""
    from decimal import Decimal as D
    from decimal import localcontext
    with localcontext() as ctx:
        ctx.prec = digits
        T, q, r = D(1) / D(rate_hz), D(jerk) ** 2, D(noise_m) ** 2
        F = [[D(1), T, T * T / 2], [D(0), D(1), T], [D(0), D(0), D(1)]]
        Q = [[q * T ** 5 / 20, q * T ** 4 / 8, q * T ** 3 / 6], [q * T ** 4 / 8, q * T ** 3 / 3, q * T ** 2 / 2],
             [q * T ** 3 / 6, q * T ** 2 / 2, q * T]]
        P = [row[:] for row in Q]
        k = [D(0)] * 3
        for _ in range(200_000):
            s = P[0][0] + r
            k_new = [P[i][0] / s for i in range(3)]
            if max(abs(k_new[i] - k[i]) / abs(k_new[i]) for i in range(3)) < tol:
                break
            k = k_new
            Pp = [[P[i][j] - k[i] * P[0][j] for j in range(3)] for i in range(3)]    # (I - K H) P
            FP = [[sum(F[i][m] * Pp[m][j] for m in range(3)) for j in range(3)] for i in range(3)]
            P = [[sum(FP[i][m] * F[j][m] for m in range(3)) + Q[i][j] for j in range(3)] for i in range(3)]
        return [float(x) for x in k_new]


KF_NOISE_M = (0.0005, 0.002, 0.01)       # around the default 2 mm (a Bar30)
KF_JERK = (0.1, 0.5, 2.5)                # around the default 0.5 m/s^3/sqrt(Hz)


@pytest.mark.parametrize("fs", CF_RATES_HZ)
def test_kalman_gains_are_scipys(fs):
    """F and the gains against scipy to 1e-12.  Where they differ by more, scipy's Schur solver is the
    one that lost digits on this badly scaled equation: the doubling must be within 1e-13 of a 50-digit
    solution, and nearer to it than scipy."""
    from controller.estimator import kalman_gains
    for noise in KF_NOISE_M:
        for jerk in KF_JERK:
            (T, T2), k = kalman_gains(fs, noise, jerk)
            F, k_ref = _scipy_kalman(fs, noise, jerk)
            assert abs(T - F[0, 1]) <= 1e-12 * F[0, 1] and abs(T2 - F[0, 2]) <= 1e-12 * F[0, 2]
            err = rel_err(k, k_ref)
            if err > 1e-12:
                exact = _exact_kalman(fs, noise, jerk)
                mine, scipys = rel_err(k, exact), rel_err(k_ref, exact)
                assert mine <= 1e-13 and mine < scipys, (fs, noise, jerk, err, mine, scipys)


@settings(max_examples=40, deadline=None)
@given(rate=st.floats(1.0, 1000.0), noise=st.floats(1e-6, 10.0), jerk=st.floats(1e-6, 1e3))
def test_kalman_gains_solve_the_riccati_equation_over_the_config_ranges(rate, noise, jerk):
    """Anywhere the config allows: the gain is the fixed point of one Riccati step (to rounding),
    and the filter is stable (poles of F - K H F inside the unit circle)."""
    from controller.estimator import kalman_gains
    (T, T2), k = kalman_gains(rate, noise, jerk)
    F = np.array([[1.0, T, T2], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    Q = jerk * jerk * np.array([[T ** 5 / 20, T ** 4 / 8, T ** 3 / 6], [T ** 4 / 8, T ** 3 / 3, T ** 2 / 2],
                                [T ** 3 / 6, T ** 2 / 2, T]])
    H, R = np.array([[1.0, 0.0, 0.0]]), noise * noise
    # P from K: the a posteriori covariance is (I - K H) P; one step of the recursion must give P back
    K = np.array(k)[:, None]
    # P solves P = F (I - K H) P F' + Q for this fixed K: a linear (Stein) equation in P's 9 entries
    Acl = F @ (np.eye(3) - K @ H)
    M = np.eye(9) - np.kron(Acl, F)
    P = np.linalg.solve(M, Q.reshape(9)).reshape(3, 3)
    k_again = (P @ H.T / (H @ P @ H.T + R))[:, 0]
    assert np.allclose(k_again, k, rtol=1e-8, atol=0)
    assert np.all(np.abs(np.linalg.eigvals(F - K @ H @ F)) < 1.0)


# --- the estimator ---------------------------------------------------------------------------

def test_kalman_gain_is_the_steady_state_of_the_riccati_recursion():
    (T, T2), k = kalman_gains(10.0, 0.002, 0.5)
    F = np.array([[1, T, T2], [0, 1, T], [0, 0, 1]])
    q = 0.25
    Q = q * np.array([[T**5 / 20, T**4 / 8, T**3 / 6], [T**4 / 8, T**3 / 3, T**2 / 2], [T**3 / 6, T**2 / 2, T]])
    H, R = np.array([[1.0, 0, 0]]), 0.002 ** 2
    Pm = np.eye(3)
    for _ in range(5000):                                            # time-varying filter, run to convergence
        K = Pm @ H.T / (H @ Pm @ H.T + R)
        Pp = (np.eye(3) - K @ H) @ Pm
        Pm = F @ Pp @ F.T + Q
    assert np.allclose(K[:, 0], k, rtol=1e-6)


def test_kalman_tracks_ramps_and_parabolas_without_bias():
    """Constant velocity and constant acceleration are in the model: tracked with no steady error."""
    est = DepthKalman(10.0, 0.002, 0.5)
    for i in range(600):
        est.update(5.0 - 0.04 * i * 0.1)
    assert est.w == pytest.approx(-0.04, abs=1e-9) and abs(est.a) < 1e-9
    est.reset()
    for i in range(600):
        t = i * 0.1
        est.update(1.0 + 0.5 * 0.02 * t * t)
    assert est.w == pytest.approx(0.02 * 59.9, rel=1e-6) and est.a == pytest.approx(0.02, rel=1e-6)
