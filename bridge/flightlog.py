"""The flight log: every tick, every event and the raw MAVLink traffic, on disk.

The loop only appends to bounded in-memory queues (a reference to the
tick's record, or the bytes of a MAVLink frame); a writer thread encodes
and writes them at least every ``flush_s`` and rotates files by size.
After a SIGKILL the files are readable up to the last write (the data is
in the kernel by then; an fsync every few seconds covers a power cut too).

No disk error reaches the loop (see ``logfile.py``): each record and frame
is written whole or not at all, what cannot be written (a full disk, an
I/O error, a queue full because the disk stalls) is dropped and counted
per stream, the outage is reported once (``on_report``, delivered on the
loop thread in ``service``) and so is its end, with what was lost.  The
.jsonl and the .tlog are written independently, neither's backlog kept
through an outage, so both resume as soon as the disk takes writes.

Files in the log directory, per run (``<stem>`` = flight-YYYYmmdd-HHMMSS, or
``flight-YYYYmmdd-HHMMSS-1``, ``-2``, ... when that name is taken: files are
created exclusively and never replace one, whether another daemon started
in the same second or the wall clock stepped back):

- ``<stem>.jsonl`` (then ``<stem>.1.jsonl``, ...): one JSON object per line,
  ``{"type": "tick", ...}`` with the tick's record, or ``{"type": "event", ...}``;
- ``<stem>.tlog`` (then ``<stem>.1.tlog``, ...): pymavlink's telemetry log
  format (8-byte big-endian microseconds since the epoch, then the frame),
  both directions, readable by ``mavlogdump.py``.

A file is created when there is something to write into it (no empty files
from rotation or from an outage).
"""
from __future__ import annotations

import errno
import json
import logging
import math
import os
import struct
import time
from collections import deque
from pathlib import Path

from .logfile import NAME_TRIES, LogStream, QueuedLog, WriteReport, open_exclusive
from .transports import TickRecord

log = logging.getLogger("depth-bridge")

QUEUE_MAX = 200_000        # records (and, apart, frames) held if the disk stalls; beyond, dropped and counted


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def tick_dict(rec: TickRecord) -> dict:
    out = rec.out
    return {
        "type": "tick", "t_s": rec.t_s, "setpoint_m": rec.setpoint_m, "depth_m": _num(rec.depth_m),
        "u_c_n": None if out is None else out.u_c_n, "u1_kg_s": None if out is None else out.u1_kg_s,
        "u2_n": None if out is None else out.u2_n, "ballast_cmd": rec.ballast_cmd, "pwm_cmd": rec.pwm_cmd,
        "saturated": None if out is None else out.saturated, "failsafe": rec.failsafe,
        "sample_age_s": _num(rec.sample_age_s), "lateness_s": rec.lateness_s,
        "depth_rate_hz": _num(rec.depth_rate_hz), "autopilot": rec.autopilot,
    }


def _take(q: deque) -> list:
    """What the loop has queued so far (it keeps appending meanwhile: popleft is atomic)."""
    return [q.popleft() for _ in range(len(q))]


def _encode_record(r) -> str:
    if isinstance(r, TickRecord):
        return json.dumps(tick_dict(r), separators=(",", ":")) + "\n"
    _, t, kind, text, sev = r
    return json.dumps({"type": "event", "unix_time_s": t, "kind": kind, "text": text, "severity": sev},
                      separators=(",", ":")) + "\n"


def _encode_frame(item) -> bytes:
    t, buf = item
    return struct.pack(">Q", int(t * 1.0e6) & ~3) + buf


class FlightLog(QueuedLog):
    name = "flightlog"
    label = "flight log"

    def __init__(self, directory: str | Path, max_bytes: int = 50_000_000, flush_s: float = 0.5,
                 fsync_s: float = 5.0):
        self.dir = Path(directory)
        # Made through symlinks (a dangling one: its target, as daemon_config.dir_problem checks):
        # Path.mkdir would find the link itself in the way.
        Path(os.path.realpath(self.dir)).mkdir(parents=True, exist_ok=True)
        self.stem = time.strftime("flight-%Y%m%d-%H%M%S", time.gmtime())
        self._claimed = False
        self.max_bytes = max_bytes
        self._records: deque = deque()
        self._frames: deque = deque()
        self.queue_max = 0           # the most records + frames waiting at one drain (bounded: QUEUE_MAX each)
        self._jsonl = LogStream("jsonl", lambda i: open_exclusive(self.dir, self.stem, ".jsonl", i), max_bytes)
        self._tlog = LogStream("tlog", lambda i: open_exclusive(self.dir, self.stem, ".tlog", i), max_bytes)
        self._tlog_first = False     # which stream writes first, alternated: neither gets freed space first
        self._init_writer(WriteReport("flight log", [self._jsonl, self._tlog], {"jsonl": "records", "tlog": "frames"}),
                          flush_s, fsync_s)

    # -- the loop's side: append only ---------------------------------------------
    def on_tick(self, rec: TickRecord) -> None:
        if len(self._records) < QUEUE_MAX:
            self._records.append(rec)
        else:
            self._jsonl.dropped += 1

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        if len(self._records) < QUEUE_MAX:
            self._records.append(("event", time.time(), kind, text, severity))
        else:
            self._jsonl.dropped += 1

    def frame(self, buf: bytes, unix_s: float | None = None) -> None:
        """A raw MAVLink frame, sent or received, stamped with its arrival (the kernel's receive
        time, as the tlog's convention has it) or, when sent or without a stamp, now."""
        if len(self._frames) < QUEUE_MAX:
            self._frames.append((time.time() if unix_s is None else unix_s, bytes(buf)))
        else:
            self._tlog.dropped += 1

    @property
    def lost(self) -> int:
        return self._jsonl.lost + self._tlog.lost

    @property
    def written_records(self) -> int:
        return self._jsonl.written

    @property
    def written_frames(self) -> int:
        return self._tlog.written

    def counters(self) -> dict:
        return {"records": self._jsonl.written, "frames": self._tlog.written, "lost": self.lost,
                "lost_records": self._jsonl.lost, "lost_frames": self._tlog.lost,
                "write_failures": self.report.outages, "queue_max": self.queue_max,
                "files": [p.name for p in self._jsonl.paths + self._tlog.paths]}

    # -- the writer thread --------------------------------------------------------------
    def _claim(self) -> None:
        """The run's stem, taken by creating its first .jsonl exclusively, when the first record
        or frame is to be written (a run that writes nothing leaves no file).  A stem in use (another daemon started in the same second, a clock stepped
        back) moves on to <stem>-1, -2, ...: one run's .jsonl and .tlog keep the same stem."""
        base = self.stem
        for k in range(NAME_TRIES):
            stem = base if k == 0 else f"{base}-{k}"
            if (self.dir / f"{stem}.tlog").exists():
                continue
            path = self.dir / f"{stem}.jsonl"
            try:
                f = open(path, "xb", buffering=0)
            except FileExistsError:
                continue
            self.stem, self._claimed = stem, True
            self._jsonl.f, self._jsonl.size = f, 0
            self._jsonl.paths.append(path)
            log.info("flight log: %s/%s.{jsonl,tlog}", self.dir, stem)
            return
        raise OSError(errno.EEXIST, f"no free flight log name for {base} after {NAME_TRIES} tries")

    def _cycle(self, sync: bool) -> None:
        """One drain of both queues: each stream writes what it has, or drops and counts it."""
        rep = self.report
        rep.begin_cycle()
        recs, frames = _take(self._records), _take(self._frames)
        waiting = len(recs) + len(frames)
        if waiting > self.queue_max:
            self.queue_max = waiting
        claim_err = None
        if not self._claimed and waiting:
            try:
                self._claim()
            except OSError as e:
                claim_err = e
        jobs = [(self._jsonl, recs, _encode_record), (self._tlog, frames, _encode_frame)]
        if self._tlog_first:
            jobs.reverse()
        self._tlog_first = not self._tlog_first
        for stream, items, encode in jobs:
            if claim_err is not None:        # no file to write in: what is queued is lost
                if items:
                    stream.fail(claim_err, len(items))
                continue
            stream.write([encode(x) for x in items], sync)
        rep.end_cycle()

    def _queued(self) -> str:
        return f"{len(self._records)} records and {len(self._frames)} frames"

    def _drop_queued(self) -> None:
        self._jsonl.dropped += len(self._records)
        self._tlog.dropped += len(self._frames)

    def _close_streams(self) -> None:
        self._jsonl.close()
        self._tlog.close()
