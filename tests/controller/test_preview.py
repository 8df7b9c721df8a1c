"""preview = "setpoint": the reference led along the planned setpoint by its own lag; the
feedforward as the exact sampled force; the identifier's noise bias compensated."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import cont2discrete

from bridge.daemon_config import DaemonConfig
from bridge.setpoint import Setpoint
from controller import make_controller
from controller.design import ControllerParams
from controller.identify import HeaveIdentifier
from controller.parts.preview import PREVIEW_T1_MAX_S
from controller.presets import PRESETS
from controller.profiles import paper_profile
from sim.plant import HeavePlant, PlantState, VehicleParams
from sim.harness import write_config
from sim.study_grid import Cell

TABLE1 = ControllerParams()
# The feedforward alone, unquantised, on a plant that is the model: thrusters only, Table 1's model.
FF_MODEL = TABLE1.with_(allocation="thrusters-only", feedforward="model", ff_filter_s=0.5)


class ModelPlant:
    """M z'' + beta z' = F, F held over each tick: the exact (ZOH) step of the feedforward's model."""

    def __init__(self, m_kg, beta, dt, z0):
        a = np.array([[0.0, 1.0], [0.0, -beta / m_kg]])
        b = np.array([[0.0], [1.0 / m_kg]])
        self.A, self.B, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), dt)
        self.x = np.array([z0, 0.0])

    def step(self, f_n):
        self.x = self.A @ self.x + self.B[:, 0] * f_n


def _ride_feedforward(params, profile, seconds, lead=True):
    """Step the controller along a profile with the plant driven by its feedforward only; per tick
    (reference at the tick, the feedforward held over it, the plant's depth at the tick)."""
    ctrl = make_controller(params)
    plant = ModelPlant(params.model_mass_kg, params.model_damping_n_s_m, 1.0 / params.rate_hz, profile(0.0))
    ref, ff, z = [], [], []
    for i in range(int(seconds * params.rate_hz)):
        t = i / params.rate_hz
        zk = float(plant.x[0])
        ahead = profile(t + ctrl.preview_s) if lead and ctrl.preview_s else None
        ctrl.step(profile(t), zk, ahead)
        st = ctrl.state()
        ref.append(ctrl.parts.reference.r2)
        ff.append(st["feedforward_n"])
        z.append(zk)
        plant.step(st["feedforward_n"])
    return np.array(ref), np.array(ff), np.array(z), ctrl


@pytest.mark.parametrize("preview", ["none", "setpoint"])
def test_the_feedforward_is_the_force_that_flies_the_model_along_the_reference(preview):
    """Held over a tick, M dv + beta dz = F T exactly: the model driven by the feedforward alone is on
    the reference at every tick (to 1e-9 m over the whole profile).  The instantaneous
    M z_r'' + beta z_r' taken just after the new setpoint ran half a tick ahead: 10 % too much force
    on a ramp at T1 = 1 s, 2 % at Table 1's 4.2 s, which the PI had to take back and then unwind."""
    ref, ff, z, _ = _ride_feedforward(FF_MODEL.with_(preview=preview), paper_profile, 300.0)
    # z[k] is the depth at tick k; the reference of tick k is the one stepped to at tick k (ref[k-1]).
    err = np.abs(z[1:] - ref[:-1])
    t = np.arange(1, len(z)) * 0.1
    # One force per tick matches M dv + beta dz, not dz and dv each: where the reference turns
    # (the ramp's ends) the model strays by under 0.1 mm, and is back on it along the ramp and at rest.
    # (with nothing to pull it back, what it strayed stays: it must not grow)
    assert np.max(err) < 1e-4
    assert np.ptp(err[(t > 150.0) & (t < 190.0)]) < 1e-9 and np.ptp(err[t > 280.0]) < 1e-9
    # (2 % too much force along the ramp, as the instantaneous formula gave, is 8 cm ahead at its end)
    assert np.max(np.abs(ff)) > 0.5                                        # it did climb


def test_with_the_preview_the_reference_has_no_lag_on_the_ramp_and_never_brakes():
    """Led by T1 + T2 + T/2 = M/beta + ff_filter_s + half a tick (the hold's), the reference is on the
    ramp in its middle (the lag v (T1 + T2 + T/2) = 0.19 m without the lead); it coasts into the ramp's end, so the feedforward keeps
    one sign (up, negative) and its impulse is beta times the 4 m climbed, the minimum."""
    p = FF_MODEL.with_(preview="setpoint")
    ref, ff, z, ctrl = _ride_feedforward(p, paper_profile, 300.0)
    t = np.arange(len(ref)) * 0.1
    assert ctrl.preview_s == pytest.approx(66.0 / 15.8 + 0.5 + 0.05, rel=1e-12)
    mid = (t >= 150.0) & (t <= 190.0)                                      # 12 T1 after the lead began
    want = np.array([paper_profile(x + 0.1) for x in t[mid]])              # ref[k] is the tick k + 1's
    assert np.max(np.abs(ref[mid] - want)) < 1e-6
    assert np.max(ff) < 1e-9                                               # never a downward (braking) force
    assert np.sum(np.abs(ff)) * 0.1 == pytest.approx(15.8 * 4.0, rel=0.005)
    assert abs(z[-1] - 1.0) < 0.001                                        # and it arrives
    # without the lead: the lag, and still no braking (T1 is the model's own coasting time)
    ref0, ff0, _, _ = _ride_feedforward(FF_MODEL, paper_profile, 300.0)
    lag = ref0[mid] - want
    assert np.median(lag) == pytest.approx(0.04 * (66.0 / 15.8 + 0.5 + 0.05), rel=0.01)


def test_without_a_future_the_step_is_the_causal_one():
    """A live setpoint has no future: given none (or a NaN), the controller with the preview is the
    one without it, output for output; a constant setpoint's future is itself."""
    prof = lambda t: 5.0 if t < 20.0 else 6.0                              # noqa: E731 (a step, then hold)
    a = make_controller(FF_MODEL)
    b = make_controller(FF_MODEL.with_(preview="setpoint"))
    c = make_controller(FF_MODEL.with_(preview="setpoint"))
    z = 5.0
    for i in range(600):
        zd = prof(i * 0.1)
        oa = a.step(zd, z)
        ob = b.step(zd, z, None if i % 2 else math.nan)
        oc = c.step(zd, z, zd)
        assert oa == ob == oc
        z += 0.001 * math.sin(i * 0.05)
    assert a.preview_s == 0.0 and b.preview_s > 0.0


def test_adaptive_preview_lag_is_the_identified_time_constant_floored_at_the_model():
    """With the preview T1 follows the identified M/beta above the model's (a reference that coasts
    faster than the vehicle asks for braking; slower only pushes less), up to PREVIEW_T1_MAX_S;
    without it T1 is capped at the model's (the lag is paid with a braking thrust instead)."""
    cell = Cell("profile", 100.0, 5.0, "leaky")
    for preview, lo, hi in (("setpoint", 15.0, PREVIEW_T1_MAX_S), ("none", 66.0 / 15.8, 66.0 / 15.8)):
        keys = {**PRESETS["scheduled"][1], "tank_design": "leaky", "preview": preview}
        ctrl = make_controller(TABLE1.with_(**keys))
        plant = HeavePlant(cell.vehicle(), PlantState(depth_m=5.0))
        for i in range(2000):
            t = i * 0.1
            out = ctrl.step(paper_profile(t), plant.state.depth_m, paper_profile(t + ctrl.preview_s))
            plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
        t1 = 1.0 / ctrl.parts.reference.inv_t1_1_s
        assert lo - 1e-9 <= t1 <= hi + 1e-9, (preview, t1)
        if preview == "setpoint":
            assert ctrl.preview_s == pytest.approx(t1 + 0.5 + 0.05)
            st = ctrl.state()
            assert t1 == pytest.approx(st["model_mass_kg"] / st["model_damping_n_s_m"], rel=1e-9)


def test_the_setpoint_ahead_is_planned_or_none(tmp_path):
    """The daemon's side: a profile (or the paper's) is known ahead, held at its ends; a setpoint
    from MAVLink or Zenoh has no future (None)."""
    cfg = DaemonConfig(write_config(tmp_path / "a.toml", setpoint={"source": "paper"}))
    sp = Setpoint(cfg)
    assert sp.ahead(150.0, 10.0) == pytest.approx(paper_profile(160.0))
    assert sp.ahead(50.0, 10.0) == 5.0 and sp.ahead(300.0, 10.0) == 1.0
    sp.set_external(3.0)
    assert sp.ahead(150.0, 10.0) is None and sp(150.0) == 3.0
    prof = tmp_path / "p.csv"
    prof.write_text("time_s,depth_m\n0,2\n10,4\n")
    cfg = DaemonConfig(write_config(tmp_path / "b.toml", setpoint={"source": "profile", "profile_file": str(prof)}))
    assert Setpoint(cfg).ahead(2.0, 3.0) == pytest.approx(3.0)


# --- the identifier: errors in variables -------------------------------------------------------

def _excite(idf, noise_m, seed=3, seconds=600.0, period_s=120.0):
    """The default vehicle excited by one 3.43 N pulse in 7 ticks, its sign flipping every
    period_s / 2, through a depth sensor with white noise: dv is excited only where the sign
    flips, like the paper's profile at its ramp's two ends."""
    plant = HeavePlant(VehicleParams(), PlantState(depth_m=5.0))
    rng = np.random.default_rng(seed)
    for i in range(int(seconds * 10)):
        u = 3.43 * (1 if math.sin(2 * math.pi * i * 0.1 / period_s) > 0 else -1) * (i % 7 < 1)
        idf.update(plant.state.depth_m + noise_m * rng.standard_normal(), u)
        plant.advance_inputs(0.1, 0.0, u)
    return idf


def test_the_identifier_measures_the_sensor_noise():
    """sigma^2 = E[(second difference)^2] / 6: 2 mm measured as 2 mm (within 10 %), a perfect sensor
    as under 0.1 mm (its motion's own second difference)."""
    assert math.sqrt(_excite(HeaveIdentifier(10.0, 66.0, 15.8), 0.002).noise_var) == pytest.approx(0.002, rel=0.1)
    assert math.sqrt(_excite(HeaveIdentifier(10.0, 66.0, 15.8), 0.0).noise_var) < 1e-4


def test_bias_compensation_takes_the_noise_out_of_the_mass():
    """Plain least squares reads the regressors' noise as signal and the vehicle as lighter than it
    is (errors in variables): over 8 noise seeds, 2 mm of noise reads 66 kg as 49-55 kg (median
    51).  Compensated with the measured noise: median within 5 % of 66 kg, every seed within 10 %.
    Damping, whose regressor dz averages 40 samples, is right either way."""
    plain, comp = [], []
    for seed in range(3, 11):
        plain.append(_excite(HeaveIdentifier(10.0, 66.0, 15.8, compensate=False), 0.002, seed).mass_kg)
        c = _excite(HeaveIdentifier(10.0, 66.0, 15.8), 0.002, seed)
        comp.append(c.mass_kg)
        assert c.damping_n_s_m == pytest.approx(15.8, rel=0.02)
    assert np.median(plain) < 0.85 * 66.0
    assert np.median(comp) == pytest.approx(66.0, rel=0.05)
    assert all(abs(m - 66.0) <= 0.1 * 66.0 for m in comp), comp
    # no noise: nothing to compensate, the two agree
    a = _excite(HeaveIdentifier(10.0, 66.0, 15.8, compensate=False), 0.0)
    b = _excite(HeaveIdentifier(10.0, 66.0, 15.8), 0.0)
    assert b.mass_kg == pytest.approx(a.mass_kg, rel=1e-3)
    assert a.mass_kg == pytest.approx(66.0, rel=0.01)


def test_a_retune_keeps_what_the_identifier_learnt_and_measured():
    """Retuned (a parameter set over MAVLink, say) mid-flight on a noisy sensor: the identified M and
    beta, the measured noise and the bias compensation carry over, so the estimate does not move."""
    cell = Cell("profile", 100.0, 5.0, "leaky", noise_m=0.002)
    keys = {**PRESETS["preview"][1], "tank_design": "leaky", "depth_delay_s": 0.0}
    p = TABLE1.with_(**keys)
    ctrl = make_controller(p)
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=5.0))
    rng = np.random.default_rng(1)
    for i in range(2200):
        t = i * 0.1
        out = ctrl.step(paper_profile(t), plant.state.depth_m + 0.002 * rng.standard_normal(),
                        paper_profile(t + ctrl.preview_s))
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
    before = ctrl.state()
    noise = ctrl.parts.identifier.noise_var
    assert math.sqrt(noise) == pytest.approx(0.002, rel=0.2)
    assert before["model_mass_kg"] != pytest.approx(66.0, rel=0.05)        # it did learn something
    ctrl.retune(p.with_(k_pi=p.k_pi * 1.1))
    after = ctrl.state()
    assert ctrl.parts.identifier.noise_var == noise
    # (re-compensated with the noise as measured now, not at the last window: within 0.1 %; the
    # plain least-squares mass, what a retune that forgot the noise would report, is further off)
    assert after["model_mass_kg"] == pytest.approx(before["model_mass_kg"], rel=1e-3)
    assert after["model_damping_n_s_m"] == pytest.approx(before["model_damping_n_s_m"], rel=1e-3)
    assert abs(ctrl.parts.identifier.theta[0] - before["model_mass_kg"]) > 0.01 * before["model_mass_kg"]
