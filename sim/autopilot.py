"""The simulated ArduSub autopilot: its state and behaviour, with no sockets and no clock.

``Autopilot`` owns what a real ArduSub (4.5-era, hardware build) keeps: armed or
not, the flight mode, the parameters, the stream intervals, the failsafe timers,
the RC channel values in force, the relays and servo outputs, and its own depth
loop (ALT_HOLD, SURFACE).  It is driven by decoded MAVLink messages
(``handle``), simulated time (``update``) and depth-sensor readings
(``on_depth``); each returns the messages the autopilot sends in answer
(COMMAND_ACK, STATUSTEXT, PARAM_VALUE, MESSAGE_INTERVAL, an early HEARTBEAT on
a mode change), as pymavlink message objects, for the caller to put on the link.
``build`` makes a stream message from the state at a given time.  The parameter
table it boots with is sim/autopilot_params.py's.  sim/vehicle.py wires it to the
link and to the heave plant; the facts both ends share are in
bridge/common/ardusub.py.

What is modelled, each fact from ArduPilot's source (file: function):

* Arming (AP_Arming_Sub::arm/disarm, GCS_Common handle_command_component_arm_disarm):
  boots disarmed in MANUAL unless [sitl] says otherwise; COMMAND_LONG/INT
  MAV_CMD_COMPONENT_ARM_DISARM p1 1/0, ACCEPTED when already in that state,
  FAILED with "PreArm: <text>" (CRITICAL) when [sitl] prearm_failure is set (p2
  2989 forces); "Arming motors" / "Disarming motors" (INFO).  While disarmed the
  pre-arm failure is repeated every 30 s (AP_Arming::update).
* Modes (Sub::set_mode, GCS_MAVLINK::handle_set_mode/_set_mode_common): SET_MODE is
  answered with a COMMAND_ACK whose command is 11 (the message id), DO_SET_MODE
  with its own ACK; base_mode must carry CUSTOM_MODE_ENABLED (else DENIED); an
  unknown number is FAILED with "No such mode N"; AUTO/GUIDED/CIRCLE/POSHOLD need a
  position ("Mode change failed: X requires position"); ALT_HOLD and SURFACE need
  the depth sensor ("Depth sensor is not connected.").  SURFTRAK and MOTOR_DETECT
  are not modelled and refused ("Flight mode change failed X").  A change sends a
  HEARTBEAT at once and no STATUSTEXT.  MAV_CMD_NAV_LAND enters SURFACE.
* HEARTBEAT (GCS_MAVLINK_Sub::base_mode/vehicle_system_status): SUBMARINE,
  ARDUPILOTMEGA, SAFETY_ARMED only while armed, CRITICAL while a failsafe is
  active (armed or not), else ACTIVE armed / STANDBY disarmed.
* Channel 3 (mode_manual.cpp, mode_althold.cpp, Attitude.cpp): MANUAL, STABILIZE
  and ACRO pass norm_input() (above 1500 is up) to the thrusters; ALT_HOLD reads
  it as a climb rate with a dead band of THR_DZ x joystick gain control units and
  PILOT_SPEED_UP/DN limits, and runs the depth loop of controller/ardusub.py
  (AC_PosControl's z cascade) on the autopilot's own depth; SURFACE climbs at
  WPNAV_SPEED_UP and switches to ALT_HOLD once surfaced (mode_surface.cpp,
  surface_bottom_detector.cpp).  Disarmed, every mode outputs neutral (1500 us).
* RC_CHANNELS_OVERRIDE (GCS_MAVLINK_Sub::handle_message): from SYSID_MYGCS only,
  target not checked; 1-8: 65535 ignore, 0 release; 9-16: 0/65535 ignore, 65534
  release; 17-18 unread.  With no RC receiver an expired (RC_OVERRIDE_TIME) or
  released override leaves the value where it was ([sitl]
  override_timeout_neutral = true restores the old neutral-on-timeout).
* MANUAL_CONTROL (joystick.cpp): from SYSID_MYGCS addressed to this sysid;
  rewrites channels 1-11 (z -> 3: 1500 + (z - 500) x 0.8 gain JS_THR_GAIN) every
  message, buttons ignored; it feeds the pilot-input and GCS failsafes.
* FS_PILOT_INPUT / FS_PILOT_TIMEOUT (failsafe.cpp failsafe_pilot_input_check, run
  armed or not; the SITL build compiles it out, the hardware build does not):
  "Lost manual control", neutral channels 1-6, disarm at 2; once per loss.
* FS_GCS_ENABLE / FS_GCS_TIMEOUT (failsafe_gcs_check): from the first HEARTBEAT,
  override or MANUAL_CONTROL of SYSID_MYGCS; "MYGCS: N, heartbeat lost" every 30 s
  of loss counted from boot; the action (2 disarm, 3 ALT_HOLD, 4 SURFACE; disarm if
  that mode is refused) only while armed, once per loss.
* Parameters (GCS_Param.cpp): PARAM_REQUEST_READ/LIST answered with PARAM_VALUE
  (AP types: INT8, INT16, REAL32); PARAM_SET of a known name is echoed; an unknown
  name, NaN or inf is ignored without an answer, as ArduPilot does.
* Streams (GCS_MAVLink_Parameters.cpp, GCS_Common set_message_interval,
  GCS_Param handle_request_data_stream): Sub's group rates (SR0_*);
  SET_MESSAGE_INTERVAL per message (0 default, -1 stop, us -> whole ms);
  REQUEST_DATA_STREAM resets every message of the group; GET_MESSAGE_INTERVAL;
  REQUEST_MESSAGE.  Only the messages in STREAMED (and HEARTBEAT) are modelled:
  asking for another is FAILED.
* Relays and servos (AP_Relay::enabled, AP_ServoRelayEvents::do_set_servo):
  DO_SET_RELAY needs RELAYn_PIN != -1 and RELAYn_FUNCTION = 1 (p2 0 off, 1 on,
  else toggle); DO_SET_SERVO only on an output whose SERVOn_FUNCTION is Disabled,
  RCPassThru, sprayer, gripper or RCIN1-16, else FAILED with "ServoRelayEvent:
  Channel N is already in use"; both work disarmed.
* Depth source (AP_Baro, Sub::get_alt_rel, GCS_Common send_scaled_pressure*): the
  depth is (p - BARO<primary+1>_GND_PRESS) / (9800 BARO_SPEC_GRAV); faults from
  [sitl]: a dry internal baro in SCALED_PRESSURE2 (the depth sensor then baro
  instance 2, in no SCALED_PRESSURE message), no depth sensor (relative_alt 0),
  home re-zeroed at every arming (relative_alt from the depth at arming).

Not modelled: attitude, RC receivers, buttons, missions, the leak, pressure and
temperature failsafes, battery, EKF failures.
"""
from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass
from typing import Any

from bridge.common import ardusub as ap
from bridge.common.mavlink_codec import depth_to_pressure_hpa, mavlink

from .autopilot_params import INT16, sub_params
from .autopilot_params import to_type as _to_type

log = logging.getLogger("depth-sim.autopilot")

M = mavlink
MANUAL, STABILIZE, ACRO = ap.SUB_MODES["MANUAL"], ap.SUB_MODES["STABILIZE"], ap.SUB_MODES["ACRO"]
ALT_HOLD, SURFACE = ap.SUB_MODES["ALT_HOLD"], ap.SUB_MODES["SURFACE"]
MODELLED_MODES = frozenset({MANUAL, STABILIZE, ACRO, ALT_HOLD, SURFACE})
# Mode::name() where it differs from the enum name
_MODE_TEXT_NAME = {ap.SUB_MODES["MOTOR_DETECT"]: "MOTORDETECT"}

# The stream messages this autopilot builds, and their groups.
STREAMED: dict[str, int] = {
    "SCALED_PRESSURE": M.MAV_DATA_STREAM_RAW_SENSORS,
    "SCALED_PRESSURE2": M.MAV_DATA_STREAM_RAW_SENSORS,
    "SYS_STATUS": M.MAV_DATA_STREAM_EXTENDED_STATUS,
    "SERVO_OUTPUT_RAW": M.MAV_DATA_STREAM_RC_CHANNELS,
    "RC_CHANNELS": M.MAV_DATA_STREAM_RC_CHANNELS,
    "GLOBAL_POSITION_INT": M.MAV_DATA_STREAM_POSITION,
    "VFR_HUD": M.MAV_DATA_STREAM_EXTRA2,
}
# The ones that carry the depth (the link impairments apply to these).
DEPTH_MESSAGES = frozenset({"SCALED_PRESSURE2", "GLOBAL_POSITION_INT", "VFR_HUD"})
HEARTBEAT_INTERVAL_S = 1.0

SEV = {M.MAV_SEVERITY_EMERGENCY: "EMERGENCY", M.MAV_SEVERITY_ALERT: "ALERT", M.MAV_SEVERITY_CRITICAL: "CRITICAL",
       M.MAV_SEVERITY_ERROR: "ERROR", M.MAV_SEVERITY_WARNING: "WARNING", M.MAV_SEVERITY_NOTICE: "NOTICE",
       M.MAV_SEVERITY_INFO: "INFO", M.MAV_SEVERITY_DEBUG: "DEBUG"}
RC_IGNORE, RC_RELEASE_HIGH = 65535, 65534
PREARM_REPEAT_S = 30.0          # AP_Arming PREARM_DISPLAY_PERIOD
GCS_WARN_REPEAT_S = 30.0        # failsafe_gcs_check's warning period
WPNAV_SPEED_UP_CM_S = 250.0     # AC_WPNav default: SURFACE's climb rate
SURFACE_HYSTERESIS_M = 0.05     # surface_bottom_detector.cpp: 5 cm buffer once surfaced
DRY_BARO_OFFSET_HPA = 0.3       # a dry internal baro reads about, not exactly, its calibration
INTERNAL_TEMP_CDEG = 3000       # SCALED_PRESSURE temperature of an internal (dry) baro
WATER_TEMP_CDEG = 1500          # the depth sensor's temperature
BATTERY_MV = 16000
SENSORS_BASE = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)


@dataclass(frozen=True)
class DepthReading:
    """One delivered depth-sensor reading: when it was measured, the depth (m, down) and heave
    rate (m/s, down) it says, and whether its pressure is a NaN (the depth-nan fault)."""
    t_s: float
    depth_m: float
    heave_m_s: float
    nan: bool = False


def _ms(t: float) -> int:
    return int(round(t * 1000.0)) & 0xFFFFFFFF


class Autopilot:
    """ArduSub as a state machine in simulated time (seconds since boot).

    ``sitl``: the validated [sitl] section; ``rho_kg_m3``, ``g_m_s2``: the water, for the
    depth sensor's pressure; ``depth_loop_rate_hz``: how often ``on_depth`` is called (the
    sensor rate, or the lockstep rate); ``fixed_intervals``: stream messages the caller sends
    at its own fixed period whatever is asked (the old "sensor" behaviour, lockstep).
    """

    def __init__(self, sitl: dict[str, Any], rho_kg_m3: float, g_m_s2: float, depth_loop_rate_hz: float,
                 fixed_intervals: dict[str, float] | None = None):
        s = sitl
        self.sysid, self.compid = s["system_id"], s["component_id"]
        self.rho, self.g = rho_kg_m3, g_m_s2
        self.surface_hpa = s["surface_pressure_hpa"]
        self.heave_channel = s["thruster_channels"][0]
        self.thruster_outputs = tuple(ch for ch in s["thruster_channels"] if ch <= 16)
        self.valve_relay, self.pump_relay, self.ballast_servo = s["valve_relay"], s["pump_relay"], s["ballast_servo"]
        self.prearm_failure = s["prearm_failure"]
        self.override_timeout_neutral = s["override_timeout_neutral"]
        self.dry_sp2, self.depth_sensor = s["sp2_dry_baro"], not s["no_depth_sensor"]
        self.home_reset_at_arming = s["home_reset_at_arming"]
        self.depth_loop_rate_hz = float(depth_loop_rate_hz)
        self.fixed_intervals = dict(fixed_intervals or {})
        # Baro instances: 0 internal; then either the depth sensor (1), or a second dry
        # internal baro (1) and the depth sensor after it (2).
        self.depth_instance = (2 if self.dry_sp2 else 1) if self.depth_sensor else None
        spec_grav = s["baro_spec_grav"]
        if spec_grav is None:        # "auto": what an integrator calibrates for this water
            spec_grav = rho_kg_m3 * g_m_s2 / ap.WATER_PA_PER_M_SG1
        self.params = sub_params(s, self.heave_channel, self.thruster_outputs, self.depth_instance, self.dry_sp2,
                                 self.depth_sensor, spec_grav)
        self.gain = min(max(self.p(ap.PARAM_JS_GAIN_DEFAULT), 0.1), 1.0)   # joystick gain, set at boot

        self.armed = bool(s["armed_at_boot"])
        self.mode = ap.mode_number(s["mode_at_boot"])
        # RC channels 1-18 in force (0: never set); init_rc_in sets 1-6 to 1500
        self.rc = [ap.RC_TRIM_US] * 6 + [0] * 12
        self.ch3_source = "init"
        self.override_t: float | None = None
        self.override_active = False
        self.last_pilot_input_t = 0.0        # failsafe.last_pilot_input_ms starts at 0
        self.fs_pilot = False
        self.gcs_seen_t: float | None = None
        self.fs_gcs = False
        self.gcs_warn_t = 0.0                # failsafe.last_gcs_warn_ms starts at 0
        self.prearm_text_t: float | None = None
        self.relay_on = [self.p(ap.relay_param(i, "DEFAULT")) == 1 for i in range(ap.RELAY_INSTANCES)]
        self.servo_out: dict[int, int] = {}
        self.group_hz = {g: int(self.p(ap.stream_rate_param(g))) for g in ap.STREAM_RATE_PARAM_SUFFIX}
        self.intervals = {name: ap.stream_interval_s(self.group_hz[g]) for name, g in STREAMED.items()}
        self.intervals["HEARTBEAT"] = HEARTBEAT_INTERVAL_S
        self.intervals.update(self.fixed_intervals)
        self.reading: DepthReading | None = None
        self.home_depth_m = 0.0              # relative_alt reference: the surface, or the depth at arming
        self.at_surface = False
        self.thrust = 0.0                    # heave thrust demand in force, -1..1, up positive
        self._ctrl = None
        self._ctrl_fmax = 1.0
        self._target_m = 0.0                 # the depth loop's target, m down
        self._vel_cmd_m_s = 0.0              # its shaped climb rate, m/s up
        self._loop_reset = True
        self.t = 0.0
        self.counters = collections.Counter()
        self.ignored = collections.Counter()
        self.statustexts: list[dict] = []
        self.failsafe_events: list[dict] = []
        self.interval_changes: set[str] = set()      # stream messages whose interval changed
        self.output_changes: list[tuple] = []        # ("relay", instance) / ("servo", output), in order
        self._logged: set[str] = set()
        self._boot_params = {n: prm.value for n, prm in self.params.items()}

    # -- parameters ---------------------------------------------------------------------

    def p(self, name: str) -> float:
        return self.params[name].value

    @property
    def gcs_sysid(self) -> int:
        return int(self.p(ap.PARAM_SYSID_MYGCS))

    # -- outgoing helpers ---------------------------------------------------------------

    def _text(self, out: list, severity: int, text: str) -> None:
        self.statustexts.append({"t_s": self.t, "severity": SEV.get(severity, str(severity)), "text": text})
        self.counters["statustexts_sent"] += 1
        log.info("STATUSTEXT %s: %s", SEV.get(severity, severity), text)
        out.append(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _event(self, failsafe: str, action: str) -> None:
        self.failsafe_events.append({"t_s": self.t, "failsafe": failsafe, "action": action})
        log.warning("failsafe %s at t = %.2f s: %s", failsafe, self.t, action)

    def _once(self, key: str, level: int, fmt: str, *args) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.log(level, fmt, *args)

    def _ignore(self, reason: str, msg) -> None:
        self.ignored[reason] += 1
        self._once("ignored:" + reason, logging.WARNING, "ignoring %s from %d/%d: %s (counted; not logged again)",
                   msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), reason.replace("_", " "))

    # -- arming and modes ----------------------------------------------------------------

    def _arm(self, out: list, force: bool = False) -> bool:
        if self.armed:
            return True
        if self.prearm_failure and not force:
            self._text(out, M.MAV_SEVERITY_CRITICAL, ap.PREARM_PREFIX + self.prearm_failure)
            self.counters["arm_refused"] += 1
            return False
        self.armed = True
        self.counters["arms"] += 1
        self._text(out, M.MAV_SEVERITY_INFO, ap.TEXT_ARMING)
        if self.home_reset_at_arming and self.reading is not None:
            d = self._depth_est(self.reading)
            self.home_depth_m = d if d is not None else 0.0
        self._loop_reset = True
        return True

    def _disarm(self, out: list, why: str) -> bool:
        if not self.armed:
            return False
        self.armed = False
        self.counters["disarms"] += 1
        self._text(out, M.MAV_SEVERITY_INFO, ap.TEXT_DISARMING)
        log.info("disarmed (%s) at t = %.2f s", why, self.t)
        self.at_surface = False
        return True

    def set_mode(self, out: list, mode: int, why: str = "GCS") -> bool:
        """Sub::set_mode: True when in the mode afterwards (HEARTBEAT sent on a change)."""
        if mode == self.mode:
            return True
        name = _MODE_TEXT_NAME.get(mode, ap.MODE_NAMES.get(mode))
        if name is None:
            self._text(out, M.MAV_SEVERITY_WARNING, ap.no_such_mode_text(mode))
            ok = False
        elif mode in ap.POSITION_MODES:
            self._text(out, M.MAV_SEVERITY_WARNING, ap.mode_needs_position_text(name))
            ok = False
        elif mode not in MODELLED_MODES:
            self._text(out, M.MAV_SEVERITY_WARNING, ap.mode_change_failed_text(name))
            ok = False
        elif mode in ap.DEPTH_MODES and not self.depth_sensor:
            self._text(out, M.MAV_SEVERITY_WARNING, ap.TEXT_DEPTH_SENSOR_MISSING)
            self._text(out, M.MAV_SEVERITY_WARNING, ap.mode_change_failed_text(name))
            ok = False
        else:
            ok = True
        if not ok:
            self.counters["mode_refused"] += 1
            return False
        log.info("mode %s -> %s (%s) at t = %.2f s", ap.mode_name(self.mode), name, why, self.t)
        self.mode = mode
        self.counters["mode_changes"] += 1
        self._loop_reset = True
        if mode in ap.DEPTH_MODES:
            self.thrust = 0.0              # hover (neutral) until the depth loop's first step
        out.append(self.heartbeat())
        return True

    def _set_mode_common(self, out: list, base_mode: float, custom_mode: float) -> int:
        if not (math.isfinite(base_mode) and math.isfinite(custom_mode)):
            return M.MAV_RESULT_DENIED
        if int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_ACCEPTED if self.set_mode(out, int(custom_mode) & 0xFF) else M.MAV_RESULT_FAILED
        return M.MAV_RESULT_DENIED      # the safety-switch form is not modelled

    def any_failsafe(self) -> bool:
        return self.fs_pilot or self.fs_gcs

    def heartbeat(self):
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           ap.sub_base_mode(self.armed, self.mode), self.mode,
                                           ap.sub_system_status(self.armed, self.any_failsafe()), 3)

    # -- incoming messages ------------------------------------------------------------------

    def handle(self, msg, t: float) -> list:
        """Act on one decoded message at simulated time t; the messages to send in answer."""
        self.t = max(self.t, t)
        out: list = []
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is None:
            return out
        handler(self, msg, out)
        out += self.update(t)
        return out

    def _gcs_seen(self) -> None:
        if self.gcs_seen_t is None:
            log.info("GCS (sysid %d) seen at t = %.2f s", self.gcs_sysid, self.t)
        self.gcs_seen_t = self.t

    def _on_heartbeat(self, msg, out: list) -> None:
        if msg.get_srcSystem() == self.gcs_sysid:
            self.counters["gcs_heartbeats_received"] += 1
            self._gcs_seen()

    def _on_override(self, msg, out: list) -> None:
        if msg.get_srcSystem() != self.gcs_sysid:
            self._ignore("rc_override_wrong_sysid", msg)
            return
        self.counters["overrides_received"] += 1
        if self.counters["overrides_received"] == 1:
            log.info("first RC override from %d/%d", msg.get_srcSystem(), msg.get_srcComponent())
        if msg.target_system != self.sysid:
            self.counters["overrides_other_target"] += 1     # ArduPilot does not check the target
        self.last_pilot_input_t = self.t
        self._gcs_seen()
        changed = False
        for ch in range(1, 17):
            v = getattr(msg, f"chan{ch}_raw")
            if ch <= 8:
                ignore, release = v == RC_IGNORE, v == 0
            else:
                ignore, release = v in (0, RC_IGNORE), v == RC_RELEASE_HIGH
            if ignore:
                if ch == self.heave_channel:
                    self.counters["override_values_ignored"] += 1
                continue
            changed = True
            if release:
                # No RC receiver: the value in force stays (the old model went neutral).
                if self.override_timeout_neutral and ch == self.heave_channel:
                    self.rc[ch - 1] = ap.RC_TRIM_US
                    log.info("RC override released on channel %d: thruster neutral", ch)
                continue
            if ch == self.heave_channel:
                self.ch3_source = "override"
            self.rc[ch - 1] = v
        if changed:
            if not self.override_active and self.counters["override_timeouts"] + self.counters["override_expiries"]:
                log.info("RC override resumed")
            self.override_t = self.t
            self.override_active = True

    def _on_manual_control(self, msg, out: list) -> None:
        if msg.get_srcSystem() != self.gcs_sysid:
            self._ignore("manual_control_wrong_sysid", msg)
            return
        if msg.target != self.sysid:
            self._ignore("manual_control_wrong_target", msg)
            return
        self.counters["manual_control_received"] += 1
        if self.counters["manual_control_received"] == 1:
            log.info("first MANUAL_CONTROL from %d/%d", msg.get_srcSystem(), msg.get_srcComponent())
        rpy = 0.4 * self.gain
        clamp = lambda v: max(ap.RC_MIN_US, min(ap.RC_MAX_US, int(v)))   # noqa: E731
        self.rc[0] = self.rc[1] = ap.RC_TRIM_US                          # pitch, roll: trims 0
        self.rc[2] = ap.manual_control_z_to_ch3_us(msg.z, self.gain, self.p(ap.PARAM_JS_THR_GAIN))
        self.rc[3] = clamp(msg.r * rpy + ap.RC_TRIM_US)
        self.rc[4] = clamp(msg.x * rpy + ap.RC_TRIM_US)
        self.rc[5] = clamp(msg.y * rpy + ap.RC_TRIM_US)
        self.rc[6] = self.rc[7] = ap.RC_TRIM_US                          # camera pan, tilt
        self.rc[8] = self.rc[9] = self.rc[10] = ap.RC_MIN_US              # lights 1, 2; video switch
        if self.heave_channel == ap.THROTTLE_CHANNEL:
            self.ch3_source = "joystick"
        self.override_t = self.t
        self.override_active = True
        self.last_pilot_input_t = self.t
        self._gcs_seen()

    def _addressed(self, msg, comp_field: str | None = "target_component") -> bool:
        if msg.target_system != self.sysid:
            return False
        return comp_field is None or getattr(msg, comp_field) in (self.compid, 0)

    def _on_set_mode(self, msg, out: list) -> None:
        if msg.target_system != self.sysid:
            self._ignore("set_mode_wrong_target", msg)
            return
        result = self._set_mode_common(out, msg.base_mode, msg.custom_mode)
        self._ack(out, ap.SET_MODE_ACK_COMMAND, result, msg)

    def _ack(self, out: list, command: int, result: int, msg) -> None:
        key = {M.MAV_RESULT_ACCEPTED: "commands_accepted", M.MAV_RESULT_DENIED: "commands_denied",
               M.MAV_RESULT_FAILED: "commands_failed", M.MAV_RESULT_UNSUPPORTED: "commands_unsupported"}
        self.counters[key.get(result, "commands_other")] += 1
        self.counters["commands_acked"] += 1
        out.append(M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, msg, out: list) -> None:
        if not self._addressed(msg):
            self._ignore("command_wrong_target", msg)
            return
        self._command(out, msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg, out: list) -> None:
        if not self._addressed(msg):
            self._ignore("command_wrong_target", msg)
            return
        self._command(out, msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               float(msg.x), float(msg.y), msg.z))

    def _command(self, out: list, msg, cmd: int, p: tuple) -> None:
        replies: list = []
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm_disarm(replies, p[0], p[1])
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            result = self._set_mode_common(replies, p[0], p[1])
        elif cmd == M.MAV_CMD_NAV_LAND:          # Sub: SURFACE
            result = M.MAV_RESULT_ACCEPTED if self.set_mode(replies, SURFACE) else M.MAV_RESULT_FAILED
        elif cmd == M.MAV_CMD_DO_SET_RELAY:
            result = self._cmd_set_relay(p[0], p[1])
        elif cmd == M.MAV_CMD_DO_SET_SERVO:
            result = self._cmd_set_servo(replies, p[0], p[1])
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_set_interval(p[0], p[1])
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = self._cmd_get_interval(out, p[0])
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            result = self._cmd_request_message(out, p[0])
        else:
            result = M.MAV_RESULT_UNSUPPORTED
            log.debug("command %d unsupported", cmd)
        # The ACK goes out at once; STATUSTEXTs wait in ArduPilot's text queue.
        self._ack(out, cmd, result, msg)
        out += replies

    def _cmd_arm_disarm(self, out: list, p1: float, p2: float) -> int:
        if p1 == 1.0:
            return M.MAV_RESULT_ACCEPTED if self._arm(out, force=p2 == ap.FORCE_ARM_MAGIC) else M.MAV_RESULT_FAILED
        if p1 == 0.0:
            if self.armed:
                self._disarm(out, "GCS command")
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def relay_enabled(self, inst: int) -> bool:
        return (0 <= inst < ap.RELAY_INSTANCES and self.p(ap.relay_param(inst, "PIN")) != ap.RELAY_PIN_NONE
                and self.p(ap.relay_param(inst, "FUNCTION")) == ap.RELAY_FUNCTION_RELAY)

    def _cmd_set_relay(self, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)) or not self.relay_enabled(int(p1)):
            log.info("DO_SET_RELAY %g %g failed: relay %s not enabled (RELAYn_PIN, RELAYn_FUNCTION = 1)",
                     p1, p2, int(p1) if math.isfinite(p1) else p1)
            return M.MAV_RESULT_FAILED
        inst, state = int(p1), int(p2)
        on = (state == 1) if state in (0, 1) else not self.relay_on[inst]
        self.relay_on[inst] = on
        self.output_changes.append(("relay", inst))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_servo(self, out: list, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)) or not 1 <= int(p1) <= 16 or not 0 <= p2 <= 65535:
            return M.MAV_RESULT_FAILED
        ch = int(p1)
        if self.p(ap.servo_function_param(ch)) not in ap.SERVO_FUNCTIONS_SETTABLE:
            self._text(out, M.MAV_SEVERITY_INFO, ap.servo_in_use_text(ch))
            return M.MAV_RESULT_FAILED
        self.servo_out[ch] = int(p2)
        self.output_changes.append(("servo", ch))
        return M.MAV_RESULT_ACCEPTED

    # -- streams ---------------------------------------------------------------------------

    @staticmethod
    def _msg_name(msg_id: float) -> str | None:
        if not math.isfinite(msg_id) or msg_id < 0:
            return None
        cls = M.mavlink_map.get(int(msg_id))
        return cls.msgname if cls is not None else None

    def _set_interval(self, name: str, interval_s: float) -> None:
        if name in self.fixed_intervals:
            return                           # sent at the caller's fixed period whatever is asked
        if self.intervals.get(name) != interval_s:
            self.intervals[name] = interval_s
            self.interval_changes.add(name)

    def _default_interval(self, name: str) -> float:
        if name == "HEARTBEAT":
            return HEARTBEAT_INTERVAL_S
        return ap.stream_interval_s(self.group_hz[STREAMED[name]])

    def _cmd_set_interval(self, p1: float, p2: float) -> int:
        name = self._msg_name(p1)
        if name is None or (name not in STREAMED and name != "HEARTBEAT") or not math.isfinite(p2):
            return M.MAV_RESULT_FAILED
        ms = ap.message_interval_ms(p2)
        self._set_interval(name, self._default_interval(name) if ms is None else ms / 1000.0)
        self.counters["message_intervals_set"] += 1
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, out: list, p1: float) -> int:
        name = self._msg_name(p1)
        msg_id = int(p1) if math.isfinite(p1) else 0
        if name is None or (name not in STREAMED and name != "HEARTBEAT"):
            out.append(M.MAVLink_message_interval_message(msg_id & 0xFFFF, 0))
            return M.MAV_RESULT_FAILED
        iv = self.intervals[name]
        out.append(M.MAVLink_message_interval_message(msg_id, int(round(iv * 1e6)) if iv > 0 else -1))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, out: list, p1: float) -> int:
        name = self._msg_name(p1)
        m = self.build(name, self.t) if name in STREAMED or name == "HEARTBEAT" else None
        if m is None:
            return M.MAV_RESULT_FAILED
        out.append(m)
        return M.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg, out: list) -> None:
        if msg.target_system != self.sysid:
            self._ignore("request_data_stream_wrong_target", msg)
            return
        if msg.start_stop not in (0, 1):
            return
        rate = msg.req_message_rate if msg.start_stop == 1 else 0
        if msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
            groups = list(ap.STREAM_RATE_PARAM_SUFFIX)
        elif msg.req_stream_id in ap.STREAM_RATE_PARAM_SUFFIX:
            groups = [msg.req_stream_id]
        else:
            return
        self.counters["data_stream_requests"] += 1
        for g in groups:
            self.group_hz[g] = rate
            self.params[ap.stream_rate_param(g)].value = _to_type(rate, INT16)
            # initialise_message_intervals_for_stream: every message of the group, whatever
            # SET_MESSAGE_INTERVAL asked before
            for name, group in STREAMED.items():
                if group == g:
                    self._set_interval(name, ap.stream_interval_s(rate))
        log.info("REQUEST_DATA_STREAM from %d/%d: stream %d at %d Hz", msg.get_srcSystem(),
                 msg.get_srcComponent(), msg.req_stream_id, rate)

    # -- parameters over MAVLink ------------------------------------------------------------

    def _param_value(self, name: str, index: int):
        prm = self.params[name]
        return M.MAVLink_param_value_message(name.encode(), float(prm.value), prm.ptype, len(self.params),
                                             index & 0xFFFF)

    def _on_param_request_read(self, msg, out: list) -> None:
        if not self._addressed(msg):
            return
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return
            out.append(self._param_value(names[msg.param_index], msg.param_index))
        elif msg.param_id in self.params:
            out.append(self._param_value(msg.param_id, -1))
        else:
            self.counters["param_unknown"] += 1      # no answer, as ArduPilot
        self.counters["param_reads"] += 1

    def _on_param_request_list(self, msg, out: list) -> None:
        if not self._addressed(msg):
            return
        self.counters["param_lists"] += 1
        out += [self._param_value(name, i) for i, name in enumerate(self.params)]

    def _on_param_set(self, msg, out: list) -> None:
        if not self._addressed(msg):
            return
        name, value = msg.param_id, msg.param_value
        if name not in self.params or not math.isfinite(value):
            self.counters["param_set_ignored"] += 1  # no answer, as ArduPilot
            return
        prm = self.params[name]
        old = prm.value
        prm.value = _to_type(value, prm.ptype)
        self.counters["params_set"] += 1
        if prm.value != old:
            log.info("parameter %s %g -> %g", name, old, prm.value)
        out.append(self._param_value(name, -1))

    # -- time ----------------------------------------------------------------------------------

    def update(self, t: float) -> list:
        """Run the timers up to simulated time t: override expiry, the failsafes, the
        repeated pre-arm text.  The messages they send."""
        self.t = max(self.t, t)
        t = self.t
        out: list = []
        if self.override_active and t >= self.override_t + self.p(ap.PARAM_RC_OVERRIDE_TIME):
            self.override_active = False
            if self.override_timeout_neutral:
                self.counters["override_timeouts"] += 1
                self.rc[self.heave_channel - 1] = ap.RC_TRIM_US
                log.info("no RC override for %.1f s (t = %.2f s): thruster neutral",
                         self.p(ap.PARAM_RC_OVERRIDE_TIME), t)
            else:
                self.counters["override_expiries"] += 1
                log.info("RC override expired after %.1f s (RC_OVERRIDE_TIME, t = %.2f s); no RC receiver: "
                         "channel %d held at %d us", self.p(ap.PARAM_RC_OVERRIDE_TIME), t, self.heave_channel,
                         self.rc[self.heave_channel - 1])
        self._pilot_input_check(out)
        self._gcs_check(out)
        if not self.armed and self.prearm_failure and (
                self.prearm_text_t is None or t - self.prearm_text_t >= PREARM_REPEAT_S):
            self.prearm_text_t = t
            self._text(out, M.MAV_SEVERITY_CRITICAL, ap.PREARM_PREFIX + self.prearm_failure)
        if self.mode in ap.HEAVE_DIRECT_MODES:
            self.thrust = ap.heave_norm(self._heave_us()) if self.armed else 0.0
        elif not self.armed:
            self.thrust = 0.0
        return out

    def _heave_us(self) -> int:
        """Channel 3 (the heave input) in force; a channel never set reads as its trim."""
        return self.rc[self.heave_channel - 1] or ap.RC_TRIM_US

    def _pilot_input_check(self, out: list) -> None:
        fs = self.p(ap.PARAM_FS_PILOT_INPUT)
        if fs == ap.FS_PILOT_INPUT_DISABLED or self.t < self.last_pilot_input_t + self.p(ap.PARAM_FS_PILOT_TIMEOUT):
            if self.fs_pilot:
                log.info("pilot input back at t = %.2f s", self.t)
            self.fs_pilot = False
            return
        if self.fs_pilot:
            return                            # act once per loss
        self.fs_pilot = True
        self._text(out, M.MAV_SEVERITY_CRITICAL, ap.TEXT_LOST_MANUAL_CONTROL)
        # set_neutral_controls: channels 1-6 overridden to 1500
        for i in range(6):
            self.rc[i] = ap.RC_TRIM_US
        if self.heave_channel <= 6:
            self.ch3_source = "failsafe"
        self.override_t, self.override_active = self.t, True
        disarmed = fs == ap.FS_PILOT_INPUT_DISARM and self._disarm(out, "pilot input failsafe")
        self._event("pilot_input", "neutral, disarm" if disarmed else "neutral")

    def _gcs_check(self, out: list) -> None:
        fs = self.p(ap.PARAM_FS_GCS_ENABLE)
        if fs == ap.FS_GCS_DISABLED or self.gcs_seen_t is None:
            return
        if self.t - self.gcs_seen_t < self.p(ap.PARAM_FS_GCS_TIMEOUT):
            if self.fs_gcs:
                self._event("gcs", "resolved")
            self.fs_gcs = False
            return
        if self.t - self.gcs_warn_t > GCS_WARN_REPEAT_S:
            self.gcs_warn_t = self.t
            self._text(out, M.MAV_SEVERITY_WARNING, ap.gcs_failsafe_text(self.gcs_sysid))
        if self.fs_gcs or not self.armed:
            return
        self.fs_gcs = True
        if fs == ap.FS_GCS_DISARM:
            self._disarm(out, "GCS failsafe")
            action = "disarm"
        elif fs in (ap.FS_GCS_HOLD, ap.FS_GCS_SURFACE):
            mode = ALT_HOLD if fs == ap.FS_GCS_HOLD else SURFACE
            if self.set_mode(out, mode, "GCS failsafe"):
                action = ap.mode_name(mode)
            else:
                self._disarm(out, "GCS failsafe, mode refused")
                action = f"{ap.mode_name(mode)} refused, disarm"
        else:
            action = "warn"
        self._event("gcs", action)

    # -- the depth sensor and the depth loop -----------------------------------------------------

    def _depth_est(self, r: DepthReading) -> float | None:
        """The autopilot's depth (m, down) from the water pressure with its baro parameters;
        None without a depth sensor.  A primary set to a dry baro reads about 0 m."""
        if not self.depth_sensor:
            return None
        if self.p(ap.PARAM_BARO_PRIMARY) != self.depth_instance:
            return 0.0
        press_pa = depth_to_pressure_hpa(r.depth_m, self.surface_hpa, self.rho, self.g) * 100.0
        return ap.baro_depth_m(press_pa, self.p(ap.gnd_press_param(self.depth_instance)),
                               self.p(ap.PARAM_BARO_SPEC_GRAV))

    def _heave_est(self, r: DepthReading) -> float:
        if not self.depth_sensor or self.p(ap.PARAM_BARO_PRIMARY) != self.depth_instance:
            return 0.0
        return r.heave_m_s * self.rho * self.g / (ap.WATER_PA_PER_M_SG1 * self.p(ap.PARAM_BARO_SPEC_GRAV))

    def on_depth(self, reading: DepthReading) -> list:
        """A new depth reading reached the autopilot: the surface detector and the depth loop
        (ALT_HOLD, SURFACE) run on it.  The messages sent (a mode change)."""
        self.reading = reading
        self.t = max(self.t, reading.t_s)
        out: list = []
        depth = self._depth_est(reading)
        if depth is None or not self.armed:
            self.at_surface = False
        else:
            surf_m = -self.p(ap.PARAM_SURFACE_DEPTH) / 100.0
            self.at_surface = depth < surf_m + (SURFACE_HYSTERESIS_M if self.at_surface else 0.0)
        if self.mode == SURFACE and self.armed and self.at_surface:
            self.set_mode(out, ALT_HOLD, "surface complete")
        if self.mode in ap.DEPTH_MODES and depth is not None:
            self._depth_loop(depth)
        out += self.update(reading.t_s)
        return out

    def _controller(self):
        from controller.ardusub import ArduSubDepthController
        from controller.design import ControllerParams
        up = self.p(ap.PARAM_PILOT_SPEED_UP)
        dn = self.p(ap.PARAM_PILOT_SPEED_DN) or up
        prm = ControllerParams(law="ardusub", rate_hz=self.depth_loop_rate_hz,
                               ardusub_speed_max_m_s=max(abs(up), abs(dn)) / 100.0,
                               ardusub_accel_max_m_s2=max(self.p(ap.PARAM_PILOT_ACCEL_Z), 1.0) / 100.0)
        c = ArduSubDepthController(prm)
        self._ctrl_fmax = c.state()["force_limit_n"]
        return c

    def _depth_loop(self, depth: float) -> None:
        """One step of ArduSub's z controller on the autopilot's depth: the target moves at the
        pilot's climb rate (ALT_HOLD) or WPNAV_SPEED_UP (SURFACE), shaped by PILOT_ACCEL_Z and
        kept below SURFACE_DEPTH; disarmed, the loop relaxes to the present depth."""
        if not self.armed:
            self._loop_reset = True
            self.thrust = 0.0
            return
        if self._ctrl is None:
            self._ctrl = self._controller()
        if self._loop_reset:
            self._ctrl.reset()
            self._target_m, self._vel_cmd_m_s, self._loop_reset = depth, 0.0, False
        dt = 1.0 / self.depth_loop_rate_hz
        up = self.p(ap.PARAM_PILOT_SPEED_UP)
        dn = self.p(ap.PARAM_PILOT_SPEED_DN) or up
        surf_m = -self.p(ap.PARAM_SURFACE_DEPTH) / 100.0
        if self.mode == ALT_HOLD:
            climb = 0.0 if self.fs_pilot else ap.pilot_climb_rate_cm_s(
                self._heave_us(), self.p(ap.PARAM_THR_DZ), self.gain, up, dn)
            if abs(climb) < 0.05 and self.at_surface:
                self._target_m = max(self._target_m, surf_m)
        else:
            climb = min(max(WPNAV_SPEED_UP_CM_S, 1.0), abs(up))
        acc = max(self.p(ap.PARAM_PILOT_ACCEL_Z), 1.0) / 100.0 * dt
        self._vel_cmd_m_s += max(-acc, min(acc, climb / 100.0 - self._vel_cmd_m_s))
        self._target_m = max(self._target_m - self._vel_cmd_m_s * dt, surf_m)
        out = self._ctrl.step(self._target_m, depth)
        self.thrust = max(-1.0, min(1.0, -out.u2_n / self._ctrl_fmax))

    @property
    def depth_target_m(self) -> float | None:
        """The depth loop's target (m, down) while it runs (ALT_HOLD, SURFACE, armed), else None."""
        return self._target_m if self.armed and self.mode in ap.DEPTH_MODES and not self._loop_reset else None

    # -- what the autopilot applies --------------------------------------------------------------

    def motor_us(self) -> int:
        """The output on the thruster channels: 1500 + 400 x thrust (AP_Motors6DOF), 1500 disarmed."""
        if not self.armed:
            return ap.RC_TRIM_US
        return int(round(ap.RC_TRIM_US + 400.0 * self.thrust))

    def servo_outputs(self) -> list[int]:
        vals = [0] * 16
        for n, us in self.servo_out.items():
            vals[n - 1] = max(0, min(65535, us))
        us = self.motor_us()
        for n in self.thruster_outputs:
            vals[n - 1] = us
        return vals

    # -- stream messages ----------------------------------------------------------------------

    def build(self, name: str, t: float, reading: DepthReading | None = None):
        """The stream message ``name`` as sent at time t from the newest reading (or ``reading``);
        None if there is nothing to send (no reading yet, no such baro)."""
        r = reading if reading is not None else self.reading
        if name == "HEARTBEAT":
            return self.heartbeat()
        if name == "SERVO_OUTPUT_RAW":
            return M.MAVLink_servo_output_raw_message(int(round(t * 1e6)) & 0xFFFFFFFF, 0, *self.servo_outputs())
        if name == "RC_CHANNELS":
            count = max((i + 1 for i, v in enumerate(self.rc) if v), default=0)
            return M.MAVLink_rc_channels_message(_ms(t), count, *self.rc, 255)
        if name == "SYS_STATUS":
            present = SENSORS_BASE | (M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE if self.depth_sensor else 0)
            z_xy = M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            enabled = present & ~(z_xy | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
            enabled |= (z_xy if self.mode in ap.DEPTH_MODES else 0) | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            return M.MAVLink_sys_status_message(present, enabled, present, 0, BATTERY_MV, -1, -1, 0, 0, 0, 0, 0, 0)
        if name == "SCALED_PRESSURE":
            return M.MAVLink_scaled_pressure_message(_ms(t), self.surface_hpa, 0.0, INTERNAL_TEMP_CDEG, 0)
        if name == "SCALED_PRESSURE2":
            if self.dry_sp2:
                return M.MAVLink_scaled_pressure2_message(_ms(t), self.surface_hpa + DRY_BARO_OFFSET_HPA, 0.0,
                                                          INTERNAL_TEMP_CDEG, 0)
            if not self.depth_sensor or r is None:
                return None
            press = math.nan if r.nan else depth_to_pressure_hpa(r.depth_m, self.surface_hpa, self.rho, self.g)
            return M.MAVLink_scaled_pressure2_message(_ms(t), press, 0.0, WATER_TEMP_CDEG, 0)
        if name in ("GLOBAL_POSITION_INT", "VFR_HUD"):
            if r is None and self.depth_sensor:
                return None
            depth = self._depth_est(r) if r is not None else None
            heave = self._heave_est(r) if r is not None else 0.0
            if name == "VFR_HUD":
                thr = int(abs((0.5 + 0.5 * (self.thrust if self.armed else 0.0)) * 100))
                return M.MAVLink_vfr_hud_message(0.0, 0.0, 0, thr, -(depth or 0.0), -heave)
            if depth is None:            # Sub::get_alt_rel and the MSL altitude without a depth sensor
                alt = rel = vz = 0
            else:
                alt = _mm(-depth)
                rel = _mm(-(depth - self.home_depth_m))
                vz = max(-32768, min(32767, int(round(heave * 100.0))))
            return M.MAVLink_global_position_int_message(_ms(t), 0, 0, alt, rel, 0, 0, vz, 0)
        raise KeyError(name)

    # -- the summary ---------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        return {
            "armed": self.armed,
            "flight_mode": ap.mode_name(self.mode),
            "custom_mode": self.mode,
            "system_status": ap.sub_system_status(self.armed, self.any_failsafe()),
            "failsafes_active": {"pilot_input": self.fs_pilot, "gcs": self.fs_gcs},
            "channels_us": list(self.rc),
            "heave_channel_source": self.ch3_source,
            "override_active": self.override_active,
            "motor_us": self.motor_us(),
            "relays_on": [i for i, on in enumerate(self.relay_on) if on],
            "servo_outputs_set": {str(k): v for k, v in sorted(self.servo_out.items())},
            "stream_intervals_s": {k: (v if v > 0 else None) for k, v in sorted(self.intervals.items())},
            "stream_group_rates_hz": {ap.STREAM_RATE_PARAM_SUFFIX[g]: hz for g, hz in self.group_hz.items()},
            "home_depth_m": self.home_depth_m,
            "failsafe_events": list(self.failsafe_events),
            "statustexts": list(self.statustexts),
            "params_changed": {n: prm.value for n, prm in self.params.items() if prm.value != self._boot_params[n]},
            "counters": dict(self.counters),
            "ignored": dict(self.ignored),
        }


def _mm(m: float) -> int:
    return max(-2**31, min(2**31 - 1, int(round(m * 1000.0))))


_HANDLERS = {
    "HEARTBEAT": Autopilot._on_heartbeat,
    "RC_CHANNELS_OVERRIDE": Autopilot._on_override,
    "MANUAL_CONTROL": Autopilot._on_manual_control,
    "SET_MODE": Autopilot._on_set_mode,
    "COMMAND_LONG": Autopilot._on_command_long,
    "COMMAND_INT": Autopilot._on_command_int,
    "REQUEST_DATA_STREAM": Autopilot._on_request_data_stream,
    "PARAM_REQUEST_READ": Autopilot._on_param_request_read,
    "PARAM_REQUEST_LIST": Autopilot._on_param_request_list,
    "PARAM_SET": Autopilot._on_param_set,
}
HANDLED_TYPES = frozenset(_HANDLERS)
