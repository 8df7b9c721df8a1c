"""The continuous design of section 4 and its Tustin discretisation (controller.design).

Covers the complementary condition C1 P1 + C2 P2 = 1 (eq. 12) and the
frequency response of the discrete controller against the continuous
design P_i(s) R_PI(s), two ways: analytically from the controller's own
first-order sections, and behaviourally by driving
ComplementaryController.step and comparing with scipy's filters.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from controller.complementary import ComplementaryController
from controller.design import (TF, ComplementaryError, ControllerParams, check_complementary, complementary_residual,
                               default_grid, design, discretise, make_discrete)
from tests.support.closed_forms import CF_RATES_HZ, rel_err

TABLE1 = ControllerParams()
RATES_HZ = (10.0, 1000.0)


# --- the complementary condition, eq. (12) ------------------------------------

def test_table1_defaults_are_table1():
    p = TABLE1
    assert (p.g_m_s2, p.k_tank_1_s, p.tau_f_s, p.k_pi, p.tau_pi_s) == (9.81, 8e-3, 80.8725, 0.1201, 30.0)
    assert (p.alpha1_kg_s, p.alpha2_n, p.aw_pole_1_s) == (1e-4, 0.343, 0.3)


def test_complementary_condition_holds_for_table1():
    d = design(TABLE1)
    res, w_at = complementary_residual(d)
    # Exact in exact arithmetic; what remains is float rounding of the
    # polynomial evaluation (a few eps).
    assert res < 1e-12
    grid = default_grid(TABLE1)
    assert grid[0] <= w_at <= grid[-1]
    assert check_complementary(d) == res


def test_complementary_condition_holds_for_thrusters_only():
    d = design(TABLE1.with_(allocation="thrusters-only"))
    assert d.P1.is_zero
    w = default_grid(d.params)
    assert np.all(d.P2.freq(w) == 1.0)
    assert check_complementary(d) == 0.0


def test_weights_are_low_and_high_pass():
    """C1 P1 -> 1 below the split frequency 1/tau_f, C2 P2 -> 1 above it (Fig. 4)."""
    d = design(TABLE1)
    w_lo, w_hi = 1e-3 / TABLE1.tau_f_s, 1e3 / TABLE1.tau_f_s
    c1p1 = d.C1.freq(np.array([w_lo, w_hi])) * d.P1.freq(np.array([w_lo, w_hi]))
    c2p2 = d.C2.freq(np.array([w_lo, w_hi])) * d.P2.freq(np.array([w_lo, w_hi]))
    assert abs(c1p1[0] - 1) < 1e-2 and abs(c1p1[1]) < 1e-2
    assert abs(c2p2[0]) < 1e-5 and abs(c2p2[1] - 1) < 1e-2


@pytest.mark.parametrize("scale", [1.01, 0.99, 1.0 + 1e-6])
def test_mangled_p1_is_refused_with_the_residual_in_the_message(scale):
    d = design(TABLE1)
    bad_p1 = TF(tuple(scale * np.asarray(d.P1.num)), d.P1.den)
    bad = dataclasses.replace(d, P1=bad_p1)
    res, w_at = complementary_residual(bad)
    # C1 P1 + C2 P2 - 1 becomes (s - 1) C1 P1: the residual is |s - 1| times
    # the peak of |C1 P1| on the grid (1.15, just below the split).
    w = default_grid(TABLE1)
    peak = np.max(np.abs(d.C1.freq(w) * d.P1.freq(w)))
    assert 1.0 < peak < 1.2
    assert res == pytest.approx(abs(scale - 1.0) * peak, rel=1e-3)
    with pytest.raises(ComplementaryError) as exc:
        check_complementary(bad)
    msg = str(exc.value)
    assert f"{res:.3g}" in msg
    assert f"{w_at:.4g}" in msg
    assert "C1*P1 + C2*P2 = 1" in msg
    assert isinstance(exc.value, ValueError)


def test_mangled_p2_is_refused_too():
    d = design(TABLE1)
    bad = dataclasses.replace(d, P2=TF(tuple(1.01 * np.asarray(d.P2.num)), d.P2.den))
    with pytest.raises(ComplementaryError, match=r"reaches 0\.01\d* at w ="):
        check_complementary(bad)


def test_tolerance_is_applied():
    d = design(TABLE1)
    bad = dataclasses.replace(d, P1=TF(tuple(1.01 * np.asarray(d.P1.num)), d.P1.den))
    res = check_complementary(bad, tol=0.02)      # 0.0115 < 0.02: accepted
    assert 0.01 < res < 0.02
    with pytest.raises(ComplementaryError):
        check_complementary(bad, tol=0.011)


@settings(max_examples=60, deadline=None)
@given(tau_f=st.floats(0.1, 1e5), k=st.floats(1e-5, 1.0), g=st.floats(9.0, 10.0),
       rate=st.sampled_from([1.0, 10.0, 100.0, 1000.0]))
def test_complementary_condition_holds_over_the_config_ranges(tau_f, k, g, rate):
    """Every design the config schema allows passes the load-time check (no false refusals)."""
    p = ControllerParams(tau_f_s=tau_f, k_tank_1_s=k, g_m_s2=g, rate_hz=rate)
    res, _ = complementary_residual(design(p))
    assert res < 1e-10


def test_design_refuses_unknown_allocation():
    with pytest.raises(ValueError, match="allocation"):
        design(TABLE1.with_(allocation="ballast-only"))


@pytest.mark.parametrize("rate", [0.5, 1000.5, 1e4])
def test_make_discrete_refuses_rates_out_of_range(rate):
    with pytest.raises(ValueError, match="outside"):
        make_discrete(TABLE1.with_(rate_hz=rate))


def test_force_limit_auto_is_the_actuator_authority():
    p = TABLE1
    assert p.thruster_force_max_n == pytest.approx(34.3)
    assert p.ballast_force_max_n == pytest.approx(1e-4 * 9.81 / 8e-3)
    assert p.effective_force_limit_n == pytest.approx(34.3 + 0.122625)
    assert p.with_(allocation="thrusters-only").effective_force_limit_n == pytest.approx(34.3)
    assert p.with_(force_limit_n=2.0).effective_force_limit_n == 2.0


# --- the frequency response of the discrete controller --------------------------
#
# Tolerance 2 %, up to a tenth of the Nyquist frequency.  Why: Tustin maps
# the continuous response exactly, but with the frequency axis warped,
# H_d(e^{jwT}) = H_c(j w_a), w_a = (2/T) tan(wT/2).  At a tenth of Nyquist
# (wT = 0.1 pi) w_a / w = tan(0.05 pi) / (0.05 pi) = 1.0083: a 0.8 %
# frequency shift.  The relative change of H for a relative shift of w
# is bounded by |d ln H / d ln w|, at most 1 per first-order factor that
# is active around w, so 2 % covers the warping with margin; a loop
# solved with a one-step delay in the B path is off by ~2.9 % at 10 Hz
# (checked below), which the 2 % bound rejects.  The warped comparison
# (H_d(w) against H_c(w_a)) has no such excuse and must agree to rounding.

def _grid(fs: float) -> np.ndarray:
    return np.logspace(np.log10(1e-3 / TABLE1.tau_f_s), np.log10(0.1 * np.pi * fs), 300)


def _discrete_pi(dd, w):
    """The Fig. 5 loop, unsaturated: v = A e + B v, i.e. A / (1 - B)."""
    return dd.A.freq(w, dd.fs_hz) / (1.0 - dd.B.freq(w, dd.fs_hz))


@pytest.mark.parametrize("fs", RATES_HZ)
@pytest.mark.parametrize("channel", ["u1", "u2"])
def test_discrete_sections_match_continuous_design(fs, channel):
    dd = make_discrete(TABLE1.with_(rate_hz=fs))
    d = dd.design
    P, Pd = (d.P1, dd.P1) if channel == "u1" else (d.P2, dd.P2)
    w = _grid(fs)
    h_d = _discrete_pi(dd, w) * Pd.freq(w, fs)
    h_c = d.PI.freq(w) * P.freq(w)
    rel = np.abs(h_d - h_c) / np.abs(h_c)
    assert rel.max() < 0.02
    # The same response against the warped continuous one: Tustin exactly.
    # 1e-7: the continuous side is evaluated from expanded polynomials with
    # a double pole (conditioning ~1e-9 at 1000 Hz), the discrete side from
    # first-order sections.
    w_a = 2.0 * fs * np.tan(w / (2.0 * fs))
    h_w = d.PI.freq(w_a) * P.freq(w_a)
    assert (np.abs(h_d - h_w) / np.abs(h_w)).max() < 1e-7


@pytest.mark.parametrize("fs", RATES_HZ)
def test_discrete_pi_is_exactly_tustin_of_r_pi(fs):
    dd = make_discrete(TABLE1.with_(rate_hz=fs))
    w = _grid(fs)
    w_a = 2.0 * fs * np.tan(w / (2.0 * fs))
    r_d = _discrete_pi(dd, w)
    r_c = dd.design.PI.freq(w_a)
    # 1e-7, not eps: at the lowest frequencies 1 - B_d(e^{jwT}) is ~jw/0.3,
    # and the rounding of B_d's coefficients leaves ~1e-13 at DC, i.e.
    # ~1e-8 relative at 1000 Hz (4.3e-9 measured; 1e-10 at 10 Hz).
    assert (np.abs(r_d - r_c) / np.abs(r_c)).max() < 1e-7


def test_one_step_delay_in_b_path_would_fail_the_2pct_bound_at_10hz():
    """The 2 % tolerance has teeth: v = A e + z^-1 B v misses R_PI by ~2.9 % at 10 Hz."""
    dd = make_discrete(TABLE1)
    w = _grid(10.0)
    zinv = np.exp(-1j * w / 10.0)
    r_delayed = dd.A.freq(w, 10.0) / (1.0 - zinv * dd.B.freq(w, 10.0))
    r_c = dd.design.PI.freq(w)
    rel = np.abs(r_delayed - r_c) / np.abs(r_c)
    assert rel.min() > 0.02


@pytest.mark.parametrize("tf_name", ["P1", "P2", "A", "B", "PI"])
@pytest.mark.parametrize("fs", RATES_HZ)
def test_discretise_is_tustin(tf_name, fs):
    d = design(TABLE1)
    tf = getattr(d, tf_name)
    f = discretise(tf, fs)
    assert all(abs(s.a1) <= 1.0 for s in f.sections)           # poles inside or on the unit circle
    w = _grid(fs)
    w_a = 2.0 * fs * np.tan(w / (2.0 * fs))
    h_d, h_c = f.freq(w, fs), tf.freq(w_a)
    assert (np.abs(h_d - h_c) / np.abs(h_c)).max() < 1e-7
    # as_sos describes the same filter
    _, h_sos = signal.sosfreqz(f.as_sos(), worN=w / fs)
    assert np.allclose(h_sos, h_d, rtol=1e-12, atol=0)


# --- behaviourally: the controller's step against scipy's filters ----------------
#
# Reference: the continuous P2 R_PI and P1 R_PI in factored form, Tustin by
# scipy.signal.bilinear_zpk, filtered with sosfilt (second-order sections;
# expanded polynomials through lfilter lose 1e-7 at 10 Hz and 4e-5 at
# 1000 Hz with the double pole near z = 1, so they are not a fair
# reference).  Random errors of 1 cm keep |u_c| ~ 0.15 N, far below the
# force limit of 1e4 N: the loop never saturates (checked).  Agreement to
# 1e-9 relative at 10 Hz (measured ~4e-12) shows that the Fig. 5 loop is
# solved exactly: a one-step delay in the B path is off by percent (shown
# below).  At 1000 Hz the poles sit at 1 - 1.2e-5 and 20000 ticks
# accumulate more rounding (measured ~1.5e-10): 1e-8.

def _reference_sos(p: ControllerParams, channel: str) -> np.ndarray:
    tau, k, g, K, tpi = p.tau_f_s, p.k_tank_1_s, p.g_m_s2, p.k_pi, p.tau_pi_s
    pf = -1.0 / tau
    if channel == "u2":   # (tau s / (1 + tau s))^2 K (tau_pi s + 1)/s = K tau_pi s (s + 1/tau_pi)/(s + 1/tau)^2
        z, pl, kk = [0.0, -1.0 / tpi], [pf, pf], K * tpi
    else:                 # (2 tau s + 1)(s + k) / (g (1 + tau s)^2) * K (tau_pi s + 1)/s
        z, pl, kk = [-0.5 / tau, -k, -1.0 / tpi], [pf, pf, 0.0], 2.0 / (g * tau) * K * tpi
    zd, pd, kd = signal.bilinear_zpk(z, pl, kk, p.rate_hz)
    return signal.zpk2sos(zd, pd, kd)


def _drive(p: ControllerParams, e: np.ndarray):
    c = ComplementaryController(p)
    outs = [c.step(float(x), 0.0) for x in e]
    assert not any(o.saturated for o in outs)
    return (np.array([o.u1_kg_s for o in outs]), np.array([o.u2_n for o in outs]),
            np.array([o.u_c_n for o in outs]))


def _relerr(x, ref):
    return np.max(np.abs(x - ref)) / np.max(np.abs(ref))


@pytest.mark.parametrize("fs, n, tol", [(10.0, 3000, 1e-9), (1000.0, 20000, 1e-8)])
def test_step_matches_tustin_filters_of_the_continuous_design(fs, n, tol):
    p = TABLE1.with_(rate_hz=fs, force_limit_n=1e4)
    e = 0.01 * np.random.default_rng(1234).standard_normal(n)
    u1, u2, uc = _drive(p, e)
    assert _relerr(u2, signal.sosfilt(_reference_sos(p, "u2"), e)) < tol
    assert _relerr(u1, signal.sosfilt(_reference_sos(p, "u1"), e)) < tol
    # and u_c is the Tustin PI: K tau_pi + K T/2 (1 + z^-1)/(1 - z^-1)
    T = 1.0 / fs
    b = [p.k_pi * p.tau_pi_s + p.k_pi * T / 2, -p.k_pi * p.tau_pi_s + p.k_pi * T / 2]
    assert _relerr(uc, signal.lfilter(b, [1.0, -1.0], e)) < tol


def test_a_delayed_b_path_would_fail_the_behavioural_check():
    """The same check applied to v = A e + z^-1 B sat(v): off by percent, so the test can tell."""
    p = TABLE1.with_(force_limit_n=1e4)
    dd = make_discrete(p)
    (a,), (b,) = dd.A.sections, dd.B.sections
    # A = (a0 + a1 z^-1)/(1 + p z^-1), B = (b0 + b1 z^-1)/(1 + p z^-1), same pole:
    # A / (1 - z^-1 B) = (a0 + a1 z^-1) / (1 + (p - b0) z^-1 - b1 z^-2)
    assert a.a1 == b.a1
    e = 0.01 * np.random.default_rng(1234).standard_normal(3000)
    uc_delayed = signal.lfilter([a.b0, a.b1], [1.0, a.a1 - b.b0, -b.b1], e)
    u2_delayed = signal.sosfilt(dd.P2.as_sos(), uc_delayed)
    ref = signal.sosfilt(_reference_sos(p, "u2"), e)
    assert _relerr(u2_delayed, ref) > 1e-2


# Options that build on another: (key, a good value, a bad value, the keys it needs).
DEPENDENT_OPTIONS = [
    ("damping_schedule", "match", "sometimes", dict(feedforward="adaptive")),
    ("pi_schedule", "match", "often", dict(feedforward="adaptive")),
    ("preview", "setpoint", "always", dict(allocation="thrusters-only", feedforward="model", ff_filter_s=0.5)),
    ("depth_delay_s", 0.2, 5.0, dict(allocation="applied", feedforward="adaptive", depth_filter="model")),
]


@pytest.mark.parametrize("key,good,bad,needs", DEPENDENT_OPTIONS, ids=[c[0] for c in DEPENDENT_OPTIONS])
def test_an_option_is_refused_without_what_it_needs_or_with_a_bad_value_and_is_not_the_paper(key, good, bad,
                                                                                               needs):
    from controller import make_controller
    p = ControllerParams()
    with pytest.raises(ValueError, match=key):
        make_controller(p.with_(allocation="applied", **{key: good}))          # what it needs is missing
    with pytest.raises(ValueError, match=key):
        make_controller(p.with_(**needs, **{key: bad}))
    ok = p.with_(**needs, **{key: good})
    assert not ok.is_paper
    ctrl = make_controller(ok)
    if key == "depth_delay_s":
        assert ctrl.parts.depth.lag_ticks == 2                                                  # 0.2 s at 10 Hz


# --- the closed forms against scipy ---------------------------------------------------------
#
# A controller's construction (design, complementary check, Tustin; the
# depth-only Kalman filter's gains, checked in test_estimator.py) is plain
# floats in controller/, so the daemon loads no scipy.  These check each
# closed form against the scipy.signal call it replaces, to 1e-12 relative,
# over rates 1..1000 Hz (CF_RATES_HZ) and Table 1 with a spread around it.


def _spread():
    """Table 1 and parameter sets around it (each value x 1/10..10), both tanks, both allocations."""
    base = TABLE1
    out = [base, base.with_(allocation="thrusters-only"), base.with_(tank_design="integrating")]
    for f in (0.1, 0.5, 2.0, 10.0):
        out += [base.with_(tau_f_s=base.tau_f_s * f), base.with_(k_tank_1_s=base.k_tank_1_s * f),
                base.with_(tau_pi_s=base.tau_pi_s * f), base.with_(k_pi=base.k_pi * f),
                base.with_(aw_pole_1_s=base.aw_pole_1_s * f)]
    return out


def _design_tfs(p):
    """The design's TFs, and the ballast share C1 P1 that controller/parts/allocation.py discretises."""
    d = design(p)
    lp = TF.from_zpk((-0.5 / p.tau_f_s,), (-1.0 / p.tau_f_s, -1.0 / p.tau_f_s), 2.0 / p.tau_f_s)
    return {"C1": d.C1, "C2": d.C2, "P1": d.P1, "P2": d.P2, "PI": d.PI, "A": d.A, "B": d.B, "C1P1": lp}


@pytest.mark.parametrize("p", _spread())
def test_from_zpk_is_zpk2tf(p):
    for name, tf in _design_tfs(p).items():
        num, den = signal.zpk2tf(*tf.zpk)
        assert rel_err(tf.num, np.atleast_1d(num)) <= 1e-12, name
        assert rel_err(tf.den, np.atleast_1d(den)) <= 1e-12, name


def _sections_from(zd, pd, kd):
    """First-order sections from a discrete zpk: each sorted pole with its nearest zero, the gain first."""
    zeros, poles = sorted(np.real(zd).tolist()), sorted(np.real(pd).tolist())
    if not poles:
        return [(float(kd), 0.0, 0.0)]
    out = []
    for i, pole in enumerate(poles):
        zero = zeros.pop(min(range(len(zeros)), key=lambda j: abs(zeros[j] - pole)))
        b0 = float(kd) if i == 0 else 1.0
        out.append((b0, -zero * b0, -pole))
    return out


@pytest.mark.parametrize("fs", CF_RATES_HZ)
def test_bilinear_zpk_and_discretise_are_scipys(fs):
    from controller.design import bilinear_zpk
    for p in _spread():
        for name, tf in _design_tfs(p).items():
            z, pl, k = tf.zpk
            zd, pd, kd = bilinear_zpk(z, pl, k, fs)
            szd, spd, skd = signal.bilinear_zpk(np.asarray(z, float), np.asarray(pl, float), k, fs)
            assert rel_err(sorted(zd), np.sort(np.real(szd))) <= 1e-12, name
            assert rel_err(sorted(pd), np.sort(np.real(spd))) <= 1e-12, name
            assert abs(kd - skd) <= 1e-12 * abs(skd), name
            # and the sections: those scipy's zeros, poles and gain make, paired the same way
            got = [(s.b0, s.b1, s.a1) for s in discretise(tf, fs).sections]
            ref = _sections_from(szd, spd, skd) if not tf.is_zero else [(0.0, 0.0, 0.0)]
            assert len(got) == len(ref), name
            for g, r in zip(got, ref):
                assert all(abs(x - y) <= 1e-12 * abs(y) for x, y in zip(g, r)), (name, got, ref)


@pytest.mark.parametrize("p", _spread())
def test_frequency_responses_and_the_complementary_check_are_scipys(p):
    w = default_grid(p)
    d = design(p)
    for name in ("C1", "C2", "P1", "P2", "PI", "A", "B"):
        tf = getattr(d, name)
        _, h = signal.freqs(tf.num, tf.den, worN=w)
        assert rel_err(tf.freq(w), h) <= 1e-12, name
        assert rel_err(tf.freq_list(w.tolist()), h) <= 1e-12, name
    # the load-time residual (plain floats) against the one scipy's responses give
    h = {n: signal.freqs(getattr(d, n).num, getattr(d, n).den, worN=w)[1] for n in ("C1", "P1", "C2", "P2")}
    ref = np.abs(h["C1"] * h["P1"] + h["C2"] * h["P2"] - 1.0)
    res, w_at = complementary_residual(d, w)
    assert abs(res - ref.max()) <= 1e-15
    assert np.allclose(default_grid(p), np.logspace(np.log10(1e-3 / p.tau_f_s), np.log10(np.pi * p.rate_hz), 400),
                       rtol=1e-13, atol=0)


def test_a_tf_given_as_polynomials_is_still_discretised():
    """Only analysis builds one (products of design TFs); factored by scipy, then the same closed form."""
    d = design(TABLE1)
    tf = TF(d.A.num, d.A.den)
    assert tf.zpk is None
    a, b = discretise(tf, 10.0).sections[0], discretise(d.A, 10.0).sections[0]
    assert a.a1 == pytest.approx(b.a1, rel=1e-12) and a.b0 == pytest.approx(b.b0, rel=1e-12)
    assert a.b1 == pytest.approx(b.b1, rel=1e-12)
    with pytest.raises(ValueError, match="real poles"):
        discretise(TF((1.0,), (1.0, 0.0, 1.0)), 10.0)                  # poles +-j


# --- one declaration per option -------------------------------------------------------------

def test_every_parameter_is_one_config_key_made_from_its_declaration():
    """[controller] and [actuators] hold exactly the ControllerParams fields, each Key as declared,
    and a checked config maps back to the same ControllerParams."""
    import dataclasses

    from bridge.common.config import ACTUATORS, CONTROLLER, controller_params, validate
    from controller.design import OPTIONS
    keys = {k.name: (sec.name, k) for sec in (CONTROLLER, ACTUATORS) for k in sec.keys}
    assert sorted(keys) == sorted(f.name for f in dataclasses.fields(ControllerParams))
    for o in OPTIONS:
        section, k = keys[o.name]
        assert (section, k.type, k.default, k.min, k.max, k.choices, k.doc, k.nullable) == \
            (o.section, o.type, o.default, o.min, o.max, o.choices, o.doc, o.nullable)
        assert o.doc
    given = {"controller": {"feedforward": "adaptive", "k_pi": 0.2}, "actuators": {"tank_initial_kg": 0.1}}
    cfg = validate(given, (CONTROLLER, ACTUATORS), "f.toml")
    assert controller_params(cfg) == TABLE1.with_(feedforward="adaptive", k_pi=0.2, tank_initial_kg=0.1)


def test_is_paper_and_the_checks_follow_the_declarations():
    """Each option with paper values leaves the paper's controller for any other allowed value, and
    each declared range and choice is enforced by the parameters' own check."""
    from controller.design import OPTIONS, check_options
    for o in OPTIONS:
        if o.paper is None:
            continue
        assert getattr(TABLE1, o.name) in o.paper
        others = [c for c in (o.choices or (o.max,)) if c not in o.paper]
        assert others, o.name
        assert not TABLE1.with_(**{o.name: others[0]}).is_paper, o.name
        if o.choices:
            with pytest.raises(ValueError, match=o.name):
                check_options(TABLE1.with_(**{o.name: "no-such-choice"}))
        if o.max is not None:
            with pytest.raises(ValueError, match=f"{o.name} = .* is outside"):
                check_options(TABLE1.with_(**{o.name: o.max * 2 + 1}))
