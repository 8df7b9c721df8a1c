"""The simulated vehicle on CAN: depth and status frames out, ballast and thruster commands in.

``VehicleCan`` speaks the daemon's codec (bridge.common.dbc) and mapping (a [can]
section, the daemon's own file will do) over a python-can bus, optionally hosting
the socketcand hub (sim/can_hub.py) in the same process.  It talks to the vehicle
it is part of through ``CanHost`` only: a frame arrived (``wake``), a ballast
command (``set_ballast``), a thruster command (``log_command``); what it sends is
passed in by the vehicle (``send_depth``, ``send_status``), and the vehicle asks it
for the thrust it commands (``thrust_pwm``) and whether that has timed out
(``check_timeout``).
"""
from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass
from typing import Protocol

from bridge.common.errors import ConfigError, EndpointError

log = logging.getLogger("depth-sim.vehicle")

CAN_ROLES = ("depth", "commands")


class CanHost(Protocol):
    """What the CAN side needs from the vehicle."""

    def wake(self) -> None:
        """A frame arrived (called from the CAN link's thread): wake the vehicle's loop."""

    def set_ballast(self, source: str, cmd: int, what: str) -> None:
        """A ballast command (-1, 0, +1) from ``source``; ``what`` names it for the log."""

    def log_command(self) -> None:
        """A thruster command arrived (for the send log's latency figures)."""


@dataclass
class CanOptions:
    roles: frozenset = frozenset()          # subset of CAN_ROLES; empty: host the hub only
    hub_port: int | None = None             # host the socketcand hub on 127.0.0.1:PORT in this process
    connect: tuple[str, int] | None = None  # socketcand server to join (default: own hub, or [can] host/port)
    config_path: str | None = None          # TOML file with a [can] section (the daemon's file will do)
    channel: str | None = None
    thrust: str = "mean"                    # the plant's thrust: mean of the jets, or one jet's signal name


class VehicleCan:
    """The vehicle on CAN, with the daemon's codec (bridge.common.dbc) and mapping ([can] section).

    Sends the depth frame (with the sensor's samples, faults included; a NaN
    sample goes out with a FAULT status) and the vehicle status (at the sensor
    rate; suppressed with the heartbeat-loss fault).  Honours ballast and
    thruster command frames that pass every check (ID, DLC, ranges, alive
    counter).  The thruster commands are a thruster controller of their own,
    not the autopilot: they are not gated by arming or the flight mode, and
    while fresh they drive the plant instead of the autopilot's output; they
    are neutralised after [sitl] override_timeout_s without one.  The plant's
    1-DoF thrust is the mean of the jets (or one jet's).  Optionally hosts the
    socketcand hub.

    ``water``: (surface pressure hPa, water density kg/m3, g m/s2), to write the
    depth as the DBC's pressure.
    """

    def __init__(self, host: CanHost, opt: CanOptions, water: tuple[float, float, float]):
        from bridge.common.can_bus import bus_config
        from bridge.common.config import load_toml, validate
        from bridge.common.dbc import CAN, CanMap, Encoder, RxChecker
        self.host, self.opt = host, opt
        self.surface_hpa, self.rho_kg_m3, self.g_m_s2 = water
        src = opt.config_path or "[can] defaults"
        doc = load_toml(opt.config_path) if opt.config_path else {}
        c = validate({"can": doc.get("can", {})}, (CAN,), str(src))["can"]
        if opt.channel:
            c["channel"] = opt.channel
        if opt.connect or opt.hub_port is not None:
            host, port = opt.connect or ("127.0.0.1", opt.hub_port)
            c.update(interface="socketcand", host=host, port=port)
        self.cfg = c
        self.map = CanMap.from_config(c, f"{src}: [can] ", opt.config_path)
        self.depth_on = "depth" in opt.roles
        self.commands_on = "commands" in opt.roles
        rx = ("heartbeat",) + (("ballast", "thruster") if self.commands_on else ())
        tx = ("status",) + (("depth",) if self.depth_on else ())
        for role in rx + tx:
            if self.map.get(role) is None and role != "heartbeat":
                raise ConfigError(f"{src}: [can] {role}_frame is empty, but the vehicle needs it")
        self.checker = RxChecker(self.map, rx, tx, c["counter_resync_s"])
        self.encoder = Encoder()
        jets = self.map.get("thruster").signals["jets"] if self.map.get("thruster") else []
        names = [j.name for j in jets]
        if opt.thrust != "mean" and opt.thrust not in names:
            raise ConfigError(f"--can-thrust {opt.thrust!r}: expected mean or one of {', '.join(names)}")
        self.jets_applied = [0] * len(jets)
        self.thr_active = False          # a thruster command within the timeout drives the plant
        self.thr_t = 0.0                 # simulated time of the last one
        self.pwm = 0                     # the plant's thrust from it, percent, positive down
        self.timeouts = 0
        self.bus_kw = bus_config(c)
        self.hub = None
        self.link = None
        self.counts = collections.Counter()
        self._logged: set[str] = set()
        self.daemon_heartbeat: dict | None = None

    def open(self) -> None:
        from bridge.common.can_bus import CanLink
        from .can_hub import CanHub
        if self.opt.hub_port is not None:
            try:
                self.hub = CanHub("127.0.0.1", self.opt.hub_port).start()
            except OSError as e:
                raise EndpointError(f"CAN hub cannot listen on 127.0.0.1:{self.opt.hub_port}: "
                                    f"{e.strerror or e}") from None
        if not self.opt.roles:
            return
        c = self.cfg
        self.link = CanLink(self.bus_kw, name="vehicle-can", rx_maxlen=c["rx_queue"],
                            open_timeout_s=c["open_timeout_s"], reconnect_min_s=c["reconnect_min_s"],
                            reconnect_max_s=c["reconnect_max_s"], on_rx=self.host.wake, logger=log)
        try:
            self.link.open(wait_s=c["open_timeout_s"])
        except BaseException:
            if self.hub is not None:
                self.hub.stop()
            raise
        self.link.start()
        log.info("CAN: %s on %s (%s)", " and ".join(sorted(self.opt.roles)), self.link.desc,
                 self.map.dbc_path.name)

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        if self.hub is not None:
            self.hub.stop()

    def _once(self, key: str, fmt: str, *args) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.warning(fmt, *args)

    # -- sending ---------------------------------------------------------------------------
    def _send(self, role: str, values: dict) -> None:
        if self.link is None:
            return
        spec = self.map.get(role)
        try:
            msg = self.encoder.message(spec, values)
        except Exception as e:
            self.counts["encode_errors"] += 1
            self._once("enc:" + role, "CAN: cannot encode %s %r: %s (counted)", spec.name, values, e)
            return
        self.link.send(msg)
        self.counts[role + "_sent"] += 1

    def send_depth(self, depth: float, nan: bool) -> None:
        from bridge.common.dbc import clamp_to_signal
        spec = self.map.get("depth")
        sig = spec.signals["value"]
        vals = {}
        st = spec.signals.get("status")
        if nan or not math.isfinite(depth):
            v = clamp_to_signal(sig, 0.0)
            if st is not None:            # a bad sample: the status the DBC calls FAULT (else any not-OK one)
                bad = [k for k, n in (st.choices or {}).items() if "FAULT" in str(n).upper()]
                vals[st.name] = bad[0] if bad else self.map.depth_status_ok + 1
        else:
            v = clamp_to_signal(sig, self.map.value_from_depth(depth, self.surface_hpa, self.rho_kg_m3,
                                                                self.g_m_s2))
            if st is not None:
                vals[st.name] = self.map.depth_status_ok
        vals[sig.name] = v
        self._send("depth", vals)

    def send_status(self, tank_kg: float, ballast_cmd: int, autopilot_pwm: float) -> None:
        """The vehicle status frame: the tank (kg), the ballast command in force, the jets
        (``autopilot_pwm``, percent down, is what the autopilot drives while CAN does not)."""
        from bridge.common.dbc import clamp_to_signal
        spec = self.map.get("status")
        if spec is None or self.link is None:
            return
        vals = {}
        if "tank" in spec.signals:
            vals[spec.signals["tank"].name] = clamp_to_signal(spec.signals["tank"], tank_kg)
        if "ballast" in spec.signals:
            vals[spec.signals["ballast"].name] = ballast_cmd
        jets = spec.signals.get("jets", [])
        # the jets as CAN commanded them, else what the autopilot drives (0 disarmed)
        applied = self.jets_applied if self.thr_active else [autopilot_pwm] * len(jets)
        for sig, v in zip(jets, applied):
            vals[sig.name] = clamp_to_signal(sig, round(v))
        if "timed_out" in spec.signals:
            vals[spec.signals["timed_out"].name] = int(not self.thr_active and self.timeouts > 0)
        self._send("status", vals)

    # -- receiving -------------------------------------------------------------------------
    def drain(self, now: float) -> None:
        from bridge.common.errors import BadFrame
        if self.link is None:
            return
        for _t, msg in self.link.drain(2048):
            try:
                role, values, lost = self.checker.check(msg, now)
            except BadFrame as e:
                self.counts["bad_" + e.reason] += 1
                self._once("bad:" + e.reason, "CAN: ignored frame (%s): %s (further ones counted)", e.reason, e.detail)
                continue
            if lost:
                self.counts[f"lost_{role}"] += lost
            if role == "ballast":
                self._on_ballast(values)
            elif role == "thruster":
                self._on_thruster(values, now)
            elif role == "heartbeat":
                if self.daemon_heartbeat is None:
                    log.info("CAN: daemon heartbeat heard")
                self.daemon_heartbeat = values
                self.counts["heartbeats_received"] += 1
            else:
                self.counts["other_frames"] += 1

    def _on_ballast(self, values: dict) -> None:
        spec = self.map.get("ballast")
        v = values[spec.signals["ballast"].name]
        cmd = 1 if v > 0.5 else -1 if v < -0.5 else 0
        self.counts["ballast_received"] += 1
        self.host.set_ballast("can", cmd, f"CAN {spec.name}")

    def _on_thruster(self, values: dict, now: float) -> None:
        spec = self.map.get("thruster")
        jets = [sign * values[s.name] for s, sign in zip(spec.signals["jets"], self.map.thruster_signs)]
        self.jets_applied = jets
        if self.opt.thrust == "mean":
            pwm = sum(jets) / len(jets)
        else:
            pwm = jets[[s.name for s in spec.signals["jets"]].index(self.opt.thrust)]
        pwm = int(pwm) if float(pwm).is_integer() else float(pwm)
        self.counts["thruster_received"] += 1
        self.host.log_command()
        if self.counts["thruster_received"] == 1:
            log.info("first CAN thruster command (%s)", spec.describe())
        if not self.thr_active and self.timeouts:
            log.info("thruster commands resumed")
        self.thr_active = True
        self.thr_t = now
        self.pwm = max(-100, min(100, pwm))

    def thrust_pwm(self):
        """The thrust CAN commands (percent, positive down) while its commands are fresh, else None."""
        return self.pwm if self.thr_active else None

    def check_timeout(self, t: float, timeout_s: float) -> None:
        """At simulated time t: no thruster command for timeout_s makes the jets neutral, and the
        autopilot drives the plant again (counted in ``timeouts``)."""
        if self.thr_active and t >= self.thr_t + timeout_s:
            self._timed_out(t, timeout_s)

    def _timed_out(self, t: float, timeout_s: float) -> None:
        self.thr_active = False
        self.timeouts += 1
        log.info("no CAN thruster command for %.1f s (t = %.2f s): thruster neutral", timeout_s, t)

    def summary(self) -> dict:
        out = dict(self.counts)
        if self.link is not None:
            out["link"] = dict(self.link.counters)
        if self.hub is not None:
            out["hub"] = self.hub.summary()
        out["jets_applied"] = list(self.jets_applied)
        return out
