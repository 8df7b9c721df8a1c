"""depth-sim vehicle: a software-in-the-loop ArduSub autopilot plus the heave plant, over MAVLink 2.

The simulated autopilot speaks ArduSub's conventions (shared/notes/ardusub-mavlink.md)
and encodes everything with ``bridge.mavlink_link``, the codec the daemon uses:

* HEARTBEAT (MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA) at 1 Hz;
* SCALED_PRESSURE2 (press_abs in hPa), GLOBAL_POSITION_INT (relative_alt in mm, up
  positive; vz in cm/s, down positive) and SERVO_OUTPUT_RAW at [sitl] sensor_rate_hz;
* RC_CHANNELS_OVERRIDE honoured only from the GCS sysid and addressed to this sysid;
  the first thruster channel drives the plant's pwm_cmd; neutral after
  override_timeout_s without an override;
* COMMAND_LONG DO_SET_RELAY (valve/pump relays) and DO_SET_SERVO (ballast servo) set
  the ballast command (the most recent wins); every addressed COMMAND_LONG is ACKed.

Two ways to run:

Free-running (default).  Simulated time is ``(monotonic() - t0) * speedup``.  Every
periodic event (physics step, sensor sample, delayed send, heartbeat, override
timeout) sits on its own grid of simulated time (k / rate, never accumulated) and the
loop catches up on all events due, in time order, before reading the link.

Lockstep (``--lockstep RATE_HZ``).  Time does not run on the clock.  Protocol:

1. Heartbeats go out at 1 Hz wall time throughout.
2. Once any valid MAVLink message has been heard, the initial sample (time_boot_ms 0)
   is sent: SCALED_PRESSURE2 + GLOBAL_POSITION_INT + SERVO_OUTPUT_RAW, and repeated
   every 0.2 s wall until the first command tick.
3. A command tick is an RC_CHANNELS_OVERRIDE from the GCS sysid addressed to this
   sysid (whatever its channel values).  On each one, in arrival order: the override
   is applied (relay/servo commands that arrived before it are already applied), the
   plant advances by exactly 1/RATE_HZ (in n = round(physics_rate_hz / RATE_HZ)
   physics steps of 1/(RATE_HZ n)), and one SCALED_PRESSURE2 + GLOBAL_POSITION_INT
   with the exact new depth (no noise, resolution or delay) and time_boot_ms =
   round(ticks / RATE_HZ * 1000) goes out, followed by a SERVO_OUTPUT_RAW.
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
from bridge.mavlink_link import (EndpointError, SigningKeyError, load_signing_key, setup_signing, is_datagram, recv_datagram, ballast_to_servo_us, connect, depth_to_pressure_hpa,
                                 depth_to_relative_alt_mm, link_fd, mavlink, relays_to_ballast,
                                 servo_us_to_ballast, us_to_pwm_pct)
from .plant import HeavePlant, PlantState, VehicleParams

log = logging.getLogger("depth-sim.vehicle")

FAULT_KINDS = ("depth-dropout", "heartbeat-loss", "depth-nan", "depth-stuck")
RC_IGNORE = 65535
RC_RELEASE_HIGH = 65534           # channels 9-18: UINT16_MAX-1 releases, 0 and UINT16_MAX ignore
PWM_MIN_US, PWM_MAX_US = 1100, 1900
HEARTBEAT_PERIOD_S = 1.0
ARDUSUB_MODE_MANUAL = 19
TRACE_COLUMNS = ("t_s", "depth_m", "heave_m_s", "tank_kg", "pwm_cmd", "ballast_cmd")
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


def _as_int(x: float) -> int | None:
    if not math.isfinite(x) or x != int(x):
        return None
    return int(x)


class SimVehicle:
    """The simulated ArduSub + heave plant.  ``open()`` (or ``run()``) binds the link;
    ``run()`` loops until the duration or ``stop()``; both are single-threaded, but
    ``stop()`` may be called from another thread or a signal handler."""

    PLANT_SUBSTEPS = 1                  # RK4 substeps inside one physics step
    MAX_DRAIN = 500                     # messages read per pass
    MAX_EVENTS_PER_PASS = 20000         # catch-up bound, so the link is still read when far behind
    LOCKSTEP_PRESTART_REPEAT_S = 0.2
    LOCKSTEP_RESEND_S = 0.5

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
        self.sysid, self.compid, self.gcs_sysid = s["system_id"], s["component_id"], s["gcs_system_id"]
        self.sensor_rate = float(s["sensor_rate_hz"])
        self.phys_rate = float(s["physics_rate_hz"])
        self.phys_dt = 1.0 / self.phys_rate
        self.noise_m, self.resolution_m, self.delay_s = s["noise_m"], s["resolution_m"], s["delay_s"]
        self.surface_hpa = s["surface_pressure_hpa"]
        self.channels = list(s["thruster_channels"])
        if not self.channels:
            raise ConfigError("[sitl] thruster_channels must name at least one RC channel")
        self.override_timeout = s["override_timeout_s"]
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
        self.can: VehicleCan | None = None
        if opt.can is not None:
            if self.lockstep and opt.can.roles:
                raise ValueError("--lockstep works over MAVLink only: drop --can, or run free (--speedup)")
            self.can = VehicleCan(self, opt.can)

        # applied commands
        self.pwm = 0                     # thruster, percent, positive down
        self.override_active = False
        self.override_t = 0.0            # simulated time of the last override that set the thruster
        self.valve_on = False
        self.pump_on = False
        self.servo_us: int | None = None
        self.ballast_source = "none"     # "relay" | "servo": the most recent command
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
        self._n_hb = 0
        self._delayq: collections.deque = collections.deque()
        self._netq: list = []             # heap of (t_arrive, seq, t_stamp, depth, heave, nan): messages in flight
        self._net_seq = 0
        self._max_stamp_ms = -1           # the newest stamp sent: what a later one is compared with
        self._send_log = None
        self._n_depth_msgs = 0
        self._n_cmds = 0
        self._stuck: dict[int, tuple[float, float]] = {}
        # lockstep
        self._ticks = 0
        self._last_sample: tuple[float, float, float, bool, bool] | None = None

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
            self._send_log.write("kind,n,stamp_ms,depth_m,peer,mono_s\n")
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
            setup_signing(conn, key, lambda name: True, self._refused_unsigned)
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
        log.info("vehicle %d/%d on %s, %s; sensors %g Hz, physics %g Hz; depth %.3f m, tank %.1f g, "
                 "net buoyancy %.1f g%s%s", self.sysid, self.compid, self.endpoint, mode, self.sensor_rate,
                 self.phys_rate, self.initial["depth_m"], self.initial["tank_kg"] * 1e3,
                 self.vp.net_buoyancy_kg * 1e3,
                 f", duration {self.opt.duration_s:g} s" if self.opt.duration_s else "",
                 ("; faults " + ", ".join(map(str, self.opt.faults))) if self.opt.faults else "")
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
        log.info("stopped (%s) at t = %.3f s: depth %.3f m, heave %+.3f m/s, tank %.2f g; %d overrides, "
                 "%d commands, %d ignored, %d bad packets", self.exit_reason, st.t_s, st.depth_m, st.heave_m_s,
                 st.tank_kg * 1e3, self.counts["overrides_received"], self.counts["commands_acked"],
                 sum(self.ignored.values()), self.counts["bad_packets"])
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

    def summary(self) -> dict[str, Any]:
        st = self.plant.state
        c = self.counts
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
            "applied": {
                "pwm_cmd": self.pwm,
                "thruster_us": self._thruster_us(),
                "override_active": self.override_active,
                "ballast_cmd": self.ballast,
                "ballast_source": self.ballast_source,
                "valve_on": self.valve_on,
                "pump_on": self.pump_on,
                "ballast_servo_us": self._ballast_servo_us(),
            },
            "counters": {
                "messages_received": c["messages_received"],
                "overrides_received": c["overrides_received"],
                "override_values_ignored": c["override_values_ignored"],
                "override_timeouts": c["override_timeouts"],
                "command_ticks": self._ticks if self.lockstep else 0,
                "commands_acked": c["commands_acked"],
                "commands_accepted": c["commands_accepted"],
                "commands_denied": c["commands_denied"],
                "commands_unsupported": c["commands_unsupported"],
                "ignored": dict(self.ignored),
                "bad_packets": c["bad_packets"],
                "other_messages": dict(self.by_type),
                "heartbeats_sent": c["heartbeats_sent"],
                "heartbeats_suppressed": c["heartbeats_suppressed"],
                "depth_samples_sent": c["depth_samples_sent"],
                "depth_samples_dropped": c["depth_samples_dropped"],
                "depth_samples_resent": c["depth_samples_resent"],
                "depth_samples_lost": c["depth_samples_lost"],
                "depth_samples_duplicated": c["depth_samples_duplicated"],
                "depth_messages_late": c["depth_messages_late"],
                "depth_messages_repeated": c["depth_messages_repeated"],
                "servo_outputs_sent": c["servo_outputs_sent"],
                "late_passes": c["late_passes"],
            },
            **({"can": self.can.summary()} if self.can is not None else {}),
        }

    # -- free-running --------------------------------------------------------------

    def _run_free(self) -> None:
        self.clock = clock = Clock(self.opt.speedup)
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
        t = min(self._n_sample / self.sensor_rate, self._n_hb * HEARTBEAT_PERIOD_S)
        if self._delayq:
            t = min(t, self._delayq[0][0])
        if self._netq:
            t = min(t, self._netq[0][0])
        if self.override_active:
            t = min(t, self.override_t + self.override_timeout)
        return t

    def _advance_to(self, t: float) -> bool:
        """Handle every event due at or before simulated time t, in time order (ties:
        physics, override timeout, sample, send, heartbeat).  False if the pass bound hit."""
        inf = math.inf
        pr, sr = self.phys_rate, self.sensor_rate
        q, nq = self._delayq, self._netq
        for _ in range(self.MAX_EVENTS_PER_PASS):
            tp = (self._n_phys + 1) / pr
            to = self.override_t + self.override_timeout if self.override_active else inf
            ts = self._n_sample / sr
            tq = q[0][0] if q else inf
            tn = nq[0][0] if nq else inf
            th = self._n_hb * HEARTBEAT_PERIOD_S
            te = min(tp, to, ts, tq, tn, th)
            if te > t:
                return True
            if tp == te:
                self._physics_step()
            elif to == te:
                self._override_timed_out(te)
            elif ts == te:
                self._sample(te)
            elif tq == te:
                self._send_delayed()
            elif tn == te:
                _, _, t_stamp, depth, heave, nan = heapq.heappop(nq)
                self._send_depth(t_stamp, depth, heave, nan)
            else:
                self._n_hb += 1
                self._heartbeat(te)
        return False

    def _physics_step(self) -> None:
        n = self._n_phys
        if self._trace is not None:
            self._trace_row(n / self.phys_rate)
        self.plant.advance(self.phys_dt, self.ballast, self.pwm)
        self._n_phys = n + 1
        self.plant.state.t_s = self._n_phys / self.phys_rate     # no accumulated float drift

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
            self._send_delayed()
        self._send_servo_output(ts)

    def _send_delayed(self) -> None:
        t_send, depth, heave, nan = self._delayq.popleft()
        if self._fault_active("depth-dropout", t_send):
            self.counts["depth_samples_dropped"] += 1
            return
        self._to_link(t_send, depth, heave, nan)

    def _to_link(self, t: float, depth: float, heave: float, nan: bool) -> None:
        """The autopilot sends a depth message stamped t; the link may lose, delay or duplicate it."""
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
                self._send_depth(t, depth, heave, nan)
            return
        for _ in range(copies):
            heapq.heappush(self._netq, (t + float(rng.uniform(0.0, self.link_jitter_s)), self._net_seq,
                                        t, depth, heave, nan))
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
                self._heartbeat(self.sim_t)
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
        if self.override_active and t0 >= self.override_t + self.override_timeout:
            self._override_timed_out(t0)
        if self._trace is not None:
            self._trace_row(t0)
        for _ in range(self._nsub):
            self.plant.advance(self._sub_dt, self.ballast, self.pwm)
        self._ticks += 1
        self.sim_t = t = self._ticks / self._rate
        self.plant.state.t_s = t
        st = self.plant.state
        depth, heave, nan = self._sensor_faults(t, st.depth_m, st.heave_m_s)
        self._last_sample = (t, depth, heave, nan, self._fault_active("depth-dropout", t))
        self._send_sample(self._last_sample)
        self._next_send = time.monotonic() + self.LOCKSTEP_RESEND_S
        if self.opt.duration_s is not None and t >= self.opt.duration_s - 1e-9:
            self.stop("duration")

    def _first_contact(self) -> None:
        st = self.plant.state
        self._last_sample = (0.0, st.depth_m, st.heave_m_s, False, False)
        self._send_sample(self._last_sample)
        self._next_send = time.monotonic() + self.LOCKSTEP_PRESTART_REPEAT_S
        log.info("peer heard: sending the initial sample until the first command tick")

    def _send_sample(self, sample, resend: bool = False) -> None:
        t, depth, heave, nan, dropped = sample
        if resend:
            self.counts["depth_samples_resent"] += 1
            log.debug("no command tick for %.1f s: re-sending the sample of t = %.3f s", self.LOCKSTEP_RESEND_S, t)
        if dropped:
            self.counts["depth_samples_dropped"] += 1
        else:
            self._send_depth(t, depth, heave, nan)
        self._send_servo_output(t)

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

    def _send_depth(self, t: float, depth: float, heave: float, nan: bool) -> None:
        """Send one depth message stamped t (SCALED_PRESSURE2 + GLOBAL_POSITION_INT, and the CAN frame)."""
        mono = time.monotonic()             # before the send: the receiver may stamp it before we return
        ms = int(round(t * 1000.0)) & 0xFFFFFFFF
        # What a receiver that keeps the newest stamp will see: older (late) or the same (repeated).
        if ms < self._max_stamp_ms:
            self.counts["depth_messages_late"] += 1
        elif ms == self._max_stamp_ms:
            self.counts["depth_messages_repeated"] += 1
        else:
            self._max_stamp_ms = ms
        press = math.nan if nan else depth_to_pressure_hpa(depth, self.surface_hpa, self.vp.rho_kg_m3,
                                                            self.vp.g_m_s2)
        rel = max(-2**31, min(2**31 - 1, depth_to_relative_alt_mm(depth)))
        vz = max(-32768, min(32767, int(round(heave * 100.0))))
        mav = self.conn.mav
        mav.scaled_pressure2_send(ms, press, 0.0, 1500, 0)
        mav.global_position_int_send(ms, 0, 0, 0, rel, 0, 0, vz, 0)
        if self.can is not None and self.can.depth_on:
            self.can.send_depth(depth, nan)
        self.counts["depth_samples_sent"] += 1
        if self._send_log is not None:
            # peer 0: no MAVLink peer heard yet, so the UDP message went nowhere (CAN frames still did)
            self._send_log.write(f"depth,{self._n_depth_msgs},{ms},{math.nan if nan else depth!r},"
                                 f"{int(self.heard_peer)},{mono!r}\n")
        self._n_depth_msgs += 1

    def log_command(self) -> None:
        """A thruster command arrived (MAVLink override or CAN frame): note when, for the latency figures."""
        if self._send_log is not None:
            self._send_log.write(f"cmd,{self._n_cmds},,,{int(self.heard_peer)},{time.monotonic()!r}\n")
        self._n_cmds += 1

    def _thruster_us(self) -> int:
        return 1500 + 4 * self.pwm

    def _ballast_servo_us(self) -> int:
        if self.ballast_source == "servo" and self.servo_us is not None:
            return self.servo_us
        return ballast_to_servo_us(self.ballast, *self.servo_levels)

    def _send_servo_output(self, t: float) -> None:
        vals = [0] * 16
        if self.ballast_servo <= 16:
            vals[self.ballast_servo - 1] = max(0, min(65535, self._ballast_servo_us()))
        us = self._thruster_us()
        for ch in self.channels:
            if ch <= 16:
                vals[ch - 1] = us
        self.conn.mav.servo_output_raw_send(int(round(t * 1e6)) & 0xFFFFFFFF, 0, *vals)
        self.counts["servo_outputs_sent"] += 1
        if self.can is not None and not self._fault_active("heartbeat-loss", t):
            self.can.send_status()

    def _heartbeat(self, t: float) -> None:
        if self._fault_active("heartbeat-loss", t):
            self.counts["heartbeats_suppressed"] += 1
            return
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     base, ARDUSUB_MODE_MANUAL, mavlink.MAV_STATE_ACTIVE)
        self.counts["heartbeats_sent"] += 1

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
        if mtype == "RC_CHANNELS_OVERRIDE":
            if self._on_override(msg, now) and self.lockstep:
                self._tick()
        elif mtype == "COMMAND_LONG":
            self._on_command(msg)
        else:
            self.by_type[mtype] += 1

    def _refused_unsigned(self, name: str) -> None:
        self.ignored["unsigned_" + name.lower()] += 1
        self._once("unsigned:" + name, logging.WARNING, "ignoring unsigned or wrongly signed %s (counted; not "
                   "logged again)", name)

    def _ignore(self, reason: str, msg) -> None:
        self.ignored[reason] += 1
        self._once("ignored:" + reason, logging.WARNING, "ignoring %s from %d/%d: %s (counted; not logged again)",
                   msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), reason.replace("_", " "))

    def _on_override(self, msg, now: float) -> bool:
        """Apply an RC override; True if it counts (from the GCS, addressed to us)."""
        if msg.get_srcSystem() != self.gcs_sysid:
            self._ignore("rc_override_wrong_sysid", msg)
            return False
        if msg.target_system != self.sysid:
            self._ignore("rc_override_wrong_target", msg)
            return False
        self.counts["overrides_received"] += 1
        self.log_command()
        if self.counts["overrides_received"] == 1:
            log.info("first RC override from %d/%d", msg.get_srcSystem(), msg.get_srcComponent())
        ch = self.channels[0]
        v = getattr(msg, f"chan{ch}_raw")
        if ch <= 8:
            ignore, release = v == RC_IGNORE, v == 0
        else:
            ignore, release = v in (0, RC_IGNORE), v == RC_RELEASE_HIGH
        if ignore:
            self.counts["override_values_ignored"] += 1
            return True
        if release:
            if self.override_active or self.pwm:
                log.info("RC override released on channel %d: thruster neutral", ch)
            self.override_active = False
            self._set_pwm(0)
            return True
        us = max(PWM_MIN_US, min(PWM_MAX_US, v))
        pct = max(-100, min(100, int(round(us_to_pwm_pct(us)))))
        if not self.override_active and self.counts["override_timeouts"]:
            log.info("RC override resumed")
        self.override_active = True
        self.override_t = now
        self._set_pwm(pct)
        return True

    def _set_pwm(self, pct: int) -> None:
        if pct != self.pwm:
            log.debug("thruster %+d %% -> %+d %%", self.pwm, pct)
        self.pwm = pct

    def _override_timed_out(self, t: float) -> None:
        self.override_active = False
        self.counts["override_timeouts"] += 1
        log.info("no RC override for %.1f s (t = %.2f s): thruster neutral", self.override_timeout, t)
        self._set_pwm(0)

    def _on_command(self, msg) -> None:
        if msg.target_system != self.sysid or msg.target_component not in (self.compid, 0):
            self._ignore("command_wrong_target", msg)
            return
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_DO_SET_RELAY:
            result = self._do_set_relay(msg.param1, msg.param2)
        elif cmd == mavlink.MAV_CMD_DO_SET_SERVO:
            result = self._do_set_servo(msg.param1, msg.param2)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
            log.debug("command %d unsupported", cmd)
        key = {mavlink.MAV_RESULT_ACCEPTED: "commands_accepted", mavlink.MAV_RESULT_DENIED: "commands_denied",
               mavlink.MAV_RESULT_UNSUPPORTED: "commands_unsupported"}[result]
        self.counts[key] += 1
        self.counts["commands_acked"] += 1
        self.conn.mav.command_ack_send(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _set_ballast(self, source: str, cmd: int, what: str) -> None:
        if cmd != self.ballast or source != self.ballast_source:
            log.info("%s: ballast %+d -> %+d (%s)", what, self.ballast, cmd, source)
        self.ballast_source = source
        self.ballast = cmd

    def _do_set_relay(self, p1: float, p2: float) -> int:
        inst, setting = _as_int(p1), _as_int(p2)
        if inst not in (self.valve_relay, self.pump_relay) or setting not in (0, 1):
            log.info("DO_SET_RELAY %g %g denied (relays: valve %d, pump %d; setting 0 or 1)",
                     p1, p2, self.valve_relay, self.pump_relay)
            return mavlink.MAV_RESULT_DENIED
        on = bool(setting)
        if inst == self.valve_relay:
            self.valve_on = on
        if inst == self.pump_relay:
            self.pump_on = on
        name = "valve" if inst == self.valve_relay else "pump"
        self._set_ballast("relay", relays_to_ballast(self.valve_on, self.pump_on),
                          f"relay {inst} ({name}) {'on' if on else 'off'}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _do_set_servo(self, p1: float, p2: float) -> int:
        num = _as_int(p1)
        if num != self.ballast_servo or not math.isfinite(p2) or not 0 <= p2 <= 65535:
            log.info("DO_SET_SERVO %g %g denied (ballast servo %d)", p1, p2, self.ballast_servo)
            return mavlink.MAV_RESULT_DENIED
        us = int(round(p2))
        self.servo_us = us
        self._set_ballast("servo", servo_us_to_ballast(us, *self.servo_levels), f"servo {num} {us} us")
        return mavlink.MAV_RESULT_ACCEPTED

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
    counter); the thruster command is an override like MAVLink's, neutralised
    after [sitl] override_timeout_s without one.  The plant's 1-DoF thrust is
    the mean of the jets (or one jet's).  Optionally hosts the socketcand hub.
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
        self.jets_by_can = False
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
        applied = self.jets_applied if self.jets_by_can and veh.override_active else [veh.pwm] * len(jets)
        if not veh.override_active:
            applied = [0] * len(jets)
        for sig, v in zip(jets, applied):
            vals[sig.name] = clamp_to_signal(sig, round(v))
        if "timed_out" in spec.signals:
            vals[spec.signals["timed_out"].name] = int(not veh.override_active and veh.counts["override_timeouts"] > 0)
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
        self.jets_by_can = True
        if self.opt.thrust == "mean":
            pwm = sum(jets) / len(jets)
        else:
            pwm = jets[[s.name for s in spec.signals["jets"]].index(self.opt.thrust)]
        pwm = int(pwm) if float(pwm).is_integer() else float(pwm)
        self.counts["thruster_received"] += 1
        veh.log_command()
        if self.counts["thruster_received"] == 1:
            log.info("first CAN thruster command (%s)", spec.describe())
        if not veh.override_active and veh.counts["override_timeouts"]:
            log.info("thruster commands resumed")
        veh.override_active = True
        veh.override_t = now
        veh._set_pwm(max(-100, min(100, pwm)))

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
    from .vehicle_config import load_vehicle

    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                        stream=sys.stderr, format="%(asctime)s depth-sim vehicle %(levelname)s: %(message)s")
    vp, _cp, sitl = load_vehicle(args.config, with_sitl=True)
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
