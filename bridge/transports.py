"""The small interfaces the loop talks to, and the factory that builds them from config.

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
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Callable, NamedTuple, Protocol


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
