"""What the shore page shows of the fleet, whatever the records come from (Zenoh or a replay).

Each method takes one received item and returns the message the browsers
are sent for it; ``snapshot`` is what a page that opens late is sent
first, so its charts start with the recent past.  Nothing here does I/O.
"""
from __future__ import annotations

import collections
import math

HISTORY_POINTS = 600            # telemetry points per vehicle kept for a page that opens late (60 s at 10 Hz)
EVENTS_KEPT = 50                # recent events per vehicle
# The fields of a telemetry record the page charts and shows (docs/shore.md, "Telemetry record").
PAGE_FIELDS = ("seq", "t_s", "wall_time_s", "depth_m", "setpoint_m", "error_m", "u1_kg_s", "u2_n",
               "ballast_cmd", "pwm_cmd", "in_control", "failsafe", "autopilot")


def _finite_or_none(x):
    """JSON has no NaN or infinity (a record may still carry them: 1e999 parses as inf): None."""
    return None if isinstance(x, float) and not math.isfinite(x) else x


def page_record(record: dict) -> dict:
    """The fields the page uses; a non-finite number is None."""
    return {k: _finite_or_none(record.get(k)) for k in PAGE_FIELDS}


class VehicleView:
    def __init__(self, name: str):
        self.name = name
        self.alive: bool | None = None
        self.history: collections.deque = collections.deque(maxlen=HISTORY_POINTS)
        self.events: collections.deque = collections.deque(maxlen=EVENTS_KEPT)
        self.last_seq: int | None = None
        self.received = 0
        self.lost = 0
        self.runs = 1

    def summary(self) -> dict:
        return {"vehicle": self.name, "alive": self.alive, "received": self.received, "lost": self.lost,
                "run": self.runs}


class Fleet:
    def __init__(self):
        self.vehicles: dict[str, VehicleView] = {}
        self.unparsed = 0

    def _veh(self, name: str) -> VehicleView:
        v = self.vehicles.get(name)
        if v is None:
            v = self.vehicles[name] = VehicleView(name)
        return v

    def telemetry(self, name: str, record, rx_wall_s: float) -> dict | None:
        if not isinstance(record, dict):
            self.unparsed += 1
            return None
        v = self._veh(name)
        appeared = v.alive is None
        if appeared:
            v.alive = True                          # telemetry before (or without) its liveliness token
        rec = page_record(record)
        seq = rec["seq"]
        new_run = False
        if isinstance(seq, int) and not isinstance(seq, bool):
            if v.last_seq is not None and seq <= v.last_seq:
                new_run = True                      # the daemon restarted: it numbers its records from 1 again
                v.runs += 1
                v.history.clear()
            elif v.last_seq is not None and seq > v.last_seq + 1:
                v.lost += seq - v.last_seq - 1
            v.last_seq = seq
        v.received += 1
        v.history.append(rec)
        return {"type": "telemetry", "vehicle": name, "record": rec, "rx_wall_s": rx_wall_s,
                "new_run": new_run, "lost": v.lost, "appeared": appeared}

    def event(self, name: str, record, rx_wall_s: float) -> dict | None:
        if not isinstance(record, dict):
            self.unparsed += 1
            return None
        v = self._veh(name)
        ev = {k: _finite_or_none(record.get(k)) for k in ("seq", "t_s", "wall_time_s", "event", "severity", "text")}
        v.events.append(ev)
        return {"type": "event", "vehicle": name, "record": ev, "rx_wall_s": rx_wall_s}

    def alive(self, name: str, alive: bool, rx_wall_s: float) -> dict:
        v = self._veh(name)
        v.alive = alive
        return {"type": "alive", "vehicle": name, "alive": alive, "rx_wall_s": rx_wall_s}

    def snapshot(self) -> list[dict]:
        return [{**v.summary(), "history": list(v.history), "events": list(v.events)}
                for v in sorted(self.vehicles.values(), key=lambda v: v.name)]
