"""End-to-end latency: from the simulated vehicle's depth message to the command that used it.

The vehicle (``depth-sim vehicle --send-log``) writes the monotonic time of
every depth message it sends and of every thruster command it receives; the
daemon's trace has, per tick, when the sample it used arrived and when its
commands left.  CLOCK_MONOTONIC is one clock for every process on the
machine, so the two files join without any clock offset:

* the sample a tick used is the last message the vehicle sent before that
  sample arrived (the sensor period, 50 ms, is far longer than the transport);
* the command is the first one the vehicle received after the tick began.

Legs, for every tick: in (vehicle sends depth -> daemon has it), wait (until
the tick runs: the loop is clocked, not driven by samples), tick (the tick's
start -> its commands handed to the kernel or the CAN client), out (-> the
vehicle has the command), and the sum, end to end.  Over UDP (MAVLink) and
over the socketcand CAN hub, at real time.

Registered in bench/run.py as "latency"; also runs alone:
    .venv/bin/python -m bench.latency --duration 30
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sim import harness

ROOT = Path(__file__).resolve().parent.parent

LEGS = ("in", "wait", "tick", "out", "end_to_end")


def _send_log(path: Path, source: str = "SCALED_PRESSURE2"):
    """Send times of the daemon's depth source (a MAVLink message, "sample" in lockstep, or "CAN")
    and of the thruster commands received."""
    depth, cmd = [], []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            if r["kind"] == "cmd":
                cmd.append(float(r["mono_s"]))
            elif r["message"] in (source, "sample"):
                depth.append(float(r["mono_s"]))
    return np.array(depth), np.array(cmd)


def join(send_log: Path, trace: Path, source: str = "SCALED_PRESSURE2") -> dict[str, np.ndarray]:
    """Per-tick legs in seconds, for the ticks that used a sample and whose command was received."""
    sent, cmds = _send_log(send_log, source)
    tr = harness.read_trace(trace)
    ok = np.isfinite(tr["sample_rx_mono_s"]) & np.isfinite(tr["depth_m"])
    rx, start, tx = tr["sample_rx_mono_s"][ok], tr["start_mono_s"][ok], tr["tx_mono_s"][ok]
    i = np.searchsorted(sent, rx, side="right") - 1      # the last message sent before the sample arrived
    # The first command received after the tick began (the vehicle, on the other core,
    # may log it before the daemon has read the clock after sending).
    j = np.searchsorted(cmds, start, side="left")
    good = (i >= 0) & (j < len(cmds))
    i, j, rx, start, tx = i[good], j[good], rx[good], start[good], tx[good]
    return {"in": rx - sent[i], "wait": start - rx, "tick": tx - start, "out": np.maximum(cmds[j] - tx, 0.0),
            "end_to_end": cmds[j] - sent[i]}


def run_case(bus: str, duration_s: float, tmp: Path, rate_hz: float = 10.0, sensor_hz: float = 20.0) -> dict:
    port = harness.free_udp_port()
    vcfg = harness.write_config(tmp / f"v-{bus}.toml", base=Path(harness.CONFIG_DIR / "vehicle.toml"),
                             sitl={"sensor_rate_hz": sensor_hz})
    send_log, trace, stats = tmp / f"sent-{bus}.csv", tmp / f"trace-{bus}.csv", tmp / f"stats-{bus}.json"
    common = dict(setpoint={"source": "fixed", "depth_m": 5.0}, controller={"rate_hz": float(rate_hz)},
                  log={"summary_period_s": 3600.0})
    vargs = ["-m", "sim.cli", "vehicle", "--config", str(vcfg), "--endpoint", f"udpin:127.0.0.1:{port}",
             "--initial-depth", "5", "--send-log", str(send_log)]
    if bus == "can":
        hub = harness.free_tcp_port()
        vargs += ["--can", "all", "--can-hub", str(hub)]
        bcfg = harness.write_config(tmp / f"b-{bus}.toml", mavlink={"endpoint": ""}, depth={"source": "CAN"},
                                 outputs={"actuators": "can"}, can={"port": hub}, **common)
    else:
        bcfg = harness.write_config(tmp / f"b-{bus}.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"}, **common)
    vehicle = harness.start(vargs, log_path=tmp / f"vehicle-{bus}.log")
    try:
        time.sleep(1.0)
        r = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--config", str(bcfg), "--duration",
                            str(duration_s), "--stats", str(stats), "--trace", str(trace)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=duration_s + 60)
    finally:
        harness.stop(vehicle)
    if r.returncode != 0:
        raise RuntimeError(f"latency {bus}: depth-bridge exited {r.returncode}")
    legs = join(send_log, trace, "CAN" if bus == "can" else "SCALED_PRESSURE2")
    st = json.loads(stats.read_text())
    out = {"bus": bus, "rate_hz": rate_hz, "sensor_hz": sensor_hz, "duration_s": duration_s,
           "ticks_joined": int(len(legs["end_to_end"])), "ticks": st["ticks"], "overruns": st["overruns"]}
    for k in LEGS:
        v = np.sort(legs[k]) * 1e3
        out[f"{k}_median_ms"] = float(np.median(v)) if len(v) else float("nan")
        out[f"{k}_p99_ms"] = float(v[min(len(v) - 1, int(0.99 * len(v)))]) if len(v) else float("nan")
        out[f"{k}_max_ms"] = float(v[-1]) if len(v) else float("nan")
    out["transport_only_median_ms"] = float(np.median((legs["in"] + legs["tick"] + legs["out"]) * 1e3))
    return out


def bench_latency(opts) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-latency-"))
    dur = 8.0 if getattr(opts, "quick", False) else 30.0
    runs = [run_case(bus, dur, tmp) for bus in ("mavlink", "can")]
    rows = []
    for r in runs:
        name = "UDP (MAVLink)" if r["bus"] == "mavlink" else "CAN hub (socketcand)"
        rows += [
            (f"{name}: depth message -> command at the vehicle, median / p99",
             f"{r['end_to_end_median_ms']:.2f} / {r['end_to_end_p99_ms']:.2f}", "ms",
             f"{r['ticks_joined']} ticks, 10 Hz loop, 20 Hz sensor, {r['duration_s']:.0f} s"),
            (f"{name}: legs in / wait / tick / out, medians",
             f"{r['in_median_ms']:.3f} / {r['wait_median_ms']:.2f} / {r['tick_median_ms']:.3f} / "
             f"{r['out_median_ms']:.3f}", "ms", "wait: for the clocked tick, up to one sensor period"),
            (f"{name}: without the wait (in + tick + out), median", round(r["transport_only_median_ms"], 3), "ms",
             "what a sample-driven loop would see"),
        ]
    return {"rows": rows, "runs": runs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--bus", choices=("mavlink", "can"), action="append")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-latency-"))
    runs = [run_case(b, a.duration, tmp) for b in (a.bus or ("mavlink", "can"))]
    text = json.dumps(runs, indent=1)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
