"""What both ends of the link must agree on about an ArduSub autopilot.

ArduSub's flight-mode numbers (``ArduSub/mode.h``), which modes leave
channel 3 as a direct heave command, the HEARTBEAT flags, the stream
groups and their default rates for Sub
(``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``), the parameter
names a companion computer reads or sets, how MANUAL_CONTROL's z axis
becomes channel 3 (``ArduSub/joystick.cpp``), how ALT_HOLD reads channel 3
as a climb rate (``ArduSub/Attitude.cpp``) and the STATUSTEXTs a companion
reacts to.  The simulated autopilot (sim/autopilot.py) and the daemon
(bridge/) both import this; it holds data and small pure functions, no I/O.

Checked against ArduPilot's source (master, V4.7.0-beta, and 4.5 where the
names differ; 4.5 names are used here).
"""
from __future__ import annotations

from .mavlink_codec import mavlink

# --- flight modes ---------------------------------------------------------------------

# ArduSub Mode::Number (ArduSub/mode.h)
SUB_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7, "SURFACE": 9,
    "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21,
}
MODE_NAMES: dict[int, str] = {v: k for k, v in SUB_MODES.items()}

# Modes whose run() passes channel 3's norm_input() straight to the throttle
# (mode_manual.cpp, mode_stabilize.cpp, mode_acro.cpp): there the companion's
# override is heave thrust.  In every other mode ArduSub's own depth loop owns it.
HEAVE_DIRECT_MODES = frozenset({SUB_MODES["MANUAL"], SUB_MODES["STABILIZE"], SUB_MODES["ACRO"]})

# Modes whose requires_GPS() is true: set_mode() refuses them without a position
# estimate ("Mode change failed: <name> requires position").
POSITION_MODES = frozenset({SUB_MODES["AUTO"], SUB_MODES["GUIDED"], SUB_MODES["CIRCLE"], SUB_MODES["POSHOLD"]})
# Modes that need the depth sensor: their init() calls control_check_barometer().
DEPTH_MODES = frozenset({SUB_MODES["ALT_HOLD"], SUB_MODES["SURFACE"]})


def mode_name(custom_mode: int) -> str:
    return MODE_NAMES.get(custom_mode, f"mode {custom_mode}")


def mode_number(name: str) -> int:
    """A mode's number from its name (case-insensitive); ValueError naming the known ones."""
    try:
        return SUB_MODES[name.upper()]
    except KeyError:
        raise ValueError(f"unknown ArduSub mode {name!r}; known: {', '.join(SUB_MODES)}") from None


# --- HEARTBEAT ------------------------------------------------------------------------

def is_armed(base_mode: int) -> bool:
    return bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def sub_base_mode(armed: bool, custom_mode: int) -> int:
    """HEARTBEAT.base_mode as GCS_MAVLINK_Sub::base_mode() builds it."""
    base = (mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if custom_mode in POSITION_MODES:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return base


def sub_system_status(armed: bool, any_failsafe: bool) -> int:
    """HEARTBEAT.system_status as GCS_MAVLINK_Sub::vehicle_system_status(): CRITICAL in a
    failsafe (pilot input, GCS, ...: armed or not), else ACTIVE armed, STANDBY disarmed."""
    if any_failsafe:
        return mavlink.MAV_STATE_CRITICAL
    return mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY


# ArduPilot answers a SET_MODE *message* with a COMMAND_ACK whose command is the
# SET_MODE message id (11), addressed to the sender (GCS_MAVLINK::handle_set_mode).
SET_MODE_ACK_COMMAND = mavlink.MAVLINK_MSG_ID_SET_MODE
# MAV_CMD_COMPONENT_ARM_DISARM param2 values that skip the checks (GCS_Common.cpp)
FORCE_ARM_MAGIC = 2989.0
FORCE_DISARM_MAGIC = 21196.0

# --- stream groups --------------------------------------------------------------------

# MAVLink stream groups (MAV_DATA_STREAM) and the messages ArduPilot sends in
# each (GCS_MAVLink_Parameters.cpp's STREAM_*_msgs tables, as MAVLink names).
STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE",
                                          "SCALED_PRESSURE2", "SCALED_PRESSURE3"),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "POWER_STATUS", "MEMINFO", "MISSION_CURRENT",
                                              "GPS_RAW_INT", "NAV_CONTROLLER_OUTPUT",
                                              "POSITION_TARGET_GLOBAL_INT", "NAMED_VALUE_FLOAT"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW", "RC_CHANNELS", "RC_CHANNELS_RAW"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE", "AHRS2", "PID_TUNING"),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("AHRS", "SYSTEM_TIME", "DISTANCE_SENSOR", "BATTERY_STATUS",
                                     "EKF_STATUS_REPORT", "VIBRATION"),
}
# Sub's defaults, Hz (AP_MAV_DEFAULT_STREAM_RATE_* for APM_BUILD_ArduSub): RAW_SENS 2,
# EXT_STAT 2, RC_CHAN 2, RAW_CTRL 0, POSITION 3, EXTRA1 10, EXTRA2 10, EXTRA3 3, PARAMS 0.
SUB_DEFAULT_STREAM_HZ: dict[int, float] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: 2.0,
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: 2.0,
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: 2.0,
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: 0.0,
    mavlink.MAV_DATA_STREAM_POSITION: 3.0,
    mavlink.MAV_DATA_STREAM_EXTRA1: 10.0,
    mavlink.MAV_DATA_STREAM_EXTRA2: 10.0,
    mavlink.MAV_DATA_STREAM_EXTRA3: 3.0,
}
# The per-link parameter holding each group's rate: SRn_<suffix> in 4.5, MAVn_<suffix> in master.
STREAM_RATE_PARAM_SUFFIX: dict[int, str] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: "RAW_SENS",
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: "EXT_STAT",
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: "RC_CHAN",
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: "RAW_CTRL",
    mavlink.MAV_DATA_STREAM_POSITION: "POSITION",
    mavlink.MAV_DATA_STREAM_EXTRA1: "EXTRA1",
    mavlink.MAV_DATA_STREAM_EXTRA2: "EXTRA2",
    mavlink.MAV_DATA_STREAM_EXTRA3: "EXTRA3",
}


def stream_group_of(message_name: str) -> int | None:
    for group, names in STREAM_GROUPS.items():
        if message_name in names:
            return group
    return None


def stream_rate_param(group: int, link: int = 0) -> str:
    """SRn_* name of a stream group's rate on link n (4.5 naming)."""
    return f"SR{link}_{STREAM_RATE_PARAM_SUFFIX[group]}"


def stream_interval_s(rate_hz: float) -> float:
    """The interval ArduPilot derives from a group rate: whole milliseconds, 1000 // rate
    (get_interval_for_stream); 0 for a rate of 0 (not sent)."""
    r = int(rate_hz)
    return 0.0 if r <= 0 else (1000 // r) / 1000.0


def message_interval_ms(interval_us: float) -> int | None:
    """MAV_CMD_SET_MESSAGE_INTERVAL param2 as GCS_MAVLINK::set_message_interval reads it:
    -1 stop (0 ms), below 1 ms -> 1 ms, above 60 s -> 60 s; 0 (default rate) -> None."""
    us = int(interval_us)
    if us == 0:
        return None
    if us == -1:
        return 0
    if us < 1000:
        return 1
    if us > 60_000_000:
        return 60_000
    return us // 1000


# --- parameters (4.5 names) -----------------------------------------------------------

PARAM_BARO_PRIMARY = "BARO_PRIMARY"       # the depth sensor's baro instance (0-based)
PARAM_BARO_GND_PRESS = "BARO{n}_GND_PRESS"  # n = instance + 1: ground (surface) pressure, Pa
PARAM_BARO_SPEC_GRAV = "BARO_SPEC_GRAV"   # specific gravity: depth = (gnd - p) / (9800 SG), m
PARAM_FS_PILOT_INPUT = "FS_PILOT_INPUT"   # 0 off, 1 warn + neutral, 2 disarm
PARAM_FS_PILOT_TIMEOUT = "FS_PILOT_TIMEOUT"   # s
PARAM_FS_GCS_ENABLE = "FS_GCS_ENABLE"     # 0 off, 1 warn, 2 disarm, 3 depth hold, 4 surface
PARAM_FS_GCS_TIMEOUT = "FS_GCS_TIMEOUT"   # s (a parameter in master; FS_GCS_TIMEOUT_MS 2500 in 4.x)
PARAM_RC_OVERRIDE_TIME = "RC_OVERRIDE_TIME"   # s
PARAM_SYSID_MYGCS = "SYSID_MYGCS"         # MAV_GCS_SYSID in master
PARAM_SYSID_THISMAV = "SYSID_THISMAV"     # MAV_SYSID in master
PARAM_THR_DZ = "THR_DZ"                   # ALT_HOLD dead band, channel-3 control units (0..1000)
PARAM_PILOT_SPEED_UP = "PILOT_SPEED_UP"   # cm/s
PARAM_PILOT_SPEED_DN = "PILOT_SPEED_DN"   # cm/s; 0: PILOT_SPEED_UP
PARAM_PILOT_ACCEL_Z = "PILOT_ACCEL_Z"     # cm/s/s
PARAM_JS_GAIN_DEFAULT = "JS_GAIN_DEFAULT"  # joystick gain at boot
PARAM_JS_THR_GAIN = "JS_THR_GAIN"         # throttle gain scalar
PARAM_SURFACE_DEPTH = "SURFACE_DEPTH"     # cm, negative: the depth counted as surfaced
PARAM_RCMAP_THROTTLE = "RCMAP_THROTTLE"   # the RC channel that is throttle (heave)

FS_PILOT_INPUT_DISABLED, FS_PILOT_INPUT_WARN, FS_PILOT_INPUT_DISARM = 0, 1, 2
FS_GCS_DISABLED, FS_GCS_WARN, FS_GCS_DISARM, FS_GCS_HOLD, FS_GCS_SURFACE = 0, 1, 2, 3, 4

# Sub defaults (ArduSub/Parameters.cpp, config.h, GCS and RC libraries)
SUB_PARAM_DEFAULTS: dict[str, float] = {
    PARAM_FS_PILOT_INPUT: FS_PILOT_INPUT_DISARM, PARAM_FS_PILOT_TIMEOUT: 3.0,
    PARAM_FS_GCS_ENABLE: FS_GCS_DISARM, PARAM_FS_GCS_TIMEOUT: 2.5,
    PARAM_RC_OVERRIDE_TIME: 3.0, PARAM_SYSID_MYGCS: 255, PARAM_SYSID_THISMAV: 1,
    PARAM_THR_DZ: 100, PARAM_PILOT_SPEED_UP: 500, PARAM_PILOT_SPEED_DN: 0, PARAM_PILOT_ACCEL_Z: 100,
    PARAM_JS_GAIN_DEFAULT: 0.5, PARAM_JS_THR_GAIN: 1.0, PARAM_SURFACE_DEPTH: -10.0,
    PARAM_BARO_SPEC_GRAV: 1.0, PARAM_RCMAP_THROTTLE: 3,
}


def gnd_press_param(instance: int) -> str:
    return PARAM_BARO_GND_PRESS.format(n=instance + 1)


# SCALED_PRESSUREn carries baro instance n-1: SCALED_PRESSURE2 is instance 1.  Sub
# overrides SCALED_PRESSURE3 to carry its temperature sensor, so a depth sensor that
# is baro instance 2 (a board with two internal baros) is in no SCALED_PRESSURE message.
SCALED_PRESSURE_INSTANCE = {"SCALED_PRESSURE": 0, "SCALED_PRESSURE2": 1, "SCALED_PRESSURE3": 2}
# ArduPilot's water-baro depth: (ground pressure - pressure) / (9800 * BARO_SPEC_GRAV), Pa -> m
WATER_PA_PER_M_SG1 = 9800.0


def baro_depth_m(press_pa: float, gnd_press_pa: float, spec_grav: float) -> float:
    """Depth (m, positive down) as AP_Baro computes a water sensor's altitude, negated."""
    return (press_pa - gnd_press_pa) / (WATER_PA_PER_M_SG1 * spec_grav)


# --- relays and servo outputs -----------------------------------------------------------

RELAY_FUNCTION_NONE, RELAY_FUNCTION_RELAY = 0, 1   # RELAYn_FUNCTION (4.5+): DO_SET_RELAY needs 1
RELAY_PIN_NONE = -1                                # RELAYn_PIN default: no pin, relay disabled
RELAY_INSTANCES = 16        # AP_RELAY_NUM_RELAYS on boards with over 1 MB of flash (6 on smaller ones)


def relay_param(instance: int, field: str) -> str:
    """RELAYn_<field> of DO_SET_RELAY instance (0-based): FUNCTION, PIN, DEFAULT, INVERTED."""
    return f"RELAY{instance + 1}_{field}"


def servo_function_param(output: int) -> str:
    """SERVOn_FUNCTION of output n (1-based, the DO_SET_SERVO number)."""
    return f"SERVO{output}_FUNCTION"


SERVO_FUNCTION_DISABLED, SERVO_FUNCTION_RCPASSTHRU = 0, 1
SERVO_FUNCTION_MOTOR1 = 33                          # Motor1..Motor8 are 33..40
# SERVOn_FUNCTION values DO_SET_SERVO may drive (AP_ServoRelayEvents::do_set_servo):
# Disabled, RCPassThru, sprayer pump and spinner, gripper, RCIN1..RCIN16.
SERVO_FUNCTIONS_SETTABLE = frozenset({0, 1, 22, 23, 28, *range(51, 67)})

# --- RC input, MANUAL_CONTROL and ALT_HOLD's reading of channel 3 ------------------------

RC_MIN_US, RC_TRIM_US, RC_MAX_US = 1100, 1500, 1900   # RCn_MIN / TRIM / MAX defaults
THROTTLE_CHANNEL = 3                                 # RCMAP_THROTTLE: heave
MANUAL_CONTROL_Z_NEUTRAL = 500                        # ArduSub reads z as 0..1000, 500 neutral


def heave_norm(ch3_us: float) -> float:
    """RC_Channel::norm_input() of channel 3 in -1..1, above trim positive: in MANUAL,
    STABILIZE and ACRO this is the heave thrust demand, positive UP."""
    us = min(max(ch3_us, RC_MIN_US), RC_MAX_US)
    if us >= RC_TRIM_US:
        return (us - RC_TRIM_US) / (RC_MAX_US - RC_TRIM_US)
    return (us - RC_TRIM_US) / (RC_TRIM_US - RC_MIN_US)


def manual_control_z_to_ch3_us(z: int, gain: float = 0.5, throttle_gain: float = 1.0) -> int:
    """The channel-3 override ArduSub's joystick.cpp makes from MANUAL_CONTROL.z (0..1000,
    500 neutral): z * 0.8 gain JS_THR_GAIN + (1500 - 500 * 0.8 gain JS_THR_GAIN), truncated
    to an integer and kept in 1100..1900.  With the default gain 0.5: 1300..1700 us."""
    scale = 0.8 * gain * throttle_gain
    us = int(z * scale + (RC_TRIM_US - MANUAL_CONTROL_Z_NEUTRAL * scale))
    return max(RC_MIN_US, min(RC_MAX_US, us))


def ch3_us_to_manual_control_z(ch3_us: float, gain: float = 0.5, throttle_gain: float = 1.0) -> int:
    """The MANUAL_CONTROL.z giving a wanted channel 3 (the inverse of the mapping above)."""
    scale = 0.8 * gain * throttle_gain
    return int(round(MANUAL_CONTROL_Z_NEUTRAL + (ch3_us - RC_TRIM_US) / scale))


def throttle_control_in(ch3_us: float) -> float:
    """Channel 3's control_in, 0..1000 over RC3_MIN..RC3_MAX (set_range(1000), no dead zone)."""
    us = min(max(ch3_us, RC_MIN_US), RC_MAX_US)
    return (us - RC_MIN_US) * 1000.0 / (RC_MAX_US - RC_MIN_US)


def althold_dead_band_us(thr_dz: float = 100, gain: float = 0.5) -> float:
    """Half-width, in microseconds around 1500, of ALT_HOLD's climb-rate dead band: THR_DZ
    times the joystick gain in control units (0..1000 over 800 us): 50 units = 40 us by default."""
    return thr_dz * gain * (RC_MAX_US - RC_MIN_US) / 1000.0


def pilot_climb_rate_cm_s(ch3_us: float, thr_dz: float = 100, gain: float = 0.5,
                          speed_up_cm_s: float = 500, speed_dn_cm_s: float = 0) -> float:
    """Sub::get_pilot_desired_climb_rate: channel 3 as a climb rate (cm/s, up positive) with a
    dead band of THR_DZ * gain control units around mid stick, scaled to PILOT_SPEED_UP above it
    and PILOT_SPEED_DN (PILOT_SPEED_UP if 0) below, and kept within those limits."""
    c = throttle_control_in(ch3_us)
    dz = min(max(thr_dz, 0), 400) * gain
    mid = 500.0
    top, bottom = mid + dz, mid - dz
    dn = abs(speed_dn_cm_s) if speed_dn_cm_s else abs(speed_up_cm_s)
    if c < bottom:
        rate = dn * (c - bottom) / bottom
    elif c > top:
        rate = speed_up_cm_s * (c - top) / (1000.0 - top)
    else:
        rate = 0.0
    return max(-dn, min(speed_up_cm_s, rate))


# --- STATUSTEXTs a companion reacts to ---------------------------------------------------

TEXT_ARMING = "Arming motors"                      # AP_Arming_Sub::arm, MAV_SEVERITY_INFO
TEXT_DISARMING = "Disarming motors"                # AP_Arming_Sub::disarm, MAV_SEVERITY_INFO
TEXT_LOST_MANUAL_CONTROL = "Lost manual control"   # failsafe_pilot_input_check, CRITICAL
TEXT_DEPTH_SENSOR_MISSING = "Depth sensor is not connected."   # control_check_barometer, WARNING
PREARM_PREFIX = "PreArm: "                         # AP_Arming check_failed, CRITICAL


def gcs_failsafe_text(gcs_sysid: int) -> str:
    """failsafe_gcs_check's warning (WARNING, every 30 s while the GCS is lost)."""
    return f"MYGCS: {gcs_sysid}, heartbeat lost"


def servo_in_use_text(output: int) -> str:
    """AP_ServoRelayEvents::do_set_servo's refusal (INFO)."""
    return f"ServoRelayEvent: Channel {output} is already in use"


def no_such_mode_text(custom_mode: int) -> str:
    return f"No such mode {custom_mode}"


def mode_needs_position_text(name: str) -> str:
    return f"Mode change failed: {name} requires position"


def mode_change_failed_text(name: str) -> str:
    return f"Flight mode change failed {name}"
