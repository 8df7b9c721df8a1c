"""The simulated vehicle's output files: the true-state trace, the send log and the summary.

* ``--trace FILE``: ``VehicleTrace``, a CSV row of the plant's true state and the
  commands applied per physics step (per command tick in lockstep), with the columns
  of ``VEHICLE_TRACE_COLUMNS``.
* ``--send-log FILE``: ``SendLog``, a CSV row per depth message sent (its type in the
  last column) and per thruster command received, with the monotonic clock; the
  latency benchmark (bench/latency.py) joins it with the daemon's trace.
* ``--json FILE``: ``write_summary``, written whole through a temporary file.

An output that cannot be opened is an ``OutputError`` (the command exits 2); one
that fails while closing is logged, as the run itself went well.
"""
from __future__ import annotations

import csv
import json
import logging
import os
from pathlib import Path
from typing import Any

from bridge.common.errors import OutputError

log = logging.getLogger("depth-sim.vehicle")

VEHICLE_TRACE_COLUMNS = ("t_s", "depth_m", "heave_m_s", "tank_kg", "pwm_cmd", "ballast_cmd")


class VehicleTrace:
    """--trace: one row per physics step (per command tick in lockstep)."""

    def __init__(self, path: str):
        self.path = path
        try:
            self._file = open(path, "w", newline="")
        except OSError as e:
            raise OutputError(f"cannot write the trace {path}: {e.strerror or e}") from None
        self._csv = csv.writer(self._file)
        self._csv.writerow(VEHICLE_TRACE_COLUMNS)

    def row(self, t: float, state, pwm, ballast: int) -> None:
        """The plant's state (a PlantState) at t and the commands applied from t on."""
        self._csv.writerow((repr(t), repr(state.depth_m), repr(state.heave_m_s), repr(state.tank_kg), pwm,
                            ballast))

    def close(self) -> None:
        try:
            self._file.close()
        except OSError as e:
            log.error("cannot finish the trace %s: %s", self.path, e)


class SendLog:
    """--send-log: every depth message sent and every thruster command received.

    Rows: ``kind,n,stamp_ms,depth_m,peer,mono_s,message``; kind is depth or cmd, n counts
    each kind from 0, peer is 1 once a MAVLink peer has been heard (before that a UDP
    message goes nowhere; CAN frames always count as heard)."""

    HEADER = "kind,n,stamp_ms,depth_m,peer,mono_s,message\n"

    def __init__(self, path: str):
        self.path = path
        try:
            self._file = open(path, "w")
        except OSError as e:
            raise OutputError(f"cannot write the send log {path}: {e.strerror or e}") from None
        self._file.write(self.HEADER)
        self.n_depth = 0
        self.n_cmds = 0

    def depth(self, stamp_ms: int, depth_m: float, peer: bool, mono_s: float, message: str) -> None:
        """One depth message sent.  VFR_HUD is numbered but not written (it is not a depth
        source the daemon reads)."""
        if message != "VFR_HUD":
            self._file.write(f"depth,{self.n_depth},{stamp_ms},{depth_m!r},{int(peer)},{mono_s!r},{message}\n")
        self.n_depth += 1

    def command(self, peer: bool, mono_s: float) -> None:
        self._file.write(f"cmd,{self.n_cmds},,,{int(peer)},{mono_s!r},\n")
        self.n_cmds += 1

    def close(self) -> None:
        try:
            self._file.close()
        except OSError as e:
            log.error("cannot finish the send log %s: %s", self.path, e)


def check_summary_path(path: str) -> None:
    """Refuse a --json path whose directory does not exist, before the run rather than after."""
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise OutputError(f"cannot write the summary {path}: no directory {parent}")


def write_summary(path: str, summary: dict[str, Any]) -> None:
    """Write the summary JSON through a temporary file, so a reader never sees half of it."""
    try:
        tmp = Path(str(path) + ".tmp")
        tmp.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        os.replace(tmp, path)
    except OSError as e:
        log.error("cannot write the summary %s: %s", path, e)
