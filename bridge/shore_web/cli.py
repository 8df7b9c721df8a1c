"""The options of ``depth-watch serve``, declared without importing the server (aiohttp loads only
when ``serve`` runs, so ``depth-watch`` itself starts as fast as before)."""
from __future__ import annotations

import argparse

DEFAULT_HTTP = "127.0.0.1:8080"
TOKEN_ENV = "DEPTH_WATCH_TOKEN"


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"{text}: must be a positive number")
    return x


def _run(args) -> int:
    from .server import cmd_serve
    return cmd_serve(args)


def add_serve_parser(sub, common: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p = sub.add_parser("serve", parents=[common], help="the shore web page: every vehicle live, commands, replay",
                       description="Serve one web page of the fleet: live charts of every vehicle, its "
                                   "events and failsafe state, its status on request and, for a page that "
                                   "authenticated with the operator token, setpoint, hold and resume.")
    p.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"where the page is served (default {DEFAULT_HTTP}: this machine only; port 0: any free)")
    p.add_argument("--token-file", metavar="FILE",
                   help=f"the operator token (first line, >= 16 characters); default ${TOKEN_ENV}; "
                        f"without one the page is read-only")
    p.add_argument("--command-endpoint", action="append", metavar="VEHICLE=EP",
                   help="send this vehicle's commands over a session to its own endpoint (where it "
                        "authenticates users), e.g. auv1=tcp/127.0.0.1:7448; repeatable")
    p.add_argument("--command-user", metavar="U", help="Zenoh usrpwd user for the command sessions")
    p.add_argument("--command-password-file", metavar="FILE",
                   help="its password (default $DEPTH_WATCH_PASSWORD)")
    p.add_argument("--vehicle", default="*", help="vehicle name or key pattern (default: all)")
    p.add_argument("--replay", metavar="FILE", help="play a recording (depth-watch --record FILE) instead of Zenoh")
    p.add_argument("--speed", type=_positive, metavar="X", help="replay speed, times real time (default 1)")
    p.add_argument("--alpha1-kg-s", type=_positive, metavar="KG_S",
                   help="ballast flow per command unit, for the page's tank-water estimate (default: the "
                        "[actuators] alpha1_kg_s default, the paper's 1e-4)")
    p.set_defaults(func=_run)
    return p
