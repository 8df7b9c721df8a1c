"""The flight log: every tick, every event and the raw MAVLink traffic, on disk.

The loop only appends to in-memory queues (a reference to the tick's
record, or the bytes of a MAVLink frame); a writer thread encodes and
writes them, flushes at least every ``flush_s`` and rotates files by size.
After a SIGKILL the files are readable up to the last flush (the data is
in the kernel by then; an fsync every few seconds covers a power cut too).

Files in the log directory, per run (``<stem>`` = flight-YYYYmmdd-HHMMSS):

- ``<stem>.jsonl`` (then ``<stem>.1.jsonl``, ...): one JSON object per line,
  ``{"type": "tick", ...}`` with the tick's record, or ``{"type": "event", ...}``;
- ``<stem>.tlog`` (then ``<stem>.1.tlog``, ...): pymavlink's telemetry log
  format (8-byte big-endian microseconds since the epoch, then the frame),
  both directions, readable by ``mavlogdump.py``.
"""
from __future__ import annotations

import json
import logging
import math
import os
import struct
import threading
import time
from collections import deque
from pathlib import Path

from .transports import TickRecord, Transport

log = logging.getLogger("depth-bridge")

QUEUE_MAX = 200_000        # records held if the disk stalls (about 20 s at 10 kHz); beyond, counted as lost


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


class _RotatingFile:
    def __init__(self, directory: Path, stem: str, suffix: str, max_bytes: int, mode: str):
        self.dir, self.stem, self.suffix, self.max_bytes, self.mode = directory, stem, suffix, max_bytes, mode
        self.index = 0
        self.paths: list[Path] = []
        self._open()

    def _open(self) -> None:
        name = f"{self.stem}{'' if self.index == 0 else f'.{self.index}'}{self.suffix}"
        path = self.dir / name
        self.f = open(path, self.mode)
        self.paths.append(path)
        self.size = 0

    def write(self, data) -> None:
        if self.size and self.size + len(data) > self.max_bytes:
            self.f.close()
            self.index += 1
            self._open()
        self.f.write(data)
        self.size += len(data)

    def flush(self, sync: bool) -> None:
        self.f.flush()
        if sync:
            os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


class FlightLog(Transport):
    name = "flightlog"

    def __init__(self, directory: str | Path, max_bytes: int = 50_000_000, flush_s: float = 0.5,
                 fsync_s: float = 5.0):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.stem = time.strftime("flight-%Y%m%d-%H%M%S", time.gmtime())
        self.max_bytes, self.flush_s, self.fsync_s = max_bytes, flush_s, fsync_s
        self._records: deque = deque()
        self._frames: deque = deque()
        self.lost = 0
        self.queue_max = 0           # the most records + frames waiting at one drain (bounded: QUEUE_MAX each)
        self.written_records = 0
        self.written_frames = 0
        self._stop = threading.Event()
        self._jsonl = _RotatingFile(self.dir, self.stem, ".jsonl", max_bytes, "w")
        self._tlog = _RotatingFile(self.dir, self.stem, ".tlog", max_bytes, "wb")
        self._thread = threading.Thread(target=self._writer, name="flightlog", daemon=True)

    # -- the loop's side: append only ---------------------------------------------
    def start(self) -> None:
        self._thread.start()
        log.info("flight log: %s/%s.{jsonl,tlog}", self.dir, self.stem)

    def on_tick(self, rec: TickRecord) -> None:
        if len(self._records) < QUEUE_MAX:
            self._records.append(rec)
        else:
            self.lost += 1

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        if len(self._records) < QUEUE_MAX:
            self._records.append(("event", time.time(), kind, text, severity))
        else:
            self.lost += 1

    def frame(self, buf: bytes, unix_s: float | None = None) -> None:
        """A raw MAVLink frame, sent or received, stamped with its arrival (the kernel's receive
        time, as the tlog's convention has it) or, when sent or without a stamp, now."""
        if len(self._frames) < QUEUE_MAX:
            self._frames.append((time.time() if unix_s is None else unix_s, bytes(buf)))
        else:
            self.lost += 1

    def counters(self) -> dict:
        return {"records": self.written_records, "frames": self.written_frames, "lost": self.lost,
                "queue_max": self.queue_max,
                "files": [p.name for p in self._jsonl.paths + self._tlog.paths]}

    # -- the writer thread --------------------------------------------------------------
    def _drain(self) -> None:
        recs, frames = self._records, self._frames
        waiting = len(recs) + len(frames)
        if waiting > self.queue_max:
            self.queue_max = waiting
        parts = []
        while recs:
            r = recs.popleft()
            if isinstance(r, TickRecord):
                parts.append(json.dumps(tick_dict(r), separators=(",", ":")))
            else:
                _, t, kind, text, sev = r
                parts.append(json.dumps({"type": "event", "unix_time_s": t, "kind": kind, "text": text,
                                         "severity": sev}, separators=(",", ":")))
            self.written_records += 1
            if len(parts) >= 1000:
                self._jsonl.write("\n".join(parts) + "\n")
                parts = []
        if parts:
            self._jsonl.write("\n".join(parts) + "\n")
        while frames:
            t, buf = frames.popleft()
            usec = int(t * 1.0e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + buf)
            self.written_frames += 1

    def _writer(self) -> None:
        last_sync = time.monotonic()
        while not self._stop.wait(self.flush_s):
            try:
                self._drain()
                sync = time.monotonic() - last_sync >= self.fsync_s
                self._jsonl.flush(sync)
                self._tlog.flush(sync)
                if sync:
                    last_sync = time.monotonic()
            except OSError as e:          # a full disk must not stop the vehicle; it is logged
                log.error("flight log write failed: %s", e)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        try:
            self._drain()
            self._jsonl.flush(True)
            self._tlog.flush(True)
        finally:
            self._jsonl.close()
            self._tlog.close()
