"""make demo: the simulated vehicle and the daemon on loopback, flying the paper's profile.

Starts `depth-sim vehicle` and `depth-bridge run` as separate processes
talking MAVLink over UDP on 127.0.0.1, at a speedup (300 s of mission in
about half a minute), shows the daemon's progress, then prints the figures
beside the offline run of the same scenario and writes the plot.
Ctrl-C stops both cleanly.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from .metrics import figures
from .plot import plot_runs
from .scenarios import SCENARIOS, RunResult, run
from .harness import free_tcp_port, free_udp_port, from_first_control, read_trace, start, stop, write_config
from .vehicle_config import load_vehicle

FIGS = ("rms_error_m", "max_abs_error_m", "final_error_m", "thruster_impulse_n_s", "pwm_changes",
        "ballast_changes", "final_tank_kg", "mean_abs_pwm_last10pct")


def fly(out: Path, scenario: str = "paper-neutral", speedup: float = 10.0, quiet: bool = False,
        lockstep: bool = False, extra_bridge: dict | None = None, vehicle_args: list[str] | None = None):
    """Run vehicle + daemon for the scenario; returns (daemon trace, vehicle summary, exit codes)."""
    scn = SCENARIOS[scenario]
    port = free_udp_port()
    out.mkdir(parents=True, exist_ok=True)
    setpoint = {"source": "paper"} if scn.setpoint.__name__ == "paper_profile" else \
        {"source": "fixed", "depth_m": scn.setpoint(0.0)}
    overrides = {"mavlink": {"endpoint": f"udpout:127.0.0.1:{port}"}, "setpoint": setpoint,
                 "controller": {"allocation": scn.allocation},
                 "log": {"summary_period_s": max(10.0, scn.duration_s / 10)},
                 "failsafe": {"startup_timeout_s": 10.0}}
    for sec, keys in (extra_bridge or {}).items():
        overrides.setdefault(sec, {}).update(keys)
    tmp = Path(tempfile.mkdtemp(prefix="depth-demo-"))
    cfg = write_config(tmp / "bridge.toml", **overrides)
    vjson, vtrace, btrace = out / f"{scenario}-vehicle.json", out / f"{scenario}-vehicle.csv", out / f"{scenario}-bridge.csv"
    rate = 10.0
    vargs = ["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}", "--scenario", scenario,
             "--json", str(vjson), "--trace", str(vtrace)]
    bargs = ["-m", "bridge.cli", "run", "--config", str(cfg), "--duration", str(scn.duration_s - 1.0 / rate),
             "--trace", str(btrace)]
    if lockstep:
        vargs += ["--lockstep", str(rate)]
        bargs += ["--lockstep"]
    else:
        vargs += ["--speedup", str(speedup)]
        bargs += ["--speedup", str(speedup)]
    vargs += vehicle_args or []
    vehicle = start(vargs, log_path=tmp / "vehicle.log")
    bridge = None
    try:
        time.sleep(0.5)
        if vehicle.poll() is not None:
            raise RuntimeError("the simulated vehicle did not start:\n" + (tmp / "vehicle.log").read_text())
        bridge = start(bargs, log_path=None if not quiet else tmp / "bridge.log")
        # Progress: the daemon's own log (a summary line every tenth of the run).
        t0 = time.monotonic()
        expect = scn.duration_s / speedup if not lockstep else 60.0
        while bridge.poll() is None:
            time.sleep(0.2)
            if time.monotonic() - t0 > 3 * expect + 30:
                raise RuntimeError("the daemon did not finish in time")
        brc = bridge.returncode
    finally:
        if bridge is not None:
            brc = stop(bridge)
        vrc = stop(vehicle)
    summary = json.loads(vjson.read_text()) if vjson.exists() else {}
    return from_first_control(read_trace(btrace)), summary, (brc, vrc)


def live_figures(trace, summary, dt_s: float, alpha2_n: float) -> dict:
    f = figures(trace, dt_s, alpha2_n)
    f["final_tank_kg"] = float(summary.get("final", {}).get("tank_kg", float("nan")))
    return f


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__)
    ap.add_argument("--out", default="out")
    ap.add_argument("--scenario", default="paper-neutral", choices=list(SCENARIOS))
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--bus", choices=("mavlink", "can"), default="mavlink",
                    help="what carries depth and commands: MAVLink over UDP, or CAN through the vehicle's "
                         "socketcand hub")
    args = ap.parse_args(argv)
    out = Path(args.out)
    vp, cp = load_vehicle()
    print(f"demo: depth-sim vehicle + depth-bridge on 127.0.0.1 over {args.bus}, {args.scenario}, "
          f"speedup {args.speedup:g}", file=sys.stderr)
    extra, vargs = None, None
    if args.bus == "can":
        port = free_tcp_port()
        extra = {"mavlink": {"endpoint": ""}, "depth": {"source": "CAN"}, "outputs": {"actuators": "can"},
                 "can": {"port": port}}
        vargs = ["--can", "--can-hub", str(port)]
    try:
        trace, summary, (brc, vrc) = fly(out, args.scenario, args.speedup, extra_bridge=extra, vehicle_args=vargs)
    except KeyboardInterrupt:
        print("\ndemo: interrupted; both processes stopped", file=sys.stderr)
        return 130
    live = live_figures(trace, summary, 1.0 / cp.rate_hz, vp.alpha2_n)
    offline = run(SCENARIOS[args.scenario], vp, cp)
    bus = "MAVLink/UDP" if args.bus == "mavlink" else "CAN (socketcand hub)"
    print(f"\n{args.scenario}: live over {bus} (speedup {args.speedup:g}) vs offline")
    print(f"{'figure':28s} {'live':>12s} {'offline':>12s}")
    for k in FIGS:
        print(f"{k:28s} {live[k]:12.4g} {offline.figures[k]:12.4g}")
    st = summary.get("counters", {})
    print(f"daemon exit {brc}, vehicle exit {vrc}; vehicle counters: {st}")
    live_run = RunResult(f"{args.scenario} (live, {args.bus})", trace | {"tank_kg": _tank_from(out, args.scenario, trace)},
                         live, vp, cp)
    offline.scenario = f"{args.scenario} (offline)"
    plot_runs([live_run, offline], out / "demo.png")
    (out / "demo.json").write_text(json.dumps({"live": live, "offline": offline.figures}, indent=2))
    print(f"wrote {out / 'demo.png'} and {out / 'demo.json'}")
    return 0 if brc == 0 and vrc == 0 else 1


def _tank_from(out: Path, scenario: str, trace):
    """The vehicle's tank mass resampled onto the daemon's ticks (both start near t = 0)."""
    import numpy as np
    vt = read_trace(out / f"{scenario}-vehicle.csv")
    return np.interp(trace["t_s"], vt["t_s"] - vt["t_s"][0], vt["tank_kg"])


if __name__ == "__main__":
    sys.exit(main())
