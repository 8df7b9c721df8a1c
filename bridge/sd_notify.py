"""What the daemon tells systemd under a ``Type=notify`` unit: sd_notify(3), from the loop.

The protocol: each message is one datagram of ``KEY=VALUE`` lines, sent to
the AF_UNIX datagram socket named by ``$NOTIFY_SOCKET`` (a path, or a name
in the abstract namespace written with a leading ``@``).  ``$WATCHDOG_USEC``
is the watchdog period; it applies to this process unless ``$WATCHDOG_PID``
names another one (sd_watchdog_enabled(3)).  Without ``$NOTIFY_SOCKET``
nothing here is built and nothing is sent.

What the daemon sends (see ``Supervision``):

- ``READY=1`` once, after the first tick that had a valid depth sample and
  sent its commands: systemd counts the service started only then.
- ``WATCHDOG=1`` from the control loop itself, after a tick, at most every
  half of the watchdog period and only if the loop has ticked since the
  last ping: a stalled loop stops pinging, and systemd kills and restarts it.
- ``STATUS=`` a short line with the failsafe state, the depth and the
  setpoint (``systemctl status`` shows it), when it changes, at most once a
  second.
- ``STOPPING=1`` on every exit path that sends the safe state.

Written here, not taken from a library, because none of those on PyPI fits
a control loop that must not block: ``sdnotify`` has had no release since
2017; ``systemd-python`` builds against libsystemd's headers and a C
compiler, which a companion computer's venv may not have; ``cysystemd``
(maintained) is a 2.4 MB compiled wheel that bundles libsystemd, libgcrypt,
zstd and lz4, all loaded into the daemon for one ``sendto``, and libsystemd's
sd_notify sends on a blocking socket; ``systemd-watchdog`` times its pings on
the wall clock (a clock step stops or floods them) and raises socket errors
into the caller.  Here the socket is non-blocking: a message the receiver
has no room for is dropped and counted, never waited for, and no error
reaches the loop.
"""
from __future__ import annotations

import logging
import math
import os
import socket
import time

log = logging.getLogger("depth-bridge")

STATUS_MIN_S = 1.0      # STATUS= at most this often (wall time)
STATUS_CHECK_S = 0.1    # an unchanged status line is rebuilt at most this often


def socket_address(value: str | None) -> str | None:
    """The address ``sendto`` takes for a ``$NOTIFY_SOCKET`` value, or None: unset, empty, or a
    form this module does not speak (``vsock:``, which a virtual machine's manager uses)."""
    if not value:
        return None
    if value[0] == "@":
        return "\0" + value[1:]            # Linux's abstract namespace: a leading NUL byte
    if value[0] == "/":
        return value
    return None


def watchdog_period_s(env, pid: int) -> float | None:
    """The watchdog period ``$WATCHDOG_USEC`` gives this process (seconds), or None: unset, not a
    positive integer, or meant for another process (``$WATCHDOG_PID``), as sd_watchdog_enabled(3)."""
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    owner = env.get("WATCHDOG_PID")
    if owner:
        try:
            if int(owner) != pid:
                return None
        except ValueError:
            return None
    return usec / 1e6


def format_message(**fields) -> bytes:
    """One datagram: a ``KEY=VALUE`` line per field, in order.  A value is one line: a newline in
    it (a status built from text) becomes a space, so it cannot forge another assignment."""
    lines = []
    for key, value in fields.items():
        if not key.isupper() or not key.replace("_", "").isalnum():
            raise ValueError(f"{key!r} is not a notify variable name")
        text = str(value).replace("\r", " ").replace("\n", " ")
        lines.append(f"{key}={text}")
    return "\n".join(lines).encode("utf-8")


def status_line(action: str | None, causes, depth_m: float | None, setpoint_m: float | None) -> str:
    """The STATUS= text: the failsafe action in force and its causes, the depth, the setpoint."""
    fs = "failsafe none" if action is None else f"failsafe {action} ({', '.join(causes) or '?'})"
    depth = "none" if depth_m is None or not math.isfinite(depth_m) else f"{depth_m:.2f} m"
    sp = "none" if setpoint_m is None or not math.isfinite(setpoint_m) else f"{setpoint_m:.2f} m"
    return f"{fs} | depth {depth} | setpoint {sp}"


class Notifier:
    """Datagrams to the notify socket, never blocking, never raising: a failure is counted and
    logged once."""

    def __init__(self, address: str):
        self.address = address
        self.sent = 0
        self.failed = 0
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)   # close-on-exec, as Python makes it
        self._sock.setblocking(False)

    def send(self, **fields) -> bool:
        try:
            self._sock.sendto(format_message(**fields), self.address)
        except OSError as e:
            self.failed += 1
            if self.failed == 1:
                log.warning("systemd notify socket: %s not sent (%r); further failures are only counted",
                            ",".join(fields), e)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._sock.close()


class WatchdogGate:
    """When the loop may ping: at most every half of the watchdog period, and only if the loop's
    tick count advanced since the last ping."""

    def __init__(self, period_s: float):
        self.interval_s = period_s / 2.0
        self._ticks: int | None = None
        self._next_s = -math.inf

    def passes(self, ticks: int, now_s: float) -> bool:
        if (self._ticks is not None and ticks <= self._ticks) or now_s < self._next_s:
            return False
        self._ticks = ticks
        self._next_s = now_s + self.interval_s
        return True


class Supervision:
    """The daemon's side of a Type=notify unit; the loop calls ``after_tick`` and the exit path
    ``stopping``.  All times are of the monotonic wall clock: systemd's watchdog runs in real
    time, whatever the daemon's speedup."""

    def __init__(self, notifier: Notifier, watchdog_s: float | None, clock=time.monotonic):
        self.notifier = notifier
        self.watchdog = WatchdogGate(watchdog_s) if watchdog_s else None
        self.clock = clock
        self.ready = False
        self._status: str | None = None
        self._status_next_s = -math.inf
        self._status_failed = False

    @classmethod
    def from_env(cls, env=None, pid: int | None = None) -> "Supervision | None":
        """From the environment systemd gives the service; None when ``$NOTIFY_SOCKET`` is unset."""
        env = os.environ if env is None else env
        raw = env.get("NOTIFY_SOCKET")
        address = socket_address(raw)
        if address is None:
            if raw:
                log.warning("NOTIFY_SOCKET=%s: not a path or @name; systemd will not be notified", raw)
            return None
        wd = watchdog_period_s(env, os.getpid() if pid is None else pid)
        log.info("systemd: notify socket %s, %s", raw,
                 "no watchdog" if wd is None else f"watchdog {wd:g} s (pinged every {wd / 2:g} s from the loop)")
        return cls(Notifier(address), wd)

    def after_tick(self, ticks: int, had_depth: bool, status) -> None:
        """After each tick: ``ticks`` the loop's count, ``had_depth`` whether some tick so far had
        a valid depth sample (and, having returned, sent its commands), ``status`` a callable
        giving the STATUS= line."""
        now = self.clock()
        if not self.ready and had_depth:
            self.ready = True
            log.info("systemd: READY=1 (the first tick with a valid depth sample has sent its commands)")
            self.notifier.send(READY=1)
        if self.watchdog is not None and self.watchdog.passes(ticks, now):
            self.notifier.send(WATCHDOG=1)
        if now >= self._status_next_s:
            line = self._line(status)
            if line is not None and line != self._status:
                self._status = line
                self.notifier.send(STATUS=line)
                self._status_next_s = now + STATUS_MIN_S
            else:
                self._status_next_s = now + STATUS_CHECK_S

    def stopping(self, why: str) -> None:
        """On the way out, before the safe state is sent."""
        self.notifier.send(STOPPING=1)
        self.notifier.send(STATUS=f"stopping ({why}): sending neutral thrust and stopped ballast")

    def close(self) -> None:
        self.notifier.close()

    def _line(self, status) -> str | None:
        try:
            return status()
        except Exception as e:            # a status the daemon cannot build is not worth a tick
            if not self._status_failed:
                self._status_failed = True
                log.error("systemd: status line failed: %r", e)
            return None
