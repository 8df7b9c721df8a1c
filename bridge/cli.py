"""depth-bridge: complementary depth control on the vehicle's companion computer."""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys

from .common.errors import AlreadyRunning, ConfigError, EndpointError, OptionError

EXIT_CONFIG = 2
EXIT_ENDPOINT = 3
EXIT_ALREADY_RUNNING = 4   # another daemon holds this vehicle's lock


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(message)s", datefmt="%H:%M:%S")


def checked_config(args, take_lock: bool = False):
    """The config of a run with these options, checked as far as it can be without opening a socket.

    The one path `check` and `run` share: the file (DaemonConfig), then what
    the run needs beside it (daemon_config.check_run: the flight log
    directory, the trace and stats files, the signing key, the endpoints).
    A config one of them refuses, the other refuses with the same message.

    Returns (config, lock).  With ``take_lock`` (`run`, `commission`) the
    vehicle's instance lock is taken between the two, so a second daemon on a
    udpin link is told who holds the vehicle (exit 4), not that its port is in
    use (exit 3); without it the lock is None.
    """
    from .daemon_config import DaemonConfig, check_run
    cfg = DaemonConfig(args.config)
    lock = None
    if take_lock:
        from .instance_lock import InstanceLock, vehicle_key
        lock = InstanceLock(vehicle_key(cfg))
        lock.acquire()
    try:
        check_run(cfg, lockstep=args.lockstep, log_dir=args.log_dir, trace_path=args.trace, stats_path=args.stats)
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    return cfg, lock


def cmd_run(args) -> int:
    cfg, lock = checked_config(args, take_lock=True)
    try:
        from .daemon import Daemon
        d = Daemon(cfg, speedup=args.speedup, lockstep=args.lockstep, duration_s=args.duration,
                   trace_path=args.trace, log_dir=args.log_dir, stats_path=args.stats, instance_lock=lock)
    except BaseException:
        lock.release()
        raise
    return d.run()


def commission_plan(args, cfg):
    """The plan of `depth-bridge commission`: the [commission] section (with the keys of --plan FILE in
    place of the config's), checked against the rest of the config."""
    from .commission import plan_from_config
    src = str(args.config)
    if args.plan:
        from .common.config import load_toml, validate
        from .daemon_config import COMMISSION
        doc = load_toml(args.plan)
        given = doc.get("commission") if isinstance(doc.get("commission"), dict) else {}
        checked = validate(doc, (COMMISSION,), str(args.plan))["commission"]
        cfg.raw["commission"].update({k: checked[k] for k in given})
        src = f"{args.config} with --plan {args.plan}"
    return plan_from_config(cfg, src)


def cmd_commission(args) -> int:
    cfg, lock = checked_config(args, take_lock=not args.show_plan)
    try:
        return _commission(args, cfg, commission_plan(args, cfg), lock)
    except BaseException:
        if lock is not None:
            lock.release()          # idempotent: a daemon that was built releases it itself too
        raise


def _commission(args, cfg, plan, lock) -> int:
    from .commission import Commission
    cm = Commission(plan)
    total = cm.schedule.total_s
    if args.show_plan:
        print(f"{args.config}: commissioning plan, band {plan.depth_min_m:g}..{plan.depth_max_m:g} m, settle at "
              f"{cm.setpoint_m:g} m first")
        print(f"{'start':>10}  {'length':>8}  {'phase':<16} commands")
        print("\n".join(cm.schedule.table()))
        print(f"{total:.1f} s of mission time after the settle")
        return 0
    if not (args.log_dir if args.log_dir is not None else cfg["log"]["dir"]):
        raise OptionError(f"commission needs a flight log (the identification reads it): set [log] dir in "
                          f"{args.config} or give --log-dir DIR")
    if args.plot:
        from .daemon_config import file_problem
        why = file_problem(args.plot)
        if why:
            raise OptionError(f"--plot {args.plot!r}: {why}; allowed: a writable file in a directory that exists")
    from .daemon import Daemon
    logging.getLogger("depth-bridge").info(
        "commissioning: band %g..%g m, settle at %g m, then %d phases, %.0f s", plan.depth_min_m,
        plan.depth_max_m, cm.setpoint_m, len(cm.schedule.phases), total)
    d = Daemon(cfg, speedup=args.speedup, lockstep=args.lockstep, duration_s=args.duration,
               trace_path=args.trace, log_dir=args.log_dir, stats_path=args.stats, commission=cm,
               instance_lock=lock)
    rc = d.run()
    files = [str(d.flightlog.dir / f) for f in d.flightlog.counters()["files"]]
    logs = "flight log " + (", ".join(files) if files else "(nothing written)")
    if args.trace:
        logs += f", trace {args.trace}"
    if args.plot and files:
        try:
            _plot_flight([f for f in files if f.endswith(".jsonl")], args.plot, cm)
            logs += f", plot {args.plot}"
        except (OSError, ValueError) as e:     # the flight is over and logged: a plot that fails says so
            logging.getLogger("depth-bridge").error("--plot %s: not drawn: %s", args.plot, e)
    print(f"depth-bridge commission: {cm.summary()}; {logs}", flush=True)
    return rc


def _plot_flight(jsonl_files: list[str], path: str, cm) -> None:
    """A PNG of the flight, read back from its flight log: depth and setpoint, the controller's force
    (a gap where the excitation flew), the PWM and ballast commands (bridge/common/plotting.py)."""
    import json
    from .common.plotting import plot_panels
    keys = ("t_s", "setpoint_m", "depth_m", "u_c_n", "pwm_cmd", "ballast_cmd")
    tr = {k: [] for k in keys}
    for name in jsonl_files:
        with open(name) as f:
            for line in f:
                try:
                    r = json.loads(line)
                except ValueError:
                    continue                     # a line cut by a disk that filled (bridge/flightlog.py)
                if r.get("type") == "tick":
                    for k in keys:
                        tr[k].append(math.nan if r.get(k) is None else r[k])
    plot_panels([(f"band {cm.plan.depth_min_m:g}..{cm.plan.depth_max_m:g} m", tr)], path,
                f"depth-bridge commission: {cm.result or 'not finished'}",
                ballast_panel=("u_c_n", 1.0, "controller force u_c [N]"), time_label="mission time [s]")


def cmd_check(args) -> int:
    cfg, _ = checked_config(args)
    if cfg.can_map is not None:                 # the CAN bus: opened (handshake included) and closed again
        from .common.can_bus import bus_config, open_bus
        from .common.errors import CanBusError
        from .daemon_config import named_can_error
        try:
            bus = open_bus(bus_config(cfg["can"]), cfg["can"]["open_timeout_s"])
        except CanBusError as e:                # as the run says it (transports/can.py)
            raise named_can_error(str(cfg.path), cfg["can"], e) from None
        bus.shutdown()
    print(f"{args.config}: ok ({cfg.controller.allocation}, {cfg.controller.rate_hz:g} Hz, "
          f"depth from {cfg['depth']['source']}, setpoint {cfg['setpoint']['source']})")
    return 0


def cmd_init(args) -> int:
    """Copy the shipped data (CONFIG_DIR) into a folder for editing; no file is overwritten without --force."""
    import shutil
    from pathlib import Path
    from .common.config import CONFIG_DIR, shipped_files
    dest = Path(args.dir)
    files = shipped_files()
    if dest.exists() and not dest.is_dir():
        raise OptionError(f"init DIR = {args.dir!r}: not a directory")
    if dest.exists() and dest.samefile(CONFIG_DIR):
        raise OptionError(f"init DIR = {args.dir!r}: that is the shipped data itself ({CONFIG_DIR})")
    clash = [str(dest / f.name) for f in files if (dest / f.name).exists() or (dest / f.name).is_symlink()]
    if clash and not args.force:
        raise OptionError(f"init DIR = {args.dir!r}: {', '.join(clash)} already exist; nothing written "
                          f"(--force overwrites them)")
    try:
        dest.mkdir(parents=True, exist_ok=True)
        for f in files:
            shutil.copyfile(f, dest / f.name)
            print(f"wrote {dest / f.name}")
    except OSError as e:
        raise OptionError(f"init DIR = {args.dir!r}: cannot write {e.filename or dest}: {e.strerror or e}") from None
    return 0


def positive_number(what: str):
    """An argparse type: a finite number > 0; a refusal names the value and the allowed range."""
    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; allowed: a finite number > 0 "
                                             f"({what})") from None
        if not (math.isfinite(x) and x > 0):
            raise argparse.ArgumentTypeError(f"{text} is out of range; allowed: a finite number > 0 ({what})")
        return x
    return parse


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="depth-bridge", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    # `check` takes the options of `run`, so `depth-bridge check <run's options>` checks what
    # that run would (its log directory, trace and stats files), as far as it can without flying.
    opts = argparse.ArgumentParser(add_help=False)
    opts.add_argument("--config", required=True, help="daemon TOML file (see config/bridge.toml)")
    opts.add_argument("--speedup", type=positive_number("mission time runs N times faster"), default=1.0,
                      help="run mission time N times faster (SITL only)")
    opts.add_argument("--lockstep", action="store_true",
                      help="tick on each new depth sample: deterministic SITL runs")
    opts.add_argument("--duration", type=positive_number("seconds of mission time"), default=None,
                      help="stop after this much mission time (s)")
    opts.add_argument("--trace", help="write one CSV row per tick to this file")
    opts.add_argument("--log-dir", help="flight log directory (overrides [log] dir)")
    opts.add_argument("--stats", help="write the loop's statistics (timing, counters) as JSON here at exit")
    opts.add_argument("--verbose", "-v", action="store_true")
    r = sub.add_parser("run", parents=[opts], help="run the daemon")
    r.set_defaults(func=cmd_run)
    c = sub.add_parser("check", parents=[opts],
                       help="check a config file, its endpoints and what a run with these options writes, then exit")
    c.set_defaults(func=cmd_check)
    m = sub.add_parser("commission", parents=[opts],
                       help="fly the commissioning manoeuvre ([commission]: a settle, thrust steps, PRBS, a ballast "
                            "cycle, a hold) in its depth band with every failsafe on, log it, then exit")
    m.add_argument("--plan", help="TOML file whose [commission] keys replace the config's")
    m.add_argument("--show-plan", action="store_true", help="print the plan's phases and exit without flying")
    m.add_argument("--plot", metavar="PNG", help="at the end, draw the flight (from its flight log) into this PNG")
    m.set_defaults(func=cmd_commission)
    i = sub.add_parser("init", help="copy the shipped configs (daemon, vehicle, DBC, Zenoh json5, systemd unit) "
                                    "into DIR for editing, then exit")
    i.add_argument("dir", metavar="DIR", help="folder to write them to (made if missing), e.g. /etc/depth-bridge")
    i.add_argument("--force", action="store_true", help="overwrite files that already exist in DIR")
    i.set_defaults(func=cmd_init, verbose=False)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return args.func(args)
    except OptionError as e:
        print(f"depth-bridge: bad option: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ConfigError as e:
        print(f"depth-bridge: bad config: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except EndpointError as e:
        print(f"depth-bridge: {e}", file=sys.stderr)
        return EXIT_ENDPOINT
    except AlreadyRunning as e:
        print(f"depth-bridge: {e}; refusing to start a second one", file=sys.stderr)
        return EXIT_ALREADY_RUNNING
    except KeyboardInterrupt:
        return 0


def entry() -> None:
    """The depth-bridge command: main(), then out without the interpreter's finalisation.

    By the time main() returns, the daemon has sent neutral commands and
    closed its log, trace, stats and sessions.  What finalisation would add is
    a chance for a native thread (Zenoh's) to touch Python while it is torn
    down, which aborts the process: a clean stop reported to systemd as a crash.
    """
    rc = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
