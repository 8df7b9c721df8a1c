"""depth-watch serve: one web page of the fleet, live over Zenoh (or replayed), with commands.

The server is an aiohttp application.  Records come from a *source*: the
Zenoh session of ``depth-watch`` (``ZenohSource``: the same session
options, key expressions and multicast-off configuration) or a recording
(``bridge.shore_web.replay.ReplaySource``).  Each received item goes
through ``Fleet`` and is pushed to every open page over its WebSocket as
JSON: one frame carries every message queued for that page since its last
frame, so a slow page gets fewer, larger frames, and at most
``CLIENT_QUEUE`` messages wait for it (the oldest are dropped and counted).

The page is read-only unless it authenticates with the operator token the
server was given (``--token-file`` or ``DEPTH_WATCH_TOKEN``): the token is
compared in constant time, on the server, and only an authenticated
WebSocket may send setpoint, hold or resume.  Those go to the vehicle as
the same Zenoh queries as ``depth-watch setpoint/hold/resume``: over a
session that connects to the vehicle's own endpoint with the Zenoh user
and password (``--command-endpoint NAME=EP``, ``--command-user``,
``--command-password-file``), where the vehicle authenticates and its ACL
decides.  Bad messages from a page are counted, logged at a bounded rate
and answered with an error; they never raise.
"""
from __future__ import annotations

import asyncio
import collections
import hmac
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from ..common.errors import OptionError
from ..common.ratelog import RateLimitedLog
from ..common.zenoh_config import COMMANDS, VEHICLE_NAME, query, session_config, split_replies, vehicle_of
from .cli import DEFAULT_HTTP, TOKEN_ENV
from .fleet import Fleet

log = logging.getLogger("depth-watch.serve")
STATIC = Path(__file__).with_name("static")
CLIENT_QUEUE = 4000             # messages waiting for one page (20 vehicles at 10 Hz: 20 s); oldest dropped
INBOX_SIZE = 20000              # items from Zenoh's threads waiting for the event loop; oldest dropped
MAX_MESSAGE_BYTES = 4096        # a page's message is a few dozen bytes; anything longer is refused
MIN_TOKEN_CHARS = 16
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
AUTH_FAILURES_MAX = 5           # wrong tokens on one WebSocket before it is closed
COMMANDS_IN_FLIGHT = 4          # Zenoh queries (commands and status) running at once, server-wide
QUERY_TIMEOUT_S = 3.0
ROUTES_S = 1.0                  # a query waits at most this long for the routes to the vehicle's queryables


# --- options ------------------------------------------------------------------------------------
def parse_http(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535 or not host:
        raise OptionError(f"--http {text!r}: expected HOST:PORT, e.g. {DEFAULT_HTTP} (port 0: any free port)")
    return host.strip("[]"), int(port)


def parse_command_endpoints(items: list[str] | None) -> dict[str, str]:
    out = {}
    for item in items or ():
        name, sep, ep = item.partition("=")
        if not sep or not VEHICLE_NAME.match(name) or "/" not in ep:
            raise OptionError(f"--command-endpoint {item!r}: expected VEHICLE=ENDPOINT, e.g. "
                             f"auv1=tcp/127.0.0.1:7448 (the vehicle's own listen endpoint)")
        out[name] = ep
    return out


def load_token(path: str | None) -> str | None:
    """The operator token from a file (first line) or the environment; None: the page is read-only."""
    if path:
        try:
            tok = Path(path).read_text().strip()
        except OSError as e:
            raise OptionError(f"--token-file {path}: {e.strerror or e}") from None
        where = f"--token-file {path}"
    else:
        tok = os.environ.get(TOKEN_ENV, "").strip()
        where = f"${TOKEN_ENV}"
        if not tok:
            return None
    if len(tok) < MIN_TOKEN_CHARS:
        raise OptionError(f"{where}: the operator token has {len(tok)} characters; at least {MIN_TOKEN_CHARS} "
                         f"(e.g. openssl rand -hex 16)")
    return tok


def token_matches(expected: str | None, given) -> bool:
    """Constant-time comparison; no token configured matches nothing."""
    if expected is None or not isinstance(given, str):
        return False
    return hmac.compare_digest(expected.encode("utf-8"), given.encode("utf-8"))


# --- one open page ------------------------------------------------------------------------------
class Page:
    def __init__(self, ws: web.WebSocketResponse, peer: str):
        self.ws = ws
        self.peer = peer
        self.authenticated = False
        self.auth_failures = 0
        self.queue: collections.deque = collections.deque(maxlen=CLIENT_QUEUE)
        self.dropped = 0
        self.unencodable = 0
        self.wake = asyncio.Event()
        self.closed = False

    def push(self, msg: dict) -> None:
        if self.closed:
            return
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append(msg)
        self.wake.set()

    async def writer(self) -> None:
        """Send what is queued, as one JSON array per frame, until the page goes."""
        try:
            while not self.closed:
                await self.wake.wait()
                self.wake.clear()
                if not self.queue:
                    continue
                batch = list(self.queue)
                self.queue.clear()
                try:
                    text = json.dumps(batch, separators=(",", ":"), allow_nan=False)
                except (TypeError, ValueError):      # Fleet makes every message JSON; this is the backstop
                    self.unencodable += 1
                    continue
                await self.ws.send_str(text)
        except (ConnectionError, RuntimeError):
            pass                     # the page went away mid-stream: its handler cleans up
        finally:
            self.closed = True


# --- the server -----------------------------------------------------------------------------------
class ShoreServer:
    """The aiohttp application, the fleet's state and the open pages.

    ``source`` has ``start(server)``, ``stop()``, ``mode`` ("live" or "replay"),
    ``describe()`` and, live, ``status(vehicle)`` and ``command(vehicle, name, payload)``
    (blocking: run in a thread; each returns (ok replies, error replies) as dicts).
    """

    def __init__(self, source, *, token: str | None, alpha1_kg_s: float, loopback_hosts_only: bool = True):
        self.source = source
        self.loopback_hosts_only = loopback_hosts_only
        self.token = token
        self.alpha1_kg_s = alpha1_kg_s
        self.fleet = Fleet()
        self.pages: set[Page] = set()
        self.counters = collections.Counter()
        self.rlog = RateLimitedLog(log, 10.0)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.inbox: collections.deque = collections.deque(maxlen=INBOX_SIZE)
        self.replay_done = False
        self._drain_pending = False
        self._queries = asyncio.Semaphore(COMMANDS_IN_FLIGHT)
        self.app = web.Application(client_max_size=64 * 1024, middlewares=[self._check_host])
        self.app.router.add_get("/", self.index)
        self.app.router.add_get("/ws", self.websocket)
        self.app.router.add_get("/counters", self.get_counters)
        self.app.router.add_static("/static/", STATIC, follow_symlinks=False)
        self.app.on_startup.append(self._on_startup)
        self.app.on_shutdown.append(self._on_shutdown)

    @property
    def read_only_reason(self) -> str | None:
        if self.source.mode == "replay":
            return "a replay: there is no vehicle to command"
        if self.token is None:
            return "no operator token was given to the server (--token-file or $DEPTH_WATCH_TOKEN)"
        return None

    # -- lifecycle
    async def _on_startup(self, app) -> None:
        self.loop = asyncio.get_running_loop()
        await self.source.start(self)

    async def _on_shutdown(self, app) -> None:
        for p in list(self.pages):
            p.closed = True
            p.wake.set()
            await p.ws.close(code=1001, message=b"server shutting down")
        if self.source.mode == "replay":
            self.source.stop()                    # cancels its task: in the loop's own thread
        else:
            await asyncio.to_thread(self.source.stop)

    # -- items in: from Zenoh's threads (thread-safe) or the loop itself
    def offer(self, kind: str, key: str, payload, rx_wall_s: float | None = None) -> None:
        """Queue one received item for the event loop; safe to call from any thread."""
        if len(self.inbox) == self.inbox.maxlen:
            self.counters["inbox_dropped"] += 1
        self.inbox.append((kind, key, payload, time.time() if rx_wall_s is None else rx_wall_s))
        if not self._drain_pending and self.loop is not None:
            self._drain_pending = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:                 # the loop has closed: shutting down
                pass

    def _drain(self) -> None:
        self._drain_pending = False
        while self.inbox:
            kind, key, payload, rx = self.inbox.popleft()
            self.ingest(kind, key, payload, rx)

    def ingest(self, kind: str, key: str, payload, rx_wall_s: float) -> None:
        """One item: kind "telemetry" or "event" with a JSON payload (bytes, str or parsed), or
        "alive"/"gone" for a liveliness change; pushed to every page."""
        name = vehicle_of(key)
        if kind in ("alive", "gone"):
            msg = self.fleet.alive(name, kind == "alive", rx_wall_s)
        else:
            rec = payload
            if isinstance(payload, (bytes, str)):
                try:
                    rec = json.loads(payload, parse_constant=lambda c: None)    # NaN, Infinity: no value
                except ValueError:
                    rec = None
            msg = (self.fleet.telemetry if kind == "telemetry" else self.fleet.event)(name, rec, rx_wall_s)
            if msg is None:
                self.counters["records_unparsed"] += 1
                self.rlog.log(logging.WARNING, "unparsed", "a %s record on %s is not a JSON object", kind, key)
                return
        self.counters[f"{kind}_received"] += 1
        self.broadcast(msg)

    def broadcast(self, msg: dict) -> None:
        for p in list(self.pages):
            p.push(msg)

    # -- HTTP
    @web.middleware
    async def _check_host(self, request: web.Request, handler):
        """Served on loopback, answer only requests addressed to loopback: a page of another site
        whose name was made to resolve to 127.0.0.1 (DNS rebinding) names its own host."""
        if self.loopback_hosts_only:
            host = urlsplit("//" + request.host).hostname or ""
            if host not in LOOPBACK_NAMES:
                self.counters["foreign_host_refused"] += 1
                self.rlog.log(logging.WARNING, "host", "request for host %r refused (served on loopback)",
                              request.host)
                raise web.HTTPMisdirectedRequest(text="this server answers for 127.0.0.1 and localhost only\n")
        return await handler(request)

    async def index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def get_counters(self, request: web.Request) -> web.Response:
        return web.json_response(self.snapshot_counters())

    def snapshot_counters(self) -> dict:
        return {**self.counters, "pages_open": len(self.pages),
                "pages_dropped_messages": sum(p.dropped for p in self.pages) + self.counters["closed_pages_dropped"],
                "vehicles": len(self.fleet.vehicles)}

    def _cross_origin(self, request: web.Request) -> bool:
        """A WebSocket opened by a page of another site (the operator's browser visiting it)."""
        origin = request.headers.get("Origin")
        if not origin:
            return False                 # not a browser (a script or test client): the token still gates commands
        return urlsplit(origin).netloc.lower() != request.host.lower()

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        if self._cross_origin(request):
            self.counters["cross_origin_refused"] += 1
            self.rlog.log(logging.WARNING, "origin", "WebSocket from origin %s refused (this server is %s)",
                          request.headers.get("Origin"), request.host)
            raise web.HTTPForbidden(text="cross-origin WebSocket refused\n")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_MESSAGE_BYTES)
        await ws.prepare(request)
        page = Page(ws, request.remote or "?")
        self.pages.add(page)
        self.counters["pages_opened"] += 1
        page.push({"type": "hello", "mode": self.source.mode, "source": self.source.describe(),
                   "read_only_reason": self.read_only_reason, "operate_possible": self.read_only_reason is None,
                   "commands": list(COMMANDS), "replay_done": self.replay_done, "alpha1_kg_s": self.alpha1_kg_s, "server_wall_s": time.time(),
                   "vehicles": self.fleet.snapshot()})
        writer = asyncio.create_task(page.writer())
        if hasattr(self.source, "page_opened"):
            self.source.page_opened()
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    try:
                        await self.on_message(page, msg.data)
                    except Exception as e:       # a bug here must not end the page, nor the server
                        self.counters["page_errors"] += 1
                        log.exception("message from the page at %s: %s", page.peer, _one_line(e))
                        page.push({"type": "error", "reason": "internal error (logged by the server)"})
                elif msg.type == WSMsgType.BINARY:
                    self._bad(page, "binary frame; messages are JSON text")
                elif msg.type == WSMsgType.ERROR:
                    break
                if page.closed:
                    break
        except ConnectionError:
            pass
        finally:
            page.closed = True
            page.wake.set()
            self.pages.discard(page)
            self.counters["pages_closed"] += 1
            self.counters["closed_pages_dropped"] += page.dropped
            writer.cancel()
            await asyncio.gather(writer, return_exceptions=True)
            if not ws.closed:
                await ws.close()
        return ws

    # -- messages from a page
    def _bad(self, page: Page, reason: str, msg_id=None) -> None:
        self.counters["bad_messages"] += 1
        self.rlog.log(logging.WARNING, "bad_message", "bad message from the page at %s: %s", page.peer, reason)
        page.push({"type": "error", "id": msg_id, "reason": reason})

    async def on_message(self, page: Page, text: str) -> None:
        try:
            doc = json.loads(text, parse_constant=lambda c: float("nan"))
        except ValueError as e:
            self._bad(page, f"not JSON: {e}")
            return
        if not isinstance(doc, dict) or not isinstance(doc.get("type"), str):
            self._bad(page, "a message is a JSON object with a string \"type\"")
            return
        kind, msg_id = doc["type"], doc.get("id")
        if kind == "auth":
            self.on_auth(page, doc.get("token"), msg_id)
        elif kind == "command":
            await self.on_command(page, doc, msg_id)
        elif kind == "status":
            await self.on_status(page, doc, msg_id)
        elif kind == "ping":
            page.push({"type": "pong", "id": msg_id, "server_wall_s": time.time()})
        else:
            self._bad(page, f"unknown message type {kind!r}; known: auth, command, status, ping", msg_id)

    def on_auth(self, page: Page, token, msg_id) -> None:
        if self.read_only_reason is not None:
            page.push({"type": "auth", "id": msg_id, "ok": False, "reason": f"read-only: {self.read_only_reason}"})
            return
        if token_matches(self.token, token):
            page.authenticated = True
            self.counters["auth_ok"] += 1
            page.push({"type": "auth", "id": msg_id, "ok": True, "reason": "operator"})
            return
        page.authenticated = False
        page.auth_failures += 1
        self.counters["auth_refused"] += 1
        self.rlog.log(logging.WARNING, "auth_refused", "wrong operator token from the page at %s", page.peer)
        page.push({"type": "auth", "id": msg_id, "ok": False, "reason": "wrong token"})
        if page.auth_failures >= AUTH_FAILURES_MAX:
            page.push({"type": "error", "id": msg_id, "reason": f"{AUTH_FAILURES_MAX} wrong tokens: closing"})
            page.closed = True                 # the handler's loop ends and closes the WebSocket

    def _refuse(self, page: Page, msg_id, vehicle, command, reason: str) -> None:
        self.counters["commands_refused"] += 1
        page.push({"type": "command_reply", "id": msg_id, "vehicle": vehicle, "command": command,
                   "accepted": False, "reason": reason, "sent": False})

    async def on_command(self, page: Page, doc: dict, msg_id) -> None:
        vehicle, command = doc.get("vehicle"), doc.get("command")
        if not page.authenticated:
            self.rlog.log(logging.WARNING, "unauthenticated", "command from an unauthenticated page at %s refused",
                          page.peer)
            self._refuse(page, msg_id, vehicle, command, "not authenticated: this page is read-only"
                         + (f" ({self.read_only_reason})" if self.read_only_reason else ""))
            return
        if not isinstance(vehicle, str) or not VEHICLE_NAME.match(vehicle):
            self._bad(page, f"vehicle {vehicle!r}: one vehicle's name (letters, digits, '_', '-', '.')", msg_id)
            return
        if command not in COMMANDS:
            self._bad(page, f"command {command!r}; known: {', '.join(COMMANDS)}", msg_id)
            return
        body: dict = {}
        if command == "setpoint":
            z = doc.get("depth_m")
            if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z):
                self._bad(page, f"depth_m = {z!r}: a finite number of metres, positive down", msg_id)
                return
            body = {"depth_m": float(z)}
        async with self._queries:
            self.counters["commands_sent"] += 1
            try:
                oks, errs, via = await asyncio.to_thread(self.source.command, vehicle, command, json.dumps(body))
            except Exception as e:                 # a session that could not be opened: told, not raised
                oks, errs, via = [], [{"reason": f"no Zenoh session for commands: {_one_line(e)}"}], None
        reply = (oks + errs)[0] if oks or errs else None
        if reply is None:
            out = {"accepted": False, "reason": f"no answer from auv/{vehicle}/depth/cmd/{command} within "
                                               f"{QUERY_TIMEOUT_S:g} s: the vehicle is not reachable, or its "
                                               f"access control did not let the command through"}
        else:
            out = {"accepted": bool(reply.get("accepted")) and not errs, "reason": reply.get("reason", "?"),
                   "setpoint_m": reply.get("setpoint_m")}
        self.counters["commands_accepted" if out["accepted"] else "commands_not_accepted"] += 1
        log.info("page %s: %s %s %s: %s (%s)", page.peer, vehicle, command, body or "",
                 "accepted" if out["accepted"] else "NOT accepted", out["reason"])
        page.push({"type": "command_reply", "id": msg_id, "vehicle": vehicle, "command": command, "sent": True,
                   "via": via, **out})

    async def on_status(self, page: Page, doc: dict, msg_id) -> None:
        vehicle = doc.get("vehicle")
        if not isinstance(vehicle, str) or not VEHICLE_NAME.match(vehicle):
            self._bad(page, f"vehicle {vehicle!r}: one vehicle's name", msg_id)
            return
        if self.source.mode != "live":
            page.push({"type": "status_reply", "id": msg_id, "vehicle": vehicle, "ok": [],
                       "errors": [{"reason": "a replay has no vehicle to ask"}]})
            return
        async with self._queries:
            self.counters["status_queries"] += 1
            try:
                oks, errs = await asyncio.to_thread(self.source.status, vehicle)
            except Exception as e:
                oks, errs = [], [{"reason": _one_line(e)}]
        if not oks and not errs:
            errs = [{"reason": f"no answer from auv/{vehicle}/depth/status within {QUERY_TIMEOUT_S:g} s"}]
        page.push({"type": "status_reply", "id": msg_id, "vehicle": vehicle, "ok": oks, "errors": errs})


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


# --- the live source: depth-watch's Zenoh session ----------------------------------------------
class ZenohSource:
    mode = "live"

    def __init__(self, args, command_endpoints: dict[str, str], command_user: str | None,
                 command_password: str | None):
        self.args = args
        self.command_endpoints = command_endpoints
        self.command_user = command_user
        self.command_password = command_password
        self.session = None
        self.handles: list = []
        self.command_sessions: dict[str, object] = {}
        self.lock = threading.Lock()

    def describe(self) -> str:
        a = self.args
        if a.listen:
            return "Zenoh router on " + ", ".join(a.listen)
        return "Zenoh " + (a.mode or "client") + " of " + ", ".join(a.connect or [a.zenoh_config or "tcp/127.0.0.1:7447"])

    async def start(self, server: ShoreServer) -> None:
        self.session = await asyncio.to_thread(self._open)
        pat = self.args.vehicle
        s = self.session

        def on_tel(smp):
            server.offer("telemetry", str(smp.key_expr), smp.payload.to_bytes())

        def on_ev(smp):
            server.offer("event", str(smp.key_expr), smp.payload.to_bytes())

        def on_alive(smp):
            import zenoh
            server.offer("alive" if smp.kind == zenoh.SampleKind.PUT else "gone", str(smp.key_expr), None)

        self.handles = [s.declare_subscriber(f"auv/{pat}/depth/telemetry", on_tel),
                        s.declare_subscriber(f"auv/{pat}/depth/events", on_ev),
                        s.liveliness().declare_subscriber(f"auv/{pat}/alive", on_alive, history=True)]

    def _open(self):
        from ..watch import open_session
        return open_session(self.args)

    def stop(self) -> None:
        for h in self.handles:
            try:
                h.undeclare()
            except Exception:
                pass
        self.handles = []
        with self.lock:
            sessions = list(self.command_sessions.values())
            self.command_sessions.clear()
        for s in [*sessions, self.session]:
            if s is not None:
                try:
                    s.close()
                except Exception:
                    pass
        self.session = None

    def status(self, vehicle: str):
        return split_replies(query(self.session, f"auv/{vehicle}/depth/status", None, QUERY_TIMEOUT_S, ROUTES_S))

    def _command_session(self, vehicle: str):
        """The session commands to this vehicle go through, and what it is: the vehicle's own
        endpoint with the Zenoh user (opened once, kept), or the shared session."""
        ep = self.command_endpoints.get(vehicle)
        if ep is None:
            return self.session, "the shared session"
        with self.lock:
            s = self.command_sessions.get(vehicle)
        if s is None:
            import zenoh
            zc = session_config(mode="client", connect=[ep], lease_s=self.args.lease_s,
                                multicast_scouting=self.args.multicast_scouting, gossip=self.args.gossip,
                                user=self.command_user, password=self.command_password if self.command_user else None,
                                where="depth-watch serve --command-endpoint")
            s = zenoh.open(zc)
            with self.lock:
                self.command_sessions[vehicle] = s
        return s, ep + (f" as {self.command_user}" if self.command_user else "")

    def command(self, vehicle: str, name: str, payload: str):
        s, via = self._command_session(vehicle)
        try:
            oks, errs = split_replies(query(s, f"auv/{vehicle}/depth/cmd/{name}", payload, QUERY_TIMEOUT_S, ROUTES_S))
        except Exception:
            with self.lock:                        # a broken session: opened afresh next time
                if self.command_sessions.get(vehicle) is s:
                    del self.command_sessions[vehicle]
            raise
        return oks, errs, via


# --- running it -----------------------------------------------------------------------------------
def make_source(args):
    if args.replay:
        from .replay import ReplaySource
        return ReplaySource(args.replay, args.speed, vehicle=args.vehicle)
    password = None
    if args.command_password_file:
        try:
            password = Path(args.command_password_file).read_text().strip()
        except OSError as e:
            raise OptionError(f"--command-password-file {args.command_password_file}: {e.strerror or e}") from None
    elif args.command_user:
        password = os.environ.get("DEPTH_WATCH_PASSWORD")
    return ZenohSource(args, parse_command_endpoints(args.command_endpoint), args.command_user, password)


async def _serve(server: ShoreServer, host: str, port: int, ready) -> None:
    runner = web.AppRunner(server.app, access_log=None, handle_signals=False)
    await runner.setup()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound = site._server.sockets[0].getsockname()[:2]
        ready(bound)
        await stop.wait()
    finally:
        await runner.cleanup()


def cmd_serve(args) -> int:
    logging.basicConfig(level=logging.INFO, format="depth-watch serve: %(message)s", stream=sys.stderr)
    try:
        host, port = parse_http(args.http)
        token = load_token(args.token_file)
        if args.speed is not None and not args.replay:
            raise OptionError("--speed is for --replay")
        source = make_source(args)
    except OptionError as e:
        print(f"depth-watch serve: {e}", file=sys.stderr)
        return 2
    alpha1 = args.alpha1_kg_s
    if alpha1 is None:
        from controller.design import ControllerParams
        alpha1 = ControllerParams().alpha1_kg_s
    server = ShoreServer(source, token=token, alpha1_kg_s=alpha1, loopback_hosts_only=host in LOOPBACK_NAMES)
    if host not in LOOPBACK_NAMES:
        log.warning("listening on %s, not loopback: anyone who reaches it sees the fleet%s; the token "
                    "crosses the network in clear over plain HTTP", host,
                    "" if token is None else ", and the token lets them command it")

    def ready(bound):
        h, p = bound
        url = f"http://{'[' + h + ']' if ':' in h else h}:{p}/"
        operate = "read-only" if server.read_only_reason else "operate with the token"
        print(f"depth-watch serve: {url} ({source.describe()}; {operate})", flush=True)

    try:
        asyncio.run(_serve(server, host, port, ready))
    except OSError as e:
        print(f"depth-watch serve: cannot serve on {args.http}: {e.strerror or e}", file=sys.stderr)
        return 3
    return 0
