"""depth-sim vehicle: a software-in-the-loop ArduSub autopilot plus the heave plant, over MAVLink 2.

The autopilot is sim/autopilot.py (arming, modes, parameters, failsafes, streams,
relays and servos, its own depth hold: a real ArduSub's defaults, each with a [sitl]
switch).  This module is the rest of the vehicle: the heave plant, the depth sensor
([sitl] sensor_rate_hz, noise, resolution, delay), the link (impairments, signing),
the CAN side, and the loops that drive them in simulated time.  Everything is
encoded with ``bridge.mavlink_link``, the codec the daemon uses.

Out go the HEARTBEAT (1 s, and at once after a mode change), the autopilot's answers
(COMMAND_ACK, STATUSTEXT, PARAM_VALUE, ...) and the stream messages of
sim/autopilot.py's STREAMED at the intervals in force (Sub's: SCALED_PRESSURE2 2 Hz,
GLOBAL_POSITION_INT 3 Hz, ...), each with the newest delivered reading and stamped at
its send time.  [sitl] stream_defaults = "sensor" is the old model: SCALED_PRESSURE2 +
GLOBAL_POSITION_INT per delivered reading (stamped at delivery), SERVO_OUTPUT_RAW per
sample, whatever is asked.  The link impairments ([sitl] depth_loss, depth_jitter_s,
depth_duplicate) apply to each depth message (to each pair in the old model).

The plant's thrust is the autopilot's thruster output read through [sitl]
thrust_above_1500 (ArduSub's frame, "up": percent = -(us - 1500) / 4, positive down).
CAN thruster commands (VehicleCan) are a separate thruster controller, not gated by
arming or mode: while fresh they drive the plant instead of the autopilot.

Free-running (default).  Simulated time is ``(monotonic() - t0) * speedup``.  Every
periodic event (physics step, sensor sample, delayed delivery, stream message) sits on
its own grid of simulated time and the loop catches up on all events due, in time
order, before reading the link.  The autopilot's timers run at every physics step.

Lockstep (``--lockstep RATE_HZ``).  Time does not run on the clock.  Protocol:

1. Heartbeats go out at 1 Hz wall time throughout.
2. Once any valid MAVLink message has been heard, the initial sample (time_boot_ms 0)
   is sent: SCALED_PRESSURE2 + GLOBAL_POSITION_INT + SERVO_OUTPUT_RAW, and repeated
   every 0.2 s wall until the first command tick.
3. A command tick is an RC_CHANNELS_OVERRIDE from the GCS sysid addressed to this
   sysid (whatever its channel values).  On each one, in arrival order: the override
   is applied (commands before it, arming included, are already applied), the plant
   advances by exactly 1/RATE_HZ (n = round(physics_rate_hz / RATE_HZ) steps of
   1/(RATE_HZ n)) with the autopilot's output at the tick's start, and one
   SCALED_PRESSURE2 + GLOBAL_POSITION_INT with the exact new depth (no noise,
   resolution or delay) and time_boot_ms = round(ticks / RATE_HZ * 1000) goes out,
   then a SERVO_OUTPUT_RAW.  The autopilot's depth loop runs once per tick.
4. If no tick has arrived for 0.5 s wall since the last sample went out, the last
   sample is re-sent unchanged (same time_boot_ms), and again every 0.5 s.
5. Fault windows count simulated seconds since the first tick (no fault before it).
"""
from __future__ import annotations

import argparse
import collections
import csv
import errno
import heapq
import json
import logging
import math
import os
import re
import select
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.clock import Clock
from bridge.config import ConfigError
from bridge.mavlink_link import (EndpointError, SigningKeyError, connect, is_datagram, link_fd, load_signing_key,
                                 recv_datagram, relays_to_ballast, servo_us_to_ballast, setup_signing)
from .autopilot import DEPTH_MESSAGES, HANDLED_TYPES, Autopilot, DepthReading
from .plant import HeavePlant, PlantState, VehicleParams

log = logging.getLogger("depth-sim.vehicle")

FAULT_KINDS = ("depth-dropout", "heartbeat-loss", "depth-nan", "depth-stuck")
HEARTBEAT_PERIOD_S = 1.0          # lockstep: wall-clock heartbeat period
TRACE_COLUMNS = ("t_s", "depth_m", "heave_m_s", "tank_kg", "pwm_cmd", "ballast_cmd")
# MAVLink 2 signing on: besides the commands bridge.mavlink_link always refuses unsigned,
# these change what the vehicle does and are refused unsigned too.
SIGNED_ONLY = frozenset({"SET_MODE", "REQUEST_DATA_STREAM"})
_NUMBER = re.compile(r"\d+(?:\.\d*)?|\.\d+")

class OutputError(ValueError):
    """An output file (--json, --trace) that cannot be written."""


# --- command-line value parsers (argparse ``type=``) ------------------------------

@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    end_s: float

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def __str__(self) -> str:
        return f"{self.kind}:{self.start_s:g}:{self.end_s:g}"


def parse_fault(text: str) -> Fault:
    """KIND:START:END, simulated seconds, 0 <= START < END, KIND one of FAULT_KINDS."""
    want = f"expected KIND:START:END with KIND one of {', '.join(FAULT_KINDS)} and 0 <= START < END (seconds)"
    parts = text.split(":")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: {want}")
    kind, a, b = parts
    if kind not in FAULT_KINDS:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: unknown kind {kind!r}; {want}")
    if not _NUMBER.fullmatch(a) or not _NUMBER.fullmatch(b):
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: START and END must be plain numbers; {want}")
    start, end = float(a), float(b)
    if not end > start:
        raise argparse.ArgumentTypeError(f"bad fault {text!r}: END must be after START; {want}")
    return Fault(kind, start, end)


def _finite(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number ({what})")
    return v


def positive_float(text: str) -> float:
    v = _finite(text, "must be > 0")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def nonnegative_float(text: str) -> float:
    v = _finite(text, "must be >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def net_buoyancy(text: str) -> float:
    v = _finite(text, "kg, in [-1, 1]")
    if not -1.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is outside [-1, 1] kg")
    return v


def scenario_name(text: str) -> str:
    from .scenarios import SCENARIOS
    if text not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"unknown scenario {text!r}; known: {', '.join(SCENARIOS)}")
    return text


# --- the vehicle --------------------------------------------------------------------

@dataclass
class VehicleOptions:
    endpoint: str | None = None            # None: [sitl] endpoint
    speedup: float = 1.0
    lockstep_hz: float | None = None
    faults: tuple[Fault, ...] = ()
    duration_s: float | None = None        # simulated seconds; None: until stop()
    json_path: str | None = None
    trace_path: str | None = None
    initial_depth_m: float | None = None   # None: [sitl] initial_depth_m
    initial_tank_kg: float | None = None   # None: [sitl] initial_tank_kg
    can: "CanOptions | None" = None        # the CAN side (see VehicleCan); None: MAVLink only
    send_log_path: str | None = None       # CSV of every depth message sent and command received (latency)
    signing_key_file: str | None = None    # MAVLink 2 signing: sign everything, obey only signed commands




class SimVehicle:
    """The simulated ArduSub + heave plant.  ``open()`` (or ``run()``) binds the link;
    ``run()`` loops until the duration or ``stop()``; both are single-threaded, but
    ``stop()`` may be called from another thread or a signal handler."""

    PLANT_SUBSTEPS = 1                  # RK4 substeps inside one physics step
    MAX_DRAIN = 500                     # messages read per pass
    MAX_EVENTS_PER_PASS = 20000         # catch-up bound, so the link is still read when far behind
    LOCKSTEP_PRESTART_REPEAT_S = 0.2
    LOCKSTEP_RESEND_S = 0.5
    SENSOR_MODE_MESSAGES = ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW")

    def __init__(self, vp: VehicleParams, sitl: dict[str, Any], options: VehicleOptions | None = None):
        self.vp = vp
        self.sitl = dict(sitl)
        self.opt = opt = options or VehicleOptions()
        s = self.sitl
        if not opt.speedup > 0 or not math.isfinite(opt.speedup):
            raise ValueError(f"speedup {opt.speedup!r} must be a finite number > 0")
        if opt.lockstep_hz is not None and not opt.lockstep_hz > 0:
            raise ValueError(f"lockstep rate {opt.lockstep_hz!r} must be > 0")
        self.endpoint = opt.endpoint or s["endpoint"]
        self.sysid, self.compid = s["system_id"], s["component_id"]
        self.sensor_rate = float(s["sensor_rate_hz"])
        self.phys_rate = float(s["physics_rate_hz"])
        self.phys_dt = 1.0 / self.phys_rate
        self.noise_m, self.resolution_m, self.delay_s = s["noise_m"], s["resolution_m"], s["delay_s"]
        self.surface_hpa = s["surface_pressure_hpa"]
        self.channels = list(s["thruster_channels"])
        if not self.channels:
            raise ConfigError("[sitl] thruster_channels must name at least one RC channel")
        if s["ballast_servo"] in self.channels:
            raise ConfigError(f"[sitl] ballast_servo = {s['ballast_servo']} is also a thruster channel")
        if s["valve_relay"] == s["pump_relay"]:
            raise ConfigError(f"[sitl] valve_relay and pump_relay are both relay {s['valve_relay']}")
        # PWM percent (positive down) per microsecond above 1500 on the thruster outputs
        self.pct_per_us = -0.25 if s["thrust_above_1500"] == "up" else 0.25
        self.can_timeout_s = s["override_timeout_s"]
        self.valve_relay, self.pump_relay, self.ballast_servo = s["valve_relay"], s["pump_relay"], s["ballast_servo"]
        self.servo_levels = (s["servo_eject_us"], s["servo_stop_us"], s["servo_inject_us"])
        depth0 = s["initial_depth_m"] if opt.initial_depth_m is None else opt.initial_depth_m
        tank0 = s["initial_tank_kg"] if opt.initial_tank_kg is None else opt.initial_tank_kg
        if not math.isfinite(depth0) or depth0 < 0:
            raise ConfigError(f"initial depth {depth0!r} m must be >= 0")
        if not vp.tank_min_kg <= tank0 <= vp.tank_max_kg:
            raise ConfigError(f"initial tank {tank0!r} kg is outside the tank's [{vp.tank_min_kg:g}, "
                              f"{vp.tank_max_kg:g}] kg")
        self.initial = {"depth_m": depth0, "tank_kg": tank0, "net_buoyancy_kg": vp.net_buoyancy_kg}
        self.plant = HeavePlant(vp, PlantState(depth_m=depth0, tank_kg=tank0), substeps=self.PLANT_SUBSTEPS)
        self.rng = np.random.default_rng(s["seed"])
        # The link between autopilot and companion computer, for depth messages: loss,
        # jitter (and so reordering) and duplication, on a generator of its own so that
        # impairing the link does not change the sensor's noise sequence.
        self.link_loss, self.link_jitter_s, self.link_dup = s["depth_loss"], s["depth_jitter_s"], s["depth_duplicate"]
        self.link_rng = np.random.default_rng([s["seed"], 1])
        self.lockstep = opt.lockstep_hz is not None
        if self.lockstep and (self.link_loss or self.link_jitter_s or self.link_dup):
            raise ValueError("[sitl] depth_loss, depth_jitter_s and depth_duplicate impair the free-running link; "
                             "lockstep sends every sample exactly: set them to 0 or run free (--speedup)")
        self.sensor_streams = s["stream_defaults"] == "sensor" and not self.lockstep
        # The autopilot's depth loop runs on every delivered reading; lockstep and the
        # "sensor" model send their depth messages at a fixed period, whatever is asked.
        loop_rate = float(opt.lockstep_hz) if self.lockstep else self.sensor_rate
        fixed = ({n: 1.0 / loop_rate for n in self.SENSOR_MODE_MESSAGES}
                 if self.lockstep or self.sensor_streams else {})
        self.ap = Autopilot(s, vp.rho_kg_m3, vp.g_m_s2, loop_rate, fixed)
        self.can: VehicleCan | None = None
        if opt.can is not None:
            if self.lockstep and opt.can.roles:
                raise ValueError("--lockstep works over MAVLink only: drop --can, or run free (--speedup)")
            self.can = VehicleCan(self, opt.can)

        # applied to the plant
        self.pwm = 0                     # thruster, percent, positive down
        self.ballast_source = "none"     # "relay" | "servo" | "can": the most recent command
        self.ballast = 0

        # counters
        self.counts = collections.Counter()
        self.ignored = collections.Counter()
        self.by_type = collections.Counter()
        self._logged_once: set[str] = set()
        self.heard_peer = False

        # loop state
        self.conn = None
        self._fd: int | None = None
        self._stop = False
        self.exit_reason: str | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._trace_file = None
        self._trace = None
        self._wall0 = None
        self.sim_t = 0.0                 # simulated time of the last event handled
        # free-running grids
        self.clock: Clock | None = None
        self._n_phys = 0
        self._n_sample = 0
        self._next_stream: dict[str, float] = {}   # stream message -> simulated time it is next due
        self._delayq: collections.deque = collections.deque()
        self._netq: list = []             # heap of (t_arrive, seq, key, t_stamp, msgs, depth): depth messages in flight
        self._net_seq = 0
        self._max_stamp_ms: dict[str, int] = {}   # per depth message: the newest stamp sent
        self._send_log = None
        self._n_depth_msgs = 0
        self._n_cmds = 0
        self._stuck: dict[int, tuple[float, float]] = {}
        # lockstep
        self._ticks = 0
        self._last_sample: tuple[float, DepthReading, bool] | None = None

    # -- life cycle ----------------------------------------------------------------

    def open(self) -> None:
        """Bind/connect the link and open the trace; EndpointError or OutputError if impossible."""
        if self.conn is not None:
            return
        if self.opt.trace_path:
            try:
                self._trace_file = open(self.opt.trace_path, "w", newline="")
            except OSError as e:
                raise OutputError(f"cannot write the trace {self.opt.trace_path}: {e.strerror or e}") from None
            self._trace = csv.writer(self._trace_file)
            self._trace.writerow(TRACE_COLUMNS)
        if self.opt.send_log_path:
            try:
                self._send_log = open(self.opt.send_log_path, "w")
            except OSError as e:
                raise OutputError(f"cannot write the send log {self.opt.send_log_path}: {e.strerror or e}") from None
            self._send_log.write("kind,n,stamp_ms,depth_m,peer,mono_s,message\n")
        if self.opt.json_path:
            parent = Path(self.opt.json_path).resolve().parent
            if not parent.is_dir():
                raise OutputError(f"cannot write the summary {self.opt.json_path}: no directory {parent}")
        key = None
        if self.opt.signing_key_file:
            try:
                key = load_signing_key(self.opt.signing_key_file)
            except SigningKeyError as e:
                raise OutputError(f"--signing-key-file: {e}") from None
        conn = connect(self.endpoint, self.sysid, self.compid)
        if key is not None:
            # As ArduPilot with signing on: every command must be signed with our key;
            # unsigned telemetry (a heartbeat) is still read.  The key is never logged.
            setup_signing(conn, key, lambda name: name not in SIGNED_ONLY, self._refused_unsigned)
            del key
        if self.can is not None:
            try:
                self.can.open()
            except BaseException:
                conn.close()
                raise
        fd = link_fd(conn)
        if fd is None:
            conn.close()
            raise EndpointError(f"endpoint {self.endpoint!r}: no file descriptor to wait on")
        self.conn, self._fd = conn, fd

    @property
    def local_address(self):
        port = getattr(self.conn, "port", None)
        return port.getsockname() if port is not None and hasattr(port, "getsockname") else None

    def stop(self, reason: str = "stopped") -> None:
        """Ask run() to return; safe from a signal handler or another thread."""
        if not self._stop:
            self.exit_reason = reason
        self._stop = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def run(self) -> dict[str, Any]:
        """Run until the duration is reached or stop(); write --json/--trace; return the summary."""
        self.open()
        self._wall0 = time.monotonic()
        if self.lockstep and self.opt.speedup != 1.0:
            log.warning("--speedup %g has no effect in lockstep: time advances per command tick", self.opt.speedup)
        mode = (f"lockstep at {self.opt.lockstep_hz:g} Hz per command tick" if self.lockstep
                else f"free-running at speedup {self.opt.speedup:g}")
        ap_ = self.ap
        log.info("vehicle %d/%d on %s, %s; sensors %g Hz, physics %g Hz; depth %.3f m, tank %.1f g, "
                 "net buoyancy %.1f g%s%s", self.sysid, self.compid, self.endpoint, mode, self.sensor_rate,
                 self.phys_rate, self.initial["depth_m"], self.initial["tank_kg"] * 1e3,
                 self.vp.net_buoyancy_kg * 1e3,
                 f", duration {self.opt.duration_s:g} s" if self.opt.duration_s else "",
                 ("; faults " + ", ".join(map(str, self.opt.faults))) if self.opt.faults else "")
        log.info("autopilot %s in %s, GCS sysid %d; streams %s; FS_PILOT_INPUT %d, FS_GCS_ENABLE %d",
                 "armed" if ap_.armed else "disarmed", self.sitl["mode_at_boot"], ap_.gcs_sysid,
                 "at the sensor rate (old model)" if self.sensor_streams else "as ArduSub's",
                 self.sitl["fs_pilot_input"], self.sitl["fs_gcs_enable"])
        try:
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_free()
        finally:
            if self.exit_reason is None:
                self.exit_reason = "error"
            self._finish()
        return self.summary()

    def _finish(self) -> None:
        if self.can is not None:
            self.can.close()
        if self._trace_file is not None:
            try:
                self._trace_file.close()
            except OSError as e:
                log.error("cannot finish the trace %s: %s", self.opt.trace_path, e)
            self._trace_file = None
        if self._send_log is not None:
            try:
                self._send_log.close()
            except OSError as e:
                log.error("cannot finish the send log %s: %s", self.opt.send_log_path, e)
            self._send_log = None
        if self.opt.json_path:
            try:
                tmp = Path(str(self.opt.json_path) + ".tmp")
                tmp.write_text(json.dumps(self.summary(), indent=2, default=float) + "\n")
                os.replace(tmp, self.opt.json_path)
            except OSError as e:
                log.error("cannot write the summary %s: %s", self.opt.json_path, e)
        st = self.plant.state
        c = self._counters()
        log.info("stopped (%s) at t = %.3f s: depth %.3f m, heave %+.3f m/s, tank %.2f g; %s in %s; %d overrides, "
                 "%d commands, %d ignored, %d bad packets", self.exit_reason, st.t_s, st.depth_m, st.heave_m_s,
                 st.tank_kg * 1e3, "armed" if self.ap.armed else "disarmed", self.ap.summary()["flight_mode"],
                 c["overrides_received"], c["commands_acked"], sum(c["ignored"].values()), c["bad_packets"])
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    # the summary's counters: from the autopilot, and from the vehicle (link, sensor, CAN)
    AP_COUNTERS = ("overrides_received", "overrides_other_target", "override_values_ignored", "override_expiries",
                   "manual_control_received", "gcs_heartbeats_received", "commands_acked", "commands_accepted",
                   "commands_denied", "commands_failed", "commands_unsupported", "arms", "disarms", "arm_refused",
                   "mode_changes", "mode_refused", "params_set", "param_set_ignored", "message_intervals_set",
                   "data_stream_requests", "statustexts_sent")
    VEHICLE_COUNTERS = ("heartbeats_sent", "heartbeats_suppressed", "depth_samples_sent", "depth_samples_dropped",
                        "depth_samples_resent", "depth_samples_lost", "depth_samples_duplicated",
                        "depth_messages_late", "depth_messages_repeated", "servo_outputs_sent", "late_passes")

    def _counters(self) -> dict[str, Any]:
        c, a = self.counts, self.ap.counters
        return {"messages_received": c["messages_received"], **{k: a[k] for k in self.AP_COUNTERS},
                "override_timeouts": c["override_timeouts"] + a["override_timeouts"],
                "command_ticks": self._ticks if self.lockstep else 0,
                "ignored": dict(self.ignored) | dict(self.ap.ignored), "bad_packets": c["bad_packets"],
                "other_messages": dict(self.by_type), **{k: c[k] for k in self.VEHICLE_COUNTERS},
                "stream_messages_sent": dict(sorted((k[7:], v) for k, v in c.items() if k.startswith("stream:")))}

    def summary(self) -> dict[str, Any]:
        st = self.plant.state
        a = self.ap.summary()
        return {
            "mode": "lockstep" if self.lockstep else "free-running",
            "endpoint": self.endpoint,
            "system_id": self.sysid,
            "component_id": self.compid,
            "speedup": None if self.lockstep else self.opt.speedup,
            "lockstep_hz": self.opt.lockstep_hz,
            "exit_reason": self.exit_reason,
            "wall_s": (time.monotonic() - self._wall0) if self._wall0 is not None else 0.0,
            "initial": dict(self.initial),
            "faults": [str(f) for f in self.opt.faults],
            "final": {"t_s": st.t_s, "depth_m": st.depth_m, "heave_m_s": st.heave_m_s,
                      "tank_kg": st.tank_kg},
            "armed": a["armed"],
            "flight_mode": a["flight_mode"],
            "applied": {
                "pwm_cmd": self.pwm,
                "thruster_us": self.ap.motor_us(),
                "override_active": self.ap.override_active,
                "can_thrust_active": bool(self.can is not None and self.can.thr_active),
                "ballast_cmd": self.ballast,
                "ballast_source": self.ballast_source,
                "valve_on": self.ap.relay_on[self.valve_relay],
                "pump_on": self.ap.relay_on[self.pump_relay],
                "ballast_servo_us": self.ap.servo_out.get(self.ballast_servo, 0),
            },
            "autopilot": a,
            "counters": self._counters(),
            **({"can": self.can.summary()} if self.can is not None else {}),
        }

    # -- free-running --------------------------------------------------------------

    def _run_free(self) -> None:
        self.clock = clock = Clock(self.opt.speedup)
        for name, iv in self.ap.intervals.items():
            if iv > 0 and name not in self.ap.fixed_intervals:
                self._next_stream[name] = 0.0
        dur = self.opt.duration_s
        while not self._stop:
            now = clock.now()
            if dur is not None and now >= dur:
                while not self._advance_to(dur):
                    pass
                self.sim_t = dur
                self.exit_reason = "duration"
                break
            if not self._advance_to(now):
                self.counts["late_passes"] += 1
                self._once("late", logging.WARNING, "falling behind the clock (speedup %g too high for this "
                           "machine?); catching up by simulated time", self.opt.speedup)
            self.sim_t = now
            self._drain(now)
            if self._stop:
                break
            nxt = self._next_due()
            if dur is not None:
                nxt = min(nxt, dur)
            self._wait(min(max(0.0, clock.wall_until(nxt)), 0.25))

    def _next_due(self) -> float:
        """The earliest event other than a physics step (physics is caught up lazily)."""
        t = self._n_sample / self.sensor_rate
        if self._next_stream:
            t = min(t, min(self._next_stream.values()))
        if self._delayq:
            t = min(t, self._delayq[0][0])
        if self._netq:
            t = min(t, self._netq[0][0])
        return t

    def _advance_to(self, t: float) -> bool:
        """Handle every event due at or before simulated time t, in time order (ties:
        physics, sample, delivery, link, stream messages).  False if the pass bound hit."""
        inf = math.inf
        pr, sr = self.phys_rate, self.sensor_rate
        q, nq, streams = self._delayq, self._netq, self._next_stream
        for _ in range(self.MAX_EVENTS_PER_PASS):
            tp = (self._n_phys + 1) / pr
            ts = self._n_sample / sr
            tq = q[0][0] if q else inf
            tn = nq[0][0] if nq else inf
            name, tm = min(streams.items(), key=lambda kv: kv[1]) if streams else (None, inf)
            te = min(tp, ts, tq, tn, tm)
            if te > t:
                return True
            if tp == te:
                self._physics_step()
            elif ts == te:
                self._sample(te)
            elif tq == te:
                self._deliver()
            elif tn == te:
                _, _, key, t_stamp, msgs, depth = heapq.heappop(nq)
                self._send_depth(key, t_stamp, msgs, depth)
            else:
                iv = self.ap.intervals.get(name, 0.0)
                if iv > 0:
                    streams[name] = tm + iv
                else:
                    del streams[name]
                self._send_stream(name, tm)
        return False

    def _physics_step(self) -> None:
        n = self._n_phys
        t = n / self.phys_rate
        self._send_out(self.ap.update(t), t)
        if self.can is not None and self.can.thr_active and t >= self.can.thr_t + self.can_timeout_s:
            self.can.timed_out(t, self.can_timeout_s)
        self.pwm = self._plant_pwm()
        if self._trace is not None:
            self._trace_row(t)
        self.plant.advance(self.phys_dt, self.ballast, self.pwm)
        self._n_phys = n + 1
        self.plant.state.t_s = self._n_phys / self.phys_rate     # no accumulated float drift

    def _plant_pwm(self) -> float:
        """What drives the thrusters: fresh CAN commands, else the autopilot's output."""
        if self.can is not None and self.can.thr_active:
            return self.can.pwm
        pct = (self.ap.motor_us() - 1500) * self.pct_per_us
        return int(pct) if float(pct).is_integer() else pct

    def _sample(self, ts: float) -> None:
        """Measure the depth at ts (noise, resolution, sensor faults) and queue it for ts + delay."""
        self._n_sample += 1
        st = self.plant.state
        depth, heave = st.depth_m, st.heave_m_s
        if self.noise_m > 0:
            depth += float(self.rng.normal(0.0, self.noise_m))
        if self.resolution_m > 0:
            depth = round(depth / self.resolution_m) * self.resolution_m
        depth, heave, nan = self._sensor_faults(ts, depth, heave)
        self._delayq.append((ts + self.delay_s, depth, heave, nan))
        while self._delayq and self._delayq[0][0] <= ts:
            self._deliver()
        if self.sensor_streams:
            self._send_stream("SERVO_OUTPUT_RAW", ts)
        if self.can is not None and not self._fault_active("heartbeat-loss", ts):
            self.can.send_status()

    def _deliver(self) -> None:
        """A reading reaches the autopilot (after the sensor delay); the CAN depth frame goes
        out, and in the old "sensor" model its SCALED_PRESSURE2 + GLOBAL_POSITION_INT."""
        t_send, depth, heave, nan = self._delayq.popleft()
        reading = DepthReading(t_send, depth, heave, nan)
        self._send_out(self.ap.on_depth(reading), t_send)
        dropped = self._fault_active("depth-dropout", t_send)
        if self.can is not None and self.can.depth_on and not dropped:
            self.can.send_depth(depth, nan)
            if self._send_log is not None:
                self._send_log.write(f"depth,{self._n_depth_msgs},{int(round(t_send * 1000.0))},{depth!r},1,"
                                     f"{time.monotonic()!r},CAN\n")
                self._n_depth_msgs += 1
        if not self.sensor_streams:
            return
        if dropped:
            self.counts["depth_samples_dropped"] += 1
            return
        msgs = [m for m in (self.ap.build(n, t_send, reading) for n in ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT"))
                if m is not None]
        self._to_link("sample", t_send, msgs, depth)

    def _send_stream(self, name: str, t: float) -> None:
        """A stream message falls due at t: built from the autopilot's state and newest reading."""
        if name == "HEARTBEAT":
            self._send_out([self.ap.heartbeat()], t)
            return
        if name in DEPTH_MESSAGES and self._fault_active("depth-dropout", t):
            self.counts["depth_samples_dropped"] += 1
            return
        m = self.ap.build(name, t)
        if m is None:
            return
        if name in DEPTH_MESSAGES:
            r = self.ap.reading
            self._to_link(name, t, [m], r.depth_m if r is not None else math.nan)
            return
        self.conn.mav.send(m)
        self.counts["stream:" + name] += 1
        if name == "SERVO_OUTPUT_RAW":
            self.counts["servo_outputs_sent"] += 1

    def _to_link(self, key: str, t: float, msgs: list, depth: float) -> None:
        """Depth messages stamped t leave the autopilot; the link may lose, delay or duplicate them."""
        if not msgs:
            return
        rng = self.link_rng
        if self.link_loss and rng.random() < self.link_loss:
            self.counts["depth_samples_lost"] += 1
            return
        copies = 1
        if self.link_dup and rng.random() < self.link_dup:
            copies = 2
            self.counts["depth_samples_duplicated"] += 1
        if not self.link_jitter_s:
            for _ in range(copies):
                self._send_depth(key, t, msgs, depth)
            return
        for _ in range(copies):
            heapq.heappush(self._netq, (t + float(rng.uniform(0.0, self.link_jitter_s)), self._net_seq,
                                        key, t, msgs, depth))
            self._net_seq += 1

    # -- lockstep --------------------------------------------------------------------

    def _run_lockstep(self) -> None:
        self._rate = rate = float(self.opt.lockstep_hz)
        self._tick_dt = 1.0 / rate
        self._nsub = max(1, int(round(self.phys_rate / rate)))
        self._sub_dt = self._tick_dt / self._nsub
        mono = time.monotonic
        next_hb = mono()
        self._next_send: float | None = None
        while not self._stop:
            w = mono()
            if w >= next_hb:
                self._send_out([self.ap.heartbeat()], self.sim_t)
                next_hb += HEARTBEAT_PERIOD_S
                if next_hb <= w:
                    next_hb = w + HEARTBEAT_PERIOD_S
            if self._next_send is not None and w >= self._next_send:
                self._send_sample(self._last_sample, resend=self._ticks > 0)
                self._next_send = w + (self.LOCKSTEP_RESEND_S if self._ticks else self.LOCKSTEP_PRESTART_REPEAT_S)
            due = next_hb if self._next_send is None else min(next_hb, self._next_send)
            self._wait(max(0.0, due - mono()))
            self._drain(None)

    def _tick(self) -> None:
        """One command tick: advance the plant by 1/RATE and send the new exact sample."""
        t0 = self._ticks / self._rate
        self._send_out(self.ap.update(t0), t0)
        self.pwm = self._plant_pwm()
        if self._trace is not None:
            self._trace_row(t0)
        for _ in range(self._nsub):
            self.plant.advance(self._sub_dt, self.ballast, self.pwm)
        self._ticks += 1
        self.sim_t = t = self._ticks / self._rate
        self.plant.state.t_s = t
        st = self.plant.state
        depth, heave, nan = self._sensor_faults(t, st.depth_m, st.heave_m_s)
        reading = DepthReading(t, depth, heave, nan)
        self._send_out(self.ap.on_depth(reading), t)
        self._last_sample = (t, reading, self._fault_active("depth-dropout", t))
        self._send_sample(self._last_sample)
        self._next_send = time.monotonic() + self.LOCKSTEP_RESEND_S
        if self.opt.duration_s is not None and t >= self.opt.duration_s - 1e-9:
            self.stop("duration")

    def _first_contact(self) -> None:
        st = self.plant.state
        reading = DepthReading(0.0, st.depth_m, st.heave_m_s, False)
        self._send_out(self.ap.on_depth(reading), 0.0)
        self._last_sample = (0.0, reading, False)
        self._send_sample(self._last_sample)
        self._next_send = time.monotonic() + self.LOCKSTEP_PRESTART_REPEAT_S
        log.info("peer heard: sending the initial sample until the first command tick")

    def _send_sample(self, sample, resend: bool = False) -> None:
        t, reading, dropped = sample
        if resend:
            self.counts["depth_samples_resent"] += 1
            log.debug("no command tick for %.1f s: re-sending the sample of t = %.3f s", self.LOCKSTEP_RESEND_S, t)
        if dropped:
            self.counts["depth_samples_dropped"] += 1
        else:
            msgs = [m for m in (self.ap.build(n, t, reading) for n in ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT"))
                    if m is not None]
            self._send_depth("sample", t, msgs, reading.depth_m)
        self._send_stream("SERVO_OUTPUT_RAW", t)

    # -- faults ------------------------------------------------------------------------

    def _fault_time_ok(self) -> bool:
        return not self.lockstep or self._ticks > 0

    def _fault_active(self, kind: str, t: float) -> bool:
        if not self.opt.faults or not self._fault_time_ok():
            return False
        return any(f.kind == kind and f.active(t) for f in self.opt.faults)

    def _sensor_faults(self, t: float, depth: float, heave: float) -> tuple[float, float, bool]:
        """depth-stuck: the sample measured at the window's start, held; depth-nan: NaN pressure."""
        nan = False
        if self.opt.faults and self._fault_time_ok():
            for i, f in enumerate(self.opt.faults):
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

    # -- sending ---------------------------------------------------------------------------

    def _send_out(self, msgs: list, t: float) -> None:
        """Put the autopilot's answers on the link (a HEARTBEAT not during heartbeat-loss)."""
        for m in msgs:
            if m.get_type() == "HEARTBEAT":
                if self._fault_active("heartbeat-loss", t):
                    self.counts["heartbeats_suppressed"] += 1
                    continue
                self.counts["heartbeats_sent"] += 1
            self.conn.mav.send(m)

    def _send_depth(self, key: str, t: float, msgs: list, depth: float) -> None:
        """Send depth messages stamped t (one sample's pair, or one stream message)."""
        mono = time.monotonic()             # before the send: the receiver may stamp it before we return
        ms = int(round(t * 1000.0)) & 0xFFFFFFFF
        # What a receiver that keeps the newest stamp will see: older (late) or the same (repeated).
        newest = self._max_stamp_ms.get(key, -1)
        if ms < newest:
            self.counts["depth_messages_late"] += 1
        elif ms == newest:
            self.counts["depth_messages_repeated"] += 1
        else:
            self._max_stamp_ms[key] = ms
        mav = self.conn.mav
        for m in msgs:
            mav.send(m)
            self.counts["stream:" + m.get_type()] += 1
        self.counts["depth_samples_sent"] += 1
        if self._send_log is not None and key != "VFR_HUD":
            # peer 0: no MAVLink peer heard yet, so the UDP message went nowhere (CAN frames still did)
            self._send_log.write(f"depth,{self._n_depth_msgs},{ms},{depth!r},{int(self.heard_peer)},{mono!r},"
                                 f"{key}\n")
        self._n_depth_msgs += 1

    def log_command(self) -> None:
        """A thruster command arrived (MAVLink override or CAN frame): note when, for the latency figures."""
        if self._send_log is not None:
            self._send_log.write(f"cmd,{self._n_cmds},,,{int(self.heard_peer)},{time.monotonic()!r},\n")
        self._n_cmds += 1

    # -- receiving ------------------------------------------------------------------------

    def _wait(self, timeout: float) -> None:
        try:
            r, _, _ = select.select([self._fd, self._wake_r], [], [], timeout)
        except (InterruptedError, ValueError, OSError) as e:
            if isinstance(e, OSError) and e.errno not in (errno.EINTR, errno.EBADF):
                raise
            return
        if self._wake_r in r:
            try:
                while os.read(self._wake_r, 64):
                    pass
            except (BlockingIOError, OSError):
                pass

    def _drain(self, now: float | None) -> None:
        """Read up to MAX_DRAIN messages; now is the simulated time (None: lockstep)."""
        if self.can is not None:
            self.can.drain(self.sim_t if now is None else now)
        datagrams = is_datagram(self.conn)
        handled = 0
        while handled < self.MAX_DRAIN:
            if self._stop:
                return
            try:
                if datagrams:                # each datagram parsed on its own, as the daemon does
                    got = recv_datagram(self.conn)
                    if got is None:
                        return
                    msgs, dropped, _ = got
                    if dropped:
                        self.counts["bad_packets"] += 1
                else:
                    msg = self.conn.recv_msg()
                    if msg is None:
                        return
                    msgs = [msg]
            except Exception as e:           # pymavlink should not raise with robust parsing; never die on input
                self.counts["bad_packets"] += 1
                log.debug("receive error: %s", e)
                return
            for msg in msgs:
                handled += 1
                self._handle(msg, self.sim_t if now is None else now)

    def _handle(self, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counts["bad_packets"] += 1
            self._once("bad", logging.INFO, "bad packet received (counted; further ones at debug level)")
            log.debug("bad packet: %s", getattr(msg, "reason", msg))
            return
        self.counts["messages_received"] += 1
        if not self.heard_peer:
            self.heard_peer = True
            if self.lockstep and self._ticks == 0:
                self._first_contact()
        if mtype not in HANDLED_TYPES:
            self.by_type[mtype] += 1
            return
        ap_ = self.ap
        tick = (mtype == "RC_CHANNELS_OVERRIDE" and msg.get_srcSystem() == ap_.gcs_sysid
                and msg.target_system == self.sysid)
        if tick:
            self.log_command()
        self._send_out(ap_.handle(msg, now), now)
        self._apply_outputs()
        if ap_.interval_changes:
            self._reschedule(now)
        if tick and self.lockstep:
            self._tick()

    def _apply_outputs(self) -> None:
        """The relays and servo outputs the autopilot set drive the ballast (the most recent wins)."""
        ap_ = self.ap
        for kind, n in ap_.output_changes:
            if kind == "relay" and n in (self.valve_relay, self.pump_relay):
                name = "valve" if n == self.valve_relay else "pump"
                self._set_ballast("relay", relays_to_ballast(ap_.relay_on[self.valve_relay],
                                                             ap_.relay_on[self.pump_relay]),
                                  f"relay {n} ({name}) {'on' if ap_.relay_on[n] else 'off'}")
            elif kind == "servo" and n == self.ballast_servo:
                us = ap_.servo_out[n]
                self._set_ballast("servo", servo_us_to_ballast(us, *self.servo_levels), f"servo {n} {us} us")
        ap_.output_changes.clear()

    def _reschedule(self, now: float) -> None:
        """Stream intervals changed: each changed message next goes out one new interval from now."""
        for name in self.ap.interval_changes:
            iv = self.ap.intervals.get(name, 0.0)
            if iv > 0 and not self.lockstep:
                self._next_stream[name] = now + iv
            else:
                self._next_stream.pop(name, None)
        self.ap.interval_changes.clear()

    def _refused_unsigned(self, name: str) -> None:
        self.ignored["unsigned_" + name.lower()] += 1
        self._once("unsigned:" + name, logging.WARNING, "ignoring unsigned or wrongly signed %s (counted; not "
                   "logged again)", name)

    def _set_ballast(self, source: str, cmd: int, what: str) -> None:
        if cmd != self.ballast or source != self.ballast_source:
            log.info("%s: ballast %+d -> %+d (%s)", what, self.ballast, cmd, source)
        self.ballast_source = source
        self.ballast = cmd

    # -- misc ----------------------------------------------------------------------------------

    def _trace_row(self, t: float) -> None:
        st = self.plant.state
        self._trace.writerow((repr(t), repr(st.depth_m), repr(st.heave_m_s), repr(st.tank_kg), self.pwm,
                              self.ballast))

    def _once(self, key: str, level: int, fmt: str, *args) -> None:
        if key not in self._logged_once:
            self._logged_once.add(key)
            log.log(level, fmt, *args)


# --- the CAN side ------------------------------------------------------------------------

CAN_ROLES = ("depth", "commands")


def parse_can_roles(text: str) -> frozenset:
    """--can ROLES: comma-separated depth, commands, or all."""
    parts = {p.strip() for p in text.split(",") if p.strip()}
    if parts == {"all"}:
        return frozenset(CAN_ROLES)
    bad = parts - set(CAN_ROLES)
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"bad --can {text!r}: expected all, or a comma-separated list of "
                                         f"{', '.join(CAN_ROLES)}")
    return frozenset(parts)


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"bad address {text!r}: expected HOST:PORT")
    return host, int(port)


def tcp_port(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) < 65536:
        raise argparse.ArgumentTypeError(f"bad port {text!r}: expected 0..65535 (0: any free port)")
    return int(text)


@dataclass
class CanOptions:
    roles: frozenset = frozenset()          # subset of CAN_ROLES; empty: host the hub only
    hub_port: int | None = None             # host the socketcand hub on 127.0.0.1:PORT in this process
    connect: tuple[str, int] | None = None  # socketcand server to join (default: own hub, or [can] host/port)
    config_path: str | None = None          # TOML file with a [can] section (the daemon's file will do)
    channel: str | None = None
    thrust: str = "mean"                    # the plant's thrust: mean of the jets, or one jet's signal name


class VehicleCan:
    """The vehicle on CAN, with the daemon's codec (bridge.can_db) and mapping ([can] section).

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
    """

    def __init__(self, veh: "SimVehicle", opt: CanOptions):
        from bridge.can_db import CanMap, Encoder, RxChecker, bus_config
        from bridge.config import load_toml, validate
        from bridge.daemon_config import CAN
        self.veh, self.opt = veh, opt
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
        from bridge.can_db import CanLink
        from .can_hub import CanHub
        if self.opt.hub_port is not None:
            try:
                self.hub = CanHub("127.0.0.1", self.opt.hub_port).start()
            except OSError as e:
                raise EndpointError(f"CAN hub cannot listen on 127.0.0.1:{self.opt.hub_port}: "
                                    f"{e.strerror or e}") from None
        if not self.opt.roles:
            return
        veh = self.veh
        c = self.cfg

        def wake():
            if veh._wake_w >= 0:
                os.write(veh._wake_w, b"c")

        self.link = CanLink(self.bus_kw, name="vehicle-can", rx_maxlen=c["rx_queue"],
                            open_timeout_s=c["open_timeout_s"], reconnect_min_s=c["reconnect_min_s"],
                            reconnect_max_s=c["reconnect_max_s"], on_rx=wake, logger=log)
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
        from bridge.can_db import clamp_to_signal
        spec = self.map.get("depth")
        veh = self.veh
        sig = spec.signals["value"]
        vals = {}
        st = spec.signals.get("status")
        if nan or not math.isfinite(depth):
            v = clamp_to_signal(sig, 0.0)
            if st is not None:            # a bad sample: the status the DBC calls FAULT (else any not-OK one)
                bad = [k for k, n in (st.choices or {}).items() if "FAULT" in str(n).upper()]
                vals[st.name] = bad[0] if bad else self.map.depth_status_ok + 1
        else:
            v = clamp_to_signal(sig, self.map.value_from_depth(depth, veh.surface_hpa, veh.vp.rho_kg_m3,
                                                                veh.vp.g_m_s2))
            if st is not None:
                vals[st.name] = self.map.depth_status_ok
        vals[sig.name] = v
        self._send("depth", vals)

    def send_status(self) -> None:
        from bridge.can_db import clamp_to_signal
        spec = self.map.get("status")
        if spec is None or self.link is None:
            return
        veh = self.veh
        vals = {}
        if "tank" in spec.signals:
            vals[spec.signals["tank"].name] = clamp_to_signal(spec.signals["tank"], veh.plant.state.tank_kg)
        if "ballast" in spec.signals:
            vals[spec.signals["ballast"].name] = veh.ballast
        jets = spec.signals.get("jets", [])
        # the jets as CAN commanded them, else what the autopilot drives (0 disarmed)
        applied = self.jets_applied if self.thr_active else [veh.pwm] * len(jets)
        for sig, v in zip(jets, applied):
            vals[sig.name] = clamp_to_signal(sig, round(v))
        if "timed_out" in spec.signals:
            vals[spec.signals["timed_out"].name] = int(not self.thr_active and self.timeouts > 0)
        self._send("status", vals)

    # -- receiving -------------------------------------------------------------------------
    def drain(self, now: float) -> None:
        from bridge.can_db import BadFrame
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
        self.veh._set_ballast("can", cmd, f"CAN {spec.name}")

    def _on_thruster(self, values: dict, now: float) -> None:
        spec = self.map.get("thruster")
        veh = self.veh
        jets = [sign * values[s.name] for s, sign in zip(spec.signals["jets"], self.map.thruster_signs)]
        self.jets_applied = jets
        if self.opt.thrust == "mean":
            pwm = sum(jets) / len(jets)
        else:
            pwm = jets[[s.name for s in spec.signals["jets"]].index(self.opt.thrust)]
        pwm = int(pwm) if float(pwm).is_integer() else float(pwm)
        self.counts["thruster_received"] += 1
        veh.log_command()
        if self.counts["thruster_received"] == 1:
            log.info("first CAN thruster command (%s)", spec.describe())
        if not self.thr_active and self.timeouts:
            log.info("thruster commands resumed")
        self.thr_active = True
        self.thr_t = now
        self.pwm = max(-100, min(100, pwm))

    def timed_out(self, t: float, timeout_s: float) -> None:
        """No thruster command for timeout_s: neutral, and the autopilot drives the plant again."""
        self.thr_active = False
        self.timeouts += 1
        self.veh.counts["override_timeouts"] += 1
        log.info("no CAN thruster command for %.1f s (t = %.2f s): thruster neutral", timeout_s, t)

    def summary(self) -> dict:
        out = dict(self.counts)
        if self.link is not None:
            out["link"] = dict(self.link.counters)
        if self.hub is not None:
            out["hub"] = self.hub.summary()
        out["jets_applied"] = list(self.jets_applied)
        return out


# --- the subcommand -----------------------------------------------------------------------

def cmd_vehicle(args) -> int:
    """depth-sim vehicle: 0 on a clean stop, 2 on a bad config/option/output, 3 on a bad endpoint."""
    from .vehicle_config import load_vehicle, with_sitl_overrides

    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                        stream=sys.stderr, format="%(asctime)s depth-sim vehicle %(levelname)s: %(message)s")
    vp, _cp, sitl = load_vehicle(args.config, with_sitl=True)
    sitl = with_sitl_overrides(sitl, getattr(args, "sitl", None))
    initial_depth = None
    if args.scenario:
        from .scenarios import SCENARIOS
        scn = SCENARIOS[args.scenario]
        initial_depth = scn.initial_depth_m
        vp = vp.with_(net_buoyancy_kg=scn.net_buoyancy_kg)
    if args.initial_depth is not None:
        initial_depth = args.initial_depth
    if args.net_buoyancy is not None:
        vp = vp.with_(net_buoyancy_kg=args.net_buoyancy)
    opts = VehicleOptions(endpoint=args.endpoint, speedup=args.speedup, lockstep_hz=args.lockstep,
                          faults=tuple(args.fault or ()), duration_s=args.duration, json_path=args.json,
                          trace_path=args.trace, initial_depth_m=initial_depth,
                          initial_tank_kg=args.initial_tank_kg, can=_can_options(args),
                          send_log_path=getattr(args, "send_log", None),
                          signing_key_file=getattr(args, "signing_key_file", None))
    try:
        veh = SimVehicle(vp, sitl, opts)
    except ValueError as e:          # ConfigError is a ValueError: both are "bad config/option"
        print(f"depth-sim: bad config: {e}", file=sys.stderr)
        return 2

    def on_signal(signum, _frame):
        veh.stop(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            veh.open()
        except EndpointError as e:
            print(f"depth-sim: {e}", file=sys.stderr)
            return 3
        except OutputError as e:
            print(f"depth-sim: {e}", file=sys.stderr)
            return 2
        veh.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def _can_options(args) -> CanOptions | None:
    roles = getattr(args, "can", None) or frozenset()
    hub = getattr(args, "can_hub", None)
    if not roles and hub is None:
        return None
    return CanOptions(roles=roles, hub_port=hub, connect=getattr(args, "can_connect", None),
                      config_path=getattr(args, "can_config", None), channel=getattr(args, "can_channel", None),
                      thrust=getattr(args, "can_thrust", None) or "mean")
