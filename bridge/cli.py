"""depth-bridge: complementary depth control on the vehicle's companion computer."""
from __future__ import annotations

import argparse
import logging
import os
import sys

from .config import ConfigError
from .mavlink_link import EndpointError

EXIT_CONFIG = 2
EXIT_ENDPOINT = 3


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(message)s", datefmt="%H:%M:%S")


def cmd_run(args) -> int:
    from .daemon import Daemon
    from .daemon_config import DaemonConfig
    cfg = DaemonConfig(args.config)
    if args.speedup <= 0:
        raise ConfigError(f"--speedup {args.speedup}: must be positive")
    if args.lockstep and cfg["depth"]["source"] == "CAN":
        raise ConfigError(f"{args.config}: --lockstep needs the depth on MAVLink (CAN depth frames carry no "
                          f"sample time); run free (--speedup) over CAN")
    d = Daemon(cfg, speedup=args.speedup, lockstep=args.lockstep, duration_s=args.duration,
               trace_path=args.trace, log_dir=args.log_dir, stats_path=args.stats)
    return d.run()


def cmd_check(args) -> int:
    from .daemon_config import DaemonConfig
    from .mavlink_link import check_endpoint
    cfg = DaemonConfig(args.config)
    if cfg["mavlink"]["endpoint"]:
        check_endpoint(cfg["mavlink"]["endpoint"])
    if cfg["mavlink"]["gcs_endpoint"]:
        check_endpoint(cfg["mavlink"]["gcs_endpoint"])
    if cfg.can_map is not None:                 # the CAN bus: opened (handshake included) and closed again
        from .can_db import bus_config, open_bus
        open_bus(bus_config(cfg["can"]), cfg["can"]["open_timeout_s"]).shutdown()
    print(f"{args.config}: ok ({cfg.controller.allocation}, {cfg.controller.rate_hz:g} Hz, "
          f"depth from {cfg['depth']['source']}, setpoint {cfg['setpoint']['source']})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="depth-bridge", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the daemon")
    r.add_argument("--config", required=True, help="daemon TOML file (see config/bridge.toml)")
    r.add_argument("--speedup", type=float, default=1.0, help="run mission time N times faster (SITL only)")
    r.add_argument("--lockstep", action="store_true",
                   help="tick on each new depth sample: deterministic SITL runs")
    r.add_argument("--duration", type=float, default=None, help="stop after this much mission time (s)")
    r.add_argument("--trace", help="write one CSV row per tick to this file")
    r.add_argument("--log-dir", help="flight log directory (overrides [log] dir)")
    r.add_argument("--stats", help="write the loop's statistics (timing, counters) as JSON here at exit")
    r.add_argument("--verbose", "-v", action="store_true")
    r.set_defaults(func=cmd_run)
    c = sub.add_parser("check", help="check a config file and its endpoints, then exit")
    c.add_argument("--config", required=True)
    c.add_argument("--verbose", "-v", action="store_true")
    c.set_defaults(func=cmd_check)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"depth-bridge: bad config: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except EndpointError as e:
        print(f"depth-bridge: {e}", file=sys.stderr)
        return EXIT_ENDPOINT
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
