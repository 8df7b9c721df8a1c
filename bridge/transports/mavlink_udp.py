"""The UDP side of the daemon's MAVLink links: whom a link hears, and when each datagram came.

``UdpPeer`` keeps a UDP link to its peers (the autopilot; a few ground
stations) and drops everyone else's datagrams unread; the kernel's receive
stamps (``enable_rx_stamps``, ``last_rx_realtime_s``) date each datagram at
its arrival, and ``ArrivalClock`` carries those stamps onto the monotonic
clock across wall-clock steps.  Used by the MAVLink transport
(bridge/transports/mavlink.py) alone; the codec both ends share is
bridge/common/mavlink_codec.py.
"""
from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import time

try:
    import fcntl
except ImportError:          # not on Windows: no kernel receive stamps there
    fcntl = None

log = logging.getLogger("depth-bridge")

UDP_MAX_DATAGRAM = 65535
RCVBUF_BYTES = 4 << 20     # a UDP link's receive buffer: seconds of the autopilot's streams, so a
                           # stalled loop finds what came meanwhile instead of the kernel dropping it


class UdpPeer:
    """The addresses a UDP link talks to and listens to: its peers, at most ``max_peers``.

    pymavlink's ``udpin`` adds every sender to its client list, never forgets
    one and writes every frame to all of them, and its ``udpout`` socket takes
    datagrams from anyone.  Here:

    * ``udpout``: the socket is connected to the configured address, so the
      kernel itself drops datagrams from any other sender;
    * ``udpin``: the peer is the configured one (``peer``), or else an address
      a valid heartbeat of the expected system came from (``offer``); until
      one is known nothing is sent.  Datagrams from any other address are
      counted and dropped unread.  When all places are taken, a peer silent
      for ``relock_after_s`` may give its place to the next valid heartbeat (an
      autopilot or router restarted on a new source port); a configured peer
      is never replaced.  The autopilot's link has one place; a ground
      station's link a few (two ground stations on one port).

    pymavlink's client list holds the peers alone, so its writes go there and
    nowhere else; nothing here grows with the number of senders.
    """

    def __init__(self, conn, peer: str = "", relock_after_s: float = 3.0, max_peers: int = 1):
        self.conn = conn
        self.sock = conn.port
        self.listening = bool(conn.udp_server)
        self.configured = bool(peer)
        self.relock_after_s = relock_after_s
        self.max_peers = max_peers
        self.peers: dict[tuple[str, int], float] = {}     # address -> last heard (monotonic)
        self.foreign = 0                    # datagrams from another address, dropped unread
        self.last_foreign: tuple[str, int] | None = None
        _grow_rcvbuf(self.sock)
        self._buf = bytearray(UDP_MAX_DATAGRAM)   # read into, so a dropped datagram allocates nothing
        self._view = memoryview(self._buf)
        conn.clients = set()                # pymavlink writes to these alone
        conn.clients_last_alive = {}
        if not self.listening:
            host, port = conn.destination_addr
            addr = (socket.gethostbyname(host), int(port))
            conn.destination_addr = addr
            self.sock.connect(addr)
            self.peers[addr] = -math.inf
        elif peer:
            host, _, port = peer.rpartition(":")
            self._take((socket.gethostbyname(host), int(port)))

    @property
    def peer(self) -> tuple[str, int] | None:
        """The peer (the first, on a link with several), or None before one is known."""
        return next(iter(self.peers), None)

    def _take(self, addr) -> None:
        self.peers[addr] = time.monotonic()
        self.conn.clients = set(self.peers)
        self.conn.clients_last_alive = dict.fromkeys(self.peers, math.inf)   # never expired by pymavlink

    def recv(self, max_foreign: int = 65536):
        """(data, addr) of the next datagram from a peer (from anyone, before a peer is known),
        or None when nothing more waits or max_foreign datagrams from other addresses were
        dropped on the way (counted in ``foreign``, the last sender in ``last_foreign``).
        data is a view of this link's buffer, valid until the next recv.  The loop over
        foreign datagrams is as tight as it can be: a flood costs a read and a compare each."""
        sock, buf, peers = self.sock, self._buf, self.peers
        filtering = self.listening and not self.open_to_new()
        dropped = 0
        try:
            while True:
                n, addr = sock.recvfrom_into(buf)
                if not filtering or addr in peers:
                    return self._view[:n], addr
                dropped += 1
                if dropped >= max_foreign:
                    self.last_foreign = addr
                    return None
                self.last_foreign = addr
        except (BlockingIOError, InterruptedError):
            return None
        except ConnectionRefusedError:      # udpout: the peer's port is closed (ICMP); try again later
            return None
        finally:
            self.foreign += dropped

    def open_to_new(self) -> bool:
        """Would a valid heartbeat from a new address be taken?  Until then a stranger's
        datagrams are not even parsed."""
        if self.configured and self.peers:
            return False
        if len(self.peers) < self.max_peers:
            return True
        return time.monotonic() - min(self.peers.values()) >= self.relock_after_s

    def heard(self, addr) -> None:
        """A valid frame came from addr."""
        if addr in self.peers:
            self.peers[addr] = time.monotonic()

    def offer(self, addr):
        """A valid heartbeat of the expected system came from addr.  Returns None if nothing
        changed, else the address whose place it took (or () for a free place)."""
        if not self.listening or self.configured:
            return None
        now = time.monotonic()
        if addr in self.peers:
            self.peers[addr] = now
            return None
        if len(self.peers) < self.max_peers:
            self._take(addr)
            return ()
        stalest = min(self.peers, key=self.peers.get)
        if now - self.peers[stalest] < self.relock_after_s:
            return None
        del self.peers[stalest]
        self._take(addr)
        return stalest


def _grow_rcvbuf(sock) -> None:
    """Ask for RCVBUF_BYTES of receive buffer (SO_RCVBUFFORCE where allowed, else up to the
    system's rmem_max)."""
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
            break
        except OSError:
            continue
    try:
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2     # Linux reports twice the size set
    except OSError:
        return
    if got < RCVBUF_BYTES:
        # Without CAP_NET_ADMIN (the shipped unit has none) SO_RCVBUF stops at net.core.rmem_max,
        # 208 KiB by default: a stalled loop then finds the oldest datagrams and the kernel has
        # dropped the newest (the loop holds until new ones come, see daemon.Daemon._awake_age).
        log.info("UDP receive buffer %d KiB, asked for %d KiB: net.core.rmem_max limits it (set it to %d "
                 "to keep the seconds a stall of the loop brings)", got >> 10, RCVBUF_BYTES >> 10, RCVBUF_BYTES)


# Linux <asm-generic/sockios.h>: the kernel's receive time (CLOCK_REALTIME, struct
# timespec) of the last datagram read from a socket.  The first call turns the stamping
# on for that socket and fails with ENOENT, since nothing read so far was stamped.
SIOCGSTAMPNS = 0x8907
_TIMESPEC = struct.Struct("@ll")


def enable_rx_stamps(sock) -> bool:
    """Turn on the kernel's receive time stamps for a UDP socket; False where there are none."""
    if fcntl is None:
        return False
    try:
        fcntl.ioctl(sock.fileno(), SIOCGSTAMPNS, bytes(_TIMESPEC.size))
    except OSError as e:
        return e.errno == errno.ENOENT
    return True


def last_rx_realtime_s(sock) -> float | None:
    """When the kernel received the datagram last read from sock (CLOCK_REALTIME, s), or None."""
    try:
        sec, ns = _TIMESPEC.unpack(fcntl.ioctl(sock.fileno(), SIOCGSTAMPNS, bytes(_TIMESPEC.size)))
    except OSError:
        return None
    return sec + ns * 1e-9


CLOCK_STEP_S = 0.05     # CLOCK_REALTIME - CLOCK_MONOTONIC moving by more than this between passes is a step


class ArrivalClock:
    """Kernel receive stamps (CLOCK_REALTIME) onto CLOCK_MONOTONIC, across wall-clock steps.

    The offset between the two clocks is taken once per receive pass
    (``begin``).  A datagram stamped before a step and read after it carries
    the old wall time; converted with the new offset it would be dated wrong
    by the whole step (a forward step of 2 s makes a fresh sample 2 s old).
    So every arrival is also bounded by what is certain: it came after the
    link was last seen empty (``end(emptied=True)``) and before now.  A
    conversion outside those bounds is tried with the previous offset, and
    otherwise clamped into them.  A change of offset over CLOCK_STEP_S is a
    clock step: counted, and its size kept for the log (``step_s``).
    """

    def __init__(self):
        self.offset_s: float | None = None
        self._prev: float | None = None
        self.steps = 0
        self.step_s = 0.0              # the last step's size (+: the wall clock jumped forward)
        self._empty_mono: dict = {}    # link -> monotonic time it was last read empty
        self._lo = -math.inf

    def begin(self, link) -> bool:
        """Before a link's receive pass.  True if the wall clock stepped since the last pass."""
        off = time.time() - time.monotonic()
        self._lo = self._empty_mono.get(link, -math.inf)
        stepped = self.offset_s is not None and abs(off - self.offset_s) > CLOCK_STEP_S
        if stepped:
            self.steps += 1
            self.step_s = off - self.offset_s
        self._prev = self.offset_s
        self.offset_s = off
        return stepped

    def end(self, link, emptied: bool) -> None:
        """After the pass: if the link was read until empty, nothing read later arrived before now."""
        if emptied:
            self._empty_mono[link] = time.monotonic()

    def to_monotonic(self, realtime_s: float) -> float:
        """The monotonic arrival time of a datagram read in this pass."""
        lo, hi = self._lo, time.monotonic()
        t = realtime_s - self.offset_s
        if lo <= t <= hi:
            return t
        if self._prev is not None:
            t2 = realtime_s - self._prev
            if lo <= t2 <= hi:
                return t2
        return lo if t < lo else hi
