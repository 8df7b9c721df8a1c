"""A virtual CAN bus for machines without kernel CAN: a socketcand-protocol relay on loopback.

Clients are python-can's own ``socketcand`` interface (the daemon, the
simulated vehicle, ``python -m can.logger``, ...).  Every frame a raw-mode
client sends is relayed to every OTHER raw-mode client on the same channel,
as socketcand does for a SocketCAN bus; the sender never gets its own frame.

What python-can 4.6's client needs, and this server does:

* the handshake: ``< hi >`` on connect, ``< ok >`` after ``< open CH >`` and
  after ``< rawmode >``.  The client matches each reply with one exact
  ``recv(256)``, so a frame must never share a read with the rawmode ``< ok >``:
  frames for a new raw client are held for ``grace_s`` (50 ms) after it;
* frames as ``< frame ID SEC.USEC HEXDATA >`` with the data bytes as one
  contiguous hex string, and two spaces before ``>`` for empty data; IDs of
  3 hex digits are standard, 8 extended (the client decides by the length);
* no error replies once in raw mode (the client's recv raises on them): a
  malformed ``send`` (CAN FD, bad hex) is dropped and counted, and so is a
  remote frame, under its own name (the protocol has none; python-can writes
  one as a length with no data, which socketcand refuses);
* clients come and go; a slow client never stalls the others: each one has a
  bounded output buffer, and frames beyond it are dropped and counted.

It binds to the loopback only (a non-loopback address is refused): these
machines must send nothing beyond 127.0.0.1.  It runs as an asyncio loop,
in a thread (``CanHub.start()``, as ``depth-sim vehicle --can-hub PORT``
does) or in the foreground (``depth-sim can-hub --port PORT``).
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import ipaddress
import logging
import signal
import socket
import sys
import threading
import time

from bridge.common.ratelog import RateLimitedLog

log = logging.getLogger("depth-sim.can-hub")

DEFAULT_GRACE_S = 0.05
DEFAULT_MAX_BUFFER = 1 << 20            # bytes queued for one client before its frames are dropped
KERNEL_SNDBUF = 64 * 1024               # per client socket (Linux doubles it)
MAX_LINE = 4096                         # an unterminated command longer than this is discarded


def check_loopback(host: str) -> str:
    """The address to bind, refused (ValueError) unless it is a loopback address."""
    h = "127.0.0.1" if host == "localhost" else host
    try:
        ok = ipaddress.ip_address(h).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"the CAN hub binds to the loopback only (127.0.0.1); refused bind address {host!r}")
    return h


def _frame_text(ident: str, data: bytes, t: float) -> bytes:
    sec = int(t)
    usec = int((t - sec) * 1e6)
    return f"< frame {ident} {sec}.{usec:06d} {data.hex().upper()} >".encode("ascii")


class _Client(asyncio.Protocol):
    def __init__(self, hub: "CanHub"):
        self.hub = hub
        self.transport = None
        self.buf = b""
        self.channel: str | None = None
        self.mode = "new"                 # new -> open (bcm) -> raw_pending -> raw
        self.held: list[bytes] = []
        self.held_bytes = 0
        self.dropped = 0
        self.peer = "?"
        self.slow_logged = False

    # -- asyncio callbacks --------------------------------------------------------
    def connection_made(self, transport):
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                # A small kernel send buffer, so a client's lag is bounded by max_buffer, not by megabytes
                # of TCP autotuning.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, KERNEL_SNDBUF)
            except OSError:
                pass
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        self.hub._joined(self)
        transport.write(b"< hi >")

    def connection_lost(self, exc):
        self.hub._left(self)

    def data_received(self, data: bytes):
        buf = self.buf + data if self.buf else data
        pos = 0
        while True:
            start = buf.find(b"<", pos)
            if start < 0:
                rest = b""
                break
            end = buf.find(b">", start)
            if end < 0:
                rest = buf[start:]
                if len(rest) > MAX_LINE:
                    self.hub._count_bad("unterminated", self.peer, rest[:40])
                    rest = b""
                break
            self._command(buf[start + 1:end])
            pos = end + 1
        self.buf = rest

    # -- the protocol -------------------------------------------------------------------
    def _command(self, body: bytes):
        parts = body.split()
        if not parts:
            return
        cmd = parts[0]
        if cmd == b"send" and self.mode in ("raw", "raw_pending"):
            self.hub._relay(self, parts)
        elif cmd == b"open":
            ch = parts[1].decode("ascii", "replace") if len(parts) == 2 else ""
            if self.mode != "new" or not ch or not self.hub._channel_ok(ch):
                self.transport.write(b"< error could not open bus >")
                return
            self.channel = ch
            self.mode = "open"
            self.transport.write(b"< ok >")
        elif cmd == b"rawmode":
            if self.mode != "open":
                self.transport.write(b"< error no bus opened >")
                return
            self.mode = "raw_pending"
            self.transport.write(b"< ok >")
            # Held back so that no frame shares the client's recv() with this '< ok >'.
            self.hub._loop.call_later(self.hub.grace_s, self._go_raw)
        elif cmd == b"echo":
            self.transport.write(b"< echo >")
        elif cmd == b"bcmmode" and self.mode in ("raw", "raw_pending", "open"):
            self.mode = "open"
            self.transport.write(b"< ok >")
        else:
            self.hub._count_bad("command", self.peer, body[:40])

    def _go_raw(self):
        if self.mode != "raw_pending" or self.transport is None or self.transport.is_closing():
            return
        self.mode = "raw"
        if self.held:
            self.transport.write(b"".join(self.held))
        self.held, self.held_bytes = [], 0

    def deliver(self, frame: bytes) -> bool:
        """Queue a frame for this client; False (dropped) if it is too far behind."""
        hub = self.hub
        if self.mode == "raw_pending":
            if self.held_bytes + len(frame) > hub.max_buffer:
                self.dropped += 1
                return False
            self.held.append(frame)
            self.held_bytes += len(frame)
            return True
        t = self.transport
        if t is None or t.is_closing():
            return False
        if t.get_write_buffer_size() > hub.max_buffer:
            self.dropped += 1
            if not self.slow_logged:
                self.slow_logged = True
                log.warning("client %s is not reading: dropping its frames (others are not affected)", self.peer)
            return False
        t.write(frame)
        return True


class CanHub:
    """The relay.  ``start()`` runs it in a thread and returns once it listens (OSError if it cannot)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, channels: list[str] | None = None,
                 grace_s: float = DEFAULT_GRACE_S, max_buffer: int = DEFAULT_MAX_BUFFER):
        self.host = check_loopback(host)
        self.requested_port = port
        self.channels = set(channels) if channels else None
        if grace_s < 0 or max_buffer < 1024:
            raise ValueError("grace must be >= 0 s and the buffer at least 1024 bytes")
        self.grace_s = grace_s
        self.max_buffer = max_buffer
        self.port: int | None = None
        self.clients: set[_Client] = set()
        self.stats = collections.Counter()
        self._warn = RateLimitedLog(log)       # per kind: at once, then at most every 10 s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._thread: threading.Thread | None = None

    # -- bookkeeping (loop thread) -----------------------------------------------------
    def _channel_ok(self, ch: str) -> bool:
        return self.channels is None or ch in self.channels

    def _joined(self, c: _Client):
        self.clients.add(c)
        self.stats["clients_total"] += 1
        log.debug("client %s connected (%d now)", c.peer, len(self.clients))

    def _left(self, c: _Client):
        self.clients.discard(c)
        self.stats["frames_dropped"] += c.dropped
        c.dropped = 0
        c.transport = None
        log.debug("client %s left (%d now)", c.peer, len(self.clients))

    def _count_bad(self, kind: str, peer: str, what: bytes):
        self.stats["bad_" + kind] += 1
        self._warn.warning(kind, "ignored %s from %s: %r (counted)", kind, peer, what)

    def _relay(self, sender: _Client, parts: list[bytes]):
        # < send ID LEN b0 b1 ... >: ID hex (3 digits standard, 8 extended), LEN 0..8, bytes hex
        try:
            if len(parts) < 3:
                raise ValueError("too short")
            ident_s, n = parts[1].decode("ascii"), int(parts[2], 16)
            ident = int(ident_s, 16)
            if 0 < n <= 8 and len(parts) == 3:
                # python-can's client writes a remote frame as a length with no data; the
                # socketcand protocol has no remote frames and socketcand refuses this as a
                # syntax error.  Said so, by name, rather than as a malformed send.
                self._count_bad("remote_frame", sender.peer, b" ".join(parts)[:60] +
                                b" (a remote frame: socketcand cannot carry remote frames)")
                return
            if not 0 <= n <= 8 or len(parts) != 3 + n:
                raise ValueError(f"length {parts[2]!r} with {len(parts) - 3} bytes")
            data = bytes(int(b, 16) for b in parts[3:])
            if any(len(b) > 2 for b in parts[3:]):
                raise ValueError("a data byte of more than 2 hex digits")
        except (ValueError, UnicodeDecodeError) as e:
            self._count_bad("send", sender.peer, b" ".join(parts)[:60] + f" ({e})".encode())
            return
        if len(ident_s) <= 3:
            if ident > 0x7FF:
                self._count_bad("send", sender.peer, b" ".join(parts)[:60])
                return
            ident_out = f"{ident:03X}"
        else:
            if ident > 0x1FFFFFFF:
                self._count_bad("send", sender.peer, b" ".join(parts)[:60])
                return
            ident_out = f"{ident:08X}"
        self.stats["frames_in"] += 1
        frame = _frame_text(ident_out, data, time.time())
        ch = sender.channel
        for c in self.clients:
            if c is not sender and c.channel == ch and c.mode in ("raw", "raw_pending"):
                if c.deliver(frame):              # (a refused frame is counted by its client)
                    self.stats["frames_out"] += 1

    # -- running ------------------------------------------------------------------------------
    async def _serve(self):
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._server = await loop.create_server(lambda: _Client(self), self.host, self.requested_port,
                                                reuse_address=True)
        self.port = self._server.sockets[0].getsockname()[1]

    def _close_all(self):
        if self._server is not None:
            self._server.close()
        for c in list(self.clients):
            if c.transport is not None:
                c.transport.abort()

    def start(self) -> "CanHub":
        ready = threading.Event()
        box: dict = {}

        def run():
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._serve())
            except BaseException as e:
                box["error"] = e
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_forever()
            finally:
                self._close_all()
                loop.run_until_complete(asyncio.sleep(0))
                loop.close()

        self._thread = threading.Thread(target=run, name="can-hub", daemon=True)
        self._thread.start()
        ready.wait()
        if "error" in box:
            raise box["error"]
        log.info("CAN hub (socketcand protocol) on %s:%d%s", self.host, self.port,
                 f", channels {sorted(self.channels)}" if self.channels else "")
        return self

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and self._thread is not None and self._thread.is_alive():
            loop.call_soon_threadsafe(loop.stop)
            self._thread.join(2.0)
        self._thread = None

    def summary(self) -> dict:
        s = dict(self.stats)
        s["frames_dropped"] = s.get("frames_dropped", 0) + sum(c.dropped for c in list(self.clients))
        s["clients_now"] = len(self.clients)
        return s


# --- depth-sim can-hub ------------------------------------------------------------------

def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--port", type=int, required=True, help="TCP port to listen on (0: any free one)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to bind (only loopback is allowed)")
    ap.add_argument("--channels", help="comma-separated channels to serve (default: any name a client opens)")
    ap.add_argument("--grace", type=float, default=DEFAULT_GRACE_S, metavar="S",
                    help="hold frames for a new raw-mode client this long after its '< ok >' (default 0.05)")
    ap.add_argument("--max-buffer", type=int, default=DEFAULT_MAX_BUFFER, metavar="BYTES",
                    help="per-client output buffer; a client further behind loses frames (default 1 MiB)")
    ap.add_argument("--verbose", "-v", action="store_true")


def cmd_can_hub(args) -> int:
    """depth-sim can-hub: 0 on SIGINT/SIGTERM, 2 on a bad option, 3 if it cannot listen."""
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s depth-sim can-hub %(levelname)s: %(message)s")
    try:
        hub = CanHub(args.host, args.port, channels=args.channels.split(",") if args.channels else None,
                     grace_s=args.grace, max_buffer=args.max_buffer)
    except ValueError as e:
        print(f"depth-sim: bad option: {e}", file=sys.stderr)
        return 2
    try:
        hub.start()
    except OSError as e:
        print(f"depth-sim: CAN hub cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        return 3
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    hub.stop()
    log.info("stopped: %s", hub.summary())
    return 0
