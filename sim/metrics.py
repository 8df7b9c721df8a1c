"""Figures of merit of one run, from its trace (one row per control tick)."""
from __future__ import annotations

import numpy as np

TRACE_FIELDS = ("t_s", "setpoint_m", "depth_m", "heave_m_s", "tank_kg", "u_c_n", "u1_kg_s",
                "u2_n", "ballast_cmd", "pwm_cmd", "saturated")


def figures(trace: dict[str, np.ndarray], dt_s: float, alpha2_n: float) -> dict[str, float]:
    """RMS/max/final error, thruster effort, switchings, final tank mass, late |PWM|.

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
    return {
        "duration_s": float(n * dt_s),
        "rms_error_m": float(np.sqrt(np.mean(err_k ** 2))),
        "max_abs_error_m": float(np.max(np.abs(err_k))),
        "final_error_m": float(err_k[-1]),
        "ticks_without_depth": int(n - known.sum()),
        "thruster_impulse_n_s": float(np.sum(np.abs(u2_applied)) * dt_s),
        "thruster_u2_squared_n2_s": float(np.sum(u2_applied ** 2) * dt_s),
        "pwm_changes": int(np.count_nonzero(np.diff(pwm))),
        "ballast_changes": int(np.count_nonzero(np.diff(ball))),
        "final_tank_kg": float(trace["tank_kg"][-1]),
        "mean_abs_pwm_last10pct": float(np.mean(np.abs(pwm[-tail:]))),
        "mean_tank_kg_last_half": float(np.nanmean(trace["tank_kg"][half])) if np.any(np.isfinite(trace["tank_kg"][half])) else float("nan"),
        "depth_p2p_last_half_m": float(np.nanmax(trace["depth_m"][half]) - np.nanmin(trace["depth_m"][half])),
        "saturated_fraction": float(np.mean(trace["saturated"])),
    }
