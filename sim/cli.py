"""depth-sim: the paper's scenarios offline, and (later) the SITL vehicle."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bridge.config import ConfigError


def _fmt_table(rows: dict[str, dict[str, float]]) -> str:
    keys = ["rms_error_m", "max_abs_error_m", "final_error_m", "thruster_impulse_n_s",
            "thruster_u2_squared_n2_s", "pwm_changes", "ballast_changes", "final_tank_kg",
            "mean_abs_pwm_last10pct", "mean_tank_kg_last_half", "depth_p2p_last_half_m"]
    head = "| figure | " + " | ".join(rows) + " |\n|---|" + "---|" * len(rows) + "\n"
    body = ""
    for k in keys:
        vals = []
        for r in rows.values():
            v = r[k]
            vals.append(f"{v:d}" if isinstance(v, int) else f"{v:.4g}")
        body += f"| {k} | " + " | ".join(vals) + " |\n"
    return head + body


def cmd_scenario(args) -> int:
    from .plot import plot_runs
    from .scenarios import SCENARIOS, run, write_csv
    from .vehicle_config import load_vehicle

    names = list(SCENARIOS) if args.all else [args.name]
    if not args.all and args.name not in SCENARIOS:
        print(f"depth-sim: unknown scenario {args.name!r}; known: {', '.join(SCENARIOS)}", file=sys.stderr)
        return 2
    vp, cp = load_vehicle(args.config)
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    results, figs = [], {}
    for name in names:
        t0 = time.perf_counter()
        r = run(SCENARIOS[name], vp, cp)
        wall = time.perf_counter() - t0
        r.figures["wall_s"] = wall
        r.figures["real_time_factor"] = r.figures["duration_s"] / wall
        results.append(r)
        figs[name] = r.figures
        if args.csv:
            write_csv(r, _per_run(args.csv, name, len(names)))
        if out:
            write_csv(r, out / f"{name}.csv")
    for r in results:
        f = r.figures
        print(f"{r.scenario:22s} rms {f['rms_error_m']:.3f} m  max {f['max_abs_error_m']:.3f} m  "
              f"final {f['final_error_m']:+.3f} m  impulse {f['thruster_impulse_n_s']:.1f} N s  "
              f"pwm changes {f['pwm_changes']}  ballast changes {f['ballast_changes']}  "
              f"tank {f['final_tank_kg'] * 1000:.2f} g  ({f['real_time_factor']:.0f}x real time)")
    doc = {"vehicle": vars(vp) | {}, "controller": vars(cp) | {}, "scenarios": figs}
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2, default=float))
    if out:
        (out / "scenarios.json").write_text(json.dumps(doc, indent=2, default=float))
        (out / "scenarios.md").write_text(_fmt_table(figs))
        plot_runs(results, out / "scenarios.png")
    if args.plot:
        plot_runs(results, args.plot)
    return 0


def _per_run(path: str, name: str, n: int) -> Path:
    p = Path(path)
    return p if n == 1 else p.with_name(f"{p.stem}-{name}{p.suffix}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="depth-sim", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sc = sub.add_parser("scenario", help="run one of the paper's scenarios offline")
    sc.add_argument("name", nargs="?", default="paper-neutral")
    sc.add_argument("--all", action="store_true", help="run every scenario")
    sc.add_argument("--config", help="vehicle TOML file (default config/vehicle.toml)")
    sc.add_argument("--json", help="write the figures to this JSON file")
    sc.add_argument("--csv", help="write the trace (one row per tick) to this CSV file")
    sc.add_argument("--plot", help="write PNG panels to this file")
    sc.add_argument("--out", help="directory for CSV, JSON, Markdown table and PNG of every run")
    sc.set_defaults(func=cmd_scenario)

    ve = sub.add_parser("vehicle", help="the SITL vehicle: a simulated ArduSub autopilot and heave plant over MAVLink 2")
    ve.add_argument("--config", help="vehicle TOML file (default config/vehicle.toml); [sitl] configures the autopilot")
    ve.add_argument("--endpoint", help="MAVLink endpoint, udpin:HOST:PORT or udpout:HOST:PORT (default: [sitl] endpoint)")
    ve.add_argument("--speedup", type=_vehicle_arg("positive_float"), default=1.0, metavar="N",
                    help="simulated time runs N times faster than the wall clock (default 1)")
    ve.add_argument("--lockstep", type=_vehicle_arg("positive_float"), metavar="RATE_HZ",
                    help="deterministic: advance 1/RATE_HZ simulated seconds per RC override from the GCS")
    ve.add_argument("--fault", action="append", default=[], type=_vehicle_arg("parse_fault"), metavar="KIND:START:END",
                    help="inject a fault over [START, END) simulated seconds (repeatable); KIND: depth-dropout, "
                         "heartbeat-loss, depth-nan, depth-stuck")
    ve.add_argument("--duration", type=_vehicle_arg("positive_float"), metavar="S",
                    help="stop after S simulated seconds (default: run until SIGINT/SIGTERM)")
    ve.add_argument("--json", metavar="FILE", help="write a summary (final state, commands, counters) at exit")
    ve.add_argument("--trace", metavar="FILE", help="write the true state as CSV, one row per physics step "
                                                    "(per command tick in lockstep)")
    ve.add_argument("--initial-depth", type=_vehicle_arg("nonnegative_float"), metavar="M",
                    help="initial depth (default: [sitl] initial_depth_m, or the scenario's)")
    ve.add_argument("--initial-tank-kg", type=_vehicle_arg("nonnegative_float"), metavar="KG",
                    help="initial water in the ballast tank (default: [sitl] initial_tank_kg)")
    ve.add_argument("--net-buoyancy", type=_vehicle_arg("net_buoyancy"), metavar="KG",
                    help="net buoyancy, positive floats up (default: [vehicle] net_buoyancy_kg, or the scenario's)")
    ve.add_argument("--scenario", type=_vehicle_arg("scenario_name"), metavar="NAME",
                    help="initial depth and net buoyancy of a paper scenario (paper-neutral, paper-trim, ...); "
                         "--initial-depth and --net-buoyancy still override")
    ve.add_argument("--verbose", "-v", action="store_true", help="log more (every thruster change, resends, ...)")
    ve.set_defaults(func=cmd_vehicle)
    return ap


def cmd_vehicle(args) -> int:
    from .vehicle import cmd_vehicle as run_vehicle
    return run_vehicle(args)


def _vehicle_arg(name: str):
    """An argparse type that imports sim.vehicle only when the option is used."""
    def convert(text: str):
        from . import vehicle
        return getattr(vehicle, name)(text)
    convert.__name__ = name
    return convert


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"depth-sim: bad config: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
