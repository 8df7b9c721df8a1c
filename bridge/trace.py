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

from collections import deque
from pathlib import Path

from .logfile import LogStream, QueuedLog, WriteReport

QUEUE_MAX = 200_000        # rows held if the disk stalls; beyond, dropped and counted
FLUSH_S = 0.25             # rows reach the kernel at least this often


class TraceWriter(QueuedLog):
    name = "trace"
    label = "trace"

    def __init__(self, path: str | Path, header: str, flush_s: float = FLUSH_S):
        self.path = Path(path)
        # Opened here, on the start path: a path that cannot be written is a start error.
        f = open(self.path, "wb", buffering=0)
        self.stream = LogStream("trace", header=header.encode("ascii"), file=f, path=self.path)
        self._rows: deque = deque()
        self._init_writer(WriteReport("trace", [self.stream], {"trace": "rows"}), flush_s)

    # -- the loop's side ----------------------------------------------------------------
    def write(self, row: str) -> None:
        """One whole CSV row, ending in a newline (ASCII: numbers and codes)."""
        if len(self._rows) < QUEUE_MAX:
            self._rows.append(row)
        else:
            self.stream.dropped += 1

    def counters(self) -> dict:
        return {"rows": self.stream.written, "lost": self.stream.lost, "write_failures": self.report.outages}

    # -- the writer thread --------------------------------------------------------------
    def _cycle(self, sync: bool) -> None:
        self.report.begin_cycle()
        q = self._rows
        rows = [q.popleft() for _ in range(len(q))]
        if rows:
            self.stream.write(rows, sync)        # the header first, in a file that has nothing yet
        else:
            self.stream.write_header()
        self.report.end_cycle()

    def _queued(self) -> str:
        return f"{len(self._rows)} rows"

    def _drop_queued(self) -> None:
        self.stream.dropped += len(self._rows)

    def _close_streams(self) -> None:
        self.stream.close()
