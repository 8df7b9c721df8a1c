"""Every error the project raises on purpose, in one tree (as python-can's can/exceptions.py).

``BridgeError`` is the root: ``except BridgeError`` catches anything the
daemon, depth-watch or the simulator refuse with a message meant for the
user, and nothing else.  Each class also keeps the built-in base it has
always had (``ValueError`` for what is wrong with a value, ``RuntimeError``
for a state of the world), so code that catches those still does.

What the programs do with each (the exit codes are the commands' own):

- ``ConfigError``: a config file, or a value in it, is refused; the text
  names the file, the key, the value and what is allowed.  Exit 2.
  - ``OptionError``: a bad command-line option, refused as a bad config.
- ``EndpointError``: an endpoint that is malformed, unreachable or already
  in use.  Exit 3.
  - ``CanBusError``: a CAN bus that cannot be opened.
  - ``SigningKeyError``: a MAVLink signing key file that is missing,
    readable by others, or empty (the daemon and the vehicle report it as a
    config or an output problem where they read it).
- ``OutputError``: a file the simulated vehicle was asked to write cannot be.
- ``BadFrame``: a received CAN frame refused by the checks; counted by
  ``reason``, never raised out of a transport.
- ``CommandError``: a command from shore refused on arrival; ``kind`` is
  the counter it goes to.
- ``AlreadyRunning``: another daemon holds this vehicle's lock.  Exit 4.
- ``SessionError``: depth-watch could not open its Zenoh session.
- ``FlightLogError``: a flight log or trace that ``depth-sim identify`` cannot
  read; the text names the file (and line) and what is wrong.  Exit 2.
"""
from __future__ import annotations


class BridgeError(Exception):
    """The root of the project's own errors."""


class ConfigError(BridgeError, ValueError):
    """A configuration problem, with the place it was found."""


class OptionError(ConfigError):
    """A bad command-line option (named with its value): refused like a bad config, exit 2."""


class EndpointError(BridgeError, ValueError):
    """An endpoint that is malformed, unreachable or already in use."""


class CanBusError(EndpointError):
    """A CAN bus that cannot be opened: unknown interface, missing channel, unreachable hub."""


class SigningKeyError(EndpointError):
    """A signing key file that is missing, readable by others, or empty."""


class OutputError(BridgeError, ValueError):
    """An output file (--json, --trace) that cannot be written."""


class BadFrame(BridgeError):
    """A received frame refused by RxChecker: ``reason`` is the counter's name."""

    def __init__(self, reason: str, detail: str, role: str | None = None):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail, self.role = reason, detail, role


class CommandError(BridgeError, ValueError):
    """A refused command; ``kind`` is the counter it goes to."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


class AlreadyRunning(BridgeError, RuntimeError):
    """Another daemon holds the lock of this vehicle."""


class SessionError(BridgeError, RuntimeError):
    """No Zenoh session could be opened (depth-watch)."""


class FlightLogError(BridgeError, ValueError):
    """A log ``depth-sim identify`` cannot read: the message names the file and what is wrong."""
