"""The project's one panel plot: depth with setpoint, a ballast panel, thruster PWM, ballast command.

Used by the offline scenarios (sim/plot.py) and by ``depth-watch plot``, so
a recorded run and a simulated one look the same.  matplotlib is imported
only when a plot is drawn.
"""
from __future__ import annotations


def plot_panels(runs, path, title: str | None = None, ballast_panel=("tank_kg", 1000.0, "tank water [g]"),
                time_label: str = "time [s]") -> None:
    """runs: (name, trace) pairs; a trace maps t_s, setpoint_m, depth_m, pwm_cmd, ballast_cmd and the
    ballast panel's key to sequences.  ballast_panel: (key, scale, label) of the second row."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    key, scale, label = ballast_panel
    n = len(runs)
    fig, axes = plt.subplots(4, n, figsize=(5.2 * n, 9), sharex="col", squeeze=False)
    for j, (name, tr) in enumerate(runs):
        t = tr["t_s"]
        ax = axes[0][j]
        ax.plot(t, tr["setpoint_m"], "k--", lw=1, label="setpoint")
        ax.plot(t, tr["depth_m"], "C0", lw=1.5, label="depth")
        ax.invert_yaxis()
        ax.set_ylabel("depth [m]")
        ax.set_title(name)
        ax.legend(loc="best", fontsize=8)
        ax = axes[1][j]
        ax.plot(t, [x * scale for x in tr[key]], "C2")
        ax.set_ylabel(label)
        ax = axes[2][j]
        ax.step(t, tr["pwm_cmd"], "C3", where="post", lw=0.8)
        ax.set_ylabel("thruster PWM [%]")
        ax.set_ylim(-105, 105)
        ax = axes[3][j]
        ax.step(t, tr["ballast_cmd"], "C4", where="post", lw=0.8)
        ax.set_yticks([-1, 0, 1], ["eject", "stop", "inject"])
        ax.set_ylabel("ballast")
        ax.set_xlabel(time_label)
        for a in axes[:, j]:
            a.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
