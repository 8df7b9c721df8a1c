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

from controller.presets import PRESETS, RECOMMENDED, SENSOR
from .study_goal import GOAL_CANDIDATES, NEAR_ZERO_THRUST_N, REST_FRACTION_MIN, goal_checks, paper_stability
from .study_grid import (ACTUATOR_SET_DESCRIPTIONS, ACTUATOR_SET_WHY, ACTUATOR_SETS, BAND_M, CONFIGURED, Cell,
                         cell_of, is_default_vehicle)


def _ideal(r) -> bool:
    """A result row of a cell with the paper's ideal actuators (the grid of make_grid)."""
    return r["cell"].get("actuators", "ideal") == "ideal"


def _ideal_check(row) -> bool:
    """A goal_checks row of a cell with ideal actuators."""
    return row.get("actuators", "ideal") == "ideal"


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


def goal_table(results, candidates, keep=_ideal_check) -> str:
    lines = ["| option set | profile cells passed | trim cells passed | cells outside the paper's stable region |",
             "|---|---|---|---|"]
    for cand in candidates:
        rows = [r for r in goal_checks(results, cand) if keep(r)]
        if not rows:
            continue
        st = [r for r in rows if r["paper_stable"]]
        pp = [r for r in st if r["scenario"] == "profile"]
        tt = [r for r in st if r["scenario"] == "trim"]
        lines.append(f"| {cand} | {sum(r['pass'] for r in pp)}/{len(pp)} | {sum(r['pass'] for r in tt)}/{len(tt)} | "
                     f"{len(rows) - len(st)} |")
    return "\n".join(lines) + "\n"


def failures_text(results, cand: str, limit: int = 60, keep=_ideal_check, where: str = "", why=None,
                  judged_only: bool = True) -> str:
    """The cells where ``cand`` misses the goal: those where the paper's controller is stable, or with
    ``judged_only`` false every cell, the others marked."""
    rows = [r for r in goal_checks(results, cand) if keep(r) and (r["paper_stable"] or not judged_only)
            and not r["pass"]]
    if not rows:
        return (f"`{cand}` meets every criterion in every cell{where}"
                + (" where the paper's controller is stable" if judged_only else "") + ".\n")
    n_judged = sum(r["paper_stable"] for r in rows)
    out = [f"`{cand}` fails {len(rows)} cell(s){where}:\n" if judged_only else
           f"`{cand}` fails {n_judged} judged cell(s){where}, and {len(rows) - n_judged} not judged:\n"]
    for r in rows[:limit]:
        failed = [k for k, ok in r["checks"].items() if not ok]
        if r["scenario"] == "profile":
            detail = f"RMS ratio {r['rms_ratio']:.2f}, impulse ratio {r['impulse_ratio']:.3f}"
        else:
            detail = (f"settle {_fmt(r['settle_time_s'])} s, steady thrust {r['steady_mean_abs_thrust_n'] * 1000:.1f} mN, "
                      f"valve rest {r['steady_valve_rest_fraction']:.2f}")
        if why is not None:
            detail += "; " + why(r)
        mark = "" if r["paper_stable"] else " [not judged]"
        out.append(f"- {r['key']}{mark}: fails {', '.join(failed)} ({detail})")
    if len(rows) > limit:
        out.append(f"- ... and {len(rows) - limit} more (cells.json)")
    return "\n".join(out) + "\n"


# --- the cells with imperfect actuators ----------------------------------------------------

IMPERFECT_PROFILE = (("rms_error_m", "RMS m", max), ("thruster_impulse_n_s", "impulse N s", max))
IMPERFECT_TRIM = (("settle_time_s", "settle s", max), ("steady_mean_abs_thrust_n", "thrust mN", max),
                  ("steady_valve_rest_fraction", "rest", min))


def _set_columns(results) -> list[tuple[str, bool]]:
    """The (actuator set, noisy sensor) pairs of the imperfect cells, in ACTUATOR_SETS' order, the ideal first."""
    seen = {(r["cell"].get("actuators", "ideal"), r["cell"]["noise_m"] > 0.0 or r["cell"]["delay_s"] > 0.0)
            for r in results if not _ideal(r)}
    return [("ideal", False)] + ([("ideal", True)] if any(noisy for _, noisy in seen) else []) \
        + [(n, noisy) for n in ACTUATOR_SETS for noisy in (False, True) if (n, noisy) in seen and n != "ideal"]


def _column_name(col: tuple[str, bool]) -> str:
    return col[0] + (", noisy" if col[1] else "")


def _imperfect_family(results):
    """{(actuator set, noisy): rows} over the default vehicle's cells that the imperfect cells vary:
    the imperfect cells and their ideal counterparts."""
    imperfect = [r for r in results if not _ideal(r)]
    if not imperfect:
        return {}
    counterparts = {Cell(**{**{k: r["cell"][k] for k in Cell.__dataclass_fields__}, "actuators": "ideal"}).key
                    for r in imperfect}
    fam: dict = {}
    for r in results:
        if _ideal(r) and r["cell"]["key"] not in counterparts:
            continue
        c = r["cell"]
        fam.setdefault((c.get("actuators", "ideal"), c["noise_m"] > 0.0 or c["delay_s"] > 0.0), []).append(r)
    return fam


def imperfect_goal_table(results, candidates) -> str:
    """Passed / judged cells per option set and actuator set, over the imperfect cells and their ideal
    counterparts (cells where the paper's controller is unstable are not judged)."""
    fam = _imperfect_family(results)
    cols = [c for c in _set_columns(results) if c in fam]
    lines = ["| option set | " + " | ".join(_column_name(c) for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for cand in candidates:
        checks = {r["key"]: r for r in goal_checks(results, cand)}
        if not checks:
            continue
        cells = []
        for col in cols:
            rows = [checks[r["cell"]["key"]] for r in fam[col] if r["controller"] == cand]
            judged = [r for r in rows if r["paper_stable"]]
            text = f"{sum(r['pass'] for r in judged)}/{len(judged)}" if rows else "-"
            if len(judged) < len(rows):
                text += f" ({sum(r['pass'] for r in rows)}/{len(rows)} of all)"
            cells.append(text)
        lines.append(f"| {cand} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def imperfect_cost_tables(results, controllers) -> str:
    """Per scenario and tank: each controller's figures on the default vehicle under each actuator set
    (the trim: the worse of its two offsets)."""
    fam = _imperfect_family(results)
    cols = [c for c in _set_columns(results) if c in fam]
    out = []
    for scenario, figs in (("profile", IMPERFECT_PROFILE), ("trim", IMPERFECT_TRIM)):
        for tank in ("leaky", "integrating"):
            out.append(f"\n**{scenario}, {tank} tank** ({' / '.join(h for _, h, _ in figs)})\n")
            out.append("| controller | " + " | ".join(_column_name(c) for c in cols) + " |")
            out.append("|---|" + "---|" * len(cols))
            for name in controllers:
                row = []
                for col in cols:
                    sel = [r["figures"] for r in fam[col] if r["controller"] == name
                           and r["cell"]["scenario"] == scenario and r["cell"]["tank_model"] == tank]
                    if not sel:
                        row.append("")
                        continue
                    parts = []
                    for key, _, worse in figs:
                        vals = [f[key] for f in sel]
                        if key == "settle_time_s":
                            parts.append("never" if any(v is None for v in vals) else _fmt(max(vals)))
                            continue
                        v = worse(vals)
                        parts.append(_fmt(v * 1000.0 if key.endswith("_n") else v))
                    row.append(" / ".join(parts))
                if any(row):
                    out.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(out) + "\n"


def _why_imperfect(by_key):
    """For a failing row of an imperfect cell: the figures that say what went wrong, next to its ideal
    counterpart's, and what the controller does not know about the imperfection."""
    def why(row) -> str:
        r = by_key[(row["_controller"], row["key"])]
        c, f = r["cell"], r["figures"]
        base = row["_controller"].removesuffix(CONFIGURED)          # flown on ideal actuators as the preset
        ideal = by_key.get((base, Cell(**{**{k: c[k] for k in Cell.__dataclass_fields__},
                                         "actuators": "ideal"}).key))
        g = ideal["figures"] if ideal else None
        if c["scenario"] == "profile":
            txt = (f"impulse {f['thruster_impulse_n_s']:.1f} N s, RMS {f['rms_error_m']:.3f} m" +
                   (f" against {g['thruster_impulse_n_s']:.1f} N s, {g['rms_error_m']:.3f} m with ideal actuators"
                    if g else ""))
        else:
            txt = (f"steady |PWM| {f['steady_mean_abs_pwm_pct']:.2f} %, "
                   f"depth p2p {f['steady_depth_p2p_m'] * 100:.1f} cm, "
                   f"valve {f['steady_ballast_switch_per_h']:.0f} switches/h" +
                   (f" against {g['steady_mean_abs_pwm_pct']:.2f} %, {g['steady_depth_p2p_m'] * 100:.1f} cm, "
                    f"{g['steady_ballast_switch_per_h']:.0f}/h with ideal actuators" if g else ""))
        return txt
    return why


def configured_names(results) -> list[str]:
    """The presets flown also configured for the cells' actuators (study_grid.CONFIGURED), in order."""
    return sorted({r["controller"] for r in results if r["controller"].endswith(CONFIGURED)})


def imperfect_section(results, controllers, candidates) -> list[str]:
    """report.md's section on the imperfect-actuator cells (empty list if the grid has none)."""
    if all(_ideal(r) for r in results):
        return []
    configured = configured_names(results)
    md = ["## Imperfect actuators\n",
          "The default vehicle (M 66 kg, beta 15.8 N s/m) with the plant's actuator imperfections "
          "(sim/plant.py, `[actuators]` of vehicle.toml), both tanks, the paper's profile and the 5 g trim "
          "light and heavy; with all of them also the noisy sensor. Every controller is the same as on the "
          "ideal grid: none is told of the imperfections. The sets:\n"]
    md += [f"- `{n}`: {ACTUATOR_SET_DESCRIPTIONS[n]}" for n in ACTUATOR_SETS] + [""]
    md += [f"`{n}`: `{n[:-len(CONFIGURED)]}` with the `[actuators]` keys an integrator sets for the cell's "
           "actuators where the controller has one (study_grid.actuator_keys: a PWM step above the dead band), "
           "flown in those cells only.\n" for n in configured]
    stable = paper_stability(results)
    unjudged = sorted(k for k, v in stable.items() if not v and "/a-" in k)
    md += ["The goal, cells passed of those judged, and where some are not judged, of all (the ideal columns: "
           "the same cells with ideal actuators, from the grid above; -: not flown):\n",
           imperfect_goal_table(results, candidates + configured),
           "Not judged, as on the ideal grid, where the paper's controller does not hold the vehicle: "
           + (", ".join(unjudged) or "none") + " (their figures: [imperfect.md](imperfect.md)).\n"]
    for name in [RECOMMENDED] + [n for n in configured if n.removesuffix(CONFIGURED) == RECOMMENDED]:
        rows = [r for r in goal_checks(results, name) if not _ideal_check(r)]
        if rows:
            judged = [r for r in rows if r["paper_stable"]]
            md.append(f"The recommended set{' so configured' if name != RECOMMENDED else ''}, `{name}`, passes "
                      f"{sum(r['pass'] for r in judged)} of the {len(judged)} judged cells with imperfect actuators "
                      f"it flew, and {sum(r['pass'] for r in rows)} of all {len(rows)}.\n")
    by_key = {(r["controller"], r["cell"]["key"]): r for r in results}
    for cand in candidates + configured:
        md.append(_imperfect_failures(results, cand, _why_imperfect(by_key)))
    md.append("Why, set by set (what the controller's actuator model, alpha2 per PWM percent at once and "
              "alpha1 per ballast command at any depth, does not know):\n")
    md += [f"- `{n}`: {ACTUATOR_SET_WHY[n]}." for n in ACTUATOR_SETS if n in ACTUATOR_SET_WHY] + [""]
    md.append("What they cost each controller: [imperfect.md](imperfect.md).\n")
    return md


def _imperfect_failures(results, cand, why) -> str:
    def keep(r):
        return not _ideal_check(r)

    def why_row(r):
        return why({**r, "_controller": cand})
    return failures_text(results, cand, keep=keep, where=" with imperfect actuators", why=why_row, judged_only=False)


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
    ideal_cells = [c for c in cells if c.actuators == "ideal"]
    imperfect_keys = {c.key for c in cells if c.actuators != "ideal"}
    ideal_stable = {k: v for k, v in stable.items() if k not in imperfect_keys}
    n_unstable = sum(not v for v in ideal_stable.values())
    generated = (f"Written by `depth-sim compare{' --full' if full else ''}` (sim/study_report.py): "
                 "regenerate it rather than edit it.\n")
    ideal_results = [r for r in results if _ideal(r)]
    candidates = [c for c in GOAL_CANDIDATES if c in controllers]
    size = (f"{len(cells)} cells x {len(controllers)} controllers, {len(results)} runs.\n" if not imperfect_keys else
            f"{len(cells)} cells ({len(ideal_cells)} with ideal actuators, {len(imperfect_keys)} with imperfect "
            f"ones) x {len(controllers)} controllers, {len(results)} runs.\n")
    md = [f"# depth-sim compare ({doc['grid']} grid)\n", generated, size,
          "Controllers:\n"] + [f"- `{n}`: {PRESETS[n].description}" for n in controllers] + [
          "\nThe paper's controller is stable (its design loop by Routh, and its quantised run holds the "
          f"vehicle) in {len(ideal_stable) - n_unstable} of {len(ideal_stable)} cells"
          + (" with ideal actuators" if imperfect_keys else "") + "; unstable in: "
          + (", ".join(k for k, v in sorted(ideal_stable.items()) if not v) or "none") + ".\n",
          "## Goal\n", goal_table(results, candidates)]
    for c in candidates:
        md.append(failures_text(results, c))
    for scenario in ("profile", "trim"):
        md.append(f"## {scenario}: median (worst) over the grid\n")
        md.append(summary_table(ideal_results, scenario, controllers))
        md.append(f"## {scenario}: the default vehicle (M 66 kg, beta 15.8 N s/m, ideal sensor)\n")
        md.append(headline_table(results, scenario, lambda c: is_default_vehicle(cell_of(c))))
        (out / f"{scenario}.md").write_text(f"# {scenario}\n\n{generated}\n" + md[-3] + "\n" + md[-1])
    section = imperfect_section(results, controllers, candidates)
    if section:
        md += section
        stable_imp = {k: stable[k] for k in sorted(imperfect_keys) if k in stable}
        (out / "imperfect.md").write_text(
            "# Imperfect actuators: what they cost each controller\n\n" + generated + "\n"
            "The default vehicle under each set of actuator imperfections ([report.md](report.md) lists the "
            "sets); each entry is the controller's figures in that column's cells, the trim's the worse of its "
            "two offsets (light and heavy by 5 g). Profile: RMS error, thruster impulse (commanded PWM x "
            "alpha2, what the thrusters are asked for). Trim: settle time within 2 cm (never: out of the band "
            "at the end), steady mean |thrust| in mN (commanded), the valve's rest fraction over the steady "
            "window.\n\n"
            "The paper's controller is unstable (its quantised run loses the vehicle) in: "
            + (", ".join(k for k, v in stable_imp.items() if not v) or "none") + ".\n"
            + imperfect_cost_tables(results, list(controllers) + configured_names(results)))
    if plots:
        from .study_plots import plot_all              # matplotlib only when figures are drawn
        files = plot_all(out, grid, controllers)
        md.append("## Figures\n")
        md += [f"![{f}]({f})" for f in files]
        doc["figures"] = files
    (out / "report.md").write_text("\n".join(md) + "\n")
    return doc
