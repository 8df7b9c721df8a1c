"""MAVProxy as a real ground station in tests: headless, scripted through its stdin.

What MAVProxy 1.8.75 does (found by running it; see docs/mavproxy.md):

* ``--daemon`` / ``--non-interactive`` never read stdin (the main thread only
  sleeps), and ``--cmd`` strings run once, before the main loop has heard
  anything: fine for a command whose target is given on the command line, no
  use for a ``param set`` (refused until the parameter has been fetched).  So
  the session here is interactive (no ``--daemon``) with stdin a pipe: each
  command is written once the output shows that the previous one took effect.
  Without a terminal and with no display there is nothing to draw on; HOME is
  a scratch directory (no ``~/.mavinit.scr``, no ``~/.mavproxy``).
* Commands go out on the *primary* link only (``set link N``, default 1) and to
  the target in the settings.  ``vehicle SYS:COMP`` sets the target on every
  link at once (``set target_system`` alone leaves the link's own target stale
  until a message from the new target arrives: the next request goes to the old
  one) but picks the primary link by the most recent HEARTBEAT of any sender,
  hence ``set link`` after it.
* Closing stdin is a clean exit (modules unloaded); the exit code is 1 even then.  An
  interactive MAVProxy acts on SIGTERM only once its stdin read returns; with
  ``--daemon`` SIGTERM is the clean exit.

The command lines and the session steps are constants here; docs/mavproxy.md
shows the same ones and the test runs these.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

MAVPROXY_VERSION = "1.8.75"

# The ground station's own ids: sysid 255 is ArduSub's SYSID_MYGCS (RC overrides and
# the GCS failsafe follow it); component 190 is MAV_COMP_ID_MISSIONPLANNER (the
# daemon is 255/191, so the two never share an address).
SOURCE_SYSTEM, SOURCE_COMPONENT = 255, 190
VEHICLE = (1, 1)                    # ArduSub's autopilot
DAEMON = (255, 191)                 # depth-bridge

# Flags every MAVProxy here gets (docs/mavproxy.md explains each).
GCS_FLAGS = (
    "--no-state",                   # no tlogs, no aircraft directories
    "--default-modules=arm,param,mode",   # not terrain (SRTM downloads), ftp, adsb, rc, ...
    f"--source-system={SOURCE_SYSTEM}",
    f"--source-component={SOURCE_COMPONENT}",
    "--streamrate=-1",              # no REQUEST_DATA_STREAM: ArduSub's stream rates stay the companion's
)


def two_link_args(vehicle_port: int, gcs_port: int) -> list[str]:
    """Vehicle on link 1, the daemon's GCS link on link 2; the vehicle is the target."""
    return [f"--master=udpout:127.0.0.1:{vehicle_port}", f"--master=udpout:127.0.0.1:{gcs_port}",
            *GCS_FLAGS, f"--target-system={VEHICLE[0]}", f"--target-component={VEHICLE[1]}"]


def daemon_only_args(gcs_port: int, targeted: bool = True) -> list[str]:
    """Only the daemon's GCS link; with ``targeted`` its ids are the target, else none is given."""
    tgt = [f"--target-system={DAEMON[0]}", f"--target-component={DAEMON[1]}"] if targeted else []
    return [f"--master=udpout:127.0.0.1:{gcs_port}", *GCS_FLAGS, *tgt]


# One-shot read with --daemon (no stdin): the request goes out at start, before any
# HEARTBEAT, so its target component is still 0 (255/0), which the daemon takes as its own.
ONE_SHOT_FETCH = "--cmd=param fetch {NAME}"
# Without target flags MAVProxy's target stays 0/0 (the daemon's HEARTBEAT is not an
# autopilot's), so it asks by broadcast; it files the answers under 255/191, and "Received N
# parameters" is all it shows of them (param show/set look under target 0/0: nothing there).
PARAMS_RECEIVED = r"Received (\d+) parameters"

# Session steps: (line written to stdin, regex the output then shows), in the order of
# SESSION (docs/mavproxy.md), formatted with NAME (a daemon parameter) and VALUE.
LINK_UP = r"Detected vehicle 1:1 on link 0"              # MAVProxy numbers links from 0 here
DAEMON_SEEN = r"Detected vehicle 255:191 on link 1"
ARM = ("arm throttle", r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: (\w+)")
ARMED = r"^(?:\S+> )*ARMED$"
TO_DAEMON = ("vehicle 255:191", r"Set vehicle 255:191")
DAEMON_LINK = ("set link 2", None)
TO_VEHICLE = ("vehicle 1:1", r"Set vehicle 1:1")
VEHICLE_LINK = ("set link 1", None)
PARAM_FETCH = ("param fetch {NAME}", r"{NAME} = (-?[0-9.]+)")
PARAM_WATCH = ("param watch {NAME}", None)
# The watch line shows every PARAM_VALUE of NAME (a list fetch in flight can still show the
# old value): the answer is the line with the new value, or MAVProxy giving up (3 tries).
PARAM_SET = ("param set {NAME} {VALUE}", r"> {NAME}={VALUE_F}$|Failed to set {NAME}\b.*")

SESSION = (TO_DAEMON, DAEMON_LINK, PARAM_FETCH, PARAM_WATCH, PARAM_SET, TO_VEHICLE, VEHICLE_LINK, ARM)

# Ports of the examples in docs/mavproxy.md: the vehicle's udpin (config/bridge.toml's
# endpoint) and the daemon's [mavlink] gcs_endpoint.
DOC_VEHICLE_PORT, DOC_GCS_PORT = 14551, 14560


def run_args(args, interactive: bool = True) -> list[str]:
    """The arguments MAVProxy is started with (``--daemon`` when stdin is not used)."""
    return [*args] + ([] if interactive else ["--daemon"])


def shell_line(args) -> str:
    """A command line as docs/mavproxy.md shows it."""
    return " ".join(["mavproxy.py", *(shlex.quote(a) for a in args)])


def mavproxy_executable() -> list[str] | None:
    """``mavproxy.py`` of this interpreter's environment, or None if MAVProxy is not installed."""
    if importlib.util.find_spec("MAVProxy") is None:
        return None
    exe = Path(sys.executable).parent / "mavproxy.py"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("mavproxy.py")
    return [found] if found else [sys.executable, "-m", "MAVProxy.mavproxy"]


def require_mavproxy() -> list[str]:
    exe = mavproxy_executable()
    if exe is None:
        pytest.skip(f"MAVProxy not installed (pip install MAVProxy=={MAVPROXY_VERSION}, or the 'test' extra)")
    return exe


class MAVProxy:
    """One MAVProxy process: start it, write commands, wait for output, stop it.

    ``interactive=True`` (the default) keeps stdin open for ``send``; False adds
    ``--daemon`` (stdin then goes unread: ``--cmd`` is the only input).
    """

    def __init__(self, args, workdir: Path, *, interactive: bool = True, name: str = "mavproxy"):
        self.exe = require_mavproxy()
        self.workdir = Path(workdir)
        self.home = self.workdir / f"{name}-home"
        self.home.mkdir(parents=True, exist_ok=True)
        self.log_path = self.workdir / f"{name}.log"
        self.args = run_args(args, interactive)
        self.interactive = interactive
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc: subprocess.Popen | None = None
        self._reader: threading.Thread | None = None

    @property
    def command(self) -> list[str]:
        return [*self.exe, *self.args]

    # -- life cycle -----------------------------------------------------------------
    def start(self) -> "MAVProxy":
        env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        env.update(HOME=str(self.home), PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
        self.proc = subprocess.Popen(
            self.command, cwd=self.home, env=env,
            stdin=subprocess.PIPE if self.interactive else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            start_new_session=True)             # its own process group: stop() ends every child too
        self._reader = threading.Thread(target=self._read, name="mavproxy-stdout", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        with open(self.log_path, "w") as log:
            log.write("$ " + " ".join(self.command) + "\n")
            for raw in self.proc.stdout:
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                log.write(line + "\n")
                log.flush()
                with self._cond:
                    self.lines.append(line)
                    self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """EOF on stdin (MAVProxy's clean exit), then SIGTERM, then SIGKILL, to the whole group."""
        p = self.proc
        if p is None:
            return None
        first = signal.SIGTERM               # --daemon: its SIGTERM handler is the clean exit
        if p.stdin is not None:
            first = None
            try:
                p.stdin.close()
            except OSError:
                pass
        for sig in (first, signal.SIGTERM, signal.SIGKILL):
            if sig is not None:
                self._signal_group(sig)
            try:
                p.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue
        self._signal_group(signal.SIGKILL)      # whatever it left behind in its group
        if self._reader is not None:
            self._reader.join(timeout_s)
        if p.stdout is not None:
            p.stdout.close()
        return p.returncode

    def _signal_group(self, sig) -> None:
        try:
            os.killpg(self.proc.pid, sig)       # the group id is the leader's pid (new session)
        except (ProcessLookupError, PermissionError):
            pass

    def __enter__(self) -> "MAVProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- talking to it -------------------------------------------------------------------
    def send(self, line: str) -> int:
        """Write one command line; returns the output position before it (for ``expect``)."""
        with self._cond:
            mark = len(self.lines)
        try:
            self.proc.stdin.write((line + "\n").encode())
            self.proc.stdin.flush()
        except BrokenPipeError:
            raise AssertionError(f"MAVProxy exited before {line!r}\n" + self.output(60)) from None
        return mark

    def mark(self) -> int:
        with self._cond:
            return len(self.lines)

    def expect(self, pattern: str, timeout_s: float = 30.0, since: int = 0) -> re.Match:
        """The first output line from ``since`` on that matches; fails with the output if none
        appears within timeout_s or MAVProxy exits first."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                while i < len(self.lines):
                    m = rx.search(self.lines[i])
                    if m:
                        return m
                    i += 1
                left = end - time.monotonic()
                exited = self.proc.poll() is not None and not self._reader.is_alive()
                if left <= 0 or exited:
                    why = "exited (rc %s)" % self.proc.returncode if exited else f"nothing in {timeout_s:g} s"
                    raise AssertionError(f"MAVProxy: no line matching {pattern!r}: {why}\n"
                                         f"$ {' '.join(self.command)}\n" + self.output(60))
                self._cond.wait(min(left, 0.5))

    def step(self, step: tuple[str, str | None], timeout_s: float = 30.0, **fmt) -> re.Match | None:
        """Send a session step's command (formatted with fmt) and wait for its answer."""
        cmd, pattern = step
        if "VALUE" in fmt:
            fmt["VALUE_F"] = f"{float(fmt['VALUE']):f}"     # MAVProxy's "%f"
        mark = self.send(cmd.format(**fmt))
        if pattern is None:
            return None
        return self.expect(pattern.format(**{k: re.escape(str(v)) for k, v in fmt.items()}), timeout_s, mark)

    def seen(self, pattern: str, since: int = 0, until: int | None = None) -> bool:
        """Has an output line in [since, until) matched (no waiting)?"""
        rx = re.compile(pattern)
        with self._cond:
            return any(rx.search(line) for line in self.lines[since:until])

    def output(self, last: int | None = None) -> str:
        with self._cond:
            lines = self.lines[-last:] if last else list(self.lines)
        return "\n".join(lines)
