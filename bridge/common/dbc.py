"""The CAN database both ends of the bus share: the mapping, the encoder and the checks.

Both ends of the bus encode and decode with this module, so a frame means
the same thing to both:

* the frames and signals come from a DBC file (``config/auv.dbc``, read with
  cantools); the ``[can]`` config section (``CAN``, below) names which frame
  and signal carries what (``CanMap``).  No frame layout is written in Python;
* ``Encoder`` builds ``can.Message`` objects with each frame's 4-bit alive
  counter, ``RxChecker`` checks every received frame (known ID, DLC, decoding,
  signal ranges from the DBC, counter continuity) and says why it refused one.

The bus itself (opening it, a receive and a send thread, reconnecting) is
bridge/common/can_bus.py.  cantools and python-can are imported on first use.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import CONFIG_DIR, Key, Section
from .errors import BadFrame, ConfigError

# Units a depth signal may carry (by its unit in the DBC), as factors to hPa; "m" is a depth.
PRESSURE_UNITS_TO_HPA = {"Pa": 0.01, "hPa": 1.0, "mbar": 1.0, "kPa": 10.0, "bar": 1000.0, "dbar": 100.0}

# Codes of the heartbeat frame (see the DBC's VAL_ tables).
STATE_CODES = {"boot": 0, "active": 1, "failsafe": 2, "stopped": 3}
# The failsafe action in force as a number (bridge/failsafe.py names the actions): the heartbeat
# frame's Failsafe signal, and the daemon's trace column.
FAILSAFE_CODES = {None: 0, "warn": 1, "neutral": 2, "surface": 3, "hold": 4}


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


# --- the [can] section ---------------------------------------------------------------

# The CAN bus and its database, read by the daemon (bridge/transports/can.py) and the simulated
# vehicle (sim/vehicle_can.py).  The frame layout lives in the DBC; these keys say which bus, and
# which frame and signal carries what.
CAN = Section("can", (
    Key("interface", str, "socketcand", doc="any python-can interface: socketcand, socketcan, pcan, kvaser, ..."),
    Key("channel", str, "vcan0", doc="vcan0 / can0 for socketcan; the bus a socketcand server serves"),
    Key("host", str, "127.0.0.1", doc="socketcand server (interface = socketcand)"),
    Key("port", int, 29536, 1, 65535, doc="socketcand server port"),
    Key("bitrate", int, 500000, 10000, 1000000,
        doc="passed to interfaces that set it (socketcan and socketcand buses are configured outside)"),
    Key("bus_options", dict, {}, doc="further can.Bus keyword arguments, passed through (e.g. {fd = false})"),
    Key("open_timeout_s", float, 2.0, 0.1, 30.0,
        doc="opening the bus (probe, handshake) gives up after this; at start a refusing hub is retried this long"),
    Key("reconnect_min_s", float, 0.2, 0.01, 60.0, doc="first retry after the bus is lost; doubles up to max"),
    Key("reconnect_max_s", float, 5.0, 0.1, 600.0,
        doc="longest wait between two retries while the bus is lost"),
    Key("rx_queue", int, 4096, 16, 1_000_000, doc="frames buffered between the receive thread and the loop"),
    Key("dbc_file", str, "auv.dbc", doc="the bus database, relative to this file's folder or config/"),
    Key("counter_signal", str, "Counter", doc="the alive counter signal, in every frame used"),
    Key("counter_resync_s", float, 1.0, 0.01, 60.0,
        doc="after this long without a frame of an ID, its next counter value starts afresh"),
    Key("depth_frame", str, "DEPTH", doc="frame carrying the depth (\"\": none)"),
    Key("depth_signal", str, "Depth", doc="depth in m, or absolute pressure in Pa/hPa/mbar/kPa/bar (its DBC unit)"),
    Key("depth_status_signal", str, "Status", doc="sensor status signal (\"\": none)"),
    Key("depth_status_ok", int, 0, 0, 2**32, doc="the status value of a good sample"),
    Key("ballast_frame", str, "BALLAST_CMD",
        doc="frame the ballast command is sent in (\"\": none)"),
    Key("ballast_signal", str, "Ballast", doc="-1 eject, 0 stop, +1 inject"),
    Key("thruster_frame", str, "THRUSTER_CMD",
        doc="frame the thruster commands are sent in (\"\": none)"),
    Key("thruster_signals", list, ["Bow", "Stern"], item_type=str, doc="one signed PWM % signal per vertical jet"),
    Key("thruster_signs", list, [1, 1], -1, 1, item_type=int,
        doc="per jet: +1 if a positive value pushes down, -1 if it pushes up"),
    Key("status_frame", str, "VEHICLE_STATUS", doc="the vehicle's status: its liveness (\"\": none)"),
    Key("status_tank_signal", str, "TankWater", doc="\"\": none"),
    Key("status_ballast_signal", str, "Ballast", doc="\"\": none"),
    Key("status_thruster_signals", list, ["Bow", "Stern"], item_type=str,
        doc="the status frame's signed PWM % signal per vertical jet, as the vehicle applies it"),
    Key("status_timeout_signal", str, "TimedOut", doc="1: jets neutral, commands timed out (\"\": none)"),
    Key("heartbeat_frame", str, "BRIDGE_HEARTBEAT", doc="the daemon's heartbeat and state (\"\": none)"),
    Key("heartbeat_period_s", float, 1.0, 0.0, 60.0, doc="mission seconds between heartbeats (0: every tick)"),
    Key("heartbeat_state_signal", str, "State", doc="0 boot, 1 active, 2 failsafe, 3 stopped (\"\": none)"),
    Key("heartbeat_failsafe_signal", str, "Failsafe", doc="0 none, 1 warn, 2 neutral, 3 surface, 4 hold (\"\": none)"),
    Key("heartbeat_setpoint_signal", str, "Setpoint", doc="depth setpoint in m (\"\": none)"),
))
