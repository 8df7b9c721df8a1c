"""The study's report: cells.json and the Markdown tables (report.md, profile.md, trim.md).

The files hold nothing that depends on the machine or the hour (no wall
times, no dates): the same code and options write the same bytes, so a
report can be committed (docs/study/) and regenerated.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from controller.presets import PRESETS, SENSOR
from .study_goal import GOAL_CANDIDATES, NEAR_ZERO_THRUST_N, REST_FRACTION_MIN, goal_checks, paper_stability
from .study_grid import BAND_M, Cell, cell_of, is_default_vehicle


def _fmt(v, nd=3):
    if v is None:
        return "never"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if v != 0.0 and (abs(v) >= 1e4 or abs(v) < 10 ** -nd):
            return f"{v:.2g}"
        return f"{v:.{nd}g}" if abs(v) >= 1 else f"{v:.{nd}f}".rstrip("0").rstrip(".") if v else "0"
    return str(v)


PROFILE_COLS = [("rms_error_m", "RMS err m"), ("max_abs_error_m", "max err m"), ("settle_time_s", "settle s"),
                ("thruster_impulse_n_s", "impulse N s"), ("steady_mean_abs_pwm_pct", "late mean abs PWM %"),
                ("ballast_switch_per_h", "switch/h")]
TRIM_COLS = [("rms_error_m", "RMS err m"), ("settle_time_s", "settle s"), ("thruster_impulse_n_s", "impulse N s"),
             ("steady_mean_abs_pwm_pct", "steady mean abs PWM %"), ("steady_ballast_switch_per_h", "steady switch/h"),
             ("steady_valve_rest_fraction", "valve rest"), ("tank_error_kg", "tank err g"),
             ("steady_depth_p2p_m", "steady p2p m")]


def _cell_value(f, col):
    v = f[col]
    if col == "tank_error_kg" and v is not None:
        return v * 1000.0
    return v


def headline_table(results, scenario: str, cell_filter) -> str:
    """Rows: controllers; columns: figures; one column group per tank model (the default vehicle)."""
    cols = PROFILE_COLS if scenario == "profile" else TRIM_COLS
    out = []
    for tank in ("leaky", "integrating"):
        sel = [r for r in results if r["cell"]["scenario"] == scenario and r["cell"]["tank_model"] == tank
               and cell_filter(r["cell"])]
        if not sel:
            continue
        cells = sorted({r["cell"]["key"] for r in sel})
        for key in cells:
            out.append(f"\n**{key}**\n")
            out.append("| controller | " + " | ".join(h for _, h in cols) + " |")
            out.append("|---|" + "---|" * len(cols))
            for r in [r for r in sel if r["cell"]["key"] == key]:
                out.append(f"| {r['controller']} | " + " | ".join(_fmt(_cell_value(r["figures"], c)) for c, _ in cols)
                           + " |")
    return "\n".join(out) + "\n"


def summary_table(results, scenario: str, controllers) -> str:
    """Rows: controllers; columns: median (worst) of each figure over the grid's cells of the scenario."""
    cols = PROFILE_COLS if scenario == "profile" else TRIM_COLS
    worst_is_min = {"steady_valve_rest_fraction"}
    lines = ["| controller | cells | " + " | ".join(f"{h} median (worst)" for _, h in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for name in controllers:
        sel = [r["figures"] for r in results if r["controller"] == name and r["cell"]["scenario"] == scenario]
        if not sel:
            continue
        cells_txt = []
        for c, _ in cols:
            vals = [_cell_value(f, c) for f in sel]
            if c == "settle_time_s":
                never = sum(v is None for v in vals)
                fin = [v for v in vals if v is not None]
                med = float(np.median(fin)) if fin else None
                cells_txt.append(f"{_fmt(med)} ({never} never)")
                continue
            arr = np.asarray(vals, dtype=float)
            worst = arr.min() if c in worst_is_min else (arr[np.argmax(np.abs(arr))])
            cells_txt.append(f"{_fmt(float(np.median(arr)))} ({_fmt(float(worst))})")
        lines.append(f"| {name} | {len(sel)} | " + " | ".join(cells_txt) + " |")
    return "\n".join(lines) + "\n"


def goal_table(results, candidates) -> str:
    lines = ["| option set | profile cells passed | trim cells passed | cells outside the paper's stable region |",
             "|---|---|---|---|"]
    for cand in candidates:
        rows = goal_checks(results, cand)
        if not rows:
            continue
        st = [r for r in rows if r["paper_stable"]]
        pp = [r for r in st if r["scenario"] == "profile"]
        tt = [r for r in st if r["scenario"] == "trim"]
        lines.append(f"| {cand} | {sum(r['pass'] for r in pp)}/{len(pp)} | {sum(r['pass'] for r in tt)}/{len(tt)} | "
                     f"{len(rows) - len(st)} |")
    return "\n".join(lines) + "\n"


def failures_text(results, cand: str, limit: int = 60) -> str:
    rows = [r for r in goal_checks(results, cand) if r["paper_stable"] and not r["pass"]]
    if not rows:
        return f"`{cand}` meets every criterion in every cell where the paper's controller is stable.\n"
    out = [f"`{cand}` fails {len(rows)} cell(s):\n"]
    for r in rows[:limit]:
        failed = [k for k, ok in r["checks"].items() if not ok]
        if r["scenario"] == "profile":
            detail = f"RMS ratio {r['rms_ratio']:.2f}, impulse ratio {r['impulse_ratio']:.3f}"
        else:
            detail = (f"settle {_fmt(r['settle_time_s'])} s, steady thrust {r['steady_mean_abs_thrust_n'] * 1000:.1f} mN, "
                      f"valve rest {r['steady_valve_rest_fraction']:.2f}")
        out.append(f"- {r['key']}: fails {', '.join(failed)} ({detail})")
    if len(rows) > limit:
        out.append(f"- ... and {len(rows) - limit} more (cells.json)")
    return "\n".join(out) + "\n"


def write_report(out: Path, grid: dict, controllers, cells: list[Cell], full: bool, plots: bool = True) -> dict:
    """Write cells.json, report.md, profile.md and trim.md (and with ``plots`` the PNG figures) to
    ``out``; returns cells.json's document."""
    out.mkdir(parents=True, exist_ok=True)
    results = grid["results"]
    stable = paper_stability(results)
    doc = {
        "grid": "full" if full else "default",
        "controllers": {n: {"description": PRESETS[n].description,
                            "keys": {k: ("the sensor's" if v is SENSOR else v) for k, v in PRESETS[n].keys.items()},
                            "tank_matched": PRESETS[n].tank_matched} for n in controllers},
        "criteria": {"band_m": BAND_M, "near_zero_thrust_n": NEAR_ZERO_THRUST_N,
                     "valve_rest_fraction_min": REST_FRACTION_MIN},
        "paper_stable": stable,
        "goal": {c: goal_checks(results, c) for c in GOAL_CANDIDATES if c in controllers},
        "results": results,
    }
    (out / "cells.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    n_unstable = sum(not v for v in stable.values())
    generated = (f"Written by `depth-sim compare{' --full' if full else ''}` (sim/study_report.py): "
                 "regenerate it rather than edit it.\n")
    md = [f"# depth-sim compare ({doc['grid']} grid)\n", generated,
          f"{len(cells)} cells x {len(controllers)} controllers, {len(results)} runs.\n",
          "Controllers:\n"] + [f"- `{n}`: {PRESETS[n].description}" for n in controllers] + [
          "\nThe paper's controller is stable (its design loop by Routh, and its quantised run holds the "
          f"vehicle) in {len(stable) - n_unstable} of {len(stable)} cells; unstable in: "
          + (", ".join(k for k, v in sorted(stable.items()) if not v) or "none") + ".\n",
          "## Goal\n", goal_table(results, [c for c in GOAL_CANDIDATES if c in controllers])]
    for c in GOAL_CANDIDATES:
        if c in controllers:
            md.append(failures_text(results, c))
    for scenario in ("profile", "trim"):
        md.append(f"## {scenario}: median (worst) over the grid\n")
        md.append(summary_table(results, scenario, controllers))
        md.append(f"## {scenario}: the default vehicle (M 66 kg, beta 15.8 N s/m, ideal sensor)\n")
        md.append(headline_table(results, scenario, lambda c: is_default_vehicle(cell_of(c))))
        (out / f"{scenario}.md").write_text(f"# {scenario}\n\n{generated}\n" + md[-3] + "\n" + md[-1])
    if plots:
        from .study_plots import plot_all              # matplotlib only when figures are drawn
        files = plot_all(out, grid, controllers)
        md.append("## Figures\n")
        md += [f"![{f}]({f})" for f in files]
        doc["figures"] = files
    (out / "report.md").write_text("\n".join(md) + "\n")
    return doc
