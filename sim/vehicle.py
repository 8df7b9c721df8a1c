"""depth-sim vehicle: a software-in-the-loop ArduSub autopilot plus the heave plant, over MAVLink 2.

``SimVehicle`` is the vehicle proper: it owns the heave plant and the MAVLink link
(signing included) and drives everything in simulated time, free-running or in
lockstep.  Its parts, each in a module of its own:

* sim/autopilot.py: the autopilot (arming, modes, parameters, failsafes, streams,
  relays and servos, its own depth hold: a real ArduSub's defaults, each with a
  [sitl] switch), with no sockets and no clock;
* sim/sensor_link.py: the depth sensor ([sitl] sensor_rate_hz, noise, resolution,
  delay), the injected faults, and the impairments of the link (loss, jitter,
  duplication);
* sim/vehicle_can.py: the CAN side;
* sim/vehicle_trace.py: the output files (--trace, --send-log, --json);
* sim/vehicle_cli.py: the command line, ``depth-sim vehicle``.

Everything is encoded with ``bridge.common.mavlink_codec``, the codec the daemon uses.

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
CAN thruster commands (sim/vehicle_can.py) are a separate thruster controller, not gated by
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
   SCALED_PRESSURE2 + GLOBAL_POSITION_INT with time_boot_ms = round(ticks / RATE_HZ
   * 1000) goes out, then a SERVO_OUTPUT_RAW.  Its depth is the exact new depth, or,
   with a sensor ([sitl] noise_m, resolution_m or delay_s not 0), the newest
   reading the sensor delivered by then (the true depth measured at each tick,
   delay_s late).  The autopilot's depth loop runs once per tick.
4. If no tick has arrived for 0.5 s wall since the last sample went out, the last
   sample is re-sent unchanged (same time_boot_ms), and again every 0.5 s.
5. Fault windows count simulated seconds since the first tick (no fault before it).
"""
from __future__ import annotations

import collections
import errno
import logging
import math
import os
import select
import time
from dataclasses import dataclass
from typing import Any

from bridge.common.clock import Clock
from bridge.common.errors import ConfigError, EndpointError, SigningKeyError
from bridge.common.mavlink_codec import (connect, is_datagram, link_fd, load_signing_key, recv_datagram,
                                         relays_to_ballast, servo_us_to_ballast, setup_signing)
from .autopilot import DEPTH_MESSAGES, HANDLED_TYPES, Autopilot, DepthReading
from .plant import HeavePlant, PlantState, VehicleParams
from .sensor_link import DepthLink, DepthSensor, Fault, FaultSchedule
from .vehicle_can import CanOptions, VehicleCan
from .vehicle_trace import OutputError, SendLog, VehicleTrace, check_summary_path, write_summary

log = logging.getLogger("depth-sim.vehicle")

HEARTBEAT_PERIOD_S = 1.0          # lockstep: wall-clock heartbeat period
# MAVLink 2 signing on: besides the commands bridge.common.mavlink_codec always refuses unsigned,
# these change what the vehicle does and are refused unsigned too.
SIGNED_ONLY = frozenset({"SET_MODE", "REQUEST_DATA_STREAM"})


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
    can: CanOptions | None = None          # the CAN side (see VehicleCan); None: MAVLink only
    send_log_path: str | None = None       # CSV of every depth message sent and command received (latency)
    signing_key_file: str | None = None    # MAVLink 2 signing: sign everything, obey only signed commands


class SimVehicle:
    """The simulated ArduSub + heave plant.  ``open()`` (or ``run()``) binds the link;
    ``run()`` loops until the duration or ``stop()``; both are single-threaded, but
    ``stop()`` may be called from another thread or a signal handler.

    To its CAN side (sim/vehicle_can.py) it is a ``CanHost``: ``wake``, ``set_ballast``
    and ``log_command`` are the whole of what the CAN side calls."""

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
        self.lockstep = opt.lockstep_hz is not None
        # lockstep: fault windows count from the first command tick
        self.faults = FaultSchedule(opt.faults, started=not self.lockstep)
        self.sensor = DepthSensor(s["noise_m"], s["resolution_m"], s["delay_s"], s["seed"], self.faults)
        self.depth_link = DepthLink(s["depth_loss"], s["depth_jitter_s"], s["depth_duplicate"], s["seed"])
        if self.lockstep and self.depth_link.impaired:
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
            self.can = VehicleCan(self, opt.can, (self.surface_hpa, vp.rho_kg_m3, vp.g_m_s2))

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
        self._trace: VehicleTrace | None = None
        self._wall0 = None
        self.sim_t = 0.0                 # simulated time of the last event handled
        # free-running grids
        self.clock: Clock | None = None
        self._n_phys = 0
        self._n_sample = 0
        self._next_stream: dict[str, float] = {}   # stream message -> simulated time it is next due
        self._max_stamp_ms: dict[str, int] = {}   # per depth message: the newest stamp sent
        self._send_log: SendLog | None = None
        # lockstep
        self._ticks = 0
        self._last_sample: tuple[float, DepthReading, bool] | None = None

    # -- life cycle ----------------------------------------------------------------

    def open(self) -> None:
        """Bind/connect the link and open the trace; EndpointError or OutputError if impossible."""
        if self.conn is not None:
            return
        if self.opt.trace_path:
            self._trace = VehicleTrace(self.opt.trace_path)
        if self.opt.send_log_path:
            self._send_log = SendLog(self.opt.send_log_path)
        if self.opt.json_path:
            check_summary_path(self.opt.json_path)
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

    def wake(self) -> None:
        """Wake the loop from its wait (the CAN side calls this from its thread when a frame arrives)."""
        if self._wake_w >= 0:
            os.write(self._wake_w, b"c")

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
            # The summary's pwm_cmd is the thrust in force at exit.  A physics step takes the
            # autopilot's output when it runs, and the free-running loop runs the steps due only
            # when it next wakes (at the next sample, stream message or received message); an
            # output changed since the last step (an override timeout or a failsafe fired by a
            # depth reading, a command) is already on SERVO_OUTPUT_RAW and in force.
            self.pwm = self._plant_pwm()
            self._finish()
        return self.summary()

    def _finish(self) -> None:
        if self.can is not None:
            self.can.close()
        if self._trace is not None:
            self._trace.close()
            self._trace = None
        if self._send_log is not None:
            self._send_log.close()
            self._send_log = None
        if self.opt.json_path:
            write_summary(self.opt.json_path, self.summary())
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
        c, a = self.counts.copy(), self.ap.counters
        c.update(self.depth_link.counts)
        can_timeouts = self.can.timeouts if self.can is not None else 0
        return {"messages_received": c["messages_received"], **{k: a[k] for k in self.AP_COUNTERS},
                "override_timeouts": can_timeouts + a["override_timeouts"],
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
        return min(t, self.sensor.next_delivery_s(), self.depth_link.next_arrival_s())

    def _advance_to(self, t: float) -> bool:
        """Handle every event due at or before simulated time t, in time order (ties:
        physics, sample, delivery, link, stream messages).  False if the pass bound hit."""
        inf = math.inf
        pr, sr = self.phys_rate, self.sensor_rate
        sensor, link, streams = self.sensor, self.depth_link, self._next_stream
        for _ in range(self.MAX_EVENTS_PER_PASS):
            tp = (self._n_phys + 1) / pr
            ts = self._n_sample / sr
            tq = sensor.next_delivery_s()
            tn = link.next_arrival_s()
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
                self._send_depth(*link.pop())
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
        if self.can is not None:
            self.can.check_timeout(t, self.can_timeout_s)
        self.pwm = self._plant_pwm()
        if self._trace is not None:
            self._trace.row(t, self.plant.state, self.pwm, self.ballast)
        self.plant.advance(self.phys_dt, self.ballast, self.pwm)
        self._n_phys = n + 1
        self.plant.state.t_s = self._n_phys / self.phys_rate     # no accumulated float drift

    def _plant_pwm(self) -> float:
        """What drives the thrusters: fresh CAN commands, else the autopilot's output."""
        can_pwm = self.can.thrust_pwm() if self.can is not None else None
        if can_pwm is not None:
            return can_pwm
        pct = (self.ap.motor_us() - 1500) * self.pct_per_us
        return int(pct) if float(pct).is_integer() else pct

    def _sample(self, ts: float) -> None:
        """Measure the depth at ts (noise, resolution, sensor faults) and queue it for ts + delay."""
        self._n_sample += 1
        st = self.plant.state
        self.sensor.sample(ts, st.depth_m, st.heave_m_s)
        while self.sensor.next_delivery_s() <= ts:
            self._deliver()
        if self.sensor_streams:
            self._send_stream("SERVO_OUTPUT_RAW", ts)
        if self.can is not None and not self.faults.active("heartbeat-loss", ts):
            self.can.send_status(self.plant.state.tank_kg, self.ballast, self.pwm)

    def _deliver(self) -> None:
        """A reading reaches the autopilot (after the sensor delay); the CAN depth frame goes
        out, and in the old "sensor" model its SCALED_PRESSURE2 + GLOBAL_POSITION_INT."""
        t_send, depth, heave, nan = self.sensor.pop()
        reading = DepthReading(t_send, depth, heave, nan)
        self._send_out(self.ap.on_depth(reading), t_send)
        dropped = self.faults.active("depth-dropout", t_send)
        if self.can is not None and self.can.depth_on and not dropped:
            self.can.send_depth(depth, nan)
            if self._send_log is not None:
                self._send_log.depth(int(round(t_send * 1000.0)), depth, True, time.monotonic(), "CAN")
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
        if name in DEPTH_MESSAGES and self.faults.active("depth-dropout", t):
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
        for _ in range(self.depth_link.admit(key, t, msgs, depth)):
            self._send_depth(key, t, msgs, depth)

    # -- lockstep --------------------------------------------------------------------

    def _run_lockstep(self) -> None:
        self._rate = rate = float(self.opt.lockstep_hz)
        self._tick_dt = 1.0 / rate
        self._nsub = max(1, int(round(self.phys_rate / rate)))
        self._sub_dt = self._tick_dt / self._nsub
        sn = self.sensor
        self._lockstep_sensor = sn.noise_m > 0 or sn.resolution_m > 0 or sn.delay_s > 0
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
            self._trace.row(t0, self.plant.state, self.pwm, self.ballast)
        for _ in range(self._nsub):
            self.plant.advance(self._sub_dt, self.ballast, self.pwm)
        self._ticks += 1
        self.faults.started = True           # fault windows count from the first tick
        self.sim_t = t = self._ticks / self._rate
        self.plant.state.t_s = t
        st = self.plant.state
        if self._lockstep_sensor:
            reading = self._sensed(t, st.depth_m, st.heave_m_s)
        else:
            depth, heave, nan = self.faults.apply_to_sensor(t, st.depth_m, st.heave_m_s)
            reading = DepthReading(t, depth, heave, nan)
        self._send_out(self.ap.on_depth(reading), t)
        self._last_sample = (t, reading, self.faults.active("depth-dropout", t))
        self._send_sample(self._last_sample)
        self._next_send = time.monotonic() + self.LOCKSTEP_RESEND_S
        if self.opt.duration_s is not None and t >= self.opt.duration_s - 1e-9:
            self.stop("duration")

    def _sensed(self, t: float, depth_m: float, heave_m_s: float) -> DepthReading:
        """Lockstep through the sensor ([sitl] noise_m, resolution_m, delay_s): the true state at
        t is measured and queued, and the tick's sample is the newest reading delivered by t,
        stamped t.  At the first tick the delay line is filled with the initial state, measured
        at 0 and once a tick before it over the delay, so every tick has a reading whatever the
        delay."""
        sensor = self.sensor
        if self._ticks == 1:
            back = int(math.ceil(sensor.delay_s * self._rate - 1e-9))
            for i in range(back, 0, -1):
                sensor.sample(t - i * self._tick_dt, self._initial_state[0], self._initial_state[1])
        sensor.sample(t, depth_m, heave_m_s)
        got = None
        while sensor.next_delivery_s() <= t + 1e-9:
            got = sensor.pop()
        if got is None:                      # (no delay line: cannot happen with the fill above)
            return self._last_sample[1]
        _, depth, heave, nan = got
        return DepthReading(t, depth, heave, nan)

    def _first_contact(self) -> None:
        st = self.plant.state
        self._initial_state = (st.depth_m, st.heave_m_s)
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

    # -- sending ---------------------------------------------------------------------------

    def _send_out(self, msgs: list, t: float) -> None:
        """Put the autopilot's answers on the link (a HEARTBEAT not during heartbeat-loss)."""
        for m in msgs:
            if m.get_type() == "HEARTBEAT":
                if self.faults.active("heartbeat-loss", t):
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
        if self._send_log is not None:
            # peer 0: no MAVLink peer heard yet, so the UDP message went nowhere (CAN frames still did)
            self._send_log.depth(ms, depth, self.heard_peer, mono, key)

    def log_command(self) -> None:
        """A thruster command arrived (MAVLink override or CAN frame): note when, for the latency figures."""
        if self._send_log is not None:
            self._send_log.command(self.heard_peer, time.monotonic())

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
                self.set_ballast("relay", relays_to_ballast(ap_.relay_on[self.valve_relay],
                                                             ap_.relay_on[self.pump_relay]),
                                  f"relay {n} ({name}) {'on' if ap_.relay_on[n] else 'off'}")
            elif kind == "servo" and n == self.ballast_servo:
                us = ap_.servo_out[n]
                self.set_ballast("servo", servo_us_to_ballast(us, *self.servo_levels), f"servo {n} {us} us")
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

    def set_ballast(self, source: str, cmd: int, what: str) -> None:
        """A ballast command (-1 eject, 0 stop, +1 inject) from a relay, a servo or CAN: the most
        recent wins."""
        if cmd != self.ballast or source != self.ballast_source:
            log.info("%s: ballast %+d -> %+d (%s)", what, self.ballast, cmd, source)
        self.ballast_source = source
        self.ballast = cmd

    # -- misc ----------------------------------------------------------------------------------

    def _once(self, key: str, level: int, fmt: str, *args) -> None:
        if key not in self._logged_once:
            self._logged_once.add(key)
            log.log(level, fmt, *args)
