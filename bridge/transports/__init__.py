"""The transports: the small interfaces the loop talks to, and the table that builds them from config.

The loop does not know which bus it talks to (as python-can puts every
adapter behind BusABC).  Three roles:

- a depth source offers samples to the shared DepthValidator (the loop
  only ever reads ``validator.latest``);
- an actuator sink turns (ballast_cmd, pwm_cmd) into frames or messages;
- a telemetry sink receives one record per tick and the daemon's events;
- a shore link (Zenoh) carries commands and status queries to the daemon
  through ``ShoreEndpoint``, the only part of the daemon it holds.

A transport may play several roles (the MAVLink node is all three).  Its
inputs are either file descriptors the loop select()s on between ticks
(``fds``), or its own receive thread started by ``start`` (python-can's
socketcand client and Zenoh deliver that way); in both cases the loop
thread never waits on it beyond its deadline.  A transport that reads its
fds itself at the start of each tick (in ``service``) says so with
``wake_on_input = False``, and the loop then sleeps to its deadline.

Each transport is one module of this package, named in ``BACKENDS`` (as
python-can's ``can/interfaces/`` and its ``BACKENDS`` table): the module and
class, and whether a config uses it.  ``build_transports`` imports the
modules a config uses and nothing else, so a daemon without CAN or Zenoh
never loads cantools, python-can or zenoh.  To add a transport: write a
module here with a ``Transport`` subclass (``ActuatorSink`` too if it can
carry the commands) whose ``build(cfg, daemon)`` makes it, give it a
config section (bridge/daemon_config.py), and add its row to ``BACKENDS``.
Its ``name`` is what ``[outputs] actuators`` names.
"""
from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from typing import Any, Callable, NamedTuple, Protocol


class TickRecord(NamedTuple):
    """What one tick did: the telemetry record's content."""

    t_s: float
    setpoint_m: float
    depth_m: float | None          # the sample used (None: no usable sample)
    out: object | None             # controller.ControlOutput, or None when not in control
    ballast_cmd: int
    pwm_cmd: int
    failsafe: str | None           # the action in force, or None
    sample_age_s: float | None
    lateness_s: float
    depth_rate_hz: float | None = None   # the depth message's measured rate
    autopilot: str | None = None         # the autopilot as its HEARTBEAT shows it ("armed MANUAL")


class Transport(ABC):
    """Life cycle and inputs of anything on a bus."""

    name = "transport"
    vehicle_heard_t: float | None = None    # last time the vehicle itself was heard (liveness)
    wake_on_input = True                    # False: the loop need not wake for its fds between ticks

    @classmethod
    def build(cls, cfg, daemon) -> "Transport":
        """The transport for this config, made with what it needs of the daemon (``bridge.daemon.Daemon``):
        its ``validator``, ``clock``, ``hb_clock``, ``lockstep``, ``event``, or the daemon itself as a
        ``ShoreEndpoint``.  Read here, once: the transport keeps what it is given and nothing else of the daemon."""
        raise NotImplementedError(f"{cls.__name__} is not built from a daemon config")

    def fds(self) -> dict[int, Callable[[], None]]:
        """File descriptors to wait on, each with the handler that drains it."""
        return {}

    def start(self) -> None:
        """Start receive threads, if the transport needs any."""

    def service(self, t_s: float) -> None:
        """Called in the loop thread at the start of every tick: apply what a receive
        thread queued (frames, commands from shore).  Must be quick and never block."""

    def on_tick(self, rec: TickRecord) -> None:
        """Called after every tick (telemetry sinks publish here; must not block)."""

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        """A state change: failsafe entry/exit, parameter or setpoint change, start, stop."""

    def counters(self) -> dict:
        return {}

    def refused(self) -> int:
        """Frames or messages refused so far, every reason together (the summary line's count)."""
        return sum(v for k, v in self.counters().items() if k.startswith("bad_") and isinstance(v, int))

    def close(self) -> None:
        """Release sockets and threads; called last, on every exit path."""


class ActuatorSink(ABC):
    @abstractmethod
    def send_commands(self, ballast_cmd: int, pwm_cmd: int, t_s: float, force: bool = False) -> None:
        """Send the quantised commands of one tick."""

    def check(self, t_s: float) -> None:
        """Periodic bookkeeping (acknowledgements, counters)."""

    def send_neutral(self) -> None:
        """Thrusters neutral, ballast stopped: the safe state."""
        self.send_commands(0, 0, math.inf, force=True)

    def release(self) -> None:
        """On a clean exit, after neutral: hand the outputs back (an RC override released)."""


class CommandResult(NamedTuple):
    """What the daemon made of one command from shore (``ShoreEndpoint.shore_command``)."""

    accepted: bool
    reason: str                    # "ok", or why it was refused (shown to the operator as it is)
    setpoint_m: float              # the setpoint in force after the command (NaN before the first tick)
    requested_m: float | None = None   # the depth the command asked for (None: it named none)
    refused_kind: str | None = None    # "out_of_range", "no_sample": refused by the shore-command check,
    #                                    which the link reports (log line, event) as it reports a command
    #                                    refused on arrival.  None when accepted, or when the setpoint rule
    #                                    refused it (the daemon's setpoint_refused event reports that).


class ShoreEndpoint(Protocol):
    """What a shore link may use of the daemon, and only from the loop thread (in ``service`` or
    ``on_tick``).

    The link checks a command's form (its key, JSON, types) in its own
    threads; what a command means for the vehicle (depth limits, holding the
    current depth, the configured setpoint) and what the status says are
    the daemon's.  ``bridge.daemon.Daemon`` is one.
    """

    def shore_command(self, name: str, args: dict, t_s: float) -> CommandResult:
        """Apply a checked command (``setpoint`` {"depth_m": z}, ``hold``, ``resume``) at tick time t_s."""

    def status(self) -> dict:
        """The daemon's part of the status document: failsafe_causes, mission_started, autopilot,
        config, counters.  Built when called; the caller encodes it before the loop goes on."""


# --- the table ---------------------------------------------------------------------------------

class Backend(NamedTuple):
    """One transport: where its class is, and whether a config uses it (decided without importing it)."""

    module: str
    cls: str
    used: Callable[[Any], bool]        # cfg -> does this config use it (a DaemonConfig, or its raw sections)


def _can_used(cfg) -> bool:
    return cfg["depth"]["source"] == "CAN" or cfg["outputs"]["actuators"] == "can"


# In the order the daemon builds, starts, services and closes them.
BACKENDS: dict[str, Backend] = {
    "mavlink": Backend("bridge.transports.mavlink", "MavlinkNode", lambda cfg: bool(cfg["mavlink"]["endpoint"])),
    "can": Backend("bridge.transports.can", "CanTransport", _can_used),
    "zenoh": Backend("bridge.transports.zenoh", "ZenohTransport", lambda cfg: bool(cfg["zenoh"]["enabled"])),
}


def used_by(cfg) -> list[str]:
    """The names of the transports a config uses, in BACKENDS order."""
    return [name for name, b in BACKENDS.items() if b.used(cfg)]


def transport_class(name: str) -> type[Transport]:
    """The class of the transport ``name``, its module imported now."""
    b = BACKENDS[name]
    return getattr(importlib.import_module(b.module), b.cls)


def build_transports(cfg, daemon) -> list[Transport]:
    """Every transport the config uses, built in BACKENDS order (``Transport.build``)."""
    return [transport_class(name).build(cfg, daemon) for name in used_by(cfg)]
