"""The study's PNG figures: traces side by side on the default vehicle, and maps over M x beta."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.presets import RECOMMENDED
from .plot import plot_traces
from .study_goal import index
from .study_grid import CONFIGURED

TRACE_SET = ("paper", "thrusters-only", "ardusub", "scheduled", "preview")


def plot_all(out: Path, grid: dict, controllers) -> list[str]:
    """Write the PNG figures to ``out``; returns their file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    results, traces = grid["results"], grid["traces"]
    shown = [c for c in TRACE_SET if c in controllers] or list(controllers)[:5]
    # traces side by side, default vehicle: ideal actuators, then every imperfection at once
    for actuators, suffix, label in (("", "", "default vehicle"),
                                     ("/a-all", "_imperfect", "default vehicle, every actuator imperfection")):
        for scenario in ("profile", "trim"):
            for tank in ("leaky", "integrating"):
                keys = sorted({k for (n, k) in traces if k.startswith(f"{scenario}/{tank}/")
                               and (k.endswith(actuators) if actuators else "/a-" not in k)})
                if scenario == "trim":
                    keys = [k for k in keys if "/off+" in k] or keys     # light at the start, as in the paper
                if not keys:
                    continue
                key = keys[0]
                name = f"traces_{scenario}_{tank}{suffix}.png"
                # with imperfect actuators: also the recommended set configured for them, if flown
                who = shown if not actuators else [c for c in shown if c != "scheduled"] + sorted(
                    {n for (n, k) in traces if k == key and n.endswith(CONFIGURED)})
                plot_traces([(c, traces[(c, key)]) for c in who if (c, key) in traces], out / name,
                            f"{scenario}, {tank} tank, {label} ({key})")
                files.append(name)
    # maps over M x beta (ideal sensor)
    rec = RECOMMENDED if RECOMMENDED in controllers else list(controllers)[-1]
    idx = index(results)

    def grid_of(scenario, tank, value):
        cells = [r["cell"] for r in results if r["controller"] == rec and r["cell"]["scenario"] == scenario
                 and r["cell"]["tank_model"] == tank and r["cell"]["noise_m"] == 0.0 and r["cell"]["delay_s"] == 0.0
                 and r["cell"].get("actuators", "ideal") == "ideal"]
        ms = sorted({c["mass_kg"] for c in cells})
        bs = sorted({c["damping_n_s_m"] for c in cells})
        a = np.full((len(ms), len(bs)), np.nan)
        for c in cells:
            v = value(c)
            i, j = ms.index(c["mass_kg"]), bs.index(c["damping_n_s_m"])
            a[i, j] = v if np.isnan(a[i, j]) else max(a[i, j], v)     # worst over offsets
        return ms, bs, a

    def fig_of(panels, title, fname):
        fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 7.2), squeeze=False)
        for i, tank in enumerate(("leaky", "integrating")):
            for j, (label, scenario, value, vmin, vmax, cmap) in enumerate(panels):
                ms, bs, a = grid_of(scenario, tank, value)
                ax = axes[i][j]
                if a.size == 0:
                    ax.axis("off")
                    continue
                im = ax.imshow(a, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
                ax.set_xticks(range(len(bs)), [f"{b:g}" for b in bs])
                ax.set_yticks(range(len(ms)), [f"{m:g}" for m in ms])
                ax.set_xlabel("beta [N s/m]")
                ax.set_ylabel("M [kg]")
                ax.set_title(f"{label}\n{tank} tank", fontsize=9)
                for (ii, jj), v in np.ndenumerate(a):
                    txt = "-" if np.isnan(v) else (f"{v:.3f}" if abs(v) < 10 else f"{v:.0f}")
                    shade = im.cmap(im.norm(v)) if not np.isnan(v) else (1, 1, 1, 1)
                    dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                    ax.text(jj, ii, txt, ha="center", va="center", fontsize=8, color="white" if dark else "black")
                fig.colorbar(im, ax=ax, shrink=0.8)
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=80)
        plt.close(fig)
        files.append(fname)

    def ratio(ref, fig_key):
        return lambda c: idx[(rec, c["key"])]["figures"][fig_key] / idx[(ref, c["key"])]["figures"][fig_key]

    def fig_val(name, fig_key, scale=1.0, none=np.nan):
        def f(c):
            v = idx[(name, c["key"])]["figures"][fig_key]
            return none if v is None else v * scale
        return f

    fig_of([("RMS error / paper's", "profile", ratio("paper", "rms_error_m"), 0.0, 1.0, "viridis"),
            ("thruster impulse / thrusters-only's", "profile", ratio("thrusters-only", "thruster_impulse_n_s"),
             0.8, 1.2, "coolwarm"),
            ("paper: RMS error [m]", "profile", fig_val("paper", "rms_error_m"), 0.0, 0.5, "magma_r")],
           f"paper's profile: `{rec}` against the paper and thrusters-only", "map_profile.png")
    fig_of([("settle time [s] (2400: never)", "trim", fig_val(rec, "settle_time_s", none=2400.0), 0, 1000, "magma_r"),
            ("steady mean |thrust| [mN]", "trim", fig_val(rec, "steady_mean_abs_thrust_n", 1000.0), 0, 20, "magma_r"),
            ("1 - valve rest fraction", "trim", lambda c: 1.0 - idx[(rec, c["key"])]["figures"][
                "steady_valve_rest_fraction"], 0.0, 1.0, "magma_r"),
            ("paper: steady depth p2p [m]", "trim", fig_val("paper", "steady_depth_p2p_m"), 0.0, 1.0, "magma_r")],
           f"trim (40 min hold): `{rec}`, worst over the offsets, and the paper's limit cycle", "map_trim.png")
    return files
