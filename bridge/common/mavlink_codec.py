"""The MAVLink side shared by the daemon and the simulated vehicle.

One piece of code encodes both ends of the link: how depth is carried
(pressure in hPa, relative altitude in mm), how a thruster command maps to
an RC override PWM, how the ballast maps to relays or a servo.  The
mapping values come from config; this module holds only the conversions.

Connections are pymavlink's own (``mavutil.mavlink_connection``), MAVLink 2,
with signing, and each UDP datagram is decoded on its own.  What only the
daemon does with a UDP link (peer locking, kernel receive stamps) is in
bridge/transports/mavlink_udp.py.
"""
from __future__ import annotations

import errno
import os
import socket
import sys

from .errors import EndpointError, SigningKeyError

DIALECT = "ardupilotmega"       # common.xml plus ArduPilot's messages; one dialect for both ends
# Named before pymavlink loads: at import, mavutil loads the dialect named in $MAVLINK_DIALECT,
# and when that is unset its "all" dialect, a second module the size of ardupilotmega.
os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", DIALECT)
# Everything needed to encode and decode: no connection without mavutil (below), but a daemon
# with no MAVLink link (depth and commands on CAN) never imports it.
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

# Two imports of mavutil's that nothing here uses, each in a try/except of pymavlink's own so
# that it works without them: the MAVLink 1 "all" dialect (there for pyinstaller) and, through
# mavextra, pymavlink.quaternion, which imports numpy (for log-analysis expressions).  A name
# mapped to None in sys.modules fails to import (ModuleNotFoundError), so mavutil skips both;
# the entries are removed afterwards, and whoever wants those modules can still import them.
_MAVUTIL_SKIPS = ("pymavlink.dialects.v10.all", "pymavlink.quaternion")
_mavutil = None


def load_mavutil():
    """pymavlink.mavutil with the dialect set, imported on first use (a connection)."""
    global _mavutil
    if _mavutil is None:
        skipped = [m for m in _MAVUTIL_SKIPS if m not in sys.modules]
        for m in skipped:
            sys.modules[m] = None
        try:
            from pymavlink import mavutil as mu
        finally:
            for m in skipped:
                if sys.modules.get(m, 0) is None:
                    del sys.modules[m]
        mu.set_dialect(DIALECT)
        _mavutil = mu
    return _mavutil

PWM_NEUTRAL_US = 1500
PWM_US_PER_PCT = 4              # 1500 +- 400 us for +-100 %
RC_IGNORE = 65535               # channels 1-8: leave as is
RC_CHANNELS = 18


# --- depth encodings ----------------------------------------------------------

def pressure_to_depth_m(press_abs_hpa: float, surface_hpa: float, rho_kg_m3: float, g_m_s2: float) -> float:
    """SCALED_PRESSURE2.press_abs (hPa) to depth (m, positive down)."""
    return (press_abs_hpa - surface_hpa) * 100.0 / (rho_kg_m3 * g_m_s2)


def depth_to_pressure_hpa(depth_m: float, surface_hpa: float, rho_kg_m3: float, g_m_s2: float) -> float:
    return surface_hpa + depth_m * rho_kg_m3 * g_m_s2 / 100.0


def relative_alt_to_depth_m(relative_alt_mm: int) -> float:
    """GLOBAL_POSITION_INT.relative_alt is mm, up positive: negative below the surface."""
    return -relative_alt_mm / 1000.0


def depth_to_relative_alt_mm(depth_m: float) -> int:
    return int(round(-depth_m * 1000.0))


def vfr_alt_to_depth_m(alt_m: float) -> float:
    """VFR_HUD.alt is metres above mean sea level: depth is its negative."""
    return -alt_m


# --- thrusters ------------------------------------------------------------------

def pwm_pct_to_us(pct: int) -> int:
    return PWM_NEUTRAL_US + PWM_US_PER_PCT * pct


def us_to_pwm_pct(us: int) -> float:
    return (us - PWM_NEUTRAL_US) / PWM_US_PER_PCT


def override_channels(channels: list[int], pwm_us: int) -> list[int]:
    """The 18 RC_CHANNELS_OVERRIDE fields: pwm on the given channels (1-based), the rest ignored."""
    vals = [RC_IGNORE] * 8 + [0] * (RC_CHANNELS - 8)   # 9-18: 0 means ignore
    for ch in channels:
        vals[ch - 1] = pwm_us
    return vals


# --- ballast ----------------------------------------------------------------------

def ballast_to_relays(cmd: int) -> tuple[int, int]:
    """(valve, pump) relay states: +1 inject = valve open, -1 eject = pump on, 0 both off."""
    return (1 if cmd > 0 else 0, 1 if cmd < 0 else 0)


def relays_to_ballast(valve_on: bool, pump_on: bool) -> int:
    if valve_on and not pump_on:
        return 1
    if pump_on and not valve_on:
        return -1
    return 0          # both off, or both on (conflicting: treated as stop)


def ballast_to_servo_us(cmd: int, eject_us: int, stop_us: int, inject_us: int) -> int:
    return inject_us if cmd > 0 else eject_us if cmd < 0 else stop_us


def servo_us_to_ballast(us: int, eject_us: int, stop_us: int, inject_us: int) -> int:
    """The nearest of the three configured PWM levels; half-way goes to stop."""
    return min(((abs(us - stop_us), 0), (abs(us - inject_us), 1), (abs(us - eject_us), -1)),
               key=lambda x: x[0])[1]


# --- connections -------------------------------------------------------------------

def _split_udp(endpoint: str) -> tuple[str, str, int]:
    parts = endpoint.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "udp"):
        raise EndpointError(f"endpoint {endpoint!r} is malformed: expected udpin:HOST:PORT or udpout:HOST:PORT")
    kind, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise EndpointError(f"endpoint {endpoint!r}: port {port_s!r} is not a number") from None
    if not 0 < port < 65536:
        raise EndpointError(f"endpoint {endpoint!r}: port {port} is outside 1..65535")
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as e:
        raise EndpointError(f"endpoint {endpoint!r}: host {host!r} cannot be resolved ({e.strerror})") from None
    return kind, host, port


def check_endpoint(endpoint: str) -> None:
    """Refuse a malformed endpoint, an unresolvable host, or a udpin port already bound."""
    if endpoint.startswith(("udpin:", "udpout:", "udp:")):
        kind, host, port = _split_udp(endpoint)
        if kind in ("udpin", "udp"):
            # pymavlink binds with SO_REUSEADDR, which on Linux would let two
            # programs share the port silently: probe it without that option.
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                probe.bind((host, port))
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise EndpointError(f"endpoint {endpoint!r}: port {port} is already in use") from None
                raise EndpointError(f"endpoint {endpoint!r}: cannot bind ({e.strerror})") from None
            finally:
                probe.close()
    elif endpoint.startswith(("tcp:", "tcpin:")):
        return
    elif endpoint.startswith("/dev/"):
        # The device, as `check` can see it without opening it (opening a serial port can reset
        # the board behind it): one that is missing or not a device would stop the run at start.
        import stat
        device = endpoint.partition(",")[0]
        try:
            st = os.stat(device)
        except OSError as e:
            raise EndpointError(f"endpoint {endpoint!r}: {device}: {e.strerror or e}") from None
        if not stat.S_ISCHR(st.st_mode):
            raise EndpointError(f"endpoint {endpoint!r}: {device} is not a serial device (a character device)")
    else:
        raise EndpointError(f"endpoint {endpoint!r} is malformed: expected udpin:HOST:PORT, "
                            f"udpout:HOST:PORT, tcp:HOST:PORT or a serial device /dev/...,BAUD")


def connect(endpoint: str, source_system: int, source_component: int):
    """A pymavlink connection (MAVLink 2, ardupilotmega dialect), checked first."""
    check_endpoint(endpoint)
    try:
        conn = load_mavutil().mavlink_connection(endpoint, source_system=source_system,
                                                 source_component=source_component,
                                                 dialect=DIALECT, autoreconnect=True)
    except OSError as e:
        raise EndpointError(f"endpoint {endpoint!r}: {e.strerror or e}") from None
    conn.mav.robust_parsing = True
    return conn


# --- MAVLink 2 signing (pymavlink's own) ------------------------------------------

# What must be signed when a key is set: anything that changes what the vehicle does.
COMMAND_TYPES = frozenset({"COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "SET_POSITION_TARGET_LOCAL_NED",
                           "SET_POSITION_TARGET_GLOBAL_INT", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL"})


def load_signing_key(path: str) -> bytes:
    """A 32-byte key from a file only its owner can read.

    The file holds 64 hex digits (the key itself) or a passphrase, hashed
    with SHA-256 as MAVProxy's ``signing key`` does.  The key is never logged.
    """
    import hashlib
    import stat
    try:
        st = os.stat(path)
    except OSError as e:
        raise SigningKeyError(f"signing key file {path!r}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"signing key file {path!r} is not a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(f"signing key file {path!r} has mode {stat.S_IMODE(st.st_mode):o}: "
                              f"others can read it; chmod 600 it")
    with open(path, "rb") as f:
        text = f.read().strip()
    if not text:
        raise SigningKeyError(f"signing key file {path!r} is empty")
    try:
        raw = bytes.fromhex(text.decode("ascii"))
        if len(raw) == 32:
            return raw
    except (ValueError, UnicodeDecodeError):
        pass
    return hashlib.sha256(text).digest()


def setup_signing(conn, key: bytes, allow_unsigned, on_refused) -> None:
    """Sign what we send; accept unsigned (or wrongly signed) frames only where ``allow_unsigned(type)``.

    pymavlink hands wrongly signed frames to the same callback as unsigned
    ones, so the callback is strict: commands are never let through.
    """
    def cb(mav, msg_id) -> bool:
        name = _msg_name(msg_id)
        if name not in COMMAND_TYPES and allow_unsigned(name):
            return True
        on_refused(name)
        return False
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=cb)


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"MSG{msg_id}"


def is_datagram(conn) -> bool:
    return isinstance(conn, load_mavutil().mavudp)


def frame_msgid(data: bytes) -> int | None:
    """The message ID if the datagram is exactly one whole MAVLink frame, else None.

    Reads the header only (MAVLink 2: magic 0xFD, payload length, incompat
    flags with the signed bit, 24-bit ID at bytes 7..9; MAVLink 1: magic
    0xFE, 8-bit ID at byte 5); nothing is checked beyond the length.
    """
    n = len(data)
    if n >= 12 and data[0] == 0xFD:
        if n == 12 + data[1] + (13 if data[2] & 0x01 else 0):
            return data[7] | data[8] << 8 | data[9] << 16
    elif n >= 8 and data[0] == 0xFE and n == 8 + data[1]:
        return data[5]
    return None


class FastDecoder:
    """One message type decoded straight from an unsigned MAVLink 2 datagram, with pymavlink's own tables.

    pymavlink's parser builds a full message object per frame (header
    unpack, CRC, field unpack, an object with every field and its metadata):
    about 130 us a frame with the cold caches of a loop that sleeps between
    ticks, the largest part of the daemon's CPU at 10 Hz.  For the one
    message the loop reads many times a second (the depth source) this does
    the same checks with pymavlink's own pieces: the frame's length, the
    X.25 CRC with the type's CRC_EXTRA (pymavlink's x25crc), and the payload
    through the type's own struct, zero-padded since MAVLink 2 trims trailing
    zeros.  Anything else (signed, MAVLink 1, a bad CRC or length, another
    ID) returns None and is left to pymavlink, which decides as before.
    """

    def __init__(self, name: str):
        cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
        self.msgid, self.crc_extra = cls.id, cls.crc_extra
        self._unpack, self._size = cls.unpacker.unpack, cls.unpacker.size
        self._pad = bytes(self._size)
        names = tuple(cls.ordered_fieldnames)
        if any(cls.array_lengths):
            raise ValueError(f"{name} has array fields: not decoded on the fast path")

        class Message:                      # what the node reads of a message, and no more
            __slots__ = names + ("_buf", "_sys", "_comp")

            def get_type(self):
                return name

            def get_srcSystem(self):
                return self._sys

            def get_srcComponent(self):
                return self._comp

            def get_msgbuf(self):
                return self._buf

        self._cls, self._names = Message, names

    def decode(self, data: bytes):
        n = len(data)
        if n < 12 or data[0] != 0xFD or data[2] != 0 or n != 12 + data[1] \
                or (data[7] | data[8] << 8 | data[9] << 16) != self.msgid:
            return None
        buf = bytearray(data[1:n - 2])
        buf.append(self.crc_extra)
        if mavlink.x25crc(buf).crc != (data[n - 2] | data[n - 1] << 8):
            return None
        payload = data[10:n - 2]
        if len(payload) > self._size:
            return None
        values = self._unpack(payload + self._pad[len(payload):])
        m = self._cls()
        for k, v in zip(self._names, values):
            setattr(m, k, v)
        m._buf, m._sys, m._comp = bytes(data), data[5], data[6]
        return m


def whole_frames(data, max_frames: int) -> tuple[int, int]:
    """(bytes, frames): the whole MAVLink frames a datagram starts with, back to back, at most
    max_frames of them.  Headers only (magic, payload length, the signed flag), nothing decoded.

    What follows them (a frame cut short, junk, frames beyond max_frames) is not for pymavlink:
    its parser looks for a frame at every byte of junk, tens of microseconds each, so a 60 kB
    datagram that only starts like a frame costs it 10 ms, and one of 5000 empty frames 40 ms.
    (0, 0) is junk: the datagram does not start with a whole frame."""
    n = len(data)
    i = k = 0
    while k < max_frames and i < n:
        magic = data[i]
        if magic == 0xFD and n - i >= 12:
            end = i + 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE and n - i >= 8:
            end = i + 8 + data[i + 1]
        else:
            break
        if end > n:
            break
        i = end
        k += 1
    return i, k


def is_checked(msg) -> bool:
    """Did pymavlink check this message's CRC?  Not for BAD_DATA, and not for a frame of a
    message ID the dialect does not know (MAVLink_unknown: no CRC_EXTRA to check it with), which
    random bytes are full of."""
    return not isinstance(msg, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown))



def decode_datagram(conn, data, wanted: frozenset[int] | None = None, post: bool = True,
                    fast: FastDecoder | None = None) -> tuple[list, int, bytes]:
    """The messages of one UDP datagram already read (see recv_datagram)."""
    if wanted is not None:
        mid = frame_msgid(data)
        if mid is not None and mid not in wanted:
            return [], 0, bytes(data)
    if fast is not None:
        m = fast.decode(data)
        if m is not None:
            return [m], 0, b""
    mav = conn.mav
    msgs = mav.parse_buffer(data) or []
    dropped = len(mav.buf) - mav.buf_index
    if dropped:
        mav.buf = bytearray()
        mav.buf_index = 0
    if post:
        for m in msgs:
            conn.post_message(m)
    return msgs, dropped, b""


def recv_datagram(conn, wanted: frozenset[int] | None = None, post: bool = True,
                  fast: FastDecoder | None = None) -> tuple[list, int, bytes] | None:
    """The messages of the next UDP datagram, each datagram parsed on its own.

    pymavlink's parser keeps a partial frame across reads, which suits a
    serial stream but lets one truncated datagram swallow the valid frames
    of the next.  Here the bytes a datagram leaves unfinished are dropped.

    With ``wanted`` (message IDs), a datagram that is one whole frame of any
    other ID is not decoded at all (an autopilot streams many messages a
    companion computer does not use; decoding, CRC and signature checks cost
    tens of microseconds each in Python).  ``post=False`` skips mavutil's
    per-message bookkeeping (its ``messages`` table), which a caller that
    dispatches messages itself does not read.

    ``fast``: a FastDecoder for the message read most often (the happy path
    of one unsigned frame of its type; anything else goes to pymavlink).

    Returns (messages, bytes dropped, skipped datagram or b""), or None when
    nothing is waiting.
    """
    data = conn.recv()
    if not data:
        return None
    return decode_datagram(conn, data, wanted, post, fast)


def msg_ids(names) -> frozenset[int]:
    """MAVLink message IDs of message names in this dialect."""
    return frozenset(getattr(mavlink, f"MAVLINK_MSG_ID_{n}") for n in names)


def link_fd(conn) -> int | None:
    port = getattr(conn, "port", None)
    try:
        return port.fileno() if port is not None else conn.fd
    except (AttributeError, OSError):
        return None
