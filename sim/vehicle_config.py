"""The simulated vehicle's config sections, read with the shared schema checker."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from bridge.config import ACTUATORS, CONFIG_DIR, CONTROLLER, ConfigError, Key, Section, check_design, load
from .plant import TANK_MODELS, VehicleParams

VEHICLE = Section("vehicle", (
    Key("mass_inertial_kg", float, min=1.0, max=10000.0, doc="M_I, dry mass"),
    Key("mass_added_kg", float, min=0.0, max=10000.0, doc="M_A, heave added mass"),
    Key("damping_n_s_m", float, min=0.0, max=10000.0, doc="beta, linear heave damping"),
    Key("net_buoyancy_kg", float, 0.0, -1.0, 1.0, doc="nabla rho - M_I; positive floats up"),
    Key("rho_kg_m3", float, 1025.0, 990.0, 1050.0),
    Key("g_m_s2", float, 9.81, 9.7, 9.9),
), required=True)

TANK = Section("tank", (
    Key("min_kg", float, 0.0, 0.0, 100.0),
    Key("max_kg", float, 0.35, 0.0, 100.0),
    Key("model", str, "leaky", choices=TANK_MODELS, doc="leaky: m' = -k m + u1 (eq. 15); integrating: m' = u1"),
    Key("leak_1_s", float, 8e-3, 0.0, 1.0, doc="k of eq. (15) for the leaky model"),
))

DRAG = Section("drag", (
    Key("quadratic", bool, False),
    Key("cd", float, 1.05, 0.0, 10.0),
    Key("hull_diameter_m", float, 0.155, 0.01, 10.0),
    Key("hull_length_m", float, 2.0, 0.1, 100.0),
))

SITL = Section("sitl", (
    Key("endpoint", str, "udpin:127.0.0.1:14551", doc="MAVLink endpoint of the simulated autopilot"),
    Key("system_id", int, 1, 1, 255),
    Key("component_id", int, 1, 0, 255),
    Key("gcs_system_id", int, 255, 1, 255, doc="overrides honoured only from this sysid (ArduSub SYSID_MYGCS)"),
    Key("sensor_rate_hz", float, 20.0, 0.1, 1000.0, doc="SCALED_PRESSURE2 and GLOBAL_POSITION_INT rate"),
    Key("physics_rate_hz", float, 100.0, 1.0, 10000.0),
    Key("noise_m", float, 0.0, 0.0, 10.0, doc="depth sensor noise, standard deviation"),
    Key("resolution_m", float, 0.0, 0.0, 1.0, doc="depth sensor quantisation step (0: none)"),
    Key("delay_s", float, 0.0, 0.0, 10.0, doc="depth sensor delay"),
    Key("depth_loss", float, 0.0, 0.0, 1.0, doc="link: probability that a depth message is lost"),
    Key("depth_jitter_s", float, 0.0, 0.0, 10.0,
        doc="link: each depth message waits a further U(0, jitter) s; above the sample period it reorders them"),
    Key("depth_duplicate", float, 0.0, 0.0, 1.0,
        doc="link: probability that a depth message arrives twice (the copy with its own jitter)"),
    Key("surface_pressure_hpa", float, 1013.25, 800.0, 1200.0),
    Key("thruster_channels", list, [3], 1, 18, item_type=int, doc="RC channels driving the vertical jets"),
    Key("override_timeout_s", float, 3.0, 0.1, 60.0, doc="RC_OVERRIDE_TIME: neutral after this without an override"),
    Key("valve_relay", int, 0, 0, 15, doc="DO_SET_RELAY instance of the inlet valve (inject)"),
    Key("pump_relay", int, 1, 0, 15, doc="DO_SET_RELAY instance of the pump (eject)"),
    Key("ballast_servo", int, 9, 1, 32, doc="DO_SET_SERVO output of the ballast, if driven as a servo"),
    Key("servo_eject_us", int, 1100, 800, 2200),
    Key("servo_stop_us", int, 1500, 800, 2200),
    Key("servo_inject_us", int, 1900, 800, 2200),
    Key("initial_depth_m", float, 0.0, 0.0, 1000.0),
    Key("initial_tank_kg", float, 0.0, 0.0, 100.0),
    Key("seed", int, 1, 0, 2**31),
))

SCHEMA = (VEHICLE, TANK, DRAG, ACTUATORS, CONTROLLER, SITL)
DEFAULT_VEHICLE_FILE = CONFIG_DIR / "vehicle.toml"


def vehicle_params(cfg: dict[str, dict[str, Any]]) -> VehicleParams:
    v, t, d, a = cfg["vehicle"], cfg["tank"], cfg["drag"], cfg["actuators"]
    if t["max_kg"] <= t["min_kg"]:
        raise ConfigError(f"[tank] max_kg = {t['max_kg']} must be above min_kg = {t['min_kg']}")
    return VehicleParams(
        mass_inertial_kg=v["mass_inertial_kg"], mass_added_kg=v["mass_added_kg"],
        damping_n_s_m=v["damping_n_s_m"], net_buoyancy_kg=v["net_buoyancy_kg"],
        g_m_s2=v["g_m_s2"], rho_kg_m3=v["rho_kg_m3"],
        tank_min_kg=t["min_kg"], tank_max_kg=t["max_kg"], tank_model=t["model"],
        tank_leak_1_s=t["leak_1_s"], quadratic_drag=d["quadratic"], drag_cd=d["cd"],
        hull_diameter_m=d["hull_diameter_m"], hull_length_m=d["hull_length_m"],
        alpha1_kg_s=a["alpha1_kg_s"], alpha2_n=a["alpha2_n"],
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
