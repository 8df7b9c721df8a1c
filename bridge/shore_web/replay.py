"""A recorded run (``depth-watch --record FILE``) played into the shore page at a chosen speed.

JSON lines (every item: telemetry, events, liveliness) or CSV (telemetry
only), as ``bridge.watch.Recorder`` writes them.  Items are played at their
recorded arrival times (``rx_wall_s``) divided by ``speed``; the records
themselves are unchanged, so the charts show the run's own mission time.
The replay starts when the first page opens; a page opened later gets the
recent past (``Fleet.snapshot``), then the rest as it plays.
"""
from __future__ import annotations

import asyncio
import csv
import json
import math
import time
from pathlib import Path

from ..common.errors import OptionError
from ..watch import CSV_FIELDS

_CSV_INTS = ("seq", "ballast_cmd", "pwm_cmd")
_CSV_BOOLS = ("saturated", "in_control")


def _csv_value(k: str, text: str):
    if text in ("", "nan", "None"):
        return None
    if k == "failsafe" or k == "vehicle":
        return text
    try:
        x = float(text)
    except ValueError:
        return text
    if k in _CSV_BOOLS:
        return bool(x)
    if k in _CSV_INTS and math.isfinite(x):
        return int(x)
    return x if math.isfinite(x) else None


def load_items(path: str | Path, vehicle: str = "*") -> list[tuple[float, str, str, object]]:
    """(rx_wall_s, kind, key, record) of a recording, in file order; raises OptionError naming the
    file and line of what cannot be read."""
    path = Path(path)
    items = []
    try:
        f = path.open(newline="")
    except OSError as e:
        raise OptionError(f"--replay {path}: {e.strerror or e}") from None
    with f:
        if path.suffix == ".csv":
            rows = csv.DictReader(f)
            missing = [k for k in ("rx_wall_s", "vehicle", "seq", "t_s") if k not in (rows.fieldnames or ())]
            if missing:
                raise OptionError(f"--replay {path}: not a depth-watch CSV recording: no column "
                                  f"{', '.join(missing)} (expected {', '.join(CSV_FIELDS)})")
            for n, row in enumerate(rows, 2):
                rec = {k: _csv_value(k, v) for k, v in row.items() if k != "rx_wall_s"}
                try:
                    rx = float(row["rx_wall_s"])
                except (TypeError, ValueError):
                    raise OptionError(f"--replay {path}: line {n}: rx_wall_s = {row['rx_wall_s']!r} "
                                      f"is not a number") from None
                items.append((rx, "telemetry", f"auv/{row['vehicle']}/depth/telemetry", rec))
        else:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    item = json.loads(line)
                    rx, kind, key = float(item["rx_wall_s"]), item["kind"], str(item["key"])
                except (ValueError, KeyError, TypeError) as e:
                    raise OptionError(f"--replay {path}: line {n}: not a depth-watch record line "
                                      f"({type(e).__name__}: {e})") from None
                if kind not in ("telemetry", "event", "alive", "gone"):
                    continue
                items.append((rx, kind, key, item.get("record")))
    if vehicle != "*":
        items = [i for i in items if i[2].split("/")[1:2] == [vehicle]]
    if not items:
        raise OptionError(f"--replay {path}: no record to replay" + (f" of vehicle {vehicle}" if vehicle != "*" else ""))
    return items


class ReplaySource:
    mode = "replay"

    def __init__(self, path: str, speed: float | None, vehicle: str = "*"):
        self.path = path
        self.speed = 1.0 if speed is None else speed
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise OptionError(f"--speed {speed}: must be a positive number")
        self.items = load_items(path, vehicle)
        self.task: asyncio.Task | None = None
        self.played = 0

    def describe(self) -> str:
        return f"replay of {Path(self.path).name} at {self.speed:g}x"

    async def start(self, server) -> None:
        self.server = server

    def page_opened(self) -> None:
        """The replay starts when the first page opens, so the operator sees it from its beginning."""
        if self.task is None:
            self.task = asyncio.create_task(self._play(self.server))

    async def _play(self, server) -> None:
        t0_rec = self.items[0][0]
        t0 = time.monotonic()
        for rx, kind, key, rec in self.items:
            due = t0 + (rx - t0_rec) / self.speed
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            server.ingest(kind, key, rec, time.time())
            self.played += 1
        server.broadcast({"type": "replay_end", "played": self.played})
        server.replay_done = True

    def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()

    def status(self, vehicle: str):
        return [], [{"reason": "a replay has no vehicle to ask"}]

    def command(self, vehicle: str, name: str, payload: str):
        return [], [{"reason": "a replay has no vehicle to command"}], None
