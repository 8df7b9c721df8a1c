"""The command line of ``depth-sim vehicle``: its options, their value parsers, and the entry point.

``add_arguments`` declares the options on the subcommand's parser (sim/cli.py
wires it); ``cmd_vehicle`` turns them into a ``SimVehicle`` (sim/vehicle.py) and
runs it until the duration or SIGINT/SIGTERM.  Exit codes: 0 on a clean stop, 2 on
a bad config, option or output file, 3 on an endpoint that cannot be opened.

This module imports only the standard library at load time, so ``depth-sim`` starts
quickly; the vehicle and its models are imported when they are used.
"""
from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys

_NUMBER = re.compile(r"\d+(?:\.\d*)?|\.\d+")


def add_arguments(ve: argparse.ArgumentParser) -> None:
    """The options of ``depth-sim vehicle``, on its subcommand parser."""
    ve.add_argument("--config", help="vehicle TOML file (default config/vehicle.toml); [sitl] configures the autopilot "
                                     "(every ArduSub behaviour has a switch there)")
    ve.add_argument("--endpoint", help="MAVLink endpoint, udpin:HOST:PORT or udpout:HOST:PORT (default: [sitl] endpoint)")
    ve.add_argument("--speedup", type=positive_float, default=1.0, metavar="N",
                    help="simulated time runs N times faster than the wall clock (default 1)")
    ve.add_argument("--lockstep", type=positive_float, metavar="RATE_HZ",
                    help="deterministic: advance 1/RATE_HZ simulated seconds per RC override from the GCS")
    ve.add_argument("--fault", action="append", default=[], type=parse_fault, metavar="KIND:START:END",
                    help="inject a fault over [START, END) simulated seconds (repeatable); KIND: depth-dropout, "
                         "heartbeat-loss, depth-nan, depth-stuck")
    ve.add_argument("--duration", type=positive_float, metavar="S",
                    help="stop after S simulated seconds (default: run until SIGINT/SIGTERM)")
    ve.add_argument("--json", metavar="FILE", help="write a summary (final state, commands, counters; the "
                                                   "autopilot's armed state, mode, stream intervals, failsafe "
                                                   "events and STATUSTEXTs) at exit")
    ve.add_argument("--trace", metavar="FILE", help="write the true state as CSV, one row per physics step "
                                                    "(per command tick in lockstep)")
    ve.add_argument("--signing-key-file", metavar="FILE",
                    help="MAVLink 2 signing: sign what the vehicle sends and ignore (count) every unsigned or "
                         "wrongly signed command; the file (mode 600) holds 64 hex digits or a passphrase")
    ve.add_argument("--send-log", metavar="FILE",
                    help="write a CSV row per depth message sent (SCALED_PRESSURE2, GLOBAL_POSITION_INT, the CAN "
                         "depth frame; its type in the last column) and per thruster command received, with the "
                         "monotonic clock (the latency benchmark joins it with the daemon's trace)")
    ve.add_argument("--initial-depth", type=nonnegative_float, metavar="M",
                    help="initial depth (default: [sitl] initial_depth_m, or the scenario's)")
    ve.add_argument("--initial-tank-kg", type=nonnegative_float, metavar="KG",
                    help="initial water in the ballast tank (default: [sitl] initial_tank_kg)")
    ve.add_argument("--net-buoyancy", type=net_buoyancy, metavar="KG",
                    help="net buoyancy, positive floats up (default: [vehicle] net_buoyancy_kg, or the scenario's)")
    ve.add_argument("--scenario", type=scenario_name, metavar="NAME",
                    help="initial depth and net buoyancy of a paper scenario (paper-neutral, paper-trim, ...); "
                         "--initial-depth and --net-buoyancy still override")
    ve.add_argument("--can", nargs="?", const="all", type=parse_can_roles, metavar="ROLES",
                    help="also speak CAN (frames of the [can] mapping and its DBC): ROLES is all (the default), "
                         "depth (send depth frames) or commands (honour ballast/thruster frames), comma-separated; "
                         "the vehicle status goes out either way, and MAVLink stays on")
    ve.add_argument("--can-hub", type=tcp_port, metavar="PORT",
                    help="host the virtual CAN bus in this process: a socketcand-protocol relay on 127.0.0.1:PORT "
                         "(the vehicle's --can side joins it)")
    ve.add_argument("--can-connect", type=parse_host_port, metavar="HOST:PORT",
                    help="join this socketcand server instead (e.g. a `depth-sim can-hub`)")
    ve.add_argument("--can-config", metavar="FILE",
                    help="TOML file whose [can] section names the bus, the DBC and the frames (the daemon's file "
                         "will do; default: the [can] defaults, config/auv.dbc)")
    ve.add_argument("--can-channel", metavar="CH", help="CAN channel (default: the [can] channel)")
    ve.add_argument("--can-thrust", default="mean", metavar="mean|SIGNAL",
                    help="the 1-DoF plant's thrust from the jets: their mean (default) or one jet's signal (e.g. Bow)")
    ve.add_argument("--sitl", action="append", default=[], metavar="KEY=VALUE",
                    help="override a [sitl] key of the vehicle file (repeatable; VALUE as in TOML), e.g. "
                         "armed_at_boot=true, mode_at_boot=ALT_HOLD, stream_defaults=sensor, fs_pilot_input=0")
    ve.add_argument("--verbose", "-v", action="store_true", help="log more (every thruster change, resends, ...)")


# --- command-line value parsers (argparse ``type=``) ------------------------------

def parse_fault(text: str):
    """KIND:START:END, simulated seconds, 0 <= START < END, KIND one of FAULT_KINDS: a Fault."""
    from .sensor_link import FAULT_KINDS, Fault
    want = f"expected KIND:START:END with KIND one of {', '.join(FAULT_KINDS)} and 0 <= START < END (seconds)"
    parts = text.split(":")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: {want}")
    kind, a, b = parts
    if kind not in FAULT_KINDS:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: unknown kind {kind!r}; {want}")
    if not _NUMBER.fullmatch(a) or not _NUMBER.fullmatch(b):
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: START and END must be plain numbers; {want}")
    start, end = float(a), float(b)
    if not end > start:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: END must be after START; {want}")
    return Fault(kind, start, end)


def _finite(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number ({what})")
    return v


def positive_float(text: str) -> float:
    v = _finite(text, "must be > 0")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def nonnegative_float(text: str) -> float:
    v = _finite(text, "must be >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def net_buoyancy(text: str) -> float:
    v = _finite(text, "kg, in [-1, 1]")
    if not -1.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is outside [-1, 1] kg")
    return v


def scenario_name(text: str) -> str:
    from .scenarios import SCENARIOS
    if text not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"unknown scenario {text!r}; known: {', '.join(SCENARIOS)}")
    return text


def parse_can_roles(text: str) -> frozenset:
    """--can ROLES: comma-separated depth, commands, or all."""
    from .vehicle_can import CAN_ROLES
    parts = {p.strip() for p in text.split(",") if p.strip()}
    if parts == {"all"}:
        return frozenset(CAN_ROLES)
    bad = parts - set(CAN_ROLES)
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"bad --can {text!r}: expected all, or a comma-separated list of "
                                         f"{', '.join(CAN_ROLES)}")
    return frozenset(parts)


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"bad address {text!r}: expected HOST:PORT")
    return host, int(port)


def tcp_port(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) < 65536:
        raise argparse.ArgumentTypeError(f"bad port {text!r}: expected 0..65535 (0: any free port)")
    return int(text)


# --- the subcommand -----------------------------------------------------------------------

def cmd_vehicle(args) -> int:
    """depth-sim vehicle: 0 on a clean stop, 2 on a bad config/option/output, 3 on a bad endpoint."""
    from bridge.common.errors import EndpointError

    from .vehicle import SimVehicle, VehicleOptions
    from .vehicle_config import load_vehicle, with_sitl_overrides
    from .vehicle_trace import OutputError

    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                        stream=sys.stderr, format="%(asctime)s depth-sim vehicle %(levelname)s: %(message)s")
    vp, _cp, sitl = load_vehicle(args.config, with_sitl=True)
    sitl = with_sitl_overrides(sitl, getattr(args, "sitl", None))
    initial_depth = None
    if args.scenario:
        from .scenarios import SCENARIOS
        scn = SCENARIOS[args.scenario]
        initial_depth = scn.initial_depth_m
        vp = vp.with_(net_buoyancy_kg=scn.net_buoyancy_kg)
    if args.initial_depth is not None:
        initial_depth = args.initial_depth
    if args.net_buoyancy is not None:
        vp = vp.with_(net_buoyancy_kg=args.net_buoyancy)
    opts = VehicleOptions(endpoint=args.endpoint, speedup=args.speedup, lockstep_hz=args.lockstep,
                          faults=tuple(args.fault or ()), duration_s=args.duration, json_path=args.json,
                          trace_path=args.trace, initial_depth_m=initial_depth,
                          initial_tank_kg=args.initial_tank_kg, can=_can_options(args),
                          send_log_path=getattr(args, "send_log", None),
                          signing_key_file=getattr(args, "signing_key_file", None))
    try:
        veh = SimVehicle(vp, sitl, opts)
    except ValueError as e:          # ConfigError is a ValueError: both are "bad config/option"
        print(f"depth-sim: bad config: {e}", file=sys.stderr)
        return 2

    def on_signal(signum, _frame):
        veh.stop(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            veh.open()
        except EndpointError as e:
            print(f"depth-sim: {e}", file=sys.stderr)
            return 3
        except OutputError as e:
            print(f"depth-sim: {e}", file=sys.stderr)
            return 2
        veh.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def _can_options(args):
    """The CanOptions of --can and --can-*, or None (MAVLink only)."""
    from .vehicle_can import CanOptions
    roles = getattr(args, "can", None) or frozenset()
    hub = getattr(args, "can_hub", None)
    if not roles and hub is None:
        return None
    return CanOptions(roles=roles, hub_port=hub, connect=getattr(args, "can_connect", None),
                      config_path=getattr(args, "can_config", None), channel=getattr(args, "can_channel", None),
                      thrust=getattr(args, "can_thrust", None) or "mean")
