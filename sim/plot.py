"""PNG panels in the manner of the paper's Figs. 6-13 (drawn by bridge/common/plotting.py), for the
scenarios and the study alike."""
from __future__ import annotations

from bridge.common.plotting import plot_panels


def plot_runs(results, path, title: str | None = None) -> None:
    """One column per scenario run (sim/scenarios.RunResult): see plot_traces."""
    plot_traces([(r.scenario, r.trace) for r in results], path, title)


def plot_traces(runs, path, title: str | None = None) -> None:
    """One column per (name, trace): depth and setpoint, tank water mass, thruster PWM, ballast command."""
    plot_panels(runs, path, title)
