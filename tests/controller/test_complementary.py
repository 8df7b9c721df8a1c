"""The discrete complementary controller (controller.complementary).

Frequency-response checks of the unsaturated loop are in test_design.py;
here: anti-windup, reset, state, thrusters-only allocation, retune, NaN.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from controller.complementary import ComplementaryController, ControlOutput
from controller.design import ControllerParams
from sim.plant import HeavePlant, PlantState, VehicleParams

TABLE1 = ControllerParams()


def _errors(n: int, scale: float = 1.0, seed: int = 7) -> list[float]:
    """A busy error sequence: a random walk plus noise, in metres."""
    rng = np.random.default_rng(seed)
    return list(scale * (np.cumsum(0.05 * rng.standard_normal(n)) + 0.2 * rng.standard_normal(n)))


def _run(c: ComplementaryController, errors) -> list[ControlOutput]:
    return [c.step(e, 0.0) for e in errors]


def _same(a: list[ControlOutput], b: list[ControlOutput], rtol: float = 0.0) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.ballast_cmd, x.pwm_cmd, x.saturated) == (y.ballast_cmd, y.pwm_cmd, y.saturated)
        for f in ("error_m", "u_c_n", "u1_kg_s", "u2_n"):
            assert getattr(x, f) == pytest.approx(getattr(y, f), rel=rtol, abs=1e-15 if rtol else 0.0)


# --- anti-windup (Fig. 5) --------------------------------------------------------

class NaivePI:
    """Tustin PI K (tau_pi s + 1)/s with an output clamp and no anti-windup."""

    def __init__(self, p: ControllerParams, limit: float):
        self.kp, self.ki, self.T, self.lim = p.k_pi * p.tau_pi_s, p.k_pi, 1.0 / p.rate_hz, limit
        self.i = 0.0
        self.e = 0.0

    def __call__(self, e: float) -> float:
        self.i += self.ki * self.T / 2.0 * (e + self.e)
        self.e = e
        return max(-self.lim, min(self.lim, self.kp * e + self.i))


def _closed_loop_step(pi, z0: float, zd: float, seconds: float = 600.0) -> np.ndarray:
    """Neutral heave plant, PI force applied directly (unquantised) as thrust."""
    plant = HeavePlant(VehicleParams(), PlantState(depth_m=z0))
    depth = np.empty(int(seconds * 10))
    for i in range(len(depth)):
        u = pi(zd - plant.state.depth_m)
        plant.advance_inputs(0.1, 0.0, u)
        depth[i] = plant.state.depth_m
    return depth


@pytest.mark.parametrize("limit_n", [1.0, 2.0, 5.0])
def test_fig5_anti_windup_recovers_without_the_naive_overshoot(limit_n):
    """A 5 m step (surface to 5 m) with a force limit of a few newtons saturates for tens of s.

    The naive PI's integrator keeps integrating K e while the output is
    clamped (K = 0.12 N/(m s), ~5 m for ~30-80 s: ~10-20 N stored), so it
    overshoots by metres (measured 2.1-3.8 m).  The Fig. 5 PI's state is a
    first-order lag of sat(v) (B(s) = 0.3/(s + 0.3)), bounded while
    saturated: it leaves saturation as soon as A e falls and does not
    overshoot (measured < 1e-8 m).  Asserted: the naive overshoot is at
    least 1 m (20 % of the step: it really winds up) and the Fig. 5 one is
    below a tenth of it and below 5 % of the step, a factor-10 margin on
    what is measured to be a factor > 1e8.
    """
    p = TABLE1.with_(allocation="thrusters-only", force_limit_n=limit_n)
    ctrl = ComplementaryController(p)
    fig5 = _closed_loop_step(lambda e: ctrl.step(e, 0.0).u2_n, 0.0, 5.0)
    naive = _closed_loop_step(NaivePI(p, limit_n), 0.0, 5.0)
    os_fig5 = fig5.max() - 5.0
    os_naive = naive.max() - 5.0
    assert os_naive > 1.0
    assert os_fig5 < 0.1 * os_naive
    assert os_fig5 < 0.25
    # both settle at the setpoint eventually (integral action survives anti-windup)
    assert abs(fig5[-1] - 5.0) < 1e-3 and abs(naive[-1] - 5.0) < 0.5


def test_fig5_equals_the_naive_pi_while_unsaturated():
    """Without saturation both are the same Tustin PI (so the comparison above is fair)."""
    p = TABLE1.with_(allocation="thrusters-only", force_limit_n=1e4)
    ctrl = ComplementaryController(p)
    naive = NaivePI(p, 1e4)
    for e in _errors(2000, 0.1):
        assert ctrl.step(e, 0.0).u_c_n == pytest.approx(naive(e), rel=1e-9, abs=1e-12)


def test_saturation_flag_limit_and_unwinding():
    """Saturate for 60 s at e = +10 m, then a small opposite error of -0.1 m.

    The naive integrator holds K e t = 0.12 * 10 * 60 = 72 N and needs
    ~6000 s at 0.1 m to unwind: it stays at +2 N.  The Fig. 5 state is
    bounded (A and B share the pole 0.3 1/s, a 3.3 s memory), so the
    command must reverse within 10 s (three time constants; measured: on
    the first tick).
    """
    p = TABLE1.with_(force_limit_n=2.0)
    c, naive = ComplementaryController(p), NaivePI(p, 2.0)
    for _ in range(600):
        out = c.step(10.0, 0.0)
        assert out.saturated and out.u_c_n == 2.0
        assert naive(10.0) == 2.0
    fig5 = [c.step(-0.1, 0.0).u_c_n for _ in range(100)]
    naive_out = [naive(-0.1) for _ in range(100)]
    assert all(u == 2.0 for u in naive_out)
    assert fig5[-1] == -2.0 and min(fig5) < 0.0
    assert all(abs(u) <= 2.0 for u in fig5)


# --- reset and state ---------------------------------------------------------------

def test_reset_zeroes_state_and_matches_a_fresh_controller():
    c = ComplementaryController()
    _run(c, _errors(500))
    st = c.state()
    assert st["a_state"] != 0.0 and any(x != 0.0 for x in st["p2_states"])
    c.reset()
    st = c.state()
    for k in ("a_state", "b_state", "last_error_m", "last_u_c_n"):
        assert st[k] == 0.0
    assert st["p1_states"] == [0.0, 0.0] and st["p2_states"] == [0.0, 0.0]
    later = _errors(300, seed=11)
    _same(_run(c, later), _run(ComplementaryController(), later))


def test_state_is_inspectable():
    c = ComplementaryController()
    st = c.state()
    assert set(st) >= {"a_state", "b_state", "p1_states", "p2_states", "last_error_m", "last_u_c_n",
                       "force_limit_n", "rate_hz", "allocation"}
    assert st["rate_hz"] == 10.0 and st["allocation"] == "complementary"
    assert st["force_limit_n"] == pytest.approx(TABLE1.effective_force_limit_n)
    assert len(st["p1_states"]) == 2 and len(st["p2_states"]) == 2
    out = c.step(5.5, 5.0)
    st = c.state()
    assert st["last_error_m"] == 0.5 and st["last_u_c_n"] == out.u_c_n
    assert all(isinstance(v, float) for v in (st["a_state"], st["b_state"], *st["p1_states"]))
    # a copy, not a view
    st["p1_states"][0] = 123.0
    assert c.state()["p1_states"][0] != 123.0
    t = ComplementaryController(TABLE1.with_(allocation="thrusters-only")).state()
    assert len(t["p1_states"]) == 1 and len(t["p2_states"]) == 1 and t["allocation"] == "thrusters-only"


def test_first_output_is_proportional_and_quantised():
    c = ComplementaryController()
    out = c.step(6.0, 5.0)
    # first tick of the Tustin PI: (K tau_pi + K T/2) e
    assert out.u_c_n == pytest.approx(0.1201 * 30.0 + 0.1201 * 0.05, rel=1e-12)
    assert out.error_m == 1.0 and not out.saturated
    assert out.pwm_cmd in range(-100, 101, 10) and out.ballast_cmd in (-1, 0, 1)


# --- thrusters-only ---------------------------------------------------------------

def test_thrusters_only_never_uses_the_ballast():
    c = ComplementaryController(TABLE1.with_(allocation="thrusters-only"))
    errs = _errors(3000, 5.0) + [1e6, -1e6, 0.0, 50.0]
    for e in errs:
        out = c.step(e, 0.0)
        assert out.u1_kg_s == 0.0 and out.ballast_cmd == 0
        assert out.u2_n == out.u_c_n                     # P2 = 1
        assert abs(out.u_c_n) <= 34.3 + 1e-12            # thrusters' authority only


# --- retune ----------------------------------------------------------------------

def test_retune_with_the_same_parameters_changes_nothing():
    a = ComplementaryController()
    _run(a, _errors(400))
    b = copy.deepcopy(a)
    b.retune(TABLE1)
    later = _errors(400, seed=3)
    # rtol 1e-12: re-seating is s - b0 x + b0 x in floats, an ulp at most
    _same(_run(a, later), _run(b, later), rtol=1e-12)


def test_retune_new_gains_is_bumpless_and_takes_effect():
    a = ComplementaryController()
    _run(a, _errors(400))
    e_last = a.state()["last_error_m"]
    uc_last = a.state()["last_u_c_n"]
    b = copy.deepcopy(a)
    new = TABLE1.with_(k_pi=0.2402, tau_pi_s=15.0)
    b.retune(new)
    assert b.params == new
    old_next = a.step(e_last, 0.0)
    new_next = b.step(e_last, 0.0)
    # B(s) is unchanged (same pole), so the next command is exactly the
    # one the old controller would have given for the same error.
    assert new_next.u_c_n == pytest.approx(old_next.u_c_n, rel=1e-12)
    assert new_next.u1_kg_s == pytest.approx(old_next.u1_kg_s, rel=1e-9)
    assert new_next.u2_n == pytest.approx(old_next.u2_n, rel=1e-9)
    # Reference for "no bump": a controller built fresh with the new gains
    # and fed the same error would jump to K_new tau_new e at once.
    assert abs(new_next.u_c_n - uc_last) < 0.1 * abs(ComplementaryController(new).step(e_last, 0.0).u_c_n
                                                     - uc_last)
    # The new integral gain is in charge afterwards: at a constant error
    # the unsaturated Tustin PI rises by K e T per tick.
    outs = [b.step(0.1, 0.0) for _ in range(50)]
    assert outs[-1].u_c_n - outs[-2].u_c_n == pytest.approx(0.2402 * 0.1 * 0.1, rel=1e-9)


def test_retune_new_aw_pole_is_bumpless():
    a = ComplementaryController()
    _run(a, _errors(400))
    e_last, uc_last = a.state()["last_error_m"], a.state()["last_u_c_n"]
    b = copy.deepcopy(a)
    b.retune(TABLE1.with_(aw_pole_1_s=0.6, k_pi=0.15))
    d_old = a.step(e_last, 0.0).u_c_n - uc_last
    d_new = b.step(e_last, 0.0).u_c_n - uc_last
    # With B's feedthrough b0 changed the next increment is scaled by
    # (1 - b0_old)/(1 - b0_new) = 1.015 at 10 Hz: still a one-tick increment.
    assert abs(d_new) <= 1.05 * abs(d_old) + 1e-12


@pytest.mark.parametrize("bad", [
    TABLE1.with_(rate_hz=20.0),              # valid design, but the rate cannot change live
    TABLE1.with_(rate_hz=5000.0),            # refused by make_discrete
    TABLE1.with_(allocation="ballast-only"), # refused by design
])
def test_refused_retune_leaves_the_controller_untouched(bad):
    a = ComplementaryController()
    _run(a, _errors(300))
    b = copy.deepcopy(a)
    before = b.state()
    with pytest.raises(ValueError):
        b.retune(bad)
    assert b.state() == before and b.params == TABLE1
    later = _errors(200, seed=5)
    _same(_run(a, later), _run(b, later))


def test_retune_thrusters_only_to_complementary_is_applied_or_refused_cleanly():
    c = ComplementaryController(TABLE1.with_(allocation="thrusters-only"))
    _run(c, _errors(200))
    before = c.state()
    try:
        c.retune(TABLE1)
    except ValueError:
        assert c.state() == before                       # refused: untouched
    except IndexError:
        assert c.state() == before, "IndexError and the controller was modified"
        raise
    else:
        assert c.params.allocation == "complementary"


def test_retune_complementary_to_thrusters_only_never_commands_the_ballast():
    c = ComplementaryController()
    for _ in range(5):
        c.step(6.0, 5.0)
    c.retune(TABLE1.with_(allocation="thrusters-only"))
    for _ in range(5):
        out = c.step(6.0, 5.0)
        assert out.u1_kg_s == 0.0 and out.ballast_cmd == 0


# --- NaN --------------------------------------------------------------------------

def test_nan_depth_on_a_fresh_controller_gives_zero_commands():
    c = ComplementaryController()
    out = c.step(5.0, math.nan)
    assert out.ballast_cmd == 0 and out.pwm_cmd == 0
    assert out.u_c_n == 0.0 and out.saturated        # flagged
    out = c.step(math.nan, 5.0)                      # NaN setpoint: the same
    assert out.ballast_cmd == 0 and out.pwm_cmd == 0 and out.u_c_n == 0.0


def test_controller_recovers_after_one_nan_depth():
    c = ComplementaryController()
    for _ in range(50):
        c.step(6.0, 5.0)
    c.step(6.0, math.nan)
    outs = [c.step(6.0, 5.0) for _ in range(50)]
    assert all(math.isfinite(v) for v in (c.state()["a_state"], c.state()["b_state"]))
    assert not outs[-1].saturated and outs[-1].u_c_n > 0.0


def test_nan_depth_on_a_running_controller_gives_zero_commands():
    c = ComplementaryController()
    for _ in range(50):
        c.step(6.0, 5.0)
    out = c.step(6.0, math.nan)
    assert out.ballast_cmd == 0 and out.pwm_cmd == 0


def test_nan_depth_does_not_raise_and_reset_recovers():
    c = ComplementaryController()
    for _ in range(50):
        c.step(6.0, 5.0)
    out = c.step(6.0, math.nan)                      # must not raise
    assert out.u_c_n == 0.0 and out.saturated
    c.reset()
    _same([c.step(6.0, 5.0)], [ComplementaryController().step(6.0, 5.0)])
