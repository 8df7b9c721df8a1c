"""PNG panels in the manner of the paper's Figs. 6-13 (drawn by bridge/plotting.py)."""
from __future__ import annotations

from bridge.plotting import plot_panels


def plot_runs(results, path, title: str | None = None) -> None:
    """One column per run: depth and setpoint, tank water mass, thruster PWM, ballast command."""
    plot_panels([(r.scenario, r.trace) for r in results], path, title)
