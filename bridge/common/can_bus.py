"""A CAN bus as both ends of the link open it: any python-can interface, with a deadline, threads and reconnection.

* ``open_bus`` opens any python-can interface with a deadline and a clear
  one-line ``CanBusError``; ``bus_config`` makes its arguments from a
  ``[can]`` section (bridge/common/dbc.py);
* ``CanLink`` owns a bus's life: a receive thread that stamps arrival times
  into a bounded deque, a send thread (so a stuck bus never blocks the
  caller), and rebuilding the bus with backoff when it fails.  python-can's
  socketcand client does not reconnect, spins when the server has gone, and
  can block forever on a silent server: all three are handled here.

What the frames mean (the DBC, the encoder, the checks) is
bridge/common/dbc.py.  python-can is imported on first use.
"""
from __future__ import annotations

import collections
import errno
import logging
import socket
import threading
import time
from typing import Any, Callable

from .counters import Counters
from .errors import CanBusError
from .ratelog import RateLimitedLog

log = logging.getLogger("depth-bridge.can")
# python-can's socketcand client warns on every split TCP read ("Got incomplete message").
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def bus_config(c: dict) -> dict:
    """can.Bus keyword arguments from a [can] section (bus_options passed through)."""
    kw = dict(c.get("bus_options") or {})
    iface = c["interface"]
    kw["interface"] = iface
    kw["channel"] = c["channel"]
    if iface == "socketcand":
        kw["host"], kw["port"] = c["host"], c["port"]
        kw["tcp_tune"] = True            # without it Nagle and delayed ACKs add 30-45 ms spikes
    elif iface not in ("socketcan", "virtual"):
        kw.setdefault("bitrate", c["bitrate"])
    return kw


def describe_bus(kw: dict) -> str:
    if kw.get("interface") == "socketcand":
        return f"socketcand {kw['host']}:{kw['port']} channel {kw['channel']!r}"
    return f"{kw.get('interface')} channel {kw.get('channel')!r}"


def probe_socketcand(host: str, port: int, timeout_s: float) -> None:
    """Connect, expect '< hi >', close; a one-line CanBusError otherwise (never python-can's 10 s spin)."""
    where = f"socketcand hub {host}:{port}"
    try:
        s = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError:
        raise CanBusError(f"{where} is unreachable: connection refused (is `depth-sim vehicle --can-hub {port}`, "
                          f"`depth-sim can-hub --port {port}` or socketcand running?)") from None
    except socket.timeout:
        raise CanBusError(f"{where} is unreachable: no answer within {timeout_s:g} s") from None
    except OSError as e:
        raise CanBusError(f"{where} is unreachable: {e.strerror or e}") from None
    try:
        s.settimeout(timeout_s)
        try:
            hello = s.recv(256)
        except socket.timeout:
            raise CanBusError(f"{where} accepted the connection but said nothing within {timeout_s:g} s "
                              f"(not a socketcand server?)") from None
        except OSError as e:
            raise CanBusError(f"{where}: {e.strerror or e}") from None
        if not hello.startswith(b"< hi >"):
            raise CanBusError(f"{where} is not a socketcand server (it said {hello[:40]!r})")
    finally:
        s.close()


def _explain(kw: dict, e: BaseException) -> str:
    import can
    what = describe_bus(kw)
    iface = kw.get("interface")
    if isinstance(e, NotImplementedError) or (isinstance(e, can.CanInterfaceNotImplementedError)):
        from can.interfaces import VALID_INTERFACES
        if iface not in VALID_INTERFACES:
            return (f"CAN interface {iface!r} does not exist; python-can knows: "
                    + ", ".join(sorted(VALID_INTERFACES)))
        return f"CAN interface {iface!r} is not available here: {e}"
    if isinstance(e, OSError) and e.errno == errno.EAFNOSUPPORT:
        return f"CAN bus {what}: this machine has no kernel CAN (AF_CAN is not supported); use interface = \"socketcand\""
    if isinstance(e, OSError) and e.errno == errno.ENODEV or "No such device" in str(e):
        return f"CAN bus {what}: the channel does not exist (for vcan0: sudo modprobe vcan; " \
               f"sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0)"
    if isinstance(e, TypeError):
        return f"CAN bus {what}: bad arguments for interface {iface!r}: {e}"
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if "could not open bus" in text:
        return f"CAN bus {what}: the server refused the channel ({text})"
    return f"CAN bus {what}: {text}"


def open_bus(kw: dict, timeout_s: float = 2.0, wait_s: float = 0.0):
    """A python-can bus, or CanBusError (one line) within about timeout_s (+ wait_s).

    For socketcand the server is probed first (it must say '< hi >'), retried
    every 0.1 s for up to wait_s while the port refuses (a hub still starting).
    The constructor runs in a helper thread with a deadline: python-can's
    handshake has no timeout and hangs on a server that accepts and stays silent.
    """
    import can
    if kw.get("interface") == "socketcand":
        end = time.monotonic() + wait_s
        while True:
            try:
                probe_socketcand(kw["host"], kw["port"], min(timeout_s, 1.0))
                break
            except CanBusError as e:
                if "refused" not in str(e) or time.monotonic() >= end:
                    raise
                time.sleep(0.1)
    box: dict[str, Any] = {}
    done = threading.Event()

    def make():
        try:
            bus = can.Bus(ignore_config=True, **kw)
            box["bus"] = bus
            if box.get("abandoned"):
                bus.shutdown()
        except BaseException as e:       # everything python-can raises: CanError, OSError, TypeError, ...
            box["error"] = e
        finally:
            done.set()

    t = threading.Thread(target=make, name="can-open", daemon=True)
    t.start()
    if not done.wait(timeout_s):
        box["abandoned"] = True
        raise CanBusError(f"CAN bus {describe_bus(kw)}: not open after {timeout_s:g} s "
                          f"(the server accepted the connection but did not finish the handshake)")
    if "error" in box:
        raise CanBusError(_explain(kw, box["error"])) from None
    return box["bus"]


def _peer_closed(bus) -> bool:
    """True if a socketcand bus's TCP peer has closed (python-can then spins in recv and returns None)."""
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if sock is None:
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


class CanLink:
    """A python-can bus with a receive thread, a send thread, and reconnection.

    The receive thread calls ``bus.recv(timeout)``, stamps each frame with
    ``stamp()`` on arrival and appends ``(t, msg)`` to a bounded deque (the
    oldest are dropped and counted when the owner does not keep up); the
    owner takes them with ``drain()`` in its own thread.  ``send()`` never
    blocks: frames go to a bounded queue that the send thread writes out.

    When the bus fails (an exception in recv or send, the socketcand peer
    closing, a bus-off error frame) the receive thread shuts it down and
    re-opens it with backoff (``reconnect_min_s`` doubling up to
    ``reconnect_max_s``), each attempt bounded by ``open_timeout_s``.  Frames
    sent meanwhile are dropped and counted.  Neither thread calls back into
    the owner except through ``on_rx`` (a cheap wake-up hook).
    """

    RECV_TIMEOUT_S = 0.05

    def __init__(self, bus_kw: dict, *, stamp: Callable[[], float] = time.monotonic, name: str = "can",
                 rx_maxlen: int = 4096, tx_maxlen: int = 256, open_timeout_s: float = 2.0,
                 reconnect_min_s: float = 0.2, reconnect_max_s: float = 5.0,
                 on_rx: Callable[[], None] | None = None, logger: logging.Logger | None = None):
        self.kw = dict(bus_kw)
        self.desc = describe_bus(self.kw)
        self.stamp = stamp
        self.name = name
        self.open_timeout_s = open_timeout_s
        self.reconnect_min_s, self.reconnect_max_s = reconnect_min_s, max(reconnect_max_s, reconnect_min_s)
        self.on_rx = on_rx
        self.log = logger or log
        self.counters = Counters()
        self._rxq: collections.deque = collections.deque()
        self._rx_maxlen = rx_maxlen
        self._txq: collections.deque = collections.deque()
        self._tx_maxlen = tx_maxlen
        self._tx_cv = threading.Condition()
        self._bus = None
        self._failed_bus = None          # set by the send thread; the receive thread rebuilds
        self._closing = False
        self._threads: list[threading.Thread] = []
        self._lost_at: float | None = None
        self._attempts = 0
        self._warn = RateLimitedLog(self.log)     # per kind: at once, then at most every 10 s
        self.connected = threading.Event()

    # -- life cycle -------------------------------------------------------------------
    def open(self, wait_s: float = 0.0) -> None:
        """Open the bus now (CanBusError if impossible)."""
        self._bus = open_bus(self.kw, self.open_timeout_s, wait_s)
        self.connected.set()

    def start(self) -> None:
        if self._threads:
            return
        bus = self._bus
        if bus is not None:                 # frames queued before start are old: not stamped as new
            for _ in range(100_000):
                try:
                    if bus.recv(0) is None:
                        break
                except Exception:
                    break
                self.counters.inc("rx_before_start")
        for target, nm in ((self._rx_loop, "rx"), (self._tx_loop, "tx")):
            t = threading.Thread(target=target, name=f"{self.name}-{nm}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self, flush_s: float = 0.3) -> None:
        end = time.monotonic() + flush_s
        while self._txq and self._threads and time.monotonic() < end and self._bus is not None:
            time.sleep(0.005)
        self._closing = True
        with self._tx_cv:
            self._tx_cv.notify_all()
        for t in self._threads:
            t.join(1.0)
        self._threads = []
        bus, self._bus = self._bus, None
        self.connected.clear()
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:
                pass

    # -- the owner's side ---------------------------------------------------------------
    def send(self, msg) -> None:
        with self._tx_cv:
            if len(self._txq) >= self._tx_maxlen:
                self._txq.popleft()
                self.counters.inc("tx_dropped_queue_full")
            self._txq.append(msg)
            self._tx_cv.notify()

    def drain(self, limit: int = 100_000) -> list:
        out = []
        q = self._rxq
        while q and len(out) < limit:
            out.append(q.popleft())
        return out

    # -- threads ----------------------------------------------------------------------------
    def _warned(self, key: str, level: int, fmt: str, *args) -> None:
        self._warn.log(level, key, fmt, *args)

    def _lost(self, bus, why: str) -> None:
        """Called in the receive thread: drop the bus, schedule the rebuild."""
        if bus is not self._bus:
            return
        self._bus = None
        self.connected.clear()
        self.counters.inc("bus_lost")
        self._lost_at = time.monotonic()
        self._attempts = 0
        self.log.warning("%s: CAN bus %s lost (%s); reconnecting with backoff", self.name, self.desc, why)
        try:
            bus.shutdown()
        except Exception:
            pass

    def _reconnect(self) -> None:
        # Attempt k waits reconnect_min_s * 2**k (at most reconnect_max_s) after the previous one.
        delay = min(self.reconnect_min_s * (2 ** self._attempts), self.reconnect_max_s)
        wait_until = time.monotonic() + delay
        while not self._closing and time.monotonic() < wait_until:
            time.sleep(min(0.05, max(0.0, wait_until - time.monotonic())))
        if self._closing:
            return
        self._attempts += 1
        try:
            bus = open_bus(self.kw, min(self.open_timeout_s, 1.0))
        except CanBusError as e:
            self.counters.inc("reconnect_failures")
            if self._attempts == 1:
                self.log.info("%s: reconnect failed (%s); retrying every %g s at most", self.name, e,
                              self.reconnect_max_s)
            return
        if self._closing:
            bus.shutdown()
            return
        self._failed_bus = None
        self._bus = bus
        self.connected.set()
        self.counters.inc("reconnects")
        gone = time.monotonic() - (self._lost_at or time.monotonic())
        self.log.warning("%s: CAN bus %s reconnected after %.1f s (%d attempt%s)", self.name, self.desc, gone,
                         self._attempts, "" if self._attempts == 1 else "s")

    def _rx_loop(self) -> None:
        import can
        q = self._rxq
        while not self._closing:
            bus = self._bus
            if bus is None:
                self._reconnect()
                continue
            if self._failed_bus is bus:
                self._lost(bus, "send failed")
                continue
            try:
                msg = bus.recv(timeout=self.RECV_TIMEOUT_S)
            except (can.CanError, OSError, ValueError) as e:
                if not self._closing:
                    self.counters.inc("rx_errors")
                    self._lost(bus, f"receive error: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
                continue
            except Exception as e:           # a driver bug must not end the thread
                self.counters.inc("rx_errors")
                self._warned("rx-bug", logging.ERROR, "%s: unexpected receive error %r", self.name, e)
                self._lost(bus, repr(e))
                continue
            if msg is None:
                if _peer_closed(bus):
                    self._lost(bus, "the server closed the connection")
                continue
            t = self.stamp()
            if msg.is_error_frame and msg.arbitration_id & 0x40:      # CAN_ERR_BUSOFF (SocketCAN)
                self.counters.inc("bus_off")
                self._lost(bus, "bus-off")
                continue
            if len(q) >= self._rx_maxlen:
                q.popleft()
                self.counters.inc("rx_dropped_queue_full")
            q.append((t, msg))
            self.counters.inc("rx")
            if self.on_rx is not None:
                try:
                    self.on_rx()
                except Exception:
                    pass

    def _tx_loop(self) -> None:
        import can
        while True:
            with self._tx_cv:
                while not self._txq and not self._closing:
                    self._tx_cv.wait(0.5)
                if self._closing and not self._txq:
                    return
                batch = list(self._txq)
                self._txq.clear()
            for m in batch:
                bus = self._bus
                if bus is None or bus is self._failed_bus:
                    self.counters.inc("tx_dropped_no_bus")
                    continue
                try:
                    bus.send(m)
                    self.counters.inc("tx")
                except (can.CanError, OSError, ValueError) as e:
                    self.counters.inc("tx_errors")
                    self._failed_bus = bus
                    self._warned(f"tx:{type(e).__name__}", logging.WARNING, "%s: send failed on %s: %s "
                               "(further ones counted)", self.name, self.desc, e)
                except Exception as e:
                    self.counters.inc("tx_errors")
                    self._warned("tx-bug", logging.ERROR, "%s: unexpected send error %r", self.name, e)
