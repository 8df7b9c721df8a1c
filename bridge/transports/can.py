"""The daemon on a CAN bus: depth source and/or actuator sink, with its heartbeat.

Depth source when [depth] source = "CAN"; actuator sink when [outputs]
actuators = "can"; either, or both, beside MAVLink.  The frames are the
DBC's, mapped by the [can] section (bridge/common/dbc.py), so the simulated
vehicle and the daemon encode both ends with the same code.

Threads: python-can's socketcand client has no fileno, so a receive thread
(bridge.common.can_bus.CanLink) stamps each frame on arrival into a bounded deque
and ``service()``, in the loop thread at the start of every tick, checks
them and offers the depth samples to the validator.  Sends go through a
send thread, so a stuck bus never holds a tick.  Every received frame is
checked (known ID, DLC, decoding, DBC ranges, alive counter); a bad one is
counted by reason, logged at once and then at most every 10 s per kind, and
never reaches the controller.

A second sender on the depth frame's ID (its counters interleave with the
vehicle's: repeats and steps back) puts that ID in conflict (RxChecker): the
depth sample in hand is dropped, so the depth failsafe acts at once, every
depth frame is refused until the counters run clean again, and a critical
``can_two_senders`` event goes to the log, the GCS and shore.

When the bus fails (hub gone, send or receive error, bus-off) the link
rebuilds it with backoff in its receive thread; meanwhile depth samples and
vehicle status stop, so the daemon's failsafes act as for any silent source,
and clear once fresh valid frames arrive.
"""
from __future__ import annotations

import logging
import math
from typing import Callable

from ..common.can_bus import CanLink, bus_config, describe_bus
from ..common.counters import Counters
from ..common.dbc import FAILSAFE_CODES, STATE_CODES, CanMap, Encoder, RxChecker, clamp_to_signal
from ..common.errors import BadFrame, CanBusError
from ..common.ratelog import RateLimitedLog
from ..depth import DepthValidator
from . import ActuatorSink, TickRecord, Transport

log = logging.getLogger("depth-bridge")

DRAIN_MAX = 2048         # frames handled per tick, so a flood cannot hold a tick


def can_map_of(cfg) -> CanMap:
    m = getattr(cfg, "can_map", None)
    if m is not None:
        return m
    from ..daemon_config import check_can
    return check_can(cfg.raw, str(cfg.path))


class CanTransport(Transport, ActuatorSink):
    name = "can"

    @classmethod
    def build(cls, cfg, daemon) -> "CanTransport":
        return cls(cfg, daemon.validator, daemon.clock.now, daemon.event)

    def __init__(self, cfg, validator: DepthValidator, stamp,
                 events: Callable[[str, str, str], None] | None = None):
        c = cfg["can"]
        self.events = events or (lambda kind, text, severity: None)
        self.cfg = cfg
        self.map = can_map_of(cfg)
        self.validator = validator
        self.stamp = stamp
        self.depth_on = cfg["depth"]["source"] == "CAN"
        self.sink_on = cfg["outputs"]["actuators"] == "can"
        d = cfg["depth"]
        self._phys = (d["surface_pressure_hpa"], d["water_density_kg_m3"], d["g_m_s2"])
        rx = ("status",) + (("depth",) if self.depth_on else ())
        tx = ("heartbeat",) + (("ballast", "thruster") if self.sink_on else ())
        self.checker = RxChecker(self.map, rx, tx, c["counter_resync_s"])
        self.encoder = Encoder()
        self._depth = self.map.get("depth") if self.depth_on else None
        self._status = self.map.get("status")
        self._ballast = self.map.get("ballast") if self.sink_on else None
        self._thruster = self.map.get("thruster") if self.sink_on else None
        self._heartbeat = self.map.get("heartbeat")
        self.hb_period_s = c["heartbeat_period_s"]
        self._hb_next = -math.inf
        self._state = "boot"
        self._counters = Counters()
        self._warn = RateLimitedLog(log)
        self._conflicts: frozenset[str] = frozenset()
        self.last_status: dict | None = None
        self._last_rec: TickRecord | None = None
        self.link = CanLink(bus_config(c), stamp=stamp, name="can", rx_maxlen=c["rx_queue"],
                            open_timeout_s=c["open_timeout_s"], reconnect_min_s=c["reconnect_min_s"],
                            reconnect_max_s=c["reconnect_max_s"], logger=log)
        try:
            self.link.open(wait_s=c["open_timeout_s"])    # CanBusError (exit 3) if it cannot
        except CanBusError as e:
            from ..daemon_config import named_can_error
            raise named_can_error(str(getattr(cfg, "path", "the config")), c, e) from None
        roles = [r for r, on in (("depth", self.depth_on), ("commands", self.sink_on)) if on]
        log.info("CAN: %s, %s from %s (%s)", describe_bus(self.link.kw), " and ".join(roles),
                 self.map.dbc_path.name, ", ".join(s.describe() for s in self.map.frames.values()))

    # -- bad input: counted, logged at a bounded rate ---------------------------------
    def _bad(self, kind: str, detail: str) -> None:
        self._counters.inc("bad_" + kind)
        self._warn.warning("bad:" + kind, "CAN: ignored frame (%s): %s", kind, detail)

    def _conflicts_changed(self) -> None:
        now, before = frozenset(self.checker.conflicts), self._conflicts
        self._conflicts = now
        for role in sorted(now - before):
            spec = self.map.get(role)
            text = (f"CAN: two senders on {spec.name} (0x{spec.frame_id:X}): its counters interleave; "
                    f"every {spec.name} frame refused until they run clean")
            log.critical("%s", text)
            if role == "depth":
                self.validator.distrust()
            self.events("can_two_senders", text, "critical")
        for role in sorted(before - now):
            spec = self.map.get(role)
            text = f"CAN: one sender on {spec.name} again; its frames are taken"
            log.warning("%s", text)
            self.events("can_two_senders_cleared", text, "notice")

    # -- Transport ----------------------------------------------------------------------
    def start(self) -> None:
        self.link.start()

    def service(self, t_s: float) -> None:
        for t_arr, msg in self.link.drain(DRAIN_MAX):
            try:
                role, values, lost = self.checker.check(msg, t_arr)
            except BadFrame as e:
                if e.reason == "counter_repeat" and e.role == "depth":
                    self.validator.duplicate = True
                self._bad(e.reason, e.detail)
                continue
            except Exception as e:              # a bug here must not take the loop down
                self._bad("handler_error", repr(e))
                continue
            if lost:
                self._counters.inc(f"lost_{role}", lost)
            if role == "depth":
                self._on_depth(t_arr, values)
            elif role == "status":
                self._counters.inc("rx_status")
                if self.vehicle_heard_t is None:
                    log.info("CAN: vehicle status heard (%s)", self._status.describe())
                self.vehicle_heard_t = t_arr
                self.last_status = values
            else:
                self._counters.inc("rx_other")
        if self.checker.conflicts != self._conflicts:
            self._conflicts_changed()

    def _on_depth(self, t: float, values: dict) -> None:
        spec = self._depth
        self._counters.inc("rx_depth")
        st = spec.signals.get("status")
        if st is not None and int(values[st.name]) != self.map.depth_status_ok:
            self._bad("sensor_status", f"{spec.name}.{st.name} = {int(values[st.name])} "
                                       f"(good: {self.map.depth_status_ok})")
            return
        z = self.map.depth_from_value(values[spec.signals["value"].name], *self._phys)
        reason = self.validator.offer(t, z)
        if reason is not None:
            self._warn.warning("rejected:" + reason, "depth sample rejected (%s): %r m from CAN %s",
                               reason, z, spec.name)

    def on_tick(self, rec: TickRecord) -> None:
        if rec.failsafe is not None:
            self._state = "failsafe"
        elif rec.depth_m is not None:
            self._state = "active"
        if self._heartbeat is not None and rec.t_s >= self._hb_next:
            self._send_heartbeat(rec.failsafe, rec.setpoint_m)
            self._hb_next = rec.t_s + self.hb_period_s if self.hb_period_s > 0 else -math.inf
        self._last_rec = rec

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        if kind == "start":
            self._send_heartbeat(None, None)
        elif kind == "stop":
            self._state = "stopped"
            rec = self._last_rec
            self._send_heartbeat(rec.failsafe if rec else None, rec.setpoint_m if rec else None)

    def _send_heartbeat(self, failsafe, setpoint_m) -> None:
        spec = self._heartbeat
        if spec is None:
            return
        vals = {}
        if "state" in spec.signals:
            vals[spec.signals["state"].name] = STATE_CODES[self._state]
        if "failsafe" in spec.signals:
            vals[spec.signals["failsafe"].name] = FAILSAFE_CODES.get(failsafe, 0)
        sp = spec.signals.get("setpoint")
        if sp is not None:
            vals[sp.name] = clamp_to_signal(sp, setpoint_m if setpoint_m is not None and math.isfinite(setpoint_m)
                                            else 0.0)
        self._send(spec, vals)

    def _send(self, spec, values) -> None:
        try:
            msg = self.encoder.message(spec, values)
        except Exception as e:                  # cantools EncodeError: a value the DBC cannot carry
            self._counters.inc("encode_errors")
            self._warn.log(logging.ERROR, "encode:" + spec.name, "CAN: cannot encode %s %r: %s",
                           spec.name, values, e)
            return
        self.link.send(msg)

    # -- ActuatorSink ------------------------------------------------------------------------
    def send_commands(self, ballast_cmd: int, pwm_cmd: int, t_s: float, force: bool = False) -> None:
        if not self.sink_on:
            return
        b = self._ballast
        self._send(b, {b.signals["ballast"].name: int(ballast_cmd)})
        th = self._thruster
        self._send(th, {s.name: sign * int(pwm_cmd) for s, sign in zip(th.signals["jets"], self.map.thruster_signs)})

    def counters(self) -> dict:
        out = dict(self._counters)
        out.update(self.link.counters)
        # Once closed: whether the bus was up when the daemon stopped.
        up = getattr(self, "_up_at_close", None)
        out["connected"] = self.link.connected.is_set() if up is None else up
        return out

    def close(self) -> None:
        self._up_at_close = self.link.connected.is_set()
        self.link.close()
