"""The commissioning manoeuvre's plan and state machine (bridge/commission.py), without processes."""
import numpy as np
import pytest
import scipy.signal

from bridge.commission import (NEUTRAL, PRBS_ORDERS, Commission, Plan, Schedule, default_plan, max_len_seq,
                               plan_from_config, prbs_signs)
from bridge.common.errors import ConfigError
from bridge.daemon_config import COMMISSION, DaemonConfig
from sim import harness

T = 0.1          # the default control period


def ticks(schedule):
    """The schedule's commands at every tick of a 10 Hz loop."""
    return [schedule.step(k * T) for k in range(round(schedule.total_s / T))]


def test_the_prbs_is_scipys_maximum_length_sequence_for_every_order():
    for n in PRBS_ORDERS:
        assert max_len_seq(n) == scipy.signal.max_len_seq(n)[0].tolist(), n


@pytest.mark.parametrize("order", PRBS_ORDERS)
def test_the_prbs_is_balanced_and_the_shift_that_wanders_least(order):
    s = np.array(prbs_signs(order))
    base = scipy.signal.max_len_seq(order)[0] * 2 - 1
    n = 2 ** order - 1
    assert len(s) == n and set(s.tolist()) == {-1, 1}
    assert s.sum() == 1                                       # 2^(n-1) ones, one fewer zero
    shifts = [np.roll(base, -k) for k in range(n)]
    assert any(np.array_equal(s, r) for r in shifts)          # a cyclic shift of the m-sequence
    worst = [np.abs(np.cumsum(r)).max() for r in shifts]
    assert np.abs(np.cumsum(s)).max() == min(worst) <= np.abs(np.cumsum(base)).max()
    # still white: the circular autocorrelation of an m-sequence is n at lag 0 and -1 elsewhere
    ac = np.array([np.dot(s, np.roll(s, k)) for k in range(n)])
    assert ac[0] == n and np.all(ac[1:] == -1)


def test_default_plan_commands_are_quantised_both_signs_every_amplitude():
    plan = default_plan()
    sch = Schedule(plan)
    cmds = [c for c in ticks(sch) if c is not None]
    pwm = np.array([p for _, p in cmds])
    ballast = {b for b, _ in cmds}
    assert np.all(pwm % plan.pwm_step_pct == 0) and np.all(np.abs(pwm) <= plan.pwm_max_pct)
    for a in plan.step_pwm_pct + plan.prbs_pwm_pct:
        assert a in pwm and -a in pwm, a
    assert min(plan.step_pwm_pct) <= 20                       # a small step: the dead band
    assert ballast == {-1, 0, 1}
    # thrust and ballast never move together in an open-loop phase: each phase excites one actuator
    assert all(b == 0 or p == 0 for b, p in cmds)
    names = [ph.name for ph in sch.phases]
    assert names.index("inject") < names.index("eject") and names[-1] == "hold"
    assert sch.phases[0].kind == "quiet" and sch.phases[0].duration_s == plan.quiet_s


def test_total_duration_is_the_sum_of_the_configured_phases():
    plan = default_plan(step_pwm_pct=[10, 30], prbs_pwm_pct=[50], prbs_order=5, prbs_bit_s=0.3, hold_s=12.0)
    sch = Schedule(plan)
    want = (plan.quiet_s + len(plan.step_pwm_pct) * 2 * (plan.step_s + plan.step_rest_s)
            + len(plan.prbs_pwm_pct) * ((2 ** plan.prbs_order - 1) * plan.prbs_bit_s + plan.step_rest_s)
            + plan.ballast_inject_s + 2 * plan.ballast_hold_s + plan.ballast_eject_s + plan.hold_s)
    assert sch.total_s == pytest.approx(want)
    assert sum(ph.duration_s for ph in sch.phases) == pytest.approx(want)
    # laid end to end, no gaps
    assert all(a.end_s == pytest.approx(b.start_s) for a, b in zip(sch.phases, sch.phases[1:]))
    # a phase of length 0 is left out
    short = Schedule(default_plan(quiet_s=0.0, ballast_hold_s=0.0))
    assert "quiet_start" not in [p.name for p in short.phases] and "inject_hold" not in [p.name for p in short.phases]


def test_each_bit_and_step_holds_for_whole_ticks():
    plan = default_plan(prbs_pwm_pct=[40], prbs_order=4, prbs_bit_s=0.3)
    sch = Schedule(plan)
    ph = next(p for p in sch.phases if p.kind == "prbs")
    got = [sch.step(ph.start_s + k * T)[1] for k in range(round(ph.duration_s / T))]
    want = [s * 40 for s in ph.signs for _ in range(3)]        # three ticks per 0.3 s bit
    assert got == want
    step = next(p for p in sch.phases if p.name == "step_up_20")
    n = sum(1 for c in ticks(sch)[round(step.start_s / T):round(step.end_s / T)] if c == (0, -20))
    assert n == round(plan.step_s / T)
    assert sch.step(sch.total_s - T / 2) is None and sch.step(-T) is None and sch.step(sch.total_s) is None


@pytest.mark.parametrize("changes, words", [
    ({"step_pwm_pct": [25]}, ["step_pwm_pct = [25]", "25", "multiples of [actuators] pwm_step_pct = 10"]),
    ({"prbs_pwm_pct": [40, 110]}, ["prbs_pwm_pct", "110", "pwm_max_pct = 100"]),
    ({"step_pwm_pct": [20, 40, 20]}, ["step_pwm_pct = [20, 40, 20]", "twice"]),
    ({"depth_min_m": 8.0, "depth_max_m": 4.0}, ["depth_min_m = 8", "depth_max_m = 4", "allowed"]),
    ({"settle_tolerance_m": 3.0, "depth_min_m": 4.0, "depth_max_m": 8.0}, ["settle_tolerance_m = 3", "half"]),
])
def test_a_plan_that_cannot_be_flown_is_refused_naming_the_key(changes, words):
    with pytest.raises(ValueError) as e:
        default_plan(**changes)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def _cfg(tmp_path, **over):
    return DaemonConfig(harness.write_config(tmp_path / "b.toml", **over))


@pytest.mark.parametrize("over, words", [
    ({"commission": {"depth_max_m": 120.0}}, ["[commission] depth_min_m..depth_max_m = 2..120",
                                              "[setpoint] min_m..max_m = 0..100", "allowed"]),
    ({"commission": {"depth_max_m": 30.0}, "setpoint": {"max_m": 20.0}, "failsafe": {"max_depth_m": 25.0}},
     ["2..30 m is not inside [setpoint] min_m..max_m = 0..20"]),
    ({"commission": {"depth_max_m": 20.0}, "setpoint": {"max_m": 20.0}, "failsafe": {"max_depth_m": 20.0}},
     ["[commission] depth_max_m = 20 is not shallower than [failsafe] max_depth_m = 20"]),
    ({"commission": {"prbs_bit_s": 0.25}}, ["[commission] prbs_bit_s = 0.25", "control periods", "0.1"]),
    ({"commission": {"step_pwm_pct": [15]}, "actuators": {"pwm_step_pct": 10}}, ["[commission] step_pwm_pct = [15]"]),
    ({"commission": {"quiet_s": 0.0, "step_pwm_pct": [], "prbs_pwm_pct": [], "ballast_inject_s": 0.0,
                     "ballast_hold_s": 0.0, "ballast_eject_s": 0.0, "hold_s": 0.0}}, ["no phase"]),
])
def test_plan_from_config_names_file_section_key_and_what_is_allowed(tmp_path, over, words):
    cfg = _cfg(tmp_path, **over)               # the file itself loads: the band is checked when commissioning
    with pytest.raises(ConfigError) as e:
        plan_from_config(cfg)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "b.toml")), msg
    for w in words:
        assert w in msg, (w, msg)


def test_plan_from_config_takes_the_section_and_the_quantisation(tmp_path):
    cfg = _cfg(tmp_path, commission={"depth_min_m": 3.0, "depth_max_m": 7.0, "step_pwm_pct": [5, 15],
                                     "prbs_pwm_pct": [50]},
               actuators={"pwm_step_pct": 5, "pwm_max_pct": 50})
    plan = plan_from_config(cfg)
    assert plan.middle_m == 5.0 and plan.step_pwm_pct == (5, 15) and plan.pwm_step_pct == 5
    assert {k.name for k in COMMISSION.keys} <= set(vars(plan))


class Fly:
    """A Commission ticked at 10 Hz with a depth the test chooses."""

    def __init__(self, plan):
        self.c = Commission(plan)
        self.k = 0
        self.events = []

    def tick(self, depth_m, flying=True):
        t = self.k * T
        self.k += 1
        cmd = self.c.tick(t, depth_m, flying)
        self.events += self.c.take_events()
        return t, cmd

    def until(self, pred, depth_m, flying=True, limit=100_000):
        out = []
        for _ in range(limit):
            t, cmd = self.tick(depth_m, flying)
            out.append((t, cmd))
            if pred(self.c):
                return out
        raise AssertionError("never")

    def texts(self, kind=None):
        return [t for k, t, _ in self.events if kind is None or k == kind]


SHORT = dict(quiet_s=1.0, step_pwm_pct=[20], step_s=1.0, step_rest_s=2.0, prbs_pwm_pct=[40], prbs_order=3,
             prbs_bit_s=0.5, ballast_inject_s=2.0, ballast_hold_s=1.0, ballast_eject_s=2.0, hold_s=2.0,
             settle_dwell_s=1.0, depth_min_m=4.0, depth_max_m=8.0, settle_tolerance_m=0.5, max_interruptions=1)


def test_a_full_flight_settles_then_flies_the_schedule_tick_for_tick_then_holds():
    f = Fly(default_plan(**SHORT))
    sch = f.c.schedule
    # away from the middle: the controller flies (None), nothing starts
    out = [f.tick(7.0)[1] for _ in range(50)]
    assert out == [None] * 50 and f.c.state == "settle"
    assert [t for k, t, _ in f.events] == ["centring start t_s=0.000 before phase quiet_start: the controller "
                                           "flies to 6 m"]
    # at the middle: after the dwell the excitation starts, and follows the schedule to the tick
    f.until(lambda c: c.state == "excite", 6.2)
    t0 = f.c.phase_t0
    assert t0 - 5.0 == pytest.approx(SHORT["settle_dwell_s"])
    assert f.texts("commission_centre")[-1] == f"centring end t_s={t0:.3f} after {t0:.1f} s"
    flown = f.until(lambda c: c.done, 6.0)
    for t, cmd in flown[:-1]:
        assert cmd == sch.step(t - t0), t
    assert flown[-1][1] == NEUTRAL and f.c.complete and f.c.result == "complete"
    starts = [t.split()[1] for t in f.texts("commission_phase") if " start " in t]
    ends = [t.split()[1] for t in f.texts("commission_phase") if " end " in t]
    assert starts == ends == [p.name for p in sch.phases]
    assert all("outcome=done" in t for t in f.texts("commission_phase") if " end " in t)
    assert f.c.excitation_s == pytest.approx(sch.total_s - SHORT["hold_s"])
    # events carry the mission time of the phase boundaries
    first = next(t for t in f.texts() if "phase quiet_start start" in t)
    assert f"t_s={t0:.3f}" in first
    assert f.tick(6.0)[1] == NEUTRAL                     # done stays neutral


def test_leaving_the_band_interrupts_and_skips_what_would_leave_it_again():
    plan = default_plan(**{**SHORT, "step_pwm_pct": [10, 20, 30], "prbs_pwm_pct": [20, 40], "max_interruptions": 2})
    f = Fly(plan)
    names = [p.name for p in f.c.schedule.phases]
    f.until(lambda c: c.phase is not None and c.phase.name == "rest_down_20" and c.state == "excite", 6.0)
    assert f.tick(8.3)[1] is None                        # out of the band: the controller's tick
    assert f.c.state == "recover" and f.c.interruptions == 1
    assert "phase rest_down_20 end" in f.texts("commission_phase")[-1]
    assert "outcome=interrupted" in f.texts("commission_phase")[-1]
    # not this phase again, nor the rest of the step block at 20 % and more; the PRBS is another block
    skipped = ["rest_down_20", "step_up_20", "rest_up_20", "step_down_30", "rest_down_30", "step_up_30", "rest_up_30"]
    text = f.texts("commission_interrupted")[-1]
    assert "left the band 4..8 m" in text and f"resumes with phase prbs_20 (skipped: {', '.join(skipped)})" in text
    assert f.c.skipped == skipped
    # back inside the band but not yet at the middle: still the controller's
    assert [f.tick(7.5)[1] for _ in range(30)] == [None] * 30
    f.until(lambda c: c.state == "excite", 6.1)
    assert f.c.phase.name == "prbs_20"
    # a band exit in the PRBS block skips its larger amplitudes too
    f.tick(3.9)
    assert f.c.phase.name == "inject" and f.c.skipped[-4:] == ["prbs_20", "rest_prbs_20", "prbs_40", "rest_prbs_40"]
    # a third interruption (more than max_interruptions = 2): the rest of the excitation is skipped for the hold
    f.until(lambda c: c.state == "excite", 6.0)
    f.tick(8.5)
    assert "more than max_interruptions = 2" in f.texts("commission_interrupted")[-1]
    f.until(lambda c: c.state == "excite", 6.0)
    assert f.c.phase.kind == "hold"
    f.until(lambda c: c.done, 9.5)                     # the hold is the controller's: the band does not interrupt it
    assert not f.c.complete and f.c.result.startswith(f"incomplete: {len(f.c.skipped)} phases skipped")
    flown = [t.split()[1] for t in f.texts("commission_phase") if "outcome=done" in t]
    assert set(flown) | set(f.c.skipped) == set(names) and not set(flown) & set(f.c.skipped)


def test_a_failsafe_pre_empts_an_open_loop_phase_at_once_and_commands_nothing():
    f = Fly(default_plan(**{**SHORT, "max_interruptions": 5}))
    f.until(lambda c: c.phase is not None and c.phase.kind == "prbs" and c.state == "excite", 6.0)
    # the daemon would not fly (a failsafe, a hold, no sample): the manoeuvre commands nothing
    assert [f.tick(6.0, flying=False)[1] for _ in range(20)] == [None] * 20
    assert [f.tick(None)[1] for _ in range(5)] == [None] * 5
    assert f.c.interruptions == 1 and "pre-empted" in f.texts("commission_interrupted")[0]
    f.until(lambda c: c.state == "excite", 6.0)
    assert f.c.phase.kind == "prbs"
    # in the hold too: it starts over after the failsafe
    f.until(lambda c: c.phase is not None and c.phase.kind == "hold" and c.state == "excite", 6.0)
    f.tick(6.0, flying=False)
    assert f.c.state == "recover"
    f.until(lambda c: c.done, 6.0)
    assert f.c.complete and f.c.interruptions == 2


def test_no_settle_within_the_timeout_ends_the_manoeuvre_neutral():
    f = Fly(default_plan(**{**SHORT, "settle_timeout_s": 20.0}))
    out = f.until(lambda c: c.done, 7.0)
    assert out[-1][1] == NEUTRAL and out[-1][0] == pytest.approx(20.1)
    assert all(c is None for _, c in out[:-1])
    assert not f.c.complete and "did not settle (within settle_tolerance_m = 0.5 m of 6 m" in f.c.result


def test_stop_ends_the_phase_in_force_and_the_manoeuvre():
    f = Fly(default_plan(**SHORT))
    f.until(lambda c: c.state == "excite", 6.0)
    f.c.stop(3.0, "SIGTERM")
    f.events += f.c.take_events()
    assert f.c.done and not f.c.complete and f.c.result == "incomplete: stopped (SIGTERM)"
    assert "outcome=stopped" in f.texts("commission_phase")[-1]
    assert f.texts("commission_end")[-1].startswith("commissioning incomplete: stopped (SIGTERM) t_s=3.000")
    assert f.tick(6.0)[1] == NEUTRAL
    assert "0 of" in f.c.summary() and "band 4..8 m" in f.c.summary()


def test_the_default_plan_keeps_the_default_vehicle_in_its_band():
    """Flown offline on the default (Folaga-class) plant with the default controller, from the
    surface: the steps' and PRBS's excursions stay inside the default band, with no interruption."""
    from controller import make_controller
    from sim.plant import HeavePlant, PlantState
    from sim.vehicle_config import load_vehicle
    vp, cp = load_vehicle()
    plan = default_plan()
    c, ctrl = Commission(plan), make_controller(cp)
    plant = HeavePlant(vp, PlantState(depth_m=0.0))          # from the surface: the dive is the first settle
    depths = []
    for k in range(round((plan.settle_timeout_s + Schedule(plan).total_s) / T)):
        z = plant.state.depth_m
        cmd = c.tick(k * T, z, True)
        if cmd is None:
            o = ctrl.step(c.setpoint_m, z)
            cmd = (o.ballast_cmd, o.pwm_cmd)
        if c.state == "excite":
            depths.append(z)
        if c.done:
            break
        plant.advance(T, *cmd)
    assert c.complete and c.interruptions == 0
    assert plan.depth_min_m < min(depths) and max(depths) < plan.depth_max_m
    assert max(depths) - min(depths) > 1.0              # and the vehicle did move: the excitation excites


def test_show_plan_prints_the_plan_with_the_keys_of_plan_file_in_place_of_the_configs(tmp_path, capsys):
    from bridge.cli import main
    cfg = harness.write_config(tmp_path / "b.toml", commission={"depth_min_m": 3.0, "depth_max_m": 9.0,
                                                             "step_pwm_pct": [10]})
    plan = tmp_path / "plan.toml"
    plan.write_text("[commission]\nstep_pwm_pct = [30, 50]\nhold_s = 12.0\n")
    assert main(["commission", "--config", str(cfg), "--plan", str(plan), "--show-plan"]) == 0
    out = capsys.readouterr().out
    want = Schedule(default_plan(depth_min_m=3.0, depth_max_m=9.0, step_pwm_pct=[30, 50], hold_s=12.0))
    assert "band 3..9 m, settle at 6 m" in out                  # the config's keys the plan file leaves alone
    for line in want.table():
        assert line in out
    assert "step_down_10" not in out and f"{want.total_s:.1f} s of mission time" in out
    # a plan file is checked as the config is: the file, the key, the value, what is allowed (exit 2)
    plan.write_text("[commission]\nstep_s = -1.0\n")
    assert main(["commission", "--config", str(cfg), "--plan", str(plan), "--show-plan"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(plan) in err[0] and "[commission] step_s = -1.0" in err[0] and "allowed" in err[0]
    plan.write_text("[commission]\nprbs_pwm_pct = [35]\n")
    assert main(["commission", "--config", str(cfg), "--plan", str(plan), "--show-plan"]) == 2
    err = capsys.readouterr().err
    assert f"{cfg} with --plan {plan}: [commission] prbs_pwm_pct = [35]" in err
    # flying needs a flight log: refused before anything is opened
    assert main(["commission", "--config", str(cfg)]) == 2
    assert "commission needs a flight log" in capsys.readouterr().err
    bad = tmp_path / "no-such-dir" / "f.png"
    assert main(["commission", "--config", str(cfg), "--log-dir", str(tmp_path / "logs"), "--plot", str(bad)]) == 2
    assert f"--plot '{bad}': the directory {bad.parent} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()                    # refused before anything was made


def test_a_vehicle_coasting_through_the_middle_is_not_taken_as_settled():
    """Within settle_tolerance_m for longer than the dwell, but moving (0.15 m/s, over the
    tolerance / (2 dwell) = 0.1 m/s the check allows): the excitation waits until it is still."""
    f = Fly(default_plan(**{**SHORT, "settle_tolerance_m": 1.0, "settle_dwell_s": 5.0}))
    z, near = 4.5, None
    while z < 7.0:
        t, cmd = f.tick(z)
        assert cmd is None and f.c.state == "settle", z
        if near is None and z >= 6.5:
            near = t                                     # from here within half the tolerance of where it stops
        z += 0.015
    f.until(lambda c: c.state == "excite", 7.0)
    assert f.c.phase_t0 >= near + 5.0 - 1e-9             # still for the dwell, then the first phase
