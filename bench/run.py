"""Benchmarks: the controller's step, a daemon tick, the paper's 300 s run, a 24 h mission, the real
loop at 10 to 400 Hz, end-to-end latency over UDP and CAN, a soak of hours at speedup, fleet scale,
and the daemon's start-up time and memory.

    .venv/bin/python -m bench.run --out out/bench            (make bench)
    .venv/bin/python -m bench.run --out out/bench --only step

Writes OUT/bench.json (every figure, plus date, Python, platform, CPU
count) and OUT/bench.md (a Markdown table), and prints the table.

It also keeps the project's benchmark report, docs/bench/report.md (see
--report-dir), generated from docs/bench/results.json: the table rows of
the latest run of each section, with when and where it ran.  A run
replaces the sections it ran and keeps the others, so ``--only NAME``
updates one section; the report lists the sections in BENCHMARKS order.
``--quick`` runs check the bench, their figures mean nothing, and they
leave the report alone.

Each benchmark is a function in BENCHMARKS: it takes the parsed options
and returns a dict with "rows" (a list of (figure, value, unit, note) for
the table) and any further figures for the JSON.  Add a section by
adding a function and an entry.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

from controller.complementary import ComplementaryController
from sim.scenarios import SCENARIOS, run
from sim.vehicle_config import load_vehicle
from bench.daemon_bench import bench_loop, bench_tick
from bench.latency import bench_latency
from bench.soak import bench_soak
from bench.before_after import bench_before_after
from bench.fleet import bench_fleet
from bench.flood import bench_flood
from bench.startup import bench_startup
from bench.shore_web import bench_shore_web
from bench.stats import percentile

ROOT = Path(__file__).resolve().parent.parent


def _batches_ns(fns: list[Callable[[], None]], n_batches: int) -> list[list[int]]:
    """Wall time of n_batches runs of each fn (each fn runs one batch), in ns.

    The functions are timed in turn, batch by batch, so a change of machine
    load hits all of them alike and their ratio stays meaningful.  GC is
    off while timing.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        out: list[list[int]] = [[] for _ in fns]
        for _ in range(n_batches):
            for fn, times in zip(fns, out):
                t0 = time.perf_counter_ns()
                fn()
                times.append(time.perf_counter_ns() - t0)
        return out
    finally:
        if was:
            gc.enable()


# --- 1. one controller step -----------------------------------------------------------

# The step's arithmetic, counted from controller/complementary.py: the
# Fig. 5 loop (A section, B feedthrough solve, B section: 9 multiply-adds),
# two second-order cascades for P1 and P2 (4 sections x 3 = 12), and two
# quantisers (~4) - about 25 floating-point multiply-adds.
STEP_MULADDS = 25


def _bare_muladds(e: float) -> float:
    """A bare Python function doing STEP_MULADDS float multiply-adds (no object state)."""
    a = 0.5 * e + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    a = 0.5 * a + 0.1
    return a


def bench_step(opts) -> dict:
    """One controller step (the paper's controller), against a bare function doing its arithmetic."""
    batch, n_batches = opts.step_batch, opts.step_batches
    ctrl = ComplementaryController()
    # a realistic, unsaturated operating point that moves (not a constant)
    depths = [5.0 + 0.3 * ((i % 97) / 97.0 - 0.5) for i in range(batch)]
    step = ctrl.step

    def run_step():
        for z in depths:
            step(5.0, z)

    def run_bare():
        for z in depths:
            _bare_muladds(z)

    run_step(), run_bare()                      # warm up
    step_ns, bare_ns = _batches_ns([run_step, run_bare], n_batches)
    per_step = [t / batch / 1e3 for t in step_ns]    # us per call
    per_bare = [t / batch / 1e3 for t in bare_ns]
    med, p99 = statistics.median(per_step), percentile(per_step, 0.99)
    bmed, bp99 = statistics.median(per_bare), percentile(per_bare, 0.99)
    ratio = med / bmed
    return {
        "batch_calls": batch, "batches": n_batches,
        "step_median_us": med, "step_p99_us": p99, "step_min_us": min(per_step),
        "bare_median_us": bmed, "bare_p99_us": bp99, "bare_muladds": STEP_MULADDS,
        "step_over_bare": ratio,
        "rows": [
            ("step() median", f"{med:.2f}", "us/call", f"{n_batches} batches of {batch} calls"),
            ("step() p99", f"{p99:.2f}", "us/call", "99th percentile of the per-batch means"),
            (f"bare {STEP_MULADDS} mul-adds median", f"{bmed:.2f}", "us/call", "plain Python function, same batches"),
            ("step() / bare", f"{ratio:.1f}", "x", "cost of the step over its arithmetic alone"),
        ],
    }


def bench_step_options(opts) -> dict:
    """The step of the study's option sets on the paper's profile, timed batch by batch in turn."""
    from controller import make_controller
    from controller.profiles import paper_profile
    from controller.presets import preset_params as controller_params
    batch, n_batches = opts.step_batch, max(30, opts.step_batches // 5)
    sets = (("paper", 0.0), ("scheduled", 0.0), ("preview", 0.0), ("preview", 0.2))
    # a climb: the setpoint moves, the feedforward and the identifier work (not a constant)
    zs = [paper_profile(100.0 + 0.1 * i) + 0.01 for i in range(batch)]
    fns, labels = [], []
    for name, delay in sets:
        ctrl = make_controller(controller_params(name, "leaky", sensor_delay_s=delay))
        step, lead = ctrl.step, ctrl.preview_s

        def run(step=step, lead=lead):
            for i, z in enumerate(zs):
                t = 100.0 + 0.1 * i
                step(paper_profile(t), z, paper_profile(t + lead))
        run()
        fns.append(run)
        labels.append(name + (f", sensor delay {delay:g} s" if delay else ""))
    times = _batches_ns(fns, n_batches)
    med = [statistics.median(t) / batch / 1e3 for t in times]
    out = {"batch_calls": batch, "batches": n_batches,
           "median_us": dict(zip(labels, med)), "rows": []}
    for lab, m in zip(labels, med):
        out["rows"].append((f"step() median, {lab}", f"{m:.2f}", "us/call",
                            f"{m / med[0]:.2f} x paper; {n_batches} batches of {batch}, in turn"))
    return out


# --- 2. the paper's 300 s run end to end --------------------------------------------

def _time_runs(name: str, repeats: int, duration_s: float | None = None) -> tuple[list[float], object]:
    vp, cp = load_vehicle()
    scn = SCENARIOS[name]
    walls, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = run(scn, vp, cp, duration_s=duration_s)
        walls.append(time.perf_counter() - t0)
    return walls, result


def bench_paper_neutral(opts) -> dict:
    """The paper's 300 s scenario simulated offline, end to end (controller, plant, trace)."""
    run(SCENARIOS["paper-neutral"], *load_vehicle(), duration_s=10.0)    # warm up
    walls, r = _time_runs("paper-neutral", opts.neutral_repeats)
    med = statistics.median(walls)
    sim_s = r.figures["duration_s"]
    ticks = len(r.trace["t_s"])
    return {
        "repeats": len(walls), "walls_s": walls, "median_wall_s": med, "sim_s": sim_s,
        "ticks": ticks, "real_time_factor": sim_s / med, "us_per_tick": med / ticks * 1e6,
        "rows": [
            ("paper-neutral 300 s, median wall", f"{med * 1e3:.1f}", "ms", f"{len(walls)} runs, {ticks} ticks, RK4 x5"),
            ("paper-neutral real-time factor", f"{sim_s / med:.0f}", "x", "300 s / median wall"),
            ("paper-neutral per tick", f"{med / ticks * 1e6:.1f}", "us", "controller + plant + trace"),
        ],
    }


# --- 3. a 24-hour mission --------------------------------------------------------------

def bench_mission_24h(opts) -> dict:
    """A 24-hour trim mission at 10 Hz simulated offline."""
    duration = opts.mission_hours * 3600.0
    walls, r = _time_runs("paper-trim", opts.mission_repeats, duration_s=duration)
    best, med = min(walls), statistics.median(walls)
    f = r.figures
    return {
        "repeats": len(walls), "walls_s": walls, "median_wall_s": med, "sim_s": duration,
        "ticks": len(r.trace["t_s"]), "real_time_factor": duration / med,
        "final_error_m": f["final_error_m"], "final_tank_kg": f["final_tank_kg"],
        "rows": [
            (f"paper-trim {opts.mission_hours:g} h at 10 Hz, wall", f"{med:.2f}", "s",
             f"median of {len(walls)} (best {best:.2f} s), {len(r.trace['t_s'])} ticks"),
            (f"paper-trim {opts.mission_hours:g} h real-time factor", f"{duration / med:.0f}", "x",
             f"final error {f['final_error_m']:+.3f} m, tank {f['final_tank_kg'] * 1e3:.2f} g"),
        ],
    }


BENCHMARKS: dict[str, Callable[[argparse.Namespace], dict]] = {
    "step": bench_step,
    "step-options": bench_step_options,
    "tick": bench_tick,
    "paper-neutral": bench_paper_neutral,
    "mission-24h": bench_mission_24h,
    "loop": bench_loop,
    "latency": bench_latency,
    "soak": bench_soak,
    "before-after": bench_before_after,
    "fleet": bench_fleet,
    "flood": bench_flood,
    "startup": bench_startup,
    "shore-web": bench_shore_web,
}


# --- output ------------------------------------------------------------------------------

REPORT_DIR = ROOT / "docs" / "bench"
REPORT_HEAD = """# Benchmark report

Generated by `make bench` (`python -m bench.run`); do not edit: the next run
rewrites it. Each section is the latest run of that benchmark, from
`docs/bench/results.json`; `python -m bench.run --only NAME` updates one
section. Each gives the date, the machine and the load average at its
start: figures from different runs, or from a busy machine, compare
loosely. What each figure measures is in the benchmark's own module
under `bench/`.
"""

def _table(results: dict[str, dict]) -> str:
    lines = ["| benchmark | figure | value | unit | note |", "|---|---|---|---|---|"]
    for name, res in results.items():
        for fig, val, unit, note in res["rows"]:
            lines.append(f"| {name} | {fig} | {val} | {unit} | {note} |")
    return "\n".join(lines) + "\n"


def _loadavg() -> list[float] | None:
    try:
        with open("/proc/loadavg") as f:
            return [float(x) for x in f.read().split()[:3]]
    except OSError:
        return None


def _environment() -> dict:
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
    }


def _describe(fn) -> str:
    """A section's one-paragraph description: its function's docstring, else its module's."""
    doc = fn.__doc__ or sys.modules[fn.__module__].__doc__ or ""
    return " ".join(doc.strip().split("\n\n")[0].split())


def _cell(x) -> str:
    return str(x).replace("|", "\\|")


def update_report(report_dir: Path, results: dict[str, dict], env: dict) -> Path:
    """Merge this run's sections into report_dir/results.json and rewrite report_dir/report.md from it."""
    report_dir.mkdir(parents=True, exist_ok=True)
    store = report_dir / "results.json"
    try:
        sections = json.loads(store.read_text())["sections"]
    except (OSError, ValueError, KeyError):
        sections = {}
    for name, res in results.items():
        sections[name] = {"environment": {**env, "date": res["started"], "loadavg": res["loadavg_at_start"]},
                          "bench_wall_s": round(res["bench_wall_s"], 1),
                          "rows": [[_cell(c) for c in row] for row in res["rows"]]}
    sections = {k: sections[k] for k in BENCHMARKS if k in sections}
    store.write_text(json.dumps({"sections": sections}, indent=1, sort_keys=True) + "\n")
    out = [REPORT_HEAD]
    for name, sec in sections.items():
        e = sec["environment"]
        load = e.get("loadavg")
        out.append(f"## {name}\n")
        out.append(_describe(BENCHMARKS[name]) + "\n")
        out.append(f"{e['date']}: Python {e['python']} ({e['implementation']}), {e['platform']}, "
                   f"{e['cpu_count']} CPUs; load average {' / '.join(f'{x:.2f}' for x in load) if load else 'n/a'}"
                   f" at the start; {sec['bench_wall_s']:g} s.\n")
        out.append("| figure | value | unit | note |\n|---|---|---|---|")
        out += [f"| {' | '.join(row)} |" for row in sec["rows"]]
        out.append("")
    path = report_dir / "report.md"
    path.write_text("\n".join(out))
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/bench", help="directory for bench.json and bench.md")
    ap.add_argument("--only", action="append", choices=list(BENCHMARKS), metavar="NAME",
                    help=f"run only this benchmark (repeatable): {', '.join(BENCHMARKS)}")
    ap.add_argument("--step-batch", type=int, default=1000, help="calls per timed batch")
    ap.add_argument("--step-batches", type=int, default=300, help="timed batches")
    ap.add_argument("--neutral-repeats", type=int, default=7)
    ap.add_argument("--mission-hours", type=float, default=24.0)
    ap.add_argument("--mission-repeats", type=int, default=2)
    ap.add_argument("--fleet-n", default=None, help="fleet sizes to try, e.g. 1,5,10,20,30,40 (the default)")
    ap.add_argument("--fleet-duration", type=float, default=None, help="steady window per fleet size, s (30)")
    ap.add_argument("--startup-runs", type=int, default=None, help="runs per config and version in startup (5)")
    ap.add_argument("--startup-flight-s", type=float, default=None,
                    help="startup: peak memory read this long after the first tick, s (8)")
    ap.add_argument("--quick", action="store_true", help="short runs (a check of the bench itself, not figures)")
    ap.add_argument("--report-dir", default=str(REPORT_DIR),
                    help="where report.md and results.json are kept (default docs/bench); '' for none")
    return ap


def main(argv=None) -> int:
    opts = build_parser().parse_args(argv)
    names = opts.only or list(BENCHMARKS)
    results: dict[str, dict] = {}
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        start = {"started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                 "loadavg_at_start": _loadavg()}
        results[name] = BENCHMARKS[name](opts)
        results[name].update(start)
        results[name]["bench_wall_s"] = time.perf_counter() - t0
        print(f"[{name}: {results[name]['bench_wall_s']:.1f} s]", file=sys.stderr, flush=True)
    env = _environment()
    table = _table(results)
    doc = {"environment": env, "total_wall_s": time.perf_counter() - t_all,
           "benchmarks": {k: {kk: vv for kk, vv in v.items() if kk != "rows"} | {"table_rows": v["rows"]}
                          for k, v in results.items()}}
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(doc, indent=2) + "\n")
    head = (f"Benchmarks, {env['date']}: Python {env['python']} ({env['implementation']}), "
            f"{env['platform']}, {env['cpu_count']} CPUs\n\n")
    (out / "bench.md").write_text(head + table)
    print(head + table, end="")
    if opts.report_dir and not opts.quick:
        print(f"report: {update_report(Path(opts.report_dir), results, env)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
