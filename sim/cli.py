"""depth-sim: the paper's scenarios offline, the SITL vehicle, and the virtual CAN bus."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bridge.common.errors import ConfigError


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
    from .scenarios import SCENARIOS, offset_note, run, write_csv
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
    offset_from = getattr(args, "offset_from", "scenario")
    offsets = {}
    for name in names:
        note = offset_note(SCENARIOS[name], vp, offset_from)
        if note:
            print(f"depth-sim scenario: note: {note}", file=sys.stderr)
        t0 = time.perf_counter()
        r = run(SCENARIOS[name], vp, cp, offset_from=offset_from)
        offsets[name] = {"net_buoyancy_kg": r.vehicle.net_buoyancy_kg, "source": r.net_buoyancy_source,
                         "vehicle_file_kg": vp.net_buoyancy_kg}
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
              f"tank {f['final_tank_kg'] * 1000:.2f} g  offset {r.vehicle.net_buoyancy_kg * 1000:+.2f} g "
              f"({r.net_buoyancy_source})  ({f['real_time_factor']:.0f}x real time)")
    # "vehicle": the file's values; "net_buoyancy": the offset each run flew and where it came from
    doc = {"vehicle": vars(vp) | {}, "controller": vars(cp) | {}, "scenarios": figs, "net_buoyancy": offsets}
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2, default=float))
    if out:
        (out / "scenarios.json").write_text(json.dumps(doc, indent=2, default=float))
        (out / "scenarios.md").write_text(_fmt_table(figs))
        plot_runs(results, out / "scenarios.png")
    if args.plot:
        plot_runs(results, args.plot)
    return 0


def cmd_compare(args) -> int:
    from . import compare as cmp

    names = list(cmp.CONTROLLERS) if not args.controllers else [c.strip() for c in args.controllers.split(",")]
    unknown = [n for n in names if n not in cmp.CONTROLLERS]
    if unknown:
        print(f"depth-sim: unknown controller(s) {', '.join(unknown)}; known: {', '.join(cmp.CONTROLLERS)}",
              file=sys.stderr)
        return 2
    for needed in ("paper", "thrusters-only"):       # the goal is measured against these two
        if needed not in names:
            names.insert(0, needed)
    # the grid of vehicles with ideal actuators, and the default vehicle with imperfect ones
    cells = cmp.make_grid(full=args.full) + cmp.imperfect_cells()
    out = Path(args.out)
    print(f"depth-sim compare: {len(cells)} cells x {len(names)} controllers on {args.workers} worker(s) -> {out}",
          flush=True)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(i, n):
        now = time.perf_counter()
        if now - last[0] > 10.0 or i == n:
            last[0] = now
            print(f"  {i}/{n} runs, {now - t0:.0f} s", flush=True)

    # the recommended set also configured for the imperfect actuators, where a key can express them
    flown, needs = list(names), None
    if cmp.RECOMMENDED in names:
        configured = cmp.RECOMMENDED + cmp.CONFIGURED
        flown.append(configured)

        def needs(name, cell):
            return name != configured or bool(cmp.actuator_keys(cell))
    grid = cmp.run_grid(cells, flown, workers=args.workers, progress=progress, needs=needs)
    wall = time.perf_counter() - t0
    doc = cmp.write_report(out, grid, names, cells, wall, args.full, plots=not args.no_plots)
    print((out / "report.md").read_text().split("## profile")[0])
    print(f"wrote {out / 'report.md'}, {out / 'cells.json'}, profile.md, trim.md"
          + (", " + ", ".join(doc.get("figures", [])) if doc.get("figures") else ""))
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
    sc.add_argument("--offset-from", choices=("scenario", "vehicle"), default="scenario",
                    help="the net buoyancy flown: each scenario's own (default: the paper's runs are neutral or "
                         "5 g light; a note is printed when it replaces the file's) or the vehicle file's "
                         "[vehicle] net_buoyancy_kg")
    sc.set_defaults(func=cmd_scenario)

    co = sub.add_parser("compare", help="every controller over a grid of vehicles, tanks, offsets and sensors; "
                                        "writes a report (JSON, Markdown, PNG)")
    co.add_argument("--out", default="out/compare", help="output directory (default out/compare)")
    co.add_argument("--full", action="store_true", help="the bigger grid (about 30 min on 2 cores)")
    co.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    co.add_argument("--controllers", help="comma-separated subset of the controllers (paper and thrusters-only "
                                          "are always run: the goal is measured against them)")
    co.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    co.set_defaults(func=cmd_compare)

    ve = sub.add_parser("vehicle", help="the SITL vehicle: a simulated ArduSub autopilot (as ArduSub behaves by "
                                        "default: boots disarmed, Sub's stream rates, failsafes) and heave plant "
                                        "over MAVLink 2")
    from .vehicle_cli import add_arguments as add_vehicle_arguments
    add_vehicle_arguments(ve)
    ve.set_defaults(func=cmd_vehicle)

    hub = sub.add_parser("can-hub", help="a virtual CAN bus on 127.0.0.1: the socketcand-protocol relay alone")
    from .can_hub import add_arguments
    add_arguments(hub)
    hub.set_defaults(func=cmd_can_hub)

    idf = sub.add_parser("identify", help="fit the vehicle's heave model, actuators and sensor to a flight log "
                                          "(.jsonl, .tlog or CSV trace); writes a vehicle.toml, a report and a PNG")
    from .fit import add_arguments as add_identify_arguments
    add_identify_arguments(idf)
    idf.set_defaults(func=cmd_identify)

    de = sub.add_parser("design", help="gains for a vehicle file by stated rules (crossover, phase margin, split, "
                                       "anti-windup); writes the [controller] section and flies it against Table 1")
    from .tuning import add_arguments as add_design_arguments
    add_design_arguments(de)
    de.set_defaults(func=cmd_design)
    return ap


def cmd_can_hub(args) -> int:
    from .can_hub import cmd_can_hub as run_hub
    return run_hub(args)


def cmd_identify(args) -> int:
    from .fit import cmd_identify as run_identify
    return run_identify(args)


def cmd_design(args) -> int:
    from .tuning import cmd_design as run_design
    return run_design(args)


def cmd_vehicle(args) -> int:
    from .vehicle_cli import cmd_vehicle as run_vehicle
    return run_vehicle(args)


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
