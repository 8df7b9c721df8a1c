"""Daemon benchmarks: the cost of one tick in-process, and the real loop against the SITL vehicle.

Registered in bench/run.py as "tick" and "loop".
"""
from __future__ import annotations

import gc
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridge.common.mavlink_codec import connect, override_channels, pwm_pct_to_us
from bridge.daemon import Daemon
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthSample
from controller.complementary import ComplementaryController
from sim import harness

from bench.procfs import cpu_s, rss_kb, run_s
from bench.stats import percentile


def bench_tick(opts) -> dict:
    """One whole tick of the daemon (newest sample, failsafes, step, quantise, encode and send),
    against a bare pymavlink encode-and-send of the same RC override plus a bare controller step."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-tick-"))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)       # the "autopilot": receives, never reads
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    cfg = DaemonConfig(harness.write_config(tmp / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                                         setpoint={"source": "fixed", "depth_m": 5.0},
                                         failsafe={"startup_timeout_s": 600.0, "heartbeat_timeout_s": 60.0}))
    d = Daemon(cfg)
    d.node.ap_heartbeat_t = d.node.vehicle_heard_t = 0.0
    T = d.period_s
    n_batches, per = (60, 200) if opts.quick else (300, 500)
    samples = [DepthSample(i * T, 5.0 + 0.01 * ((i % 50) - 25) / 25) for i in range(per)]
    bare_conn = connect(f"udpout:127.0.0.1:{port}", 255, 191)
    ctrl = ComplementaryController(cfg.controller)
    chans = override_channels([3], pwm_pct_to_us(10))
    k = [0]

    def daemon_ticks():
        base = k[0]
        for i in range(per):
            s = samples[i]
            d.validator.latest = s
            d.tick(s.t_s, 0.0)
        k[0] = base + per

    def bare():
        mav = bare_conn.mav
        for i in range(per):
            ctrl.step(5.0, samples[i].depth_m)
            mav.rc_channels_override_send(1, 1, *chans)

    gc.disable()
    tt, tb = [], []
    try:
        for _ in range(n_batches):
            t0 = time.perf_counter_ns()
            daemon_ticks()
            t1 = time.perf_counter_ns()
            bare()
            t2 = time.perf_counter_ns()
            tt.append((t1 - t0) / per / 1e3)
            tb.append((t2 - t1) / per / 1e3)
    finally:
        gc.enable()
        sink.close()
        bare_conn.close()
        d.close()
    med_t, med_b = statistics.median(tt), statistics.median(tb)
    rows = [
        ("daemon tick median", round(med_t, 2), "us", f"{n_batches} batches of {per} ticks, MAVLink out"),
        ("daemon tick p99", round(percentile(tt, 0.99), 2), "us", "99th percentile of the per-batch means"),
        ("bare step + pymavlink send median", round(med_b, 2), "us", "the same messages, nothing else"),
        ("daemon tick / bare", round(med_t / med_b, 2), "x", "cost of the loop's bookkeeping"),
    ]
    return {"rows": rows, "tick_us": tt, "bare_us": tb}


def run_loop(rate_hz: float, duration_s: float, tmp: Path, sensor_hz: float = 20.0, code_root: Path | None = None,
             mavlink: dict | None = None, trace: bool = True) -> dict:
    """The real daemon against the real SITL vehicle at one control rate, on the wall clock.

    ``code_root``: run both programs from another checkout of the project (the
    before/after comparison runs an earlier commit's code beside this one).
    ``mavlink``: further [mavlink] keys for the daemon (e.g. receive = "on_arrival").
    ``trace``: write the per-tick trace (off: the daemon as deployed; no sample-age figure)."""
    where = {} if code_root is None else {"extra_env": {"PYTHONPATH": str(code_root)}, "cwd": str(code_root)}
    conf = Path(code_root) / "config" if code_root is not None else harness.CONFIG_DIR   # each version's own schema
    port = harness.free_udp_port()
    cfg = harness.write_config(tmp / f"b{rate_hz:g}.toml", base=conf / "bridge.toml",
                            mavlink={"endpoint": f"udpout:127.0.0.1:{port}", **(mavlink or {})},
                            setpoint={"source": "fixed", "depth_m": 5.0}, controller={"rate_hz": float(rate_hz)},
                            log={"summary_period_s": 3600.0})
    vcfg = harness.write_config(tmp / "v.toml", base=conf / "vehicle.toml", sitl={"sensor_rate_hz": sensor_hz})
    stats_f, trace_f = tmp / f"stats{rate_hz:g}.json", tmp / f"trace{rate_hz:g}.csv"
    vehicle = harness.start(["-m", "sim.cli", "vehicle", "--config", str(vcfg), "--endpoint",
                          f"udpin:127.0.0.1:{port}", "--initial-depth", "5"], log_path=tmp / "vehicle.log", **where)
    time.sleep(0.5)
    env = dict(os.environ, **where.get("extra_env", {}))
    bridge = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration",
                               str(duration_s), "--stats", str(stats_f)] + (["--trace", str(trace_f)] if trace else []),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=where.get("cwd"))
    rss = []
    t0 = time.monotonic()
    while True:                              # wait4, not Popen.poll: it hands back the child's rusage
        pid, status, ru = os.wait4(bridge.pid, os.WNOHANG)
        if pid:
            bridge.returncode = os.waitstatus_to_exitcode(status)
            break
        time.sleep(1.0)
        r, c = rss_kb(bridge.pid), run_s(bridge.pid)
        if c is None:
            c = cpu_s(bridge.pid)
        if r is not None and c is not None:
            rss.append((round(time.monotonic() - t0, 1), r, c))
        if time.monotonic() - t0 > duration_s + 30:
            bridge.terminate()
    cpu_total_s = ru.ru_utime + ru.ru_stime
    harness.stop(vehicle)
    # Steady state: from 3 s in (start-up and imports done) to the last sample.
    steady = [x for x in rss if x[0] >= 3.0]
    if len(steady) >= 2:
        (ta, _, ca), (tb, _, cb) = steady[0], steady[-1]
        cpu_pct = 100.0 * (cb - ca) / (tb - ta)
    else:
        cpu_pct = float("nan")
    st = json.loads(stats_f.read_text())
    old = None
    if trace:
        tr = harness.from_first_control(harness.read_trace(trace_f))
        old = int((tr["sample_age_s"] > 1.0 / sensor_hz + 0.002).sum())
    return {"rate_hz": rate_hz, "duration_s": duration_s, "ticks": st["ticks"], "overruns": st["overruns"],
            "skipped_ticks": st["skipped_ticks"], "stale_ticks": st["stale_ticks"],
            "lateness_median_ms": st["lateness_median_s"] * 1e3, "lateness_p99_ms": st["lateness_p99_s"] * 1e3,
            "lateness_max_ms": st["lateness_max_s"] * 1e3, "ticks_with_sample_older_than_sensor_period": old,
            "cpu_s_total": cpu_total_s, "cpu_pct_of_core": cpu_pct,
            "rss_kb_first": steady[0][1] if steady else None, "rss_kb_last": steady[-1][1] if steady else None,
            "rss_samples": rss}


def bare_sleep_loop(rate_hz: float, duration_s: float) -> dict:
    """The machine's floor: a Python loop that only sleeps to each deadline, no I/O, no work.

    Its overruns are what the scheduler and the hypervisor alone cause; the
    daemon cannot do better than this on the same machine in the same run."""
    T = 1.0 / rate_hz
    t0 = time.monotonic()
    k = overruns = 0
    late = []
    while k * T < duration_s:
        deadline = t0 + k * T
        w = deadline - time.monotonic()
        if w > 0:
            time.sleep(w)
        lt = time.monotonic() - deadline
        if lt > T:
            overruns += 1
            k += int(lt // T)
            lt -= int(lt // T) * T
        late.append(lt)
        k += 1
    return {"ticks": len(late), "overruns": overruns, "lateness_median_ms": percentile(late, 0.5) * 1e3,
            "lateness_p99_ms": percentile(late, 0.99) * 1e3, "lateness_max_ms": max(late) * 1e3}


def bench_loop(opts) -> dict:
    """Loop timing at 10, 50, 100 and 400 Hz; CPU per simulated second; resident memory over the run.

    CPU at 10 Hz is also measured as deployed (no trace file), reading the
    sockets once per tick (the default) and waking for every datagram
    ([mavlink] receive = "on_arrival"), three alternated runs each: the
    ratio of the medians, in one run, is what reading per tick saves.  CPU
    is the scheduler's nanosecond sum (/proc/PID/task/*/schedstat).  400 Hz is
    judged beside a bare sleep loop at the same rate, the machine's floor."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    plan = [(10, 30), (50, 30), (100, 30), (400, 60)] if not opts.quick else [(10, 5), (100, 5), (400, 5)]
    runs = []
    rows = []
    for rate, dur in plan:
        r = run_loop(rate, dur, tmp)
        runs.append(r)
        rows += [
            (f"{rate} Hz lateness median / p99 / max", f"{r['lateness_median_ms']:.3f} / {r['lateness_p99_ms']:.3f} / "
             f"{r['lateness_max_ms']:.2f}", "ms", f"{r['ticks']} ticks in {dur} s, real time"),
            (f"{rate} Hz overruns", r["overruns"], "", f"skipped {r['skipped_ticks']}"),
            (f"{rate} Hz ticks on a sample older than 50 ms", r["ticks_with_sample_older_than_sensor_period"], "",
             "20 Hz sensor"),
            (f"{rate} Hz CPU, steady state", round(r["cpu_pct_of_core"], 2), "% of a core",
             f"per simulated second, from 3 s in; {r['cpu_s_total']:.2f} s CPU with start-up"),
            (f"{rate} Hz RSS from 3 s / at the end", f"{r['rss_kb_first']} / {r['rss_kb_last']}", "kB",
             "sampled every 1 s"),
        ]
        if rate == 10:
            # CPU as deployed (no trace), both receive modes, alternated so the machine's drift
            # falls on both; medians of the runs.
            n_cpu, d_cpu = (3, 20) if not opts.quick else (1, 5)
            cpu = {"per_tick": [], "on_arrival": []}
            for _ in range(n_cpu):
                for mode in cpu:
                    c = run_loop(rate, d_cpu, tmp, mavlink={"receive": mode}, trace=False)
                    cpu[mode].append(c["cpu_pct_of_core"])
            med = {m: statistics.median(v) for m, v in cpu.items()}
            runs.append({"rate_hz": rate, "cpu_pct_no_trace": cpu})
            rows += [(f"{rate} Hz CPU as deployed (no trace), per tick / on arrival, median of {n_cpu}",
                      f"{med['per_tick']:.2f} / {med['on_arrival']:.2f}", "% of a core",
                      f"ratio {med['per_tick'] / med['on_arrival']:.2f}; runs "
                      + ", ".join(f"{x:.2f}" for x in cpu["per_tick"]) + " / "
                      + ", ".join(f"{x:.2f}" for x in cpu["on_arrival"]))]
        if rate == 400:
            b = bare_sleep_loop(rate, dur)
            rows += [(f"{rate} Hz bare sleep loop (the machine's floor): overruns; p99 / max",
                      f"{b['overruns']}; {b['lateness_p99_ms']:.3f} / {b['lateness_max_ms']:.2f}", "ms",
                      f"{b['ticks']} ticks, no I/O; the daemon beside it: {r['overruns']} overruns")]
            runs.append({"rate_hz": rate, "bare_sleep_loop": b})
    return {"rows": rows, "runs": runs}
