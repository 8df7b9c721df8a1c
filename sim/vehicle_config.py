"""The simulated vehicle's config sections, read with the shared schema checker."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import tomllib

from bridge.common.config import ACTUATORS, CONFIG_DIR, CONTROLLER, Key, Section, check_design, load, validate
from bridge.common.errors import ConfigError
from .plant import ACTUATOR_IMPERFECTIONS, TANK_MODELS, THRUST_TABLE_PWM_PCT, VehicleParams

VEHICLE = Section("vehicle", (
    Key("mass_inertial_kg", float, min=1.0, max=10000.0, doc="M_I, dry mass"),
    Key("mass_added_kg", float, min=0.0, max=10000.0, doc="M_A, heave added mass"),
    Key("damping_n_s_m", float, min=0.0, max=10000.0, doc="beta, linear heave damping"),
    Key("net_buoyancy_kg", float, 0.0, -1.0, 1.0, doc="nabla rho - M_I; positive floats up"),
    Key("rho_kg_m3", float, 1025.0, 990.0, 1050.0,
        doc="water density"),
    Key("g_m_s2", float, 9.81, 9.7, 9.9,
        doc="gravity"),
), required=True)

TANK = Section("tank", (
    Key("min_kg", float, 0.0, 0.0, 100.0,
        doc="the least water the tank holds"),
    Key("max_kg", float, 0.35, 0.0, 100.0,
        doc="the most water the tank holds (the paper: 0.35 kg)"),
    Key("model", str, "leaky", choices=TANK_MODELS, doc="leaky: m' = -k m + u1 (eq. 15); integrating: m' = u1"),
    Key("leak_1_s", float, 8e-3, 0.0, 1.0, doc="k of eq. (15) for the leaky model"),
))

DRAG = Section("drag", (
    Key("quadratic", bool, False,
        doc="add the quadratic heave drag 0.5 rho Cd D L |w| w to the linear damping"),
    Key("cd", float, 1.05, 0.0, 10.0,
        doc="heave drag coefficient on the hull's D x L"),
    Key("hull_diameter_m", float, 0.155, 0.01, 10.0,
        doc="hull diameter, for the quadratic drag"),
    Key("hull_length_m", float, 2.0, 0.1, 100.0,
        doc="hull length, for the quadratic drag"),
))

# [actuators] of the vehicle file: the controller's actuator keys (shared with the daemon's file)
# and the simulated actuators' imperfections (sim/plant.py), each off at its default, so the
# paper's eqs. (27)-(30) hold unless a key is set.
PLANT_ACTUATOR_KEYS = (
    Key("thruster_dead_band_pct", float, 0.0, 0.0, 50.0,
        doc="vehicle file only; simulated thruster: |pwm| at or below this many percent gives no force "
            "(ignored with thrust_table_n)"),
    Key("thrust_up_n_per_pct", float, 0.0, 0.0, 100.0,
        doc="vehicle file only; simulated thruster: newtons per PWM percent for pwm < 0 (upward force); "
            "0: alpha2_n"),
    Key("thrust_down_n_per_pct", float, 0.0, 0.0, 100.0,
        doc="vehicle file only; simulated thruster: newtons per PWM percent for pwm > 0 (downward force); "
            "0: alpha2_n"),
    Key("thrust_table_n", list, [], -10000.0, 10000.0, item_type=(int, float),
        doc=f"vehicle file only; simulated thruster: the force in N (positive down) at each PWM step "
            f"{THRUST_TABLE_PWM_PCT[0]}, {THRUST_TABLE_PWM_PCT[1]}, ..., +{THRUST_TABLE_PWM_PCT[-1]} % "
            f"({len(THRUST_TABLE_PWM_PCT)} values), linear between steps; replaces the gains and the dead band; "
            f"empty: use them"),
    Key("thruster_lag_s", float, 0.0, 0.0, 10.0,
        doc="vehicle file only; simulated thruster: time constant of a first-order lag of the force behind the "
            "map (0: none)"),
    Key("ballast_inflow_kg_s", float, 0.0, 0.0, 1.0,
        doc="vehicle file only; simulated valve: inflow at the surface for command +1; 0: alpha1_kg_s"),
    Key("inflow_gain_1_m", float, 0.0, 0.0, 1.0,
        doc="vehicle file only; simulated valve: inflow(z) = ballast_inflow_kg_s (1 + inflow_gain_1_m z), the "
            "pressure difference growing with depth"),
    Key("ballast_outflow_kg_s", float, 0.0, 0.0, 1.0,
        doc="vehicle file only; simulated pump: outflow at the surface for command -1; 0: alpha1_kg_s"),
    Key("outflow_loss_1_m", float, 0.0, 0.0, 1.0,
        doc="vehicle file only; simulated pump: outflow(z) = ballast_outflow_kg_s max(0, 1 - outflow_loss_1_m z), "
            "pumping against the depth's pressure"),
    Key("pump_delay_s", float, 0.0, 0.0, 60.0,
        doc="vehicle file only; simulated pump: after the ballast command changes to -1 it moves no water for "
            "this long"),
)
VEHICLE_ACTUATORS = Section("actuators", ACTUATORS.keys + PLANT_ACTUATOR_KEYS, doc=(
    "The keys marked 'vehicle file only' are the simulated actuators' imperfections (docs/simulator.md), "
    "each off at its default; the daemon's file does not take them."))

SUB_MODES_MODELLED = ("MANUAL", "STABILIZE", "ACRO", "ALT_HOLD", "SURFACE")

# [sitl]: the simulated autopilot.  Every behaviour has a key, defaulting to ArduSub's
# (sim/autopilot.py says where each comes from); the old, kinder autopilot is
# armed_at_boot = true, stream_defaults = "sensor", override_timeout_neutral = true,
# fs_pilot_input = 0, fs_gcs_enable = 0, thrust_above_1500 = "down".
SITL = Section("sitl", (
    Key("endpoint", str, "udpin:127.0.0.1:14551", doc="MAVLink endpoint of the simulated autopilot"),
    Key("system_id", int, 1, 1, 255, doc="SYSID_THISMAV"),
    Key("component_id", int, 1, 0, 255,
        doc="the autopilot's component id (MAV_COMP_ID_AUTOPILOT1 is 1)"),
    Key("gcs_system_id", int, 255, 1, 255,
        doc="SYSID_MYGCS: overrides and MANUAL_CONTROL honoured, and the GCS failsafe fed, only from it"),
    Key("sensor_rate_hz", float, 20.0, 0.1, 1000.0, doc="the depth sensor's sample rate"),
    Key("physics_rate_hz", float, 100.0, 1.0, 10000.0,
        doc="the plant's integration rate (commands held between steps)"),
    Key("noise_m", float, 0.0, 0.0, 10.0, doc="depth sensor noise, standard deviation"),
    Key("resolution_m", float, 0.0, 0.0, 1.0, doc="depth sensor quantisation step (0: none)"),
    Key("delay_s", float, 0.0, 0.0, 10.0, doc="depth sensor delay"),
    Key("depth_loss", float, 0.0, 0.0, 1.0, doc="link: probability that a depth message is lost"),
    Key("depth_jitter_s", float, 0.0, 0.0, 10.0,
        doc="link: each depth message waits a further U(0, jitter) s; above the sample period it reorders them"),
    Key("depth_duplicate", float, 0.0, 0.0, 1.0,
        doc="link: probability that a depth message arrives twice (the copy with its own jitter)"),
    Key("surface_pressure_hpa", float, 1013.25, 800.0, 1200.0,
        doc="absolute pressure at the surface, as the depth sensor reads it"),
    Key("thruster_channels", list, [3], 1, 18, item_type=int,
        doc="RC channels driving the vertical jets: the first is the heave input (RCMAP_THROTTLE), every one "
            "an output carrying the thrust (SERVOn_FUNCTION a motor)"),
    Key("thrust_above_1500", str, "up", choices=("up", "down"),
        doc="what a thruster output above 1500 us does to the vehicle (ArduSub's frame: up)"),
    Key("override_timeout_s", float, 3.0, 0.1, 60.0,
        doc="RC_OVERRIDE_TIME; also the CAN thruster command timeout (neutral after it)"),
    Key("override_timeout_neutral", bool, False,
        doc="true: the old model, neutral after RC_OVERRIDE_TIME without an override; false (ArduSub with no "
            "RC receiver): the last value is held"),
    Key("armed_at_boot", bool, False, doc="ArduSub boots disarmed"),
    Key("mode_at_boot", str, "MANUAL", choices=SUB_MODES_MODELLED, doc="ArduSub boots in MANUAL"),
    Key("prearm_failure", str, "", doc="non-empty: arming refused (FAILED) with STATUSTEXT 'PreArm: <text>'"),
    Key("fs_pilot_input", int, 2, 0, 2, doc="FS_PILOT_INPUT: 0 off, 1 warn + neutral, 2 disarm"),
    Key("fs_pilot_timeout_s", float, 3.0, 0.1, 3.0, doc="FS_PILOT_TIMEOUT"),
    Key("fs_gcs_enable", int, 2, 0, 4, doc="FS_GCS_ENABLE: 0 off, 1 warn, 2 disarm, 3 depth hold, 4 surface"),
    Key("fs_gcs_timeout_s", float, 2.5, 0.1, 120.0, doc="FS_GCS_TIMEOUT (FS_GCS_TIMEOUT_MS 2500 in 4.x)"),
    Key("stream_defaults", str, "ardusub", choices=("ardusub", "sensor"),
        doc="ardusub: Sub's stream rates (SCALED_PRESSURE2 2 Hz, GLOBAL_POSITION_INT 3 Hz, ...) as requested; "
            "sensor: the old model, every depth message and SERVO_OUTPUT_RAW at sensor_rate_hz whatever is asked"),
    Key("valve_relay", int, 0, 0, 15, doc="DO_SET_RELAY instance of the inlet valve (inject)"),
    Key("pump_relay", int, 1, 0, 15, doc="DO_SET_RELAY instance of the pump (eject)"),
    Key("relays_configured", bool, True,
        doc="RELAYn_PIN and RELAYn_FUNCTION = 1 set for the valve and pump relays (else DO_SET_RELAY FAILED)"),
    Key("ballast_servo", int, 9, 1, 16, doc="DO_SET_SERVO output of the ballast, if driven as a servo"),
    Key("ballast_servo_function", int, 0, -1, 200,
        doc="SERVOn_FUNCTION of the ballast output: 0 Disabled lets DO_SET_SERVO drive it"),
    Key("servo_eject_us", int, 1100, 800, 2200,
        doc="ballast servo: pulse width read as eject"),
    Key("servo_stop_us", int, 1500, 800, 2200,
        doc="ballast servo: pulse width read as stop"),
    Key("servo_inject_us", int, 1900, 800, 2200,
        doc="ballast servo: pulse width read as inject"),
    Key("baro_spec_grav", float, None, 0.9, 1.1, nullable=True,
        doc="BARO_SPEC_GRAV; auto: the [vehicle] water's rho g / 9800, as an integrator calibrates it"),
    Key("sp2_dry_baro", bool, False,
        doc="fault: two internal baros; SCALED_PRESSURE2 is a dry one reading about the surface pressure and "
            "the depth sensor is baro instance 2 (BARO_PRIMARY 2), in no SCALED_PRESSURE message"),
    Key("no_depth_sensor", bool, False,
        doc="fault: no depth sensor detected: GLOBAL_POSITION_INT.relative_alt 0, ALT_HOLD and SURFACE refused"),
    Key("home_reset_at_arming", bool, False,
        doc="fault: home re-zeroed at every arming: relative_alt from the depth at arming"),
    Key("initial_depth_m", float, 0.0, 0.0, 1000.0,
        doc="the vehicle's depth at start"),
    Key("initial_tank_kg", float, 0.0, 0.0, 100.0,
        doc="the water in the tank at start"),
    Key("seed", int, 1, 0, 2**31,
        doc="random seed of the sensor noise and the link impairments"),
))

SCHEMA = (VEHICLE, TANK, DRAG, VEHICLE_ACTUATORS, CONTROLLER, SITL)
DEFAULT_VEHICLE_FILE = CONFIG_DIR / "vehicle.toml"


def vehicle_params(cfg: dict[str, dict[str, Any]]) -> VehicleParams:
    v, t, d, a = cfg["vehicle"], cfg["tank"], cfg["drag"], cfg["actuators"]
    if t["max_kg"] <= t["min_kg"]:
        raise ConfigError(f"[tank] max_kg = {t['max_kg']} must be above min_kg = {t['min_kg']}")
    table = a["thrust_table_n"]
    if table and len(table) != len(THRUST_TABLE_PWM_PCT):
        raise ConfigError(f"[actuators] thrust_table_n has {len(table)} values; allowed: none, or "
                          f"{len(THRUST_TABLE_PWM_PCT)}, the force at PWM {THRUST_TABLE_PWM_PCT[0]}, "
                          f"{THRUST_TABLE_PWM_PCT[1]}, ..., +{THRUST_TABLE_PWM_PCT[-1]} %")
    imperfections = {n: a[n] for n in ACTUATOR_IMPERFECTIONS if n != "thrust_table_n"}
    return VehicleParams(
        mass_inertial_kg=v["mass_inertial_kg"], mass_added_kg=v["mass_added_kg"],
        damping_n_s_m=v["damping_n_s_m"], net_buoyancy_kg=v["net_buoyancy_kg"],
        g_m_s2=v["g_m_s2"], rho_kg_m3=v["rho_kg_m3"],
        tank_min_kg=t["min_kg"], tank_max_kg=t["max_kg"], tank_model=t["model"],
        tank_leak_1_s=t["leak_1_s"], quadratic_drag=d["quadratic"], drag_cd=d["cd"],
        hull_diameter_m=d["hull_diameter_m"], hull_length_m=d["hull_length_m"],
        alpha1_kg_s=a["alpha1_kg_s"], alpha2_n=a["alpha2_n"],
        thrust_table_n=tuple(float(f) for f in table), **imperfections,
    )


def load_vehicle(path: str | Path | None = None, with_sitl: bool = False):
    """(VehicleParams, ControllerParams[, sitl section]) from a vehicle file, refused with the place if bad."""
    path = Path(path) if path else DEFAULT_VEHICLE_FILE
    cfg = load(path, SCHEMA)
    try:
        vp = vehicle_params(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    cp = check_design(cfg, str(path))
    return (vp, cp, cfg["sitl"]) if with_sitl else (vp, cp)


def with_sitl_overrides(sitl: dict[str, Any], items: list[str] | None) -> dict[str, Any]:
    """The [sitl] section with ``KEY=VALUE`` overrides (VALUE a TOML value; a bare word is a
    string), checked by the same schema; ConfigError naming the bad one."""
    if not items:
        return sitl
    given = dict(sitl)
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--sitl {item!r}: expected KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        given[key] = value
    return validate({"sitl": given}, (SITL,), "--sitl")["sitl"]
