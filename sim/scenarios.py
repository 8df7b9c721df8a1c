"""The paper's three simulations (section 5), run offline: plant + controller, no I/O; and the
flight loop every offline run flies (``closed_loop``: these scenarios and the study's cells)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from controller import make_controller
from controller.design import ControllerParams
from controller.profiles import constant, paper_profile
from .metrics import TRACE_FIELDS, figures
from .plant import HeavePlant, PlantState, VehicleParams


@dataclass(frozen=True)
class Scenario:
    """One of the paper's runs.  ``net_buoyancy_kg`` is the scenario's own offset: the paper's
    runs are defined by it (neutral, 5 g light), so it is what the run flies unless asked
    otherwise (``run(offset_from="vehicle")``); None: the vehicle file's."""
    name: str
    description: str
    duration_s: float
    initial_depth_m: float
    net_buoyancy_kg: float | None
    allocation: str
    setpoint: Callable[[float], float]


SCENARIOS: dict[str, Scenario] = {
    s.name: s for s in (
        Scenario("paper-neutral", "neutral vehicle, paper profile, complementary controller",
                 300.0, 5.0, 0.0, "complementary", paper_profile),
        Scenario("paper-thrusters-only", "neutral vehicle, paper profile, all force on the thrusters",
                 300.0, 5.0, 0.0, "thrusters-only", paper_profile),
        Scenario("paper-trim", "5 g positively buoyant, from the surface to 5 m, 2000 s",
                 2000.0, 0.0, 0.005, "complementary", constant(5.0)),
    )
}


OFFSET_FROM = ("scenario", "vehicle")
DEFAULT_NET_BUOYANCY_KG = VehicleParams().net_buoyancy_kg       # a vehicle file that does not set one


@dataclass
class RunResult:
    scenario: str
    trace: dict[str, np.ndarray]
    figures: dict[str, float]
    vehicle: VehicleParams                 # as flown: its net_buoyancy_kg is the offset used
    controller: ControllerParams
    net_buoyancy_source: str = "scenario"  # where vehicle.net_buoyancy_kg came from: OFFSET_FROM


def scenario_offset(scn: Scenario, vp: VehicleParams, offset_from: str = "scenario") -> tuple[float, str]:
    """The net buoyancy a run flies and where it comes from ("scenario" or "vehicle").

    The scenario's own offset by default (the paper's runs are defined by it);
    the vehicle's (its file's [vehicle] net_buoyancy_kg) with offset_from =
    "vehicle", or when the scenario defines none.
    """
    if offset_from not in OFFSET_FROM:
        raise ValueError(f"offset_from {offset_from!r} is not one of {OFFSET_FROM}")
    if offset_from == "vehicle" or scn.net_buoyancy_kg is None:
        return vp.net_buoyancy_kg, "vehicle"
    return scn.net_buoyancy_kg, "scenario"


def offset_note(scn: Scenario, vp: VehicleParams, offset_from: str = "scenario") -> str | None:
    """A sentence for the user when the scenario's offset replaces one the vehicle file sets
    (a value other than the default and other than the scenario's); None otherwise."""
    kg, source = scenario_offset(scn, vp, offset_from)
    if source != "scenario" or vp.net_buoyancy_kg in (DEFAULT_NET_BUOYANCY_KG, kg):
        return None
    return (f"the vehicle file sets [vehicle] net_buoyancy_kg = {vp.net_buoyancy_kg:g} kg; scenario {scn.name} "
            f"flies its own {kg:g} kg (the paper's run); --offset-from vehicle flies the file's")


def closed_loop(ctrl, plant: HeavePlant, setpoint: Callable[[float], float], n_ticks: int, dt_s: float,
                sensor: Callable[[int, float], float] | None = None) -> dict[str, np.ndarray]:
    """The flight loop: at each tick read the depth, step the controller, hold the command.

    ``sensor(tick, true depth)`` is the depth the controller reads (default:
    the true depth).  Returns the trace, one row per tick (TRACE_FIELDS),
    with the true depth and the state before the tick's command is applied.
    """
    n, dt = n_ticks, dt_s
    rows = {k: [0.0] * n for k in TRACE_FIELDS}
    t_, zd_, z_, w_, m_ = rows["t_s"], rows["setpoint_m"], rows["depth_m"], rows["heave_m_s"], rows["tank_kg"]
    uc_, u1_, u2_, b_, p_, s_ = (rows["u_c_n"], rows["u1_kg_s"], rows["u2_n"], rows["ballast_cmd"],
                                 rows["pwm_cmd"], rows["saturated"])
    st = plant.state
    sp = setpoint
    step = ctrl.step
    advance = plant.advance
    for i in range(n):
        t = i * dt
        zd = sp(t)
        z = st.depth_m
        zm = z if sensor is None else sensor(i, z)
        lead = ctrl.preview_s                     # a planned profile: its future is known
        out = step(zd, zm, sp(t + lead)) if lead else step(zd, zm)
        t_[i], zd_[i], z_[i], w_[i], m_[i] = t, zd, z, st.heave_m_s, st.tank_kg
        uc_[i], u1_[i], u2_[i], b_[i], p_[i], s_[i] = (out.u_c_n, out.u1_kg_s, out.u2_n,
                                                        out.ballast_cmd, out.pwm_cmd, out.saturated)
        advance(dt, out.ballast_cmd, out.pwm_cmd)
    trace = {k: np.asarray(v) for k, v in rows.items()}
    trace["ballast_cmd"] = trace["ballast_cmd"].astype(int)
    trace["pwm_cmd"] = trace["pwm_cmd"].astype(int)
    trace["saturated"] = trace["saturated"].astype(bool)
    return trace


def run(scn: Scenario, vp: VehicleParams, cp: ControllerParams, substeps: int = 5,
        duration_s: float | None = None, offset_from: str = "scenario") -> RunResult:
    """Fly a scenario (closed_loop) with the vehicle and the controller given, at the offset
    ``scenario_offset`` gives (the result records it and its source)."""
    kg, source = scenario_offset(scn, vp, offset_from)
    vp = vp.with_(net_buoyancy_kg=kg)
    cp = cp.with_(allocation=scn.allocation)
    ctrl = make_controller(cp)                 # the paper's, or the options a config selects
    plant = HeavePlant(vp, PlantState(depth_m=scn.initial_depth_m), substeps=substeps)
    dt = 1.0 / cp.rate_hz
    n = int(round((duration_s or scn.duration_s) * cp.rate_hz))
    trace = closed_loop(ctrl, plant, scn.setpoint, n, dt)
    return RunResult(scn.name, trace, figures(trace, dt, vp.alpha2_n), vp, cp, source)


def write_csv(result: RunResult, path) -> None:
    tr = result.trace
    with open(path, "w") as f:
        f.write(",".join(TRACE_FIELDS) + "\n")
        cols = [tr[k] for k in TRACE_FIELDS]
        for row in zip(*cols):
            f.write(",".join(
                (str(int(v)) if isinstance(v, (np.integer, np.bool_)) else repr(float(v))) for v in row
            ) + "\n")
