"""Figures of merit of one run, from its trace (one row per control tick).

One set of figures for every run: the offline scenarios, the live demo and
the study (``depth-sim compare``).  The study also asks for figures over
windows of the run (``Window``): how long the vehicle takes to settle after
the last setpoint change, and what it does once it should be steady.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The trace's columns, in this order (sim/scenarios.py's closed_loop writes them).
TRACE_FIELDS = ("t_s", "setpoint_m", "depth_m", "heave_m_s", "tank_kg", "u_c_n", "u1_kg_s",
                "u2_n", "ballast_cmd", "pwm_cmd", "saturated")


@dataclass(frozen=True)
class Window:
    """Where a run's settling and steady figures are taken."""
    settle_from_s: float          # the last setpoint change: the settle time counts from here
    steady_from_s: float          # the steady window runs from here to the end
    trim_kg: float = 0.0          # the tank water that makes the vehicle neutral
    band_m: float = 0.02          # settled: |error| within this to the end of the run


def figures(trace: dict[str, np.ndarray], dt_s: float, alpha2_n: float,
            window: Window | None = None) -> dict[str, float]:
    """RMS/max/final error, thruster effort, switchings, final tank mass, late |PWM|;
    with a ``window``, also the settle time and the steady window's figures.

    Thruster effort is what the thrusters actually applied: alpha2 * PWM,
    held over each control period.
    """
    err = trace["setpoint_m"] - trace["depth_m"]
    known = np.isfinite(err)            # a live run can have ticks without a usable sample
    if not known.any():
        raise ValueError("no tick of this trace has a depth")
    err_k = err[known]
    pwm = trace["pwm_cmd"].astype(float)
    ball = trace["ballast_cmd"]
    u2_applied = alpha2_n * pwm
    n = len(err)
    tail = max(1, n // 10)
    half = slice(n // 2, None)
    ballast_changes = int(np.count_nonzero(np.diff(ball)))
    out = {
        "duration_s": float(n * dt_s),
        "rms_error_m": float(np.sqrt(np.mean(err_k ** 2))),
        "max_abs_error_m": float(np.max(np.abs(err_k))),
        "final_error_m": float(err_k[-1]),
        "ticks_without_depth": int(n - known.sum()),
        # |PWM| summed first: an exact sum of integers, scaled once
        "thruster_impulse_n_s": float(np.sum(np.abs(pwm)) * abs(alpha2_n) * dt_s),
        "thruster_u2_squared_n2_s": float(np.sum(u2_applied ** 2) * dt_s),
        "pwm_changes": int(np.count_nonzero(np.diff(pwm))),
        "ballast_changes": ballast_changes,
        "final_tank_kg": float(trace["tank_kg"][-1]),
        "mean_abs_pwm_last10pct": float(np.mean(np.abs(pwm[-tail:]))),
        "mean_tank_kg_last_half": float(np.nanmean(trace["tank_kg"][half])) if np.any(np.isfinite(trace["tank_kg"][half])) else float("nan"),
        "depth_p2p_last_half_m": float(np.nanmax(trace["depth_m"][half]) - np.nanmin(trace["depth_m"][half])),
        "saturated_fraction": float(np.mean(trace["saturated"])),
    }
    if window is not None:
        out |= _window_figures(trace, err, pwm, ball, dt_s, alpha2_n, window)
        out["ballast_switch_per_h"] = float(ballast_changes / (out["duration_s"] / 3600.0))
    return out


def _window_figures(trace, err, pwm, ball, dt_s: float, alpha2_n: float, w: Window) -> dict:
    t = trace["t_s"]
    steady = t >= w.steady_from_s
    after = t >= w.settle_from_s
    out_band = np.nonzero(after & (np.abs(err) > w.band_m))[0]
    if len(out_band) == 0:
        settle = 0.0
    elif out_band[-1] == len(err) - 1:
        settle = None                   # out of the band at the end: never settled
    else:
        settle = float(t[out_band[-1] + 1] - w.settle_from_s)
    steady_hours = int(np.count_nonzero(steady)) * dt_s / 3600.0
    steady_abs_pwm = float(np.mean(np.abs(pwm[steady])))
    return {
        "settle_time_s": settle,
        "steady_mean_abs_pwm_pct": steady_abs_pwm,
        "steady_mean_abs_thrust_n": steady_abs_pwm * alpha2_n,
        "steady_ballast_switch_per_h": float(np.count_nonzero(np.diff(ball[steady])) / steady_hours),
        "steady_valve_rest_fraction": float(np.mean(ball[steady] == 0)),
        "tank_error_kg": float(np.mean(trace["tank_kg"][steady]) - w.trim_kg),
        "steady_depth_p2p_m": float(np.ptp(trace["depth_m"][steady])),
        "late_mean_abs_error_m": float(abs(np.mean(err[steady]))),
        "late_max_abs_error_m": float(np.max(np.abs(err[steady]))),
    }
