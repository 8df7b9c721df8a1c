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
            "mean_abs_pwm_last10pct"]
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
    return ap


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
