"""The simulated vehicle's depth sensor, its injected faults, and the link that carries its depth messages.

* ``FaultSchedule``: the ``--fault KIND:START:END`` windows, in simulated seconds.
  depth-dropout (no depth message goes out), heartbeat-loss (no HEARTBEAT, no CAN
  status), depth-nan (a NaN pressure), depth-stuck (the reading at the window's
  start, held).  In lockstep the windows count from the first command tick, and no
  fault is active before it.
* ``DepthSensor``: samples the plant's true depth with the [sitl] noise_m and
  resolution_m, applies the sensor faults, and holds each reading delay_s before it
  reaches the autopilot.
* ``DepthLink``: the link between the autopilot and the companion computer, as
  far as depth messages go: [sitl] depth_loss, depth_jitter_s (so reordering) and
  depth_duplicate.  It has a random generator of its own, so that impairing the link
  does not change the sensor's noise sequence.

Nothing here does I/O; the vehicle (sim/vehicle.py) puts the results on the link.
"""
from __future__ import annotations

import collections
import heapq
import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("depth-sim.vehicle")

FAULT_KINDS = ("depth-dropout", "heartbeat-loss", "depth-nan", "depth-stuck")


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    end_s: float

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def __str__(self) -> str:
        return f"{self.kind}:{self.start_s:g}:{self.end_s:g}"


class FaultSchedule:
    """The fault windows in force.  ``started``: whether fault time runs (lockstep: from
    the first command tick on; free-running: from the start)."""

    def __init__(self, faults: tuple[Fault, ...], started: bool = True):
        self.faults = tuple(faults)
        self.started = started
        self._stuck: dict[int, tuple[float, float]] = {}

    def active(self, kind: str, t: float) -> bool:
        if not self.faults or not self.started:
            return False
        return any(f.kind == kind and f.active(t) for f in self.faults)

    def apply_to_sensor(self, t: float, depth: float, heave: float) -> tuple[float, float, bool]:
        """depth-stuck: the sample measured at the window's start, held; depth-nan: NaN pressure.
        Returns (depth, heave, nan)."""
        nan = False
        if self.faults and self.started:
            for i, f in enumerate(self.faults):
                if f.kind == "depth-stuck":
                    if f.active(t):
                        if i not in self._stuck:
                            self._stuck[i] = (depth, heave)
                            log.info("fault %s: depth stuck at %.3f m", f, depth)
                        depth, heave = self._stuck[i]
                    elif i in self._stuck and t >= f.end_s:
                        del self._stuck[i]
                        log.info("fault %s over", f)
                elif f.kind == "depth-nan" and f.active(t):
                    nan = True
        return depth, heave, nan


class DepthSensor:
    """The depth sensor: noise, resolution, the sensor faults and the delay before a reading
    reaches the autopilot.  Readings in the delay line are (t_deliver, depth, heave, nan)."""

    def __init__(self, noise_m: float, resolution_m: float, delay_s: float, seed: int, faults: FaultSchedule):
        self.noise_m, self.resolution_m, self.delay_s = noise_m, resolution_m, delay_s
        self.faults = faults
        self.rng = np.random.default_rng(seed)
        self.pending: collections.deque = collections.deque()

    def sample(self, ts: float, depth: float, heave: float) -> None:
        """Measure the true depth and heave at ts and queue the reading for ts + delay."""
        if self.noise_m > 0:
            depth += float(self.rng.normal(0.0, self.noise_m))
        if self.resolution_m > 0:
            depth = round(depth / self.resolution_m) * self.resolution_m
        depth, heave, nan = self.faults.apply_to_sensor(ts, depth, heave)
        self.pending.append((ts + self.delay_s, depth, heave, nan))

    def next_delivery_s(self) -> float:
        """When the oldest pending reading reaches the autopilot (inf: none pending)."""
        return self.pending[0][0] if self.pending else math.inf

    def pop(self) -> tuple[float, float, float, bool]:
        return self.pending.popleft()


class DepthLink:
    """Loss, jitter and duplication of the depth messages on their way to the companion.

    ``admit`` decides the fate of one batch of depth messages stamped t: lost (0 copies
    go out), one or two copies out at once, or (with jitter) the copies held in flight
    until ``pop`` hands them back at their arrival time.  ``counts``: depth_samples_lost,
    depth_samples_duplicated.
    """

    def __init__(self, loss: float, jitter_s: float, duplicate: float, seed: int):
        self.loss, self.jitter_s, self.duplicate = loss, jitter_s, duplicate
        self.rng = np.random.default_rng([seed, 1])
        self.counts: collections.Counter = collections.Counter()
        self._in_flight: list = []       # heap of (t_arrive, seq, key, t_stamp, msgs, depth)
        self._seq = 0

    @property
    def impaired(self) -> bool:
        return bool(self.loss or self.jitter_s or self.duplicate)

    def admit(self, key: str, t: float, msgs: list, depth: float) -> int:
        """How many copies of these messages go out now; the rest (with jitter) are in flight."""
        rng = self.rng
        if self.loss and rng.random() < self.loss:
            self.counts["depth_samples_lost"] += 1
            return 0
        copies = 1
        if self.duplicate and rng.random() < self.duplicate:
            copies = 2
            self.counts["depth_samples_duplicated"] += 1
        if not self.jitter_s:
            return copies
        for _ in range(copies):
            heapq.heappush(self._in_flight, (t + float(rng.uniform(0.0, self.jitter_s)), self._seq,
                                             key, t, msgs, depth))
            self._seq += 1
        return 0

    def next_arrival_s(self) -> float:
        """When the next message in flight arrives (inf: none in flight)."""
        return self._in_flight[0][0] if self._in_flight else math.inf

    def pop(self) -> tuple[str, float, list, float]:
        """The message in flight that arrives next: (key, t_stamp, msgs, depth)."""
        _, _, key, t_stamp, msgs, depth = heapq.heappop(self._in_flight)
        return key, t_stamp, msgs, depth
