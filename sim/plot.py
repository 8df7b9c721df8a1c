"""PNG panels in the manner of the paper's Figs. 6-13."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_runs(results, path, title: str | None = None) -> None:
    """One column per run: depth and setpoint, tank water mass, thruster PWM, ballast command."""
    n = len(results)
    fig, axes = plt.subplots(4, n, figsize=(5.2 * n, 9), sharex="col", squeeze=False)
    for j, r in enumerate(results):
        tr = r.trace
        t = tr["t_s"]
        ax = axes[0][j]
        ax.plot(t, tr["setpoint_m"], "k--", lw=1, label="setpoint")
        ax.plot(t, tr["depth_m"], "C0", lw=1.5, label="depth")
        ax.invert_yaxis()
        ax.set_ylabel("depth [m]")
        ax.set_title(r.scenario)
        ax.legend(loc="best", fontsize=8)
        ax = axes[1][j]
        ax.plot(t, tr["tank_kg"] * 1000.0, "C2")
        ax.set_ylabel("tank water [g]")
        ax = axes[2][j]
        ax.step(t, tr["pwm_cmd"], "C3", where="post", lw=0.8)
        ax.set_ylabel("thruster PWM [%]")
        ax.set_ylim(-105, 105)
        ax = axes[3][j]
        ax.step(t, tr["ballast_cmd"], "C4", where="post", lw=0.8)
        ax.set_yticks([-1, 0, 1], ["eject", "stop", "inject"])
        ax.set_ylabel("ballast")
        ax.set_xlabel("time [s]")
        for a in axes[:, j]:
            a.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
