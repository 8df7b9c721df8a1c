"""One daemon per vehicle: an exclusive lock, named after what the daemon commands.

Two daemons on one vehicle both run, and the vehicle obeys both: thrust
flipping between their commands every few tens of milliseconds.  At start
the daemon takes ``flock(LOCK_EX | LOCK_NB)`` on a file named after the
link its commands go on (the MAVLink endpoint and the autopilot's system
id, or the CAN interface and channel), in ``/run/lock`` where it can write
there (shared by every user and not made private by systemd's PrivateTmp),
else the temporary directory.  The kernel releases the lock when the
process dies, however it dies, so a crashed daemon never blocks its
replacement.  The file holds the holder's pid and what it commands, for the
refusal message.  It is unlinked on release; a daemon that takes the lock
checks that the inode it locked is still the one at the path, so unlinking
cannot let two daemons hold it.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from .common.errors import AlreadyRunning

try:
    import fcntl
except ImportError:                   # not POSIX: no lock (the daemon targets Linux)
    fcntl = None

LOCK_DIRS = ("/run/lock",)


def vehicle_key(cfg) -> str:
    """What the daemon commands, as a stable string."""
    if cfg["outputs"]["actuators"] == "can":
        c = cfg["can"]
        where = f" {c['host']}:{c['port']}" if c["interface"] == "socketcand" else ""
        return f"can {c['interface']}{where} {c['channel']}"
    m = cfg["mavlink"]
    return f"mavlink {m['endpoint']} system {m['autopilot_system_id']}"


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
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise AlreadyRunning naming the holder."""
        if fcntl is None:
            return
        for _ in range(10):
            writable = True
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except PermissionError:
                # Left by a daemon of another user that was killed (the file outlives a SIGKILL):
                # flock works on a descriptor opened for reading, too.
                fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC)
                writable = False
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
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}, {self.key}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Unlink the file, then drop the lock (so no lock files pile up; a killed daemon's file
        stays, and is taken over by the next)."""
        if self._fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass                     # another user's file in a sticky directory: left
            os.close(self._fd)           # closing the descriptor drops the flock
            self._fd = None

    def __del__(self):
        self.release()
