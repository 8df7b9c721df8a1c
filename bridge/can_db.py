"""The CAN side shared by the daemon and the simulated vehicle: database, checks, bus link.

Both ends of the bus encode and decode with this module, so a frame means
the same thing to both:

* the frames and signals come from a DBC file (``config/auv.dbc``, read with
  cantools); the ``[can]`` config section names which frame and signal carries
  what (``CanMap``).  No frame layout is written in Python;
* ``Encoder`` builds ``can.Message`` objects with each frame's 4-bit alive
  counter, ``RxChecker`` checks every received frame (known ID, DLC, decoding,
  signal ranges from the DBC, counter continuity) and says why it refused one;
* ``open_bus`` opens any python-can interface with a deadline and a clear
  one-line ``CanBusError``; ``CanLink`` owns a bus's life: a receive thread that
  stamps arrival times into a bounded deque, a send thread (so a stuck bus never
  blocks the caller), and rebuilding the bus with backoff when it fails.
  python-can's socketcand client does not reconnect, spins when the server has
  gone, and can block forever on a silent server: all three are handled here.
"""
from __future__ import annotations

import collections
import errno
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import CONFIG_DIR, ConfigError
from .mavlink_link import EndpointError
from .ratelog import RateLimitedLog

log = logging.getLogger("depth-bridge.can")
# python-can's socketcand client warns on every split TCP read ("Got incomplete message").
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)

# Units a depth signal may carry (by its unit in the DBC), as factors to hPa; "m" is a depth.
PRESSURE_UNITS_TO_HPA = {"Pa": 0.01, "hPa": 1.0, "mbar": 1.0, "kPa": 10.0, "bar": 1000.0, "dbar": 100.0}

# Codes of the heartbeat frame (see the DBC's VAL_ tables).
STATE_CODES = {"boot": 0, "active": 1, "failsafe": 2, "stopped": 3}
from .failsafe import FAILSAFE_CODES  # noqa: E402,F401  (the heartbeat frame's Failsafe signal)


class CanBusError(EndpointError):
    """A CAN bus that cannot be opened: unknown interface, missing channel, unreachable hub."""


class BadFrame(Exception):
    """A received frame refused by RxChecker: ``reason`` is the counter's name."""

    def __init__(self, reason: str, detail: str, role: str | None = None):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail, self.role = reason, detail, role


# --- the database and the mapping ------------------------------------------------

def resolve_dbc(name: str, config_path: str | Path | None = None) -> Path:
    """A DBC path as given if absolute, else beside the config file, else in config/."""
    p = Path(name)
    if p.is_absolute():
        return p
    if config_path is not None:
        q = Path(config_path).resolve().parent / p
        if q.exists():
            return q
    return CONFIG_DIR / p


def load_database(path: str | Path):
    import cantools
    try:
        return cantools.database.load_file(str(path), database_format="dbc")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such DBC file") from None
    except OSError as e:                 # a directory (dbc_file = ""), no permission, ...
        raise ConfigError(f"{path}: cannot read the DBC file: {e.strerror or e}") from None
    except (cantools.database.UnsupportedDatabaseFormatError, ValueError, KeyError) as e:
        raise ConfigError(f"{path}: not a valid DBC file: {' '.join(str(e).split())}") from None   # one line


@dataclass
class FrameSpec:
    """One frame of the mapping: its DBC message, its counter and the signals it carries by role."""

    role: str
    msg: Any                                   # cantools Message
    counter: Any                               # cantools Signal
    signals: dict[str, Any] = field(default_factory=dict)   # role -> cantools Signal (or list of them)

    @property
    def name(self) -> str:
        return self.msg.name

    @property
    def frame_id(self) -> int:
        return self.msg.frame_id

    @property
    def is_extended(self) -> bool:
        return bool(self.msg.is_extended_frame)

    @property
    def modulo(self) -> int:
        return 1 << self.counter.length

    def describe(self) -> str:
        return f"{self.name} (0x{self.frame_id:0{8 if self.is_extended else 3}X})"


@dataclass
class CanMap:
    """Which frame and signal carries what, from a [can] section and its DBC."""

    db: Any
    dbc_path: Path
    frames: dict[str, FrameSpec]               # role -> spec: depth, ballast, thruster, status, heartbeat
    depth_unit: str                            # "m" or a pressure unit of PRESSURE_UNITS_TO_HPA
    depth_status_ok: int
    thruster_signs: list[int]

    def get(self, role: str) -> FrameSpec | None:
        return self.frames.get(role)

    @classmethod
    def from_config(cls, c: dict, where: str, config_path: str | Path | None = None,
                    roles: tuple[str, ...] = ("depth", "ballast", "thruster", "status", "heartbeat")) -> "CanMap":
        """Build and check the mapping; ConfigError names the key and what the DBC has."""
        path = resolve_dbc(c["dbc_file"], config_path)
        try:
            db = load_database(path)
        except ConfigError as e:         # name the config file and key too, not only the DBC
            raise ConfigError(f"{where}dbc_file = {c['dbc_file']!r}: {e}") from None
        names = sorted(m.name for m in db.messages)

        def frame(key: str):
            try:
                return db.get_message_by_name(c[key])
            except KeyError:
                raise ConfigError(f"{where}{key} = {c[key]!r}: no such frame in {path}; frames: "
                                  + ", ".join(names)) from None

        def signal(msg, key: str, value: str | None = None):
            value = c[key] if value is None else value
            for s in msg.signals:
                if s.name == value:
                    return s
            raise ConfigError(f"{where}{key} = {value!r}: frame {msg.name} of {path} has no such signal; "
                              f"signals: " + ", ".join(s.name for s in msg.signals))

        def spec(role: str, frame_key: str) -> FrameSpec | None:
            if role not in roles or not c[frame_key]:
                return None
            m = frame(frame_key)
            if m.is_container or m.is_multiplexed():
                raise ConfigError(f"{where}{frame_key} = {c[frame_key]!r}: multiplexed and container frames "
                                  f"are not supported")
            cnt = signal(m, "counter_signal")
            if cnt.is_float or cnt.is_signed or cnt.scale != 1 or cnt.offset != 0 or not 2 <= cnt.length <= 16:
                raise ConfigError(f"{where}counter_signal = {cnt.name!r}: in {m.name} it must be an unsigned "
                                  f"integer of 2 to 16 bits with scale 1 and offset 0")
            return FrameSpec(role, m, cnt)

        frames: dict[str, FrameSpec] = {}
        depth_unit = "m"
        f = spec("depth", "depth_frame")
        if f is not None:
            s = f.signals["value"] = signal(f.msg, "depth_signal")
            depth_unit = (s.unit or "").strip()
            if depth_unit != "m" and depth_unit not in PRESSURE_UNITS_TO_HPA:
                raise ConfigError(f"{where}depth_signal = {s.name!r}: its unit in {path} is {s.unit!r}; a depth "
                                  f"signal must be in m or an absolute pressure in "
                                  + ", ".join(PRESSURE_UNITS_TO_HPA))
            if c["depth_status_signal"]:
                f.signals["status"] = signal(f.msg, "depth_status_signal")
            frames["depth"] = f
        f = spec("ballast", "ballast_frame")
        if f is not None:
            f.signals["ballast"] = signal(f.msg, "ballast_signal")
            frames["ballast"] = f
        f = spec("thruster", "thruster_frame")
        if f is not None:
            if not c["thruster_signals"]:
                raise ConfigError(f"{where}thruster_signals is empty: name one signal per vertical jet")
            f.signals["jets"] = [signal(f.msg, "thruster_signals", n) for n in c["thruster_signals"]]
            frames["thruster"] = f
        f = spec("status", "status_frame")
        if f is not None:
            for key, role in (("status_tank_signal", "tank"), ("status_ballast_signal", "ballast"),
                              ("status_timeout_signal", "timed_out")):
                if c[key]:
                    f.signals[role] = signal(f.msg, key)
            f.signals["jets"] = [signal(f.msg, "status_thruster_signals", n) for n in c["status_thruster_signals"]]
            frames["status"] = f
        f = spec("heartbeat", "heartbeat_frame")
        if f is not None:
            for key, role in (("heartbeat_state_signal", "state"), ("heartbeat_failsafe_signal", "failsafe"),
                              ("heartbeat_setpoint_signal", "setpoint")):
                if c[key]:
                    f.signals[role] = signal(f.msg, key)
            frames["heartbeat"] = f
        ids = collections.Counter((s.frame_id, s.is_extended) for s in frames.values())
        for role, s in frames.items():
            if ids[(s.frame_id, s.is_extended)] > 1:
                other = [r for r, t in frames.items() if t is not s and t.frame_id == s.frame_id]
                raise ConfigError(f"{where}{role}_frame = {s.name!r}: the same frame is also the {other[0]} frame")
        signs = list(c["thruster_signs"])
        if "thruster" in frames:
            if len(signs) != len(c["thruster_signals"]) or any(x not in (-1, 1) for x in signs):
                raise ConfigError(f"{where}thruster_signs = {signs!r}: one +1 or -1 per thruster signal "
                                  f"({len(c['thruster_signals'])})")
        return cls(db, path, frames, depth_unit, c["depth_status_ok"], signs)

    # depth <-> signal value
    def depth_from_value(self, v: float, surface_hpa: float, rho: float, g: float) -> float:
        if self.depth_unit == "m":
            return float(v)
        return (v * PRESSURE_UNITS_TO_HPA[self.depth_unit] - surface_hpa) * 100.0 / (rho * g)

    def value_from_depth(self, depth_m: float, surface_hpa: float, rho: float, g: float) -> float:
        if self.depth_unit == "m":
            return depth_m
        return (surface_hpa + depth_m * rho * g / 100.0) / PRESSURE_UNITS_TO_HPA[self.depth_unit]


def clamp_to_signal(sig, value: float) -> float:
    lo = sig.minimum if sig.minimum is not None else -math.inf
    hi = sig.maximum if sig.maximum is not None else math.inf
    return min(max(value, lo), hi)


# --- encoding and checking -----------------------------------------------------------

class Encoder:
    """Frames with their alive counters: one counter per frame ID, +1 per frame sent."""

    def __init__(self):
        self._counters: dict[int, int] = {}

    def message(self, spec: FrameSpec, values: dict[str, float]):
        import can
        n = self._counters.get(spec.frame_id, 0)
        vals = dict(values)
        vals[spec.counter.name] = n
        for s in spec.msg.signals:            # signals the mapping does not use go out as 0 (or their minimum)
            if s.name not in vals:
                vals[s.name] = clamp_to_signal(s, 0)
        data = spec.msg.encode(vals, scaling=True, strict=True)
        self._counters[spec.frame_id] = (n + 1) % spec.modulo
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.is_extended, data=data,
                           dlc=len(data))


class RxChecker:
    """Every received frame checked before anything uses it.

    ``check(msg, t_s)`` returns ``(role, values, lost)`` for a frame of one of
    the roles received (``rx_roles``), ``(None, values, 0)`` for another frame
    of the DBC, or raises ``BadFrame`` with the reason:

    error_frame, remote_frame, unknown_id, foreign_sender (a frame this node
    sends, from another node), dlc, decode, range (a signal outside its DBC
    [min|max] or not one of its VAL_ choices), counter_repeat, counter_stale,
    two_senders.

    Counters: a step of 1 is normal, 2 up to half the counter's range counts
    the frames between as lost (the frame is taken), 0 is a repeated frame and
    a step back (more than half the range) a stale one; both are refused.  After
    ``resync_s`` without any frame of that ID the next one starts afresh.

    Two senders on one ID.  Counters are not authentication, but one sender's
    counter never steps back from one frame to the next (a restart does so
    once; a lost frame steps forward; a frozen sender repeats the very same
    frame).  Two interleaved sequences, whatever their offset d, step by d and
    1 - d in turn, and one of the two is a step back or the same counter with
    other data.  When ``conflict_steps`` of the last ``conflict_window`` frames
    of an ID stepped back or repeated the counter with other data (from the
    frame before, accepted or not), the ID is in conflict: every frame of it is
    refused (``two_senders``) until ``conflict_clear_s`` pass without such a
    step.  ``conflicts`` holds the roles in conflict now.
    """

    def __init__(self, cmap: CanMap, rx_roles: tuple[str, ...], tx_roles: tuple[str, ...], resync_s: float = 1.0,
                 conflict_steps: int = 3, conflict_window: int = 16, conflict_clear_s: float = 5.0):
        self.map = cmap
        self.resync_s = resync_s
        self.conflict_steps = conflict_steps
        self.conflict_window = conflict_window
        self.conflict_clear_s = conflict_clear_s
        self._raw: dict[tuple[int, bool], tuple[int, float, bytes]] = {}  # the last frame: counter, time, data
        self._broken: dict[tuple[int, bool], collections.deque] = {}    # per frame: it stepped back
        self._conflict_t: dict[tuple[int, bool], float] = {}     # ID in conflict: its last broken step
        self.conflicts: set[str] = set()
        self._by_id: dict[tuple[int, bool], Any] = {(m.frame_id, bool(m.is_extended_frame)): m
                                                    for m in cmap.db.messages}
        self._rx: dict[tuple[int, bool], FrameSpec] = {}
        for r in rx_roles:
            s = cmap.get(r)
            if s is not None:
                self._rx[(s.frame_id, s.is_extended)] = s
        self._tx = {(s.frame_id, s.is_extended) for r in tx_roles if (s := cmap.get(r)) is not None}
        self._last: dict[tuple[int, bool], tuple[int, float]] = {}    # counter, time of the last frame

    def check(self, msg, t_s: float):
        if msg.is_error_frame:
            raise BadFrame("error_frame", f"error frame 0x{msg.arbitration_id:X}")
        if msg.is_remote_frame:
            raise BadFrame("remote_frame", f"remote frame 0x{msg.arbitration_id:X}")
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        m = self._by_id.get(key)
        ident = f"0x{msg.arbitration_id:0{8 if msg.is_extended_id else 3}X}"
        if m is None:
            raise BadFrame("unknown_id", f"{'extended' if msg.is_extended_id else 'standard'} ID {ident} "
                                         f"is not in {self.map.dbc_path.name}")
        if key in self._tx:
            raise BadFrame("foreign_sender", f"{m.name} ({ident}) is sent by this node, but another node sent one")
        spec = self._rx.get(key)
        data = bytes(msg.data)
        if len(data) != m.length:
            raise BadFrame("dlc", f"{m.name} ({ident}) with {len(data)} data bytes, the DBC says {m.length}",
                           spec.role if spec else None)
        try:
            values = m.decode(data, decode_choices=False, scaling=True)
        except Exception as e:                  # cantools DecodeError and friends
            raise BadFrame("decode", f"{m.name} ({ident}): {e}", spec.role if spec else None) from None
        if spec is None:
            return None, values, 0
        for s in m.signals:
            v = values.get(s.name)
            if v is None:
                continue
            tol = abs(s.scale) / 2 if s.scale else 0.0
            if (s.minimum is not None and v < s.minimum - tol) or (s.maximum is not None and v > s.maximum + tol) \
                    or (isinstance(v, float) and not math.isfinite(v)):
                raise BadFrame("range", f"{m.name}.{s.name} = {v!r} outside [{s.minimum}, {s.maximum}]", spec.role)
            if s.choices and int(v) not in s.choices:
                raise BadFrame("range", f"{m.name}.{s.name} = {v!r} is none of its choices "
                                        f"{dict(s.choices)}", spec.role)
        c = int(values[spec.counter.name])
        self._track_steps(key, spec, c, data, t_s)
        prev = self._last.get(key)
        lost = 0
        if prev is not None and t_s - prev[1] <= self.resync_s:
            step = (c - prev[0]) % spec.modulo
            if step == 0:
                self._last[key] = (prev[0], t_s)
                raise BadFrame("counter_repeat", f"{m.name} counter {c} repeated", spec.role)
            if step > spec.modulo // 2:
                self._last[key] = (prev[0], t_s)
                raise BadFrame("counter_stale", f"{m.name} counter {c} after {prev[0]}: stale frame", spec.role)
            lost = step - 1
        self._last[key] = (c, t_s)
        since = self._conflict_t.get(key)
        if since is not None:
            if t_s - since <= self.conflict_clear_s:
                raise BadFrame("two_senders", f"{m.name} ({ident}) has two senders: its counters repeat or step "
                                              f"back; refused until {self.conflict_clear_s:g} s without that",
                               spec.role)
            del self._conflict_t[key]
            self.conflicts.discard(spec.role)
        return spec.role, values, lost

    def _track_steps(self, key: tuple[int, bool], spec: FrameSpec, c: int, data: bytes, t_s: float) -> None:
        """Each frame's counter step from the frame before it, whatever was done with that one."""
        prev = self._raw.get(key)
        self._raw[key] = (c, t_s, data)
        d = self._broken.get(key)
        if d is None:
            d = self._broken[key] = collections.deque(maxlen=self.conflict_window)
        if prev is None or t_s - prev[1] > self.resync_s:
            d.clear()
            return
        step = (c - prev[0]) % spec.modulo
        broken = step > spec.modulo // 2 or (step == 0 and data != prev[2])
        d.append(broken)
        if broken and (key in self._conflict_t or sum(d) >= self.conflict_steps):
            self._conflict_t[key] = t_s
            self.conflicts.add(spec.role)


# --- opening a bus ---------------------------------------------------------------------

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


class Counters(dict):
    def inc(self, key: str, n: int = 1) -> None:
        self[key] = self.get(key, 0) + n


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
