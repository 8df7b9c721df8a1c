"""A long run at speedup: hours of simulated time, watching memory, the loop's timing and the queues.

The real daemon (10 Hz, flight log on, as deployed) against the real
simulated vehicle, both at SPEEDUP.  Every second of wall time the resident
memory and CPU time of both processes are read from /proc.  At the end:

* memory: growth of each process after the warm-up (the first quarter), and
  its slope per simulated hour (least squares);
* the loop: ticks + skipped ticks against duration x rate (no drift: the
  deadlines are absolute), overruns, and the lateness median of the first and
  last tenth of the run (from the flight log's tick records);
* queues: the flight log's deepest queue at a drain and records lost; the
  vehicle's in-flight messages are bounded by its link model.

Used by ``make bench`` (section "soak", 3 simulated hours) and by
tests/integration/test_soak.py (20 simulated minutes).  Alone:
    .venv/bin/python -m bench.soak --hours 3 --speedup 60
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.procfs import cpu_s, rss_kb
from sim import harness

ROOT = Path(__file__).resolve().parent.parent


def run_soak(hours: float, speedup: float, tmp: Path, rate_hz: float = 10.0) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    duration_s = hours * 3600.0
    port = harness.free_udp_port()
    vcfg = harness.write_config(tmp / "v.toml", base=Path(harness.CONFIG_DIR / "vehicle.toml"),
                             sitl={"sensor_rate_hz": 20.0, "noise_m": 0.003, "depth_loss": 0.01})
    bcfg = harness.write_config(tmp / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                             setpoint={"source": "fixed", "depth_m": 5.0}, controller={"rate_hz": rate_hz},
                             log={"summary_period_s": 600.0})
    logdir, stats_f = tmp / "flightlog", tmp / "stats.json"
    vehicle = harness.start(["-m", "sim.cli", "vehicle", "--config", str(vcfg), "--endpoint",
                          f"udpin:127.0.0.1:{port}", "--initial-depth", "5", "--speedup", str(speedup),
                          "--json", str(tmp / "vehicle.json")], log_path=tmp / "vehicle.log")
    bridge = None
    samples = []                                  # (wall since start, daemon rss kB, daemon cpu s, vehicle rss, cpu)
    try:
        time.sleep(1.0)
        bridge = harness.start(["-m", "bridge.cli", "run", "--config", str(bcfg), "--speedup", str(speedup),
                             "--duration", str(duration_s), "--stats", str(stats_f), "--log-dir", str(logdir)],
                            log_path=tmp / "bridge.log")
        t0 = time.monotonic()
        limit = duration_s / speedup + 60.0
        while bridge.poll() is None and time.monotonic() - t0 < limit:
            time.sleep(1.0)
            row = (time.monotonic() - t0, rss_kb(bridge.pid), cpu_s(bridge.pid), rss_kb(vehicle.pid),
                   cpu_s(vehicle.pid))
            if None not in row:
                samples.append(row)
        if bridge.poll() is None:
            raise RuntimeError(f"soak: the daemon did not stop after {limit:.0f} s")
    finally:
        if bridge is not None:
            harness.stop(bridge)
        harness.stop(vehicle)
    if bridge.returncode != 0:
        raise RuntimeError(f"soak: depth-bridge exited {bridge.returncode}: {(tmp / 'bridge.log').read_text()[-800:]}")
    st = json.loads(stats_f.read_text())
    ticks = []
    for f in sorted(logdir.glob("*.jsonl")):
        with open(f) as fh:
            for line in fh:
                if line.startswith('{"type":"tick"'):
                    d = json.loads(line)
                    ticks.append((d["t_s"], d["lateness_s"]))
    t = np.array([x[0] for x in ticks])
    late = np.array([x[1] for x in ticks])
    n = len(late)
    a = np.array(samples)
    sim_h = a[:, 0] * speedup / 3600.0
    warm = sim_h >= 0.25 * sim_h[-1]

    def mem(col):
        kb = a[warm, col]
        slope = float(np.polyfit(sim_h[warm], kb, 1)[0]) if warm.sum() >= 3 else float("nan")
        return {"kb_after_warmup": int(kb[0]), "kb_end": int(kb[-1]), "kb_max": int(kb.max()),
                "growth_kb": int(kb[-1] - kb[0]), "slope_kb_per_sim_hour": slope}

    cpu = lambda col: 100.0 * (a[-1, col] - a[warm, col][0]) / (a[-1, 0] - a[warm, 0][0])  # noqa: E731
    fl = st["transports"].get("flightlog", {})
    return {
        "hours_simulated": hours, "speedup": speedup, "rate_hz": rate_hz, "wall_s": float(a[-1, 0]),
        "ticks": st["ticks"], "skipped_ticks": st["skipped_ticks"], "overruns": st["overruns"],
        "ticks_expected": int(round(duration_s * rate_hz)) + 1,
        "last_tick_t_s": float(t[-1]) if n else None,
        "tick_times_exact": bool(n and np.allclose(t, np.round(t * rate_hz) / rate_hz, rtol=0, atol=1e-9)),
        "lateness_median_first_tenth_ms": float(np.median(late[: n // 10]) * 1e3 / speedup) if n else None,
        "lateness_median_last_tenth_ms": float(np.median(late[-(n // 10):]) * 1e3 / speedup) if n else None,
        "daemon_memory": mem(1), "vehicle_memory": mem(3),
        "daemon_cpu_pct": cpu(2), "vehicle_cpu_pct": cpu(4),
        "flightlog_tick_lines": n,
        "flightlog_records": fl.get("records"), "flightlog_lost": fl.get("lost"),
        "flightlog_queue_max": fl.get("queue_max"), "flightlog_files": len(fl.get("files", [])),
        "samples_accepted": st["samples_accepted"], "failsafe_entries": st["failsafe_entries"],
    }


def bench_soak(opts) -> dict:
    hours, speedup = (0.25, 30.0) if getattr(opts, "quick", False) else (3.0, 60.0)
    r = run_soak(hours, speedup, Path(tempfile.mkdtemp(prefix="bench-soak-")))
    dm, vm = r["daemon_memory"], r["vehicle_memory"]
    rows = [
        ("soak: simulated / wall", f"{hours:g} h / {r['wall_s']:.0f} s", "", f"speedup {speedup:g}, 10 Hz, "
         "flight log on, 1 % depth loss"),
        ("soak: ticks / expected, skipped, overruns", f"{r['ticks']} / {r['ticks_expected']}, {r['skipped_ticks']}, "
         f"{r['overruns']}", "", "deadlines are absolute: no drift"),
        ("soak: lateness median, first / last tenth", f"{r['lateness_median_first_tenth_ms']:.3f} / "
         f"{r['lateness_median_last_tenth_ms']:.3f}", "ms wall", ""),
        ("soak: daemon RSS after warm-up / end, slope", f"{dm['kb_after_warmup']} / {dm['kb_end']}, "
         f"{dm['slope_kb_per_sim_hour']:+.1f}", "kB, kB per sim. hour", "warm-up: the first quarter"),
        ("soak: vehicle RSS after warm-up / end", f"{vm['kb_after_warmup']} / {vm['kb_end']}", "kB", ""),
        ("soak: flight log deepest queue, lost", f"{r['flightlog_queue_max']}, {r['flightlog_lost']}", "records",
         f"{r['flightlog_tick_lines']} tick records on disk for {r['ticks']} ticks"),
    ]
    return {"rows": rows, **r}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=3.0)
    ap.add_argument("--speedup", type=float, default=60.0)
    ap.add_argument("--dir", default=None)
    a = ap.parse_args(argv)
    r = run_soak(a.hours, a.speedup, Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="soak-")))
    print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
