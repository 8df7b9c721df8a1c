"""depth-watch: the shore operator's view of every depth-bridge on the Zenoh network.

    depth-watch                                   live view (client of tcp/127.0.0.1:7447)
    depth-watch --listen tcp/127.0.0.1:7447       the same, and be the router vehicles connect to
    depth-watch --json --count 100                machine-readable: one JSON line per item received
    depth-watch --record run.jsonl --duration 60  keep everything received (or run.csv: telemetry only)
    depth-watch status auv1                       ask a vehicle for its state, config and counters
    depth-watch setpoint auv1 12.5 --connect tcp/127.0.0.1:7448 --user shore --password-file F
    depth-watch hold auv1 | depth-watch resume auv1
    depth-watch plot run.jsonl --out run.png      panels of a recorded run
    depth-watch serve --listen tcp/127.0.0.1:7447 --token-file F   the fleet on a web page (127.0.0.1:8080)

Exit status: 0 done (a command accepted), 1 a command refused or nothing
seen, 2 bad usage or config, 3 no Zenoh session (nothing listening there,
or credentials refused), 4 no answer (vehicle not reachable, or the ACL
did not let the query through).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

from .common.errors import ConfigError, SessionError
from .common.zenoh_config import COMMANDS, DEFAULT_ROUTER, query, session_config, split_replies, vehicle_of

EXIT_REFUSED, EXIT_USAGE, EXIT_SESSION, EXIT_NO_ANSWER = 1, 2, 3, 4
RING_TELEMETRY, RING_EVENTS, RING_ALIVE = 4096, 1024, 256
STALE_S = 2.0
CSV_FIELDS = ("rx_wall_s", "vehicle", "seq", "t_s", "wall_time_s", "depth_m", "setpoint_m", "error_m", "u_c_n",
              "u1_kg_s", "u2_n", "ballast_cmd", "pwm_cmd", "saturated", "in_control", "failsafe", "sample_age_s",
              "lateness_s")


# --- the session ------------------------------------------------------------------------
def _password(args) -> str | None:
    if args.password_file:
        return Path(args.password_file).read_text().strip()
    if args.password is not None:
        return args.password
    return os.environ.get("DEPTH_WATCH_PASSWORD")


def open_session(args):
    import zenoh
    mode = args.mode or ("router" if args.listen else None)
    connect = args.connect
    if connect is None and not args.zenoh_config and (mode or "client") == "client":
        connect = [DEFAULT_ROUTER]
    zc = session_config(mode=mode, connect=connect, listen=args.listen, config_file=args.zenoh_config,
                        lease_s=args.lease_s, multicast_scouting=args.multicast_scouting, gossip=args.gossip,
                        user=args.user, password=_password(args) if args.user else None, where="depth-watch")
    try:
        return zenoh.open(zc)
    except Exception as e:
        where = ", ".join(connect or args.listen or [args.zenoh_config or "?"])
        raise SessionError(f"no Zenoh session via {where}: {str(e).split(' at ')[0]} "
                           f"({_why_no_session(args.listen, args.user)})") from None


def _why_no_session(listen: list[str] | None, user: str | None) -> str:
    """The likely cause, checked where it can be: a listen port another process holds."""
    for ep in listen or ():
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            continue
        import socket
        fam = socket.AF_INET6 if host.startswith("[") else socket.AF_INET
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            try:
                s.bind((host.strip("[]"), int(port)))
            except OSError as e:
                return f"cannot listen on {ep}: {e.strerror or e} (another router or depth-watch there?)"
    if listen:
        return "the listen endpoints could not be opened"
    return "nothing listening there, or the credentials were refused" if user else "nothing listening there"


# --- the live view ------------------------------------------------------------------------
class Vehicle:
    def __init__(self, name: str):
        self.name = name
        self.alive: bool | None = None
        self.last: dict | None = None
        self.rx_t: float | None = None
        self.n = 0
        self.lost = 0
        self.last_seq: int | None = None
        self.n_at_view = 0
        self.t_at_view = time.monotonic()
        self.rate = 0.0


def _f(x, fmt: str, width: int) -> str:
    return f"{x:{fmt}}" if isinstance(x, (int, float)) and not isinstance(x, bool) else "-".rjust(width)


def view_line(v: Vehicle, now: float) -> str:
    r = v.last or {}
    age = now - v.rx_t if v.rx_t is not None else None
    state = "GONE " if v.alive is False else ("stale" if age is None or age > STALE_S else "alive")
    return (f"{v.name:10s} {state}  t {_f(r.get('t_s'), '8.1f', 8)} s  depth {_f(r.get('depth_m'), '7.2f', 7)} m  "
            f"sp {_f(r.get('setpoint_m'), '7.2f', 7)} m  err {_f(r.get('error_m'), '+6.2f', 6)} m  "
            f"u_c {_f(r.get('u_c_n'), '+6.2f', 6)} N  ballast {_f(r.get('ballast_cmd'), '+2d', 2)}  "
            f"pwm {_f(r.get('pwm_cmd'), '+4d', 4)}  failsafe {str(r.get('failsafe') or 'none'):8s} "
            f"age {_f(age, '5.2f', 5)} s  {v.rate:5.1f} rec/s  lost {v.lost}")


class Recorder:
    def __init__(self, path: str | None):
        self.path = path
        self.f = open(path, "w", newline="") if path else None
        self.csv = None
        if self.f and path.endswith(".csv"):
            self.csv = csv.writer(self.f)
            self.csv.writerow(CSV_FIELDS)

    def write(self, item: dict) -> None:
        if self.f is None:
            return
        if self.csv is not None:
            if item["kind"] == "telemetry":
                r = item["record"]
                self.csv.writerow([item["rx_wall_s"] if k == "rx_wall_s" else _csv(r.get(k)) for k in CSV_FIELDS])
        else:
            self.f.write(json.dumps(item) + "\n")

    def close(self) -> None:
        if self.f:
            self.f.close()


def _csv(x):
    if x is None:
        return "nan"
    if isinstance(x, bool):
        return int(x)
    return x


def cmd_watch(args) -> int:
    import zenoh
    s = open_session(args)
    pat = args.vehicle
    out = sys.stdout
    tty = out.isatty() and not args.json
    rec = Recorder(args.record)
    vehicles: dict[str, Vehicle] = {}
    n_tel = 0
    try:
        sub_t = s.declare_subscriber(f"auv/{pat}/depth/telemetry", zenoh.handlers.RingChannel(RING_TELEMETRY))
        sub_e = s.declare_subscriber(f"auv/{pat}/depth/events", zenoh.handlers.RingChannel(RING_EVENTS))
        sub_l = s.liveliness().declare_subscriber(f"auv/{pat}/alive", zenoh.handlers.RingChannel(RING_ALIVE),
                                                  history=True)
        t0 = time.monotonic()
        next_view = t0 + args.interval
        once_deadline = t0 + (args.duration if args.duration is not None else 5.0)

        def veh(name):
            if name not in vehicles:
                vehicles[name] = Vehicle(name)
            return vehicles[name]

        def emit(item: dict, line: str | None) -> None:
            rec.write(item)
            if args.json:
                out.write(json.dumps(item) + "\n")
            elif line:
                out.write(time.strftime("%H:%M:%S ") + line + "\n")

        def parse(sample):
            try:
                return json.loads(sample.payload.to_string())
            except Exception:
                return {"unparsed": sample.payload.to_bytes()[:200].decode("utf-8", "replace")}

        while True:
            got = 0
            now = time.monotonic()
            for _ in range(2000):
                smp = sub_l.try_recv()
                if smp is None:
                    break
                got += 1
                name = vehicle_of(smp.key_expr)
                alive = smp.kind == zenoh.SampleKind.PUT
                v = veh(name)
                v.alive = alive
                emit({"rx_wall_s": time.time(), "key": str(smp.key_expr), "kind": "alive" if alive else "gone",
                      "record": {"vehicle": name}},
                     f"{name} {'ALIVE' if alive else 'GONE (liveliness ended)'}")
            for _ in range(2000):
                smp = sub_e.try_recv()
                if smp is None:
                    break
                got += 1
                r = parse(smp)
                name = vehicle_of(smp.key_expr)
                emit({"rx_wall_s": time.time(), "key": str(smp.key_expr), "kind": "event",
                      "encoding": str(smp.encoding), "record": r},
                     f"{name} {r.get('severity', '?').upper()} {r.get('event', '?')}: {r.get('text', '')}")
            for _ in range(5000):
                smp = sub_t.try_recv()
                if smp is None:
                    break
                got += 1
                n_tel += 1
                r = parse(smp)
                v = veh(vehicle_of(smp.key_expr))
                if v.alive is None:
                    v.alive = True
                seq = r.get("seq")
                if isinstance(seq, int):
                    if v.last_seq is not None and seq > v.last_seq + 1:
                        v.lost += seq - v.last_seq - 1
                    v.last_seq = seq
                v.last, v.rx_t = r, time.monotonic()
                v.n += 1
                emit({"rx_wall_s": time.time(), "key": str(smp.key_expr), "kind": "telemetry",
                      "encoding": str(smp.encoding), "record": r}, None)
                if args.count is not None and n_tel >= args.count:
                    break
            now = time.monotonic()
            done = (args.count is not None and n_tel >= args.count) or \
                   (args.duration is not None and now - t0 >= args.duration)
            if args.once:
                ready = vehicles and all(v.last is not None for v in vehicles.values() if v.alive)
                done = done or (ready and now - t0 >= 0.5) or now >= once_deadline
            if (now >= next_view or done) and not args.json and not args.quiet:
                for v in vehicles.values():
                    dt = now - v.t_at_view
                    if dt > 0:
                        v.rate = (v.n - v.n_at_view) / dt
                    v.n_at_view, v.t_at_view = v.n, now
                lines = [view_line(v, now) for v in sorted(vehicles.values(), key=lambda v: v.name)]
                if tty:
                    out.write("\x1b[H\x1b[J")
                out.write(f"--- {time.strftime('%H:%M:%S')} {len(vehicles)} vehicle(s)\n")
                out.write("".join(line + "\n" for line in lines) or "(no vehicle yet)\n")
                next_view = now + args.interval
            out.flush()
            if done:
                break
            if not got:
                time.sleep(0.005)
    except KeyboardInterrupt:
        pass
    finally:
        rec.close()
        s.close()
    if args.once or args.count is not None:
        return 0 if any(v.last is not None for v in vehicles.values()) else EXIT_REFUSED
    return 0


# --- queries: status and commands ----------------------------------------------------------
def _query(args, key: str, payload: str | None):
    """(ok replies, error replies) of one query from a session of its own."""
    s = open_session(args)
    try:
        return split_replies(query(s, key, payload, args.timeout, args.settle))
    finally:
        s.close()


def cmd_status(args) -> int:
    oks, errs = _query(args, f"auv/{args.vehicle}/depth/status", None)
    for doc in oks:
        print(json.dumps(doc) if args.json else json.dumps(doc, indent=2))
    for doc in errs:
        print(f"depth-watch: error from the vehicle: {doc.get('reason', doc)}", file=sys.stderr)
    if not oks and not errs:
        print(f"depth-watch: no answer from auv/{args.vehicle}/depth/status within {args.timeout:g} s "
              f"(vehicle not running, not reachable from here, or not allowed)", file=sys.stderr)
        return EXIT_NO_ANSWER
    return 0 if oks else EXIT_REFUSED


def cmd_command(args) -> int:
    name = args.name
    if getattr(args, "depth_m", None) is not None:
        payload = json.dumps({"depth_m": args.depth_m})
    else:
        payload = getattr(args, "payload", None) or ""
    key = f"auv/{args.vehicle}/depth/cmd/{name}"
    oks, errs = _query(args, key, payload)
    for doc in oks + errs:
        if args.json:
            print(json.dumps(doc))
        else:
            verdict = "accepted" if doc.get("accepted") else "REFUSED"
            sp = doc.get("setpoint_m")
            sp_txt = f"; setpoint in force {sp:.2f} m" if isinstance(sp, (int, float)) else ""
            print(f"{args.vehicle} {name}: {verdict} ({doc.get('reason', '?')}){sp_txt}")
    if not oks and not errs:
        print(f"depth-watch: no answer to {key} within {args.timeout:g} s: the vehicle is not reachable from "
              f"here, or its access control did not let this user's command through (commands go over a "
              f"link the vehicle authenticated: connect to the vehicle's own endpoint with --user)",
              file=sys.stderr)
        return EXIT_NO_ANSWER
    return 0 if oks and all(d.get("accepted") for d in oks) and not errs else EXIT_REFUSED


# --- plot a recorded run -------------------------------------------------------------------
def load_recording(path: str) -> dict[str, dict[str, list]]:
    """Telemetry columns per run from a --record file (JSON lines or CSV).

    A daemon restarted during the recording numbers its records from 1 again:
    where a vehicle's ``seq`` does not grow, a new run begins.  A vehicle with
    one run is keyed by its name, one with several by "name run 1", "name run 2"...
    """
    cols = ("t_s", "depth_m", "setpoint_m", "u1_kg_s", "u2_n", "pwm_cmd", "ballast_cmd")
    runs: dict[str, list[dict[str, list]]] = {}
    last_seq: dict[str, float] = {}

    def add(vehicle, r):
        try:
            seq = float(r.get("seq"))
        except (TypeError, ValueError):
            seq = math.nan
        mine = runs.setdefault(vehicle, [])
        if not mine or not seq > last_seq.get(vehicle, -math.inf):
            mine.append({c: [] for c in cols})
        if math.isfinite(seq):
            last_seq[vehicle] = seq
        d = mine[-1]
        for c in cols:
            x = r.get(c)
            try:
                d[c].append(float(x) if x is not None else math.nan)
            except (TypeError, ValueError):
                d[c].append(math.nan)

    with open(path, newline="") as f:
        if path.endswith(".csv"):
            for r in csv.DictReader(f):
                add(r["vehicle"], r)
        else:
            for line in f:
                if not line.strip():
                    continue
                item = json.loads(line)
                if item.get("kind") == "telemetry":
                    add(vehicle_of(item["key"]), item["record"])
    out: dict[str, dict[str, list]] = {}
    for vehicle, mine in runs.items():
        for k, d in enumerate(mine, 1):
            out[vehicle if len(mine) == 1 else f"{vehicle} run {k}"] = d
    return out


def cmd_plot(args) -> int:
    from .common.plotting import plot_panels
    runs = load_recording(args.recording)
    if not runs:
        print(f"depth-watch: no telemetry in {args.recording}", file=sys.stderr)
        return EXIT_REFUSED
    n = len({k.split(" run ")[0] for k in runs})
    # The daemon does not know the tank's water, so the second row is the flow demand u1.
    plot_panels(sorted(runs.items()), args.out, f"depth-watch recording {Path(args.recording).name}",
                ballast_panel=("u1_kg_s", 1000.0, "ballast flow demand u1 [g/s]"), time_label="mission time [s]")
    print(f"{args.out}: {n} vehicle(s), {len(runs)} run(s), {sum(len(r['t_s']) for r in runs.values())} records")
    return 0


# --- command line --------------------------------------------------------------------------
SUBCOMMANDS = ("watch", "status", "setpoint", "set", "hold", "resume", "cmd", "plot", "serve")


def _session_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("Zenoh session (multicast scouting and gossip are off unless asked for)")
    g.add_argument("--connect", action="append", metavar="EP",
                   help=f"endpoint to connect to, repeatable (default {DEFAULT_ROUTER} as a client)")
    g.add_argument("--listen", action="append", metavar="EP",
                   help="endpoint to listen on, repeatable: makes depth-watch a router unless --mode says otherwise")
    g.add_argument("--mode", choices=("client", "peer", "router"))
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 config (TLS, credentials); flags win")
    g.add_argument("--user", help="usrpwd user name (for a vehicle or router that authenticates)")
    g.add_argument("--password", help="usrpwd password (visible to ps: prefer --password-file or "
                                      "DEPTH_WATCH_PASSWORD)")
    g.add_argument("--password-file", metavar="FILE")
    g.add_argument("--lease-s", type=float, default=2.0, help="transport lease announced (default 2 s)")
    g.add_argument("--multicast-scouting", action="store_true", help="discover routers by UDP multicast")
    g.add_argument("--gossip", action="store_true", help="gossip scouting through routers")
    return p


def _positive(text: str) -> float:
    x = float(text)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"{text}: must be positive")
    return x


def build_parser() -> argparse.ArgumentParser:
    common = _session_options()
    ap = argparse.ArgumentParser(prog="depth-watch", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("watch", parents=[common], help="live view of every vehicle (the default)")
    w.add_argument("--vehicle", default="*", help="vehicle name or key pattern (default: all)")
    w.add_argument("--record", metavar="FILE", help="write every item received: JSON lines, or CSV if FILE ends .csv")
    w.add_argument("--json", action="store_true", help="one JSON line per item received, instead of the view")
    w.add_argument("--count", type=int, metavar="N", help="stop after N telemetry records")
    w.add_argument("--duration", type=_positive, metavar="S", help="stop after S seconds")
    w.add_argument("--once", action="store_true", help="print one view once every live vehicle has reported, then stop")
    w.add_argument("--interval", type=_positive, default=1.0, metavar="S", help="view refresh period (default 1 s)")
    w.add_argument("--quiet", action="store_true", help="no view, only events and liveliness lines")
    w.set_defaults(func=cmd_watch)

    def query_opts(p):
        p.add_argument("--timeout", type=_positive, default=3.0, metavar="S", help="wait this long for answers")
        p.add_argument("--settle", type=float, default=1.0, metavar="S",
                       help="wait at most this long for the routes to the vehicle's queryables before asking "
                            "(a wildcard vehicle waits all of it)")
        p.add_argument("--json", action="store_true", help="print answers as compact JSON lines")

    st = sub.add_parser("status", parents=[common], help="ask a vehicle (or '*') for its status")
    st.add_argument("vehicle")
    query_opts(st)
    st.set_defaults(func=cmd_status)
    for name, alias in (("setpoint", ["set"]), ("hold", []), ("resume", [])):
        c = sub.add_parser(name, aliases=alias, parents=[common],
                           help={"setpoint": "send a new depth setpoint", "hold": "hold the current depth",
                                 "resume": "return to the configured setpoint"}[name])
        c.add_argument("vehicle")
        if name == "setpoint":
            c.add_argument("depth_m", type=float, metavar="DEPTH_M")
        query_opts(c)
        c.set_defaults(func=cmd_command, name=name)
    raw = sub.add_parser("cmd", parents=[common], help="send a raw command with a JSON payload (for testing)")
    raw.add_argument("vehicle")
    raw.add_argument("name", help=f"one of {', '.join(COMMANDS)} (others are refused by the vehicle)")
    raw.add_argument("payload", nargs="?", default="")
    query_opts(raw)
    raw.set_defaults(func=cmd_command)
    pl = sub.add_parser("plot", help="plot a recording (--record FILE) in the scenario plots' panels")
    pl.add_argument("recording")
    pl.add_argument("--out", required=True, help="PNG file")
    pl.set_defaults(func=cmd_plot)
    from .shore_web.cli import add_serve_parser      # the server itself (aiohttp) is imported only to serve
    add_serve_parser(sub, common)
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in SUBCOMMANDS and argv[0] not in ("-h", "--help")):
        argv.insert(0, "watch")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"depth-watch: bad config: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SessionError as e:
        print(f"depth-watch: {e}", file=sys.stderr)
        return EXIT_SESSION
    except OSError as e:
        print(f"depth-watch: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
