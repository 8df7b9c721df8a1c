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

SCHEMA = (VEHICLE, TANK, DRAG, ACTUATORS, CONTROLLER)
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


def load_vehicle(path: str | Path | None = None):
    """(VehicleParams, ControllerParams) from a vehicle file, refused with the place if bad."""
    path = Path(path) if path else DEFAULT_VEHICLE_FILE
    cfg = load(path, SCHEMA)
    try:
        vp = vehicle_params(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return vp, check_design(cfg, str(path))
