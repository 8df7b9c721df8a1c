"""The per-tick CSV trace (``--trace``), written off the loop thread.

The loop formats each row and appends it to a bounded queue (``write``);
a writer thread writes what is queued every ``flush_s``.  A write that
fails (a full disk, an I/O error) never reaches the loop: the rows of
that write are dropped and counted, the file is cut back to its last
whole row, the outage is reported once (``on_report``, delivered on the
loop thread in ``service``) and its end once, with the rows lost.  The
header is the file's first line, written (again) until it is on disk.

It is a Transport so that the daemon starts, services, counts and closes
it with the others; it has no bus.
"""
from __future__ import annotations

import logging
import threading
from collections import deque
from pathlib import Path

from .logfile import LogStream, WriteReport, describe
from .transports import Transport

log = logging.getLogger("depth-bridge")

QUEUE_MAX = 200_000        # rows held if the disk stalls; beyond, dropped and counted
FLUSH_S = 0.25             # rows reach the kernel at least this often


class TraceWriter(Transport):
    name = "trace"

    def __init__(self, path: str | Path, header: str, flush_s: float = FLUSH_S):
        self.path = Path(path)
        # Opened here, on the start path, as before: a path that cannot be written is a start error.
        f = open(self.path, "wb", buffering=0)
        self.stream = LogStream("trace", header=header.encode("ascii"), file=f, path=self.path)
        self.report = WriteReport("trace", [self.stream], {"trace": "rows"})
        self.on_report = None        # (kind, text, severity): the daemon's event and STATUSTEXT
        self.flush_s = flush_s
        self._rows: deque = deque()
        self._writer_errors = 0
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._writer, name="trace", daemon=True)

    # -- the loop's side ----------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def write(self, row: str) -> None:
        """One whole CSV row, ending in a newline (ASCII: numbers and codes)."""
        if len(self._rows) < QUEUE_MAX:
            self._rows.append(row)
        else:
            self.stream.dropped += 1

    def service(self, t_s: float) -> None:
        if self.report.notices:
            self.report.deliver(self.on_report)

    def counters(self) -> dict:
        return {"rows": self.stream.written, "lost": self.stream.lost, "write_failures": self.report.outages}

    # -- the writer thread --------------------------------------------------------------
    def _cycle(self) -> None:
        self.report.begin_cycle()
        q = self._rows
        rows = [q.popleft() for _ in range(len(q))]
        if rows:
            self.stream.write(rows)              # the header first, in a file that has nothing yet
        else:
            self.stream.write_header()
        self.report.end_cycle()

    def _writer(self) -> None:
        while not self._stop.wait(self.flush_s):
            try:
                self._cycle()
            except Exception as e:       # a bug here must not end the writer (the queue would only fill)
                self._writer_errors += 1
                if self._writer_errors == 1:
                    log.exception("trace writer: %r", e)

    def close(self) -> None:
        """Stop the writer, write what is queued, close: never raises (it runs on every exit path)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if self._thread.is_alive():
            n = len(self._rows)
            self.stream.dropped += n
            log.error("trace: the writer is stuck in a write; %d rows not written", n)
            return
        try:
            self._cycle()
        except Exception as e:
            log.error("trace: the last rows were not written: %s", describe(e))
        finally:
            self.stream.close()
