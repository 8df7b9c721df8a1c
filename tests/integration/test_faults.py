"""The depth stream under faults: loss, bursts, delay and jitter, duplicates, reordering, a stuck reading.

Each case is a real simulated vehicle and a real daemon on 127.0.0.1, at 2x.
The vehicle impairs its own link ([sitl] depth_loss, depth_jitter_s,
depth_duplicate) or its sensor (--fault), and writes a send log: every depth
message it put on the link, with its stamp, reading and monotonic time.  From
that log alone the test predicts what the daemon must do, and checks:

* the loop stays on time: no overrun, tick lateness bounded;
* every message the vehicle sent is accounted for: accepted, or rejected as a
  duplicate or as older than the newest (exactly as many as the log says);
* depth_stale is in force exactly while the sample age is over the limit (and
  for recovery_s after), and it happens once per gap in the log longer than the
  limit, never otherwise;
* a stuck reading becomes depth_frozen once it has not changed for the limit.

The seven cases run side by side (one vehicle and one daemon each) to keep the
suite short; the timing figures are taken after the last process has started.
"""
import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from sim import harness

pytestmark = [pytest.mark.integration, pytest.mark.timing]

SPEEDUP = 2.0                # a 50 ms wall period: fourteen processes share two cores
SIM_S = 40.0                 # the vehicle's run; the daemon outlives it
RATE_HZ = 10.0
TIMEOUT_S = 1.0              # [depth] timeout_s
RECOVERY_S = 2.0
FROZEN_S = 1.5
SENSOR_HZ = 20.0
STALE, FROZEN = 3, 2         # trace failsafe codes: depth_stale -> surface, depth_frozen -> neutral
AMBIGUOUS_S = 0.15           # a gap this close to the limit may or may not trip it, by a tick's phase

CASES = {
    "loss-1pct": ({"depth_loss": 0.01}, []),
    "loss-10pct": ({"depth_loss": 0.10}, []),
    "loss-50pct": ({"depth_loss": 0.50}, []),
    "burst": ({"depth_loss": 0.01}, ["--fault", "depth-dropout:12:15"]),
    "delay-jitter": ({"delay_s": 0.2, "depth_jitter_s": 0.15}, []),
    "duplicates": ({"depth_duplicate": 0.2, "depth_jitter_s": 0.03}, []),
    "stuck": ({}, ["--fault", "depth-stuck:12:16"]),
}


def read_send_log(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        # the daemon's depth source only (the autopilot also streams GLOBAL_POSITION_INT)
        rows = [r for r in csv.DictReader(f) if r["kind"] == "depth" and r["peer"] == "1"
                and r["message"] == "SCALED_PRESSURE2"]
    return {"stamp_ms": np.array([int(r["stamp_ms"]) for r in rows]),
            "depth_m": np.array([float(r["depth_m"]) for r in rows]),
            "mono_s": np.array([float(r["mono_s"]) for r in rows])}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    procs, out = [], {}
    try:
        for name, (link, faults) in CASES.items():
            d = tmp / name
            d.mkdir()
            port = harness.free_udp_port()
            vcfg = harness.write_config(d / "v.toml", base=Path(harness.CONFIG_DIR / "vehicle.toml"),
                                     sitl={"sensor_rate_hz": SENSOR_HZ, "noise_m": 0.003, "seed": 7, **link})
            bcfg = harness.write_config(d / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                                     setpoint={"source": "fixed", "depth_m": 5.0},
                                     controller={"rate_hz": RATE_HZ}, depth={"timeout_s": TIMEOUT_S},
                                     failsafe={"recovery_s": RECOVERY_S, "depth_frozen_s": FROZEN_S,
                                               "depth_frozen_action": "neutral", "heartbeat_timeout_s": 30.0},
                                     log={"summary_period_s": 3600.0})
            procs.append(harness.start(["-m", "sim.cli", "vehicle", "--config", str(vcfg), "--endpoint",
                                     f"udpin:127.0.0.1:{port}", "--initial-depth", "5", "--speedup", str(SPEEDUP),
                                     "--duration", str(SIM_S), "--send-log", str(d / "sent.csv"),
                                     "--json", str(d / "vehicle.json"), *faults], log_path=d / "vehicle.log"))
            procs.append(harness.start(["-m", "bridge.cli", "run", "--config", str(bcfg), "--speedup", str(SPEEDUP),
                                     "--duration", str(SIM_S + 10.0), "--stats", str(d / "stats.json"),
                                     "--trace", str(d / "trace.csv")], log_path=d / "bridge.log"))
            out[name] = d
        started = time.monotonic()
        # The machine's floor, in the same run: a bare Python loop at the daemons' wall rate that
        # only sleeps to its deadlines, beside the fourteen processes.  What it suffers is the
        # scheduler's and the VM's, not any daemon's.
        floor = harness.start(["-c", "import json, sys; from bench.daemon_bench import bare_sleep_loop; "
                                  f"print(json.dumps(bare_sleep_loop({RATE_HZ * SPEEDUP}, {SIM_S / SPEEDUP - 3.0})))"],
                           log_path=tmp / "floor.json")
        procs.append(floor)
        for p in procs:
            p.wait(timeout=(SIM_S + 10.0) / SPEEDUP + 60)
        for p in procs:
            assert p.returncode == 0, (p.args, p.log.read_text()[-2000:])
    finally:
        for p in procs:
            harness.stop(p)
    out_floor = json.loads((tmp / "floor.json").read_text())
    return {name: (d, started, out_floor) for name, d in out.items()}


def load(runs, name):
    d, started, _floor = runs[name]
    sent = read_send_log(d / "sent.csv")
    tr = harness.read_trace(d / "trace.csv")
    stats = json.loads((d / "stats.json").read_text())
    # Only the ticks while the vehicle was sending (it stops first), and the first sample on.
    live = np.isfinite(tr["depth_m"]) | np.isfinite(tr["sample_age_s"])
    first = int(np.flatnonzero(live)[0])
    end = int(np.searchsorted(tr["tx_mono_s"], sent["mono_s"][-1]))
    tr = {k: v[first:end] for k, v in tr.items()}
    return sent, tr, stats, started


def reference_stale(t, age):
    """The specification of depth_stale: in force from the first tick whose sample is
    older than the limit, until the age has been within it for recovery_s."""
    active, since, out = False, None, []
    for ti, a in zip(t, age):
        stale = not a <= TIMEOUT_S              # no sample (NaN) is stale too
        if not active:
            active = stale
        elif not stale:
            since = ti if since is None else since
            if ti - since >= RECOVERY_S:
                active, since = False, None
        else:
            since = None
        out.append(active)
    return np.array(out)


def gaps_s(sent):
    """Simulated seconds between consecutive messages the daemon would accept (newest stamp only)."""
    keep = sent["stamp_ms"] > np.maximum.accumulate(np.r_[-1, sent["stamp_ms"][:-1]])
    return np.diff(sent["mono_s"][keep]) * SPEEDUP


def episodes(mask):
    m = np.r_[False, mask]
    return int(np.sum(m[1:] & ~m[:-1]))


def _overruns_wall_s(tr, started):
    """Monotonic times of the skipped ticks, from a second after the last daemon started."""
    after = tr["tx_mono_s"] > started + 1.0
    t, mono = tr["t_s"][after], tr["tx_mono_s"][after]
    return mono[1:][np.diff(t) > 1.5 / RATE_HZ]                    # a skipped tick: an overrun


def _own_overruns(mine, others, window_s=0.2, shared_by=3):
    """The overruns of one daemon that fewer than shared_by of the others had within window_s."""
    return [float(w) for w in mine if sum(bool(np.any(np.abs(o - w) < window_s)) for o in others) < shared_by]


def test_a_lone_overrun_is_told_from_a_machine_stall():
    others = [np.array([10.0, 30.05]), np.array([10.1]), np.array([9.95, 50.0]), np.array([]), np.array([10.02]),
              np.array([70.0])]
    assert _own_overruns(np.array([10.0]), others) == []             # four daemons at once: the machine
    assert _own_overruns(np.array([30.0]), others) == [30.0]         # one other only: this loop's own
    assert _own_overruns(np.array([10.0, 50.0]), others) == [50.0]


@pytest.mark.parametrize("name", list(CASES))
def test_loop_stays_on_time(runs, name):
    sent, tr, stats, started = load(runs, name)
    # Fourteen processes importing numpy and scipy at once may make the first
    # daemons late while they start; judged from a second after the last one did.
    after = tr["tx_mono_s"] > started + 1.0
    # No overrun of this daemon's own.  The seven daemons share one monotonic clock: an overrun
    # that at least three of the other six also had within 0.2 s is the machine stalling all of
    # them at once (two cores, fourteen processes, a VM), not this loop; CI saw exactly that,
    # five of the seven overrunning once at the same instant.  One seen alone fails the test.
    mine = _overruns_wall_s(tr, started)
    others = [_overruns_wall_s(load(runs, n)[1], started) for n in CASES if n != name]
    own = _own_overruns(mine, others)
    assert not own, f"{len(own)} overruns of this daemon alone (of {len(mine)}); whole run: {stats['overruns']}"
    assert len(mine) <= 2, f"{len(mine)} overruns, even if shared: the machine stalled too often to judge"
    late_wall_ms = tr["lateness_s"][after] / SPEEDUP * 1e3
    # On time, in wall milliseconds, against the floor measured beside it: the median within
    # a millisecond of the bare loop's (a tick's own work, with fourteen processes on two cores),
    # the 99th percentile within 12 ms of its (a quarter of the 50 ms wall period at 2x).
    floor = runs[name][2]
    med, p99 = np.median(late_wall_ms), np.percentile(late_wall_ms, 99)
    assert med < floor["lateness_median_ms"] + 1.0 and p99 < floor["lateness_p99_ms"] + 12.0, (med, p99, floor)


@pytest.mark.parametrize("name", list(CASES))
def test_every_message_is_accepted_or_rejected_for_its_reason(runs, name):
    sent, tr, stats, _ = load(runs, name)
    stamps = sent["stamp_ms"]
    newest_before = np.maximum.accumulate(np.r_[-1, stamps[:-1]])
    late = int(np.sum(stamps < newest_before))
    repeated = int(np.sum(stamps == newest_before))
    rej = stats["samples_rejected"]
    assert rej["stale_stamp"] == late and rej["duplicate"] == repeated, (rej, late, repeated)
    assert sum(rej.values()) == late + repeated, rej
    assert stats["samples_accepted"] == len(stamps) - late - repeated
    veh = json.loads((runs[name][0] / "vehicle.json").read_text())["counters"]
    link = CASES[name][0]
    if "depth_loss" in link:            # the loss rate is what was asked for (4 sigma of a binomial)
        n, p = veh["depth_samples_lost"] + veh["depth_samples_sent"], link["depth_loss"]
        assert abs(veh["depth_samples_lost"] - n * p) <= 4 * math.sqrt(n * p * (1 - p)) + 1
    if name == "delay-jitter":
        assert late > 20, "a jitter of three sample periods should reorder many messages"
    if name == "duplicates":
        assert repeated + late >= 0.1 * len(stamps)


@pytest.mark.parametrize("name", list(CASES))
def test_depth_stale_is_in_force_exactly_when_the_limits_say(runs, name):
    sent, tr, stats, _ = load(runs, name)
    t, age, code = tr["t_s"], tr["sample_age_s"], tr["failsafe"]
    # 1. The daemon's state machine against the specification, tick by tick.
    np.testing.assert_array_equal(code == STALE, reference_stale(t, age))
    # 2. The ages it saw against the vehicle's log: one episode per gap over the limit.
    g = gaps_s(sent)
    assert not np.any(np.abs(g - TIMEOUT_S) < AMBIGUOUS_S), f"a gap within {AMBIGUOUS_S} s of the limit: {g.max()}"
    expected = int(np.sum(g > TIMEOUT_S))
    assert episodes(code == STALE) == expected, (episodes(code == STALE), expected, np.sort(g)[-5:])
    assert stats["failsafe_entries"]["depth_stale"] >= expected       # + the one after the vehicle stopped
    if name == "burst":
        assert expected == 1
        i = int(np.flatnonzero(code == STALE)[0])
        assert TIMEOUT_S < age[i] <= TIMEOUT_S + 1 / RATE_HZ + 0.01   # the first tick past the limit
        on = np.flatnonzero(code == STALE)
        # in force for the gap, less the limit, plus the recovery time (to a tick)
        dur = t[on[-1]] - t[on[0]] + 1 / RATE_HZ
        assert abs(dur - (g.max() - TIMEOUT_S + RECOVERY_S)) <= 2 / RATE_HZ + 0.05, dur
    else:
        assert expected == 0, f"{name}: the seed gave a gap over the limit: {np.sort(g)[-3:]}"


@pytest.mark.parametrize("name", list(CASES))
def test_a_stuck_reading_is_depth_frozen_after_its_limit(runs, name):
    sent, tr, stats, _ = load(runs, name)
    code, t = tr["failsafe"], tr["t_s"]
    z, mono = sent["depth_m"], sent["mono_s"]
    # Runs of the same reading in the log: how long (simulated seconds) from the
    # run's first message to its last, and when the next different one came.
    first = np.flatnonzero(np.r_[True, z[1:] != z[:-1]])
    last = np.r_[first[1:] - 1, len(z) - 1]
    lengths = (mono[last] - mono[first]) * SPEEDUP
    if name != "stuck":
        assert lengths.max() < FROZEN_S - AMBIGUOUS_S
        assert not np.any(code == FROZEN) and stats["failsafe_entries"]["depth_frozen"] == 0
        return
    # the 4 s window, less one sample period
    assert np.sum(lengths > FROZEN_S) == 1 and abs(lengths.max() - (4.0 - 1 / SENSOR_HZ)) < 0.1, lengths.max()
    assert stats["failsafe_entries"]["depth_frozen"] == 1
    on = np.flatnonzero(code == FROZEN)
    # The tick's time on the monotonic clock; the stuck run began at its first message.
    t_mono = tr["tx_mono_s"]
    k = int(np.argmax(lengths))
    stuck_from = mono[first[k]]
    held = (t_mono[on[0]] - stuck_from) * SPEEDUP
    assert FROZEN_S < held <= FROZEN_S + 1 / RATE_HZ + 0.02, held
    held_before = (t_mono[on[0] - 1] - stuck_from) * SPEEDUP
    assert held_before <= FROZEN_S + 0.02
    # While frozen: thrusters neutral, ballast stopped (the configured action), then back in control
    # recovery_s after the reading moves again.
    assert np.all(tr["pwm_cmd"][on] == 0) and np.all(tr["ballast_cmd"][on] == 0)
    moved = mono[first[k + 1]]
    cleared = (t_mono[on[-1]] - moved) * SPEEDUP + 1 / RATE_HZ
    assert abs(cleared - RECOVERY_S) <= 1 / RATE_HZ + 0.05, cleared
    assert np.all(code[on[-1] + 1:] == 0)
