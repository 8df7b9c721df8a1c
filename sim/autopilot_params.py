"""The simulated ArduSub's parameter table: the parameters it models, their AP types and boot values.

``sub_params`` builds the table a 4.5-era ArduSub would hold at boot for the
vehicle [sitl] describes: its ids, failsafes and timeouts, Sub's pilot defaults,
the baro calibration (which instances exist, where the depth sensor is), the
relays and servo functions, and the stream-rate parameters.  ``to_type`` stores a
value as AP_Param does for its type.  The autopilot (sim/autopilot.py) reads and
writes the table over MAVLink; the names and defaults come from
bridge/common/ardusub.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from bridge.common import ardusub as ap
from bridge.common.mavlink_codec import mavlink as M

INT8, INT16, REAL32 = M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_REAL32
_INT_RANGE = {INT8: (-128, 127), INT16: (-32768, 32767)}


@dataclass
class Param:
    value: float
    ptype: int


def to_type(value: float, ptype: int) -> float:
    """AP_Param::set_float: integers take the value nudged by 0.01 towards its sign, truncated,
    then kept in the type's range."""
    if ptype in _INT_RANGE:
        lo, hi = _INT_RANGE[ptype]
        v = int(value + math.copysign(0.01, value))
        return max(lo, min(hi, v))
    return float(value)


def sub_params(s: dict[str, Any], heave_channel: int, thruster_outputs: tuple[int, ...], depth_instance: int | None,
               dry_sp2: bool, depth_sensor: bool, spec_grav: float) -> dict[str, Param]:
    """The boot parameter table, sorted by name.  ``s``: the validated [sitl] section;
    ``depth_instance``: the depth sensor's baro instance (None: no depth sensor)."""
    d = ap.SUB_PARAM_DEFAULTS
    p: dict[str, Param] = {}

    def add(name, value, ptype):
        p[name] = Param(to_type(value, ptype), ptype)

    add(ap.PARAM_SYSID_THISMAV, s["system_id"], INT16)
    add(ap.PARAM_SYSID_MYGCS, s["gcs_system_id"], INT16)
    add(ap.PARAM_RC_OVERRIDE_TIME, s["override_timeout_s"], REAL32)
    add(ap.PARAM_FS_PILOT_INPUT, s["fs_pilot_input"], INT8)
    add(ap.PARAM_FS_PILOT_TIMEOUT, s["fs_pilot_timeout_s"], REAL32)
    add(ap.PARAM_FS_GCS_ENABLE, s["fs_gcs_enable"], INT8)
    add(ap.PARAM_FS_GCS_TIMEOUT, s["fs_gcs_timeout_s"], REAL32)
    for name in (ap.PARAM_THR_DZ, ap.PARAM_PILOT_SPEED_UP, ap.PARAM_PILOT_SPEED_DN, ap.PARAM_PILOT_ACCEL_Z):
        add(name, d[name], INT16)
    for name in (ap.PARAM_JS_GAIN_DEFAULT, ap.PARAM_JS_THR_GAIN, ap.PARAM_SURFACE_DEPTH):
        add(name, d[name], REAL32)
    add(ap.PARAM_RCMAP_THROTTLE, heave_channel, INT8)
    add(ap.PARAM_BARO_PRIMARY, depth_instance if depth_instance is not None else 0, INT8)
    surface_pa = s["surface_pressure_hpa"] * 100.0
    present = {0, 1} if (dry_sp2 or depth_sensor) else {0}
    if dry_sp2 and depth_sensor:
        present.add(2)
    for i in range(3):              # the pressure each baro was calibrated to at the surface
        add(ap.gnd_press_param(i), surface_pa if i in present else 0.0, REAL32)
    add(ap.PARAM_BARO_SPEC_GRAV, spec_grav, REAL32)
    for i in range(ap.RELAY_INSTANCES):
        used = s["relays_configured"] and i in (s["valve_relay"], s["pump_relay"])
        add(ap.relay_param(i, "FUNCTION"), ap.RELAY_FUNCTION_RELAY if used else ap.RELAY_FUNCTION_NONE, INT8)
        add(ap.relay_param(i, "PIN"), 54 + i if used else ap.RELAY_PIN_NONE, INT16)   # AUX5, AUX6, ... GPIOs
        add(ap.relay_param(i, "DEFAULT"), 0, INT8)
    for n in range(1, 17):
        if n in thruster_outputs:
            fn = ap.SERVO_FUNCTION_MOTOR1 + thruster_outputs.index(n)
        elif n == s["ballast_servo"]:
            fn = s["ballast_servo_function"]
        else:
            fn = ap.SERVO_FUNCTION_DISABLED
        add(ap.servo_function_param(n), fn, INT16)
    for g, hz in ap.SUB_DEFAULT_STREAM_HZ.items():
        add(ap.stream_rate_param(g), hz, INT16)
    return dict(sorted(p.items()))
