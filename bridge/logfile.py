"""Log files that a full disk cannot break: whole records, counted losses, one report each way.

Shared by the flight log (``flightlog.py``) and the per-tick trace (``trace.py``).
Everything here runs on a log's writer thread (or at close), never on the
control loop's: the loop only appends to bounded in-memory queues.

- ``LogStream`` is one series of files (``<stem>.jsonl``, ``<stem>.1.jsonl``, ...).
  It writes lists of complete units (a JSON line, a tlog frame, a CSV row) with
  unbuffered writes, so it knows exactly how many bytes reached the file.  A
  write that fails part-way (ENOSPC, EIO, ...) is truncated back to the last
  whole unit, so the file only ever continues at a unit boundary; the units of
  a failed write are counted as lost, never retried (a full disk must not turn
  into an ever-growing backlog).  A file is opened only when there is a unit
  to write into it, and one that a failed first write left empty is removed.
- ``QueuedLog`` is the part both logs share: the loop appends to bounded
  queues, a writer thread drains them every ``flush_s``, the outage notices
  are delivered on the loop thread, and ``close`` writes what is queued
  without ever raising.  A log says how to drain (``_cycle``), what is
  queued (``_queued``) and how to count it lost (``_drop_queued``).
- ``WriteReport`` watches a log's streams and queues one notice when the
  first of them fails and one when they write again, with what was lost in
  between; the log's owner delivers the notices on the loop thread.
"""
from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

from .transports import Transport

log = logging.getLogger("depth-bridge")

FAILED = "log_write_failed"     # the event kinds of a log's outage and of its end
RESUMED = "log_write_resumed"
RESUME_S = 3.0                  # writes succeeding this long end an outage (see WriteReport)
NAME_TRIES = 1000               # names tried for a new file before giving up (counted as an open failure)


def describe(e: BaseException) -> str:
    """An OSError as its reason ("No space left on device"), anything else as its repr."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return repr(e)


class LogStream:
    """One stream's files, written from one thread only, in whole units.

    ``opener(index)`` creates the stream's file number ``index`` and returns
    ``(file, path, index)`` (the index it used: a taken name moves it on); the
    file is an unbuffered binary file object.  A stream built with ``file``
    starts with that file open.  ``header`` starts every file the stream opens
    (the trace's column names) and is not a unit."""

    def __init__(self, name: str, opener: Callable | None = None, max_bytes: int | None = None,
                 header: bytes = b"", file=None, path: Path | None = None):
        self.name, self.opener, self.max_bytes, self.header = name, opener, max_bytes, header
        self.index = 0
        self.f = file
        self.paths: list[Path] = [Path(path)] if file is not None and path is not None else []
        self.size = 0           # bytes of whole units (and header) in the current file
        self.written = 0        # units on disk
        self.lost_write = 0     # units this thread dropped: their write, open or the file's repair failed
        self.dropped = 0        # units the loop thread dropped with the queue full (only it counts these)
        self.error: str | None = None   # the reason while the stream is failing
        self.result: bool | None = None  # this cycle: None nothing to write, True written, False failed
        self._dirty = False     # the file may hold part of a unit past `size` (its cut back failed)

    @property
    def lost(self) -> int:
        return self.lost_write + self.dropped

    # -- writing ------------------------------------------------------------------------
    def write(self, units: list, sync: bool = False) -> None:
        """Write the units, each whole or not at all; never raises OSError.

        Units are str (ASCII: JSON with ensure_ascii, CSV of numbers) or bytes,
        all of one kind.  They are grouped into one write per file, so rotation
        splits between units and every file stays within max_bytes (a single
        unit larger than that gets a file of its own)."""
        if not units:
            if sync:
                self._sync()
            return
        i, n = 0, len(units)
        while i < n:
            room = None if self.max_bytes is None else self.max_bytes - self.size
            if room is not None and self.size and len(units[i]) > room:
                self._rotate()
                continue
            j, nbytes = i, 0
            while j < n and (room is None or nbytes + len(units[j]) <= room or j == i):
                nbytes += len(units[j])
                j += 1
            chunk = units[i:j]
            data = "".join(chunk).encode("ascii", "replace") if isinstance(units[i], str) else b"".join(chunk)
            try:
                self._write_chunk(data)
            except OSError as e:
                self.fail(e, n - i)          # this chunk and the rest of the batch: the disk refuses
                return
            self.written += j - i
            i = j
        if sync:
            self._sync()
        if self.result is None:
            self.result = True
        if self.result:
            self.error = None

    def write_header(self) -> None:
        """The header alone, into a file that holds nothing yet (a trace of no ticks still has
        its columns); never raises OSError."""
        if not self.header or self.size:
            return
        try:
            self._write_chunk(b"")
        except OSError as e:
            self.fail(e, 0)
            return
        if self.result is None:
            self.result = True
        if self.result:
            self.error = None

    def fail(self, e: BaseException, n_lost: int) -> None:
        """n_lost units not written because of e (also: the log could not be opened at all)."""
        self.lost_write += n_lost
        self.result = False
        if self.error is None:
            self.error = describe(e)

    def _write_chunk(self, data: bytes) -> None:
        if self._dirty and self.f is not None:   # an earlier cut failed: nothing goes after half a unit
            self.f.truncate(self.size)
            self.f.seek(self.size)
            self._dirty = False
        opened_here = self.f is None
        if opened_here:
            self._open()
        if self.size == 0 and self.header:
            data = self.header + data
        view, done = memoryview(data), 0
        try:
            while done < len(data):
                k = self.f.write(view[done:])
                if not k:                    # a regular file that takes nothing: treat as full
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += k
        except OSError:
            if done or opened_here:
                self._repair(opened_here)
            raise
        finally:
            view.release()
        self.size += len(data)

    def _repair(self, opened_here: bool) -> None:
        """After a failed write: the file back to its last whole unit (the part written is gone
        with the unit, and frees its room).  A file that holds nothing is removed (it would stay
        empty otherwise) and reopened at the next write; one that cannot be cut back is closed,
        so the next write starts a new file rather than continue after half a unit."""
        if self.size == 0 and opened_here and self.opener is not None:
            path = self.paths.pop() if self.paths else None
            self._close_file()
            if path is not None:
                try:
                    path.unlink()
                except OSError as e:
                    log.warning("%s: could not remove the empty %s: %s", self.name, path.name, describe(e))
            return
        try:
            self.f.truncate(self.size)
            self.f.seek(self.size)
        except OSError as e:
            if self.opener is None:
                self._dirty = True           # no other file to go on in: the next write retries the cut
                return
            log.warning("%s: %s could not be cut back to its last whole record (%s): a new file follows",
                        self.name, self.paths[-1].name if self.paths else "the file", describe(e))
            self._close_file()
            self.index += 1
            self.size = 0

    def _open(self) -> None:
        if self.opener is None:
            raise OSError(errno.EBADF, "the log file is closed")
        self.f, path, self.index = self.opener(self.index)
        self.paths.append(path)
        self.size = 0

    def _rotate(self) -> None:
        self._close_file()
        self.index += 1
        self.size = 0

    def _sync(self) -> None:
        if self.f is None:
            return
        try:
            os.fsync(self.f.fileno())
        except OSError as e:
            self.fail(e, 0)                  # the units are in the kernel; what a failed fsync lost is unknown

    def _close_file(self) -> None:
        f, self.f = self.f, None
        if f is not None:
            try:
                f.close()
            except OSError as e:
                log.warning("%s: close failed: %s", self.name, describe(e))

    def close(self) -> None:
        if self._dirty:
            try:
                self.f.truncate(self.size)
                self._dirty = False
            except OSError as e:
                log.warning("%s: the last record is cut (%s)", self.name, describe(e))
        if self.f is not None and self.size == 0 and self.opener is not None and self.paths:
            # Opened and never written (the flight log's first file, claimed on a disk that was
            # full from then to the end): no empty file is left.
            path = self.paths.pop()
            self._close_file()
            try:
                path.unlink()
            except OSError as e:
                log.warning("%s: could not remove the empty %s: %s", self.name, path.name, describe(e))
            return
        self._close_file()


def open_exclusive(directory: Path, stem: str, suffix: str, index: int):
    """Create ``<stem>[.<index>]<suffix>`` in directory, never replacing a file (mode "x"): a
    name that exists moves to the next index.  Returns (unbuffered binary file, path, index)."""
    for _ in range(NAME_TRIES):
        path = directory / f"{stem}{'' if index == 0 else f'.{index}'}{suffix}"
        try:
            return open(path, "xb", buffering=0), path, index
        except FileExistsError:
            index += 1
    raise OSError(errno.EEXIST, f"no free name for {stem}{suffix} after {NAME_TRIES} tries")


class WriteReport:
    """One notice when the first of a log's streams fails, one when they all write again.

    An outage ends when every stream has written without a failure for
    ``resume_s``: a full disk still takes a few small writes into the room
    left in its files' last blocks, which is not a recovery.  Called by the
    log's writer thread after each cycle; ``notices`` is taken by ``deliver``
    on the loop thread (a deque: appends and pops are atomic)."""

    def __init__(self, what: str, streams: list[LogStream], units: dict[str, str], resume_s: float = RESUME_S):
        self.what, self.streams, self.units, self.resume_s = what, streams, units, resume_s
        self.failing = False
        self.outages = 0
        self.notices: deque = deque()
        self._base = {s.name: 0 for s in streams}   # each stream's losses before the outage
        self._ok_since: float | None = None          # in an outage: since when every write succeeded

    def begin_cycle(self) -> None:
        for s in self.streams:
            s.result = None

    def end_cycle(self) -> None:
        results = [s.result for s in self.streams]
        if False not in results and True in results:
            # The disk takes writes again: a stream with nothing to write meanwhile is fine too.
            for s in self.streams:
                s.error = None
        bad = [s for s in self.streams if s.error is not None]
        if self.failing:
            if bad:
                self._ok_since = None
            elif self._ok_since is None:
                self._ok_since = time.monotonic()
        if bad and not self.failing:
            self.failing = True
            self._ok_since = None
            self.outages += 1
            # Short texts: one STATUSTEXT (50 characters) where the numbers allow.
            text = f"{self.what} write failed: {bad[0].error}"
            log.error("%s (%s): dropped and counted until it writes again", text, ", ".join(s.name for s in bad))
            self.notices.append((FAILED, text, "warning"))
        elif self.failing and self._ok_since is not None and time.monotonic() - self._ok_since >= self.resume_s:
            self.failing = False
            lost = ", ".join(f"{s.lost - self._base[s.name]} {self.units[s.name]}" for s in self.streams)
            text = f"{self.what} resumed: lost {lost}"
            log.warning("%s", text)
            self.notices.append((RESUMED, text, "notice"))
        if not self.failing:
            self._base = {s.name: s.lost for s in self.streams}

    def deliver(self, report: Callable | None) -> None:
        """Hand the queued notices to report(kind, text, severity) (on the loop thread)."""
        notices = self.notices
        while notices:
            kind, text, sev = notices.popleft()
            if report is not None:
                try:
                    report(kind, text, sev)
                except Exception as e:       # a report that fails must not stop the loop
                    log.error("%s: report %s not delivered: %r", self.what, kind, e)


class QueuedLog(Transport):
    """A log the loop appends to and a writer thread drains (see the module's docstring).

    A subclass calls ``_init_writer`` from its constructor and defines ``_cycle(sync)`` (one
    drain of its queues into its streams), ``_queued()`` (how many units wait, for the stuck
    writer's message), ``_drop_queued()`` (count them lost) and ``_close_streams()``.
    ``label`` names the log in messages ("trace", "flight log")."""

    label = "log"

    def _init_writer(self, report: "WriteReport", flush_s: float, fsync_s: float | None = None) -> None:
        self.report = report
        self.on_report = None        # (kind, text, severity): the daemon's event and STATUSTEXT
        self.flush_s, self.fsync_s = flush_s, fsync_s
        self._last_sync = time.monotonic()
        self._writer_errors = 0
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._writer, name=self.name, daemon=True)

    # -- the loop's side ----------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def service(self, t_s: float) -> None:
        """The writer's reports (an outage, its end), on the loop thread: the daemon's hook sends them."""
        if self.report.notices:
            self.report.deliver(self.on_report)

    # -- what a log defines ---------------------------------------------------------------
    def _cycle(self, sync: bool) -> None:
        raise NotImplementedError

    def _queued(self) -> str:
        raise NotImplementedError

    def _drop_queued(self) -> None:
        raise NotImplementedError

    def _close_streams(self) -> None:
        raise NotImplementedError

    # -- the writer thread --------------------------------------------------------------
    def _writer(self) -> None:
        while not self._stop.wait(self.flush_s):
            sync = self.fsync_s is not None and time.monotonic() - self._last_sync >= self.fsync_s
            try:
                self._cycle(sync)
            except Exception as e:       # a bug here must not end the writer (the queues would only fill)
                self._writer_errors += 1
                if self._writer_errors == 1:
                    log.exception("%s writer: %r", self.label, e)
            if sync:
                self._last_sync = time.monotonic()

    def close(self) -> None:
        """Stop the writer, write what is queued, close: never raises (it runs on every exit path)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if self._thread.is_alive():
            # A write that does not return (a disk that stopped answering): leave the files to it.
            waiting = self._queued()
            self._drop_queued()
            log.error("%s: the writer is stuck in a write; %s not written", self.label, waiting)
            return
        try:
            self._cycle(True)
        except Exception as e:
            log.error("%s: the last records were not written: %s", self.label, describe(e))
        finally:
            self._close_streams()
