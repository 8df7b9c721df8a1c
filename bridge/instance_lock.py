"""One daemon per vehicle: an exclusive lock, named after what the daemon commands.

Two daemons on one vehicle both run, and the vehicle obeys both: thrust
flipping between their commands every few tens of milliseconds.  At start
the daemon takes a lock named after the link its commands go on (the
MAVLink endpoint and the autopilot's system id, or the CAN interface and
channel; host names resolved, so ``localhost`` and ``127.0.0.1`` are one
vehicle).  It takes two, and a second daemon is refused if either is held:

* a listening socket in Linux's abstract Unix namespace, ``@depth-bridge-<hash>``.
  It belongs to the network namespace, not to a file system, so no
  sandbox hides it: systemd's ``PrivateTmp`` and ``ProtectSystem=strict``
  (which makes ``/run/lock`` read-only) give each unit its own files, but
  the daemon under the unit and one started by hand still meet here.  The
  kernel frees it when the process dies, however it dies; a refused daemon
  learns the holder's pid from ``SO_PEERCRED``.
* ``flock(LOCK_EX | LOCK_NB)`` on a file in ``/run/lock`` where that is
  writable (the shipped unit makes it so), else the temporary directory:
  also across network namespaces, and the only lock where there is no
  abstract namespace.  The file holds the holder's pid and what it
  commands, for the refusal message, and is readable by every user
  whatever the umask.  It is unlinked on release; a daemon that takes the
  lock checks that the inode it locked is still the one at the path, so
  unlinking cannot let two daemons hold it.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import os
import socket
import struct
import sys
import tempfile
from pathlib import Path

from .common.errors import AlreadyRunning

try:
    import fcntl
except ImportError:                   # not POSIX: no file lock (the daemon targets Linux)
    fcntl = None

log = logging.getLogger("depth-bridge")

LOCK_DIRS = ("/run/lock",)
ABSTRACT = sys.platform.startswith("linux") and hasattr(socket, "AF_UNIX")


def _host(h: str) -> str:
    try:
        return socket.gethostbyname(h)
    except OSError:
        return h


def _endpoint(ep: str) -> str:
    """One spelling per link: udp is udpin, host names resolved, a serial device by its real path."""
    if ep.startswith("/dev/"):
        return os.path.realpath(ep.split(",", 1)[0])
    kind, _, rest = ep.partition(":")
    host, _, port = rest.rpartition(":")
    if kind and host and port:
        return f"{'udpin' if kind == 'udp' else 'tcp' if kind == 'tcpin' else kind}:{_host(host)}:{port}"
    return ep


def vehicle_key(cfg) -> str:
    """What the daemon commands, as a stable string."""
    if cfg["outputs"]["actuators"] == "can":
        c = cfg["can"]
        where = f" {_host(c['host'])}:{c['port']}" if c["interface"] == "socketcand" else ""
        return f"can {c['interface']}{where} {c['channel']}"
    m = cfg["mavlink"]
    return f"mavlink {_endpoint(m['endpoint'])} system {m['autopilot_system_id']}"


def lock_dir() -> Path:
    for d in LOCK_DIRS:
        if os.path.isdir(d) and os.access(d, os.W_OK | os.X_OK):
            return Path(d)
    return Path(tempfile.gettempdir())


class InstanceLock:
    def __init__(self, key: str, directory: Path | None = None):
        self.key = key
        digest = hashlib.sha256(key.encode()).hexdigest()[:16]
        self.path = (directory or lock_dir()) / f"depth-bridge-{digest}.lock"
        self.abstract_name = f"\0depth-bridge-{digest}"
        self._fd: int | None = None
        self._sock: socket.socket | None = None

    def acquire(self) -> None:
        """Take the lock or raise AlreadyRunning naming the holder."""
        self._take_socket()
        try:
            self._take_file()
        except BaseException:
            self.release()
            raise

    def _take_socket(self) -> None:
        if not ABSTRACT:
            return
        try:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        except OSError as e:              # a sandbox without AF_UNIX (RestrictAddressFamilies): the file alone
            log.warning("instance lock: no Unix socket here (%s): the lock file alone", e.strerror or e)
            return
        try:
            s.bind(self.abstract_name)
        except OSError as e:
            s.close()
            if e.errno != errno.EADDRINUSE:
                return                    # no abstract namespace here: the file alone
            raise AlreadyRunning(f"another depth-bridge already commands this vehicle ({self.key}): "
                                 f"{self._socket_holder()}; lock @{self.abstract_name[1:]}") from None
        s.listen(64)                      # never accepted: a refused daemon connects to learn our pid
        self._sock = s

    def _socket_holder(self) -> str:
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
        try:
            c.connect(self.abstract_name)
            pid, uid, _ = struct.unpack("3i", c.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))
            return f"pid {pid} (uid {uid})"
        except OSError:
            return "pid unknown"
        finally:
            c.close()

    def _take_file(self) -> None:
        if fcntl is None:
            return
        for _ in range(10):
            writable = True
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except PermissionError:
                # Left by a daemon of another user that was killed (the file outlives a SIGKILL):
                # flock works on a descriptor opened for reading, too.
                writable = False
                try:
                    fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC)
                except OSError as e:
                    if self._sock is None:
                        raise AlreadyRunning(f"the lock {self.path} of {self.key} cannot be opened ({e.strerror}): "
                                             f"another user's daemon may hold it") from None
                    # The socket is ours: no daemon in this network namespace holds the vehicle.
                    log.warning("instance lock: %s cannot be opened (%s): locked by @%s alone", self.path,
                                e.strerror, self.abstract_name[1:])
                    return
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "unknown"
                finally:
                    os.close(fd)
                raise AlreadyRunning(f"another depth-bridge already commands this vehicle ({self.key}): "
                                     f"{holder}; lock {self.path}") from None
            # The holder before us unlinks the file as it releases: a lock on an inode that is no
            # longer at the path is no lock.  Try again on the path's file.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise AlreadyRunning(f"could not take the lock {self.path} for {self.key}")
        if writable:
            try:
                os.fchmod(fd, 0o644)          # readable by every user's daemon, whatever our umask
            except OSError:
                pass
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}, {self.key}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Unlink the file, then drop the lock (so no lock files pile up; a killed daemon's file
        stays, and is taken over by the next), and close the socket."""
        if self._fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass                     # another user's file in a sticky directory: left
            os.close(self._fd)           # closing the descriptor drops the flock
            self._fd = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __del__(self):
        self.release()
