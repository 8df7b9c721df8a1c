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


def checked_config(args):
    """The config of a run with these options, checked as far as it can be without opening a socket.

    The one path `check` and `run` share: the file (DaemonConfig), then what
    the run needs beside it (daemon_config.check_run: the flight log
    directory, the trace and stats files, the signing key, the endpoints).
    A config one of them refuses, the other refuses with the same message.
    """
    from .daemon_config import DaemonConfig, check_run
    cfg = DaemonConfig(args.config)
    check_run(cfg, lockstep=args.lockstep, log_dir=args.log_dir, trace_path=args.trace, stats_path=args.stats)
    return cfg


def cmd_run(args) -> int:
    cfg = checked_config(args)
    from .daemon import Daemon
    d = Daemon(cfg, speedup=args.speedup, lockstep=args.lockstep, duration_s=args.duration,
               trace_path=args.trace, log_dir=args.log_dir, stats_path=args.stats)
    return d.run()


def cmd_check(args) -> int:
    cfg = checked_config(args)
    if cfg.can_map is not None:                 # the CAN bus: opened (handshake included) and closed again
        from .common.can_bus import bus_config, open_bus
        open_bus(bus_config(cfg["can"]), cfg["can"]["open_timeout_s"]).shutdown()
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
