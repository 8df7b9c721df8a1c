"""The study's goal, cell by cell: where the paper's controller is stable, and whether a preset
meets the criteria there (sim/compare.py states them)."""
from __future__ import annotations

from controller.design import ControllerParams

NEAR_ZERO_THRUST_N = 0.005          # trim: steady mean |thrust| at most this
REST_FRACTION_MIN = 0.5             # trim: the valve at rest at least this share of the steady window
GOAL_CANDIDATES = ("model-ff", "adaptive", "matched", "filtered", "scheduled", "preview")


def index(results) -> dict:
    """Result rows by (controller, cell key)."""
    return {(r["controller"], r["cell"]["key"]): r for r in results}


def paper_stability(results) -> dict[str, bool]:
    """Per cell: is the paper's controller stable there?

    Linear design loop M s^3 + beta s^2 + K tau s + K: Routh needs beta tau > M.
    Quantised: its run in that cell keeps, over the steady window, the mean
    |error| under 0.5 m and the max |error| under 1.5 m (a bounded limit
    cycle about the setpoint counts as stable; losing the vehicle to the
    surface or the depths, as the paper's leaky design does on an
    integrating tank with a large offset, does not).
    """
    p = ControllerParams()
    out: dict[str, bool] = {}
    for r in results:
        if r["controller"] != "paper":
            continue
        c, f = r["cell"], r["figures"]
        out[c["key"]] = bool(c["damping_n_s_m"] * p.tau_pi_s > c["mass_kg"]
                             and f["late_mean_abs_error_m"] < 0.5 and f["late_max_abs_error_m"] < 1.5)
    return out


def goal_checks(results, candidate: str) -> list[dict]:
    """The issue's goal, cell by cell, for one option set; cells where the paper is unstable are marked."""
    idx = index(results)
    stable = paper_stability(results)
    rows = []
    for r in results:
        if r["controller"] != candidate:
            continue
        c, f = r["cell"], r["figures"]
        row = {"key": c["key"], "scenario": c["scenario"], "tank_model": c["tank_model"],
               "actuators": c.get("actuators", "ideal"), "paper_stable": stable.get(c["key"], True)}
        if c["scenario"] == "profile":
            paper = idx[("paper", c["key"])]["figures"]
            thr = idx[("thrusters-only", c["key"])]["figures"]
            row["rms_ratio"] = f["rms_error_m"] / paper["rms_error_m"]
            row["impulse_ratio"] = f["thruster_impulse_n_s"] / thr["thruster_impulse_n_s"]
            row["checks"] = {"rms <= 0.5 paper": row["rms_ratio"] <= 0.5,
                             "impulse <= thrusters-only": row["impulse_ratio"] <= 1.0}
        else:
            row["settle_time_s"] = f["settle_time_s"]
            row["steady_mean_abs_thrust_n"] = f["steady_mean_abs_thrust_n"]
            row["steady_valve_rest_fraction"] = f["steady_valve_rest_fraction"]
            row["checks"] = {"settles within 2 cm": f["settle_time_s"] is not None,
                             "steady thrust <= 5 mN": f["steady_mean_abs_thrust_n"] <= NEAR_ZERO_THRUST_N,
                             "valve at rest >= 50 %": f["steady_valve_rest_fraction"] >= REST_FRACTION_MIN}
        row["pass"] = all(row["checks"].values())
        rows.append(row)
    return rows

