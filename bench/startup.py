"""Start-up time and resident memory of the daemon, against issue 16's targets, before and after.

    .venv/bin/python -m bench.run --only startup
    .venv/bin/python -m bench.startup [--runs N] [--flight-s S] [--quick]

What is measured, for each shipped daemon config (config/bridge.toml:
MAVLink alone; bridge-zenoh.toml: MAVLink and Zenoh telemetry;
bridge-can.toml: CAN alone), each run against its own ``depth-sim vehicle``
(and, for Zenoh, a depth-watch as the router):

* **first tick after exec**: the bench reads CLOCK_MONOTONIC just before it
  starts ``python -m bridge.cli run`` (fork and exec follow at once); the
  daemon runs with ``--trace``, whose first row is the loop's first tick and
  carries ``tx_mono_s``, CLOCK_MONOTONIC when that tick's commands had left
  (the clock every process shares).  The difference is the figure.  The
  first tick runs whether or not the vehicle is ready (it commands neutral
  until then), so this is the daemon's own start: interpreter, imports,
  config, controller design, sockets and sessions.
* **in control after exec** (no target): the first trace row with a force
  command; it adds the vehicle's start sequence (arming, mode, streams,
  the depth-source check).
* **peak resident memory**: VmHWM of the daemon from /proc/PID/status,
  read ``flight_s`` after its first tick, while it flies.  MB here are
  10^6 bytes.
* **floors** in the same run, with the same interpreter: the time from
  exec to the end of ``import time`` alone (the interpreter's start) and
  to the end of ``import bridge.daemon``, and the latter's VmHWM.

Two versions of the code run alternately, run by run, so that the machine's
drift falls on both: "before", the last commit with scipy on the daemon's
path (``BEFORE``, exported from git into a temporary directory), and
"after", this checkout.  Each runs its own daemon, vehicle and configs
with the same Python and packages, its tree first on PYTHONPATH and
none of pymavlink's environment variables inherited from this process.
Figures are medians over the runs with their range; each "after" median is
judged against its target.  Registered in bench/run.py as "startup".
"""
from __future__ import annotations

import argparse
import compileall
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.before_after import export
from bench.procfs import hwm_kb, listening, rss_kb
from sim import harness

ROOT = Path(__file__).resolve().parent.parent

# The parent of 1d25525 ("Controller design without scipy at run time"): the daemon imported
# scipy.signal through controller.design.
BEFORE = "a8ed9d7"
CONFIGS = ("bridge.toml", "bridge-zenoh.toml", "bridge-can.toml")
TARGET_FIRST_TICK_S = 0.6                                       # every config
TARGET_PEAK_RSS_MB = {"bridge.toml": 45.0, "bridge-zenoh.toml": 55.0}
START_TIMEOUT_S = 60.0          # a daemon with no first tick by then is a failed run (its log is shown)
MB = 1e6

_FLOOR_IMPORT = """
import time
import bridge.daemon
t = time.monotonic()
import json, bridge
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"done_mono_s": t, "hwm_kb": hwm, "bridge_file": bridge.__file__}))
"""
_FLOOR_INTERPRETER = "import time; print(repr(time.monotonic()))"


def _env(root: Path) -> dict:
    """This process's environment for a version's programs: its tree first on PYTHONPATH, and
    pymavlink's dialect and protocol variables removed (pymavlink sets them in the
    environment of whoever imports it, and each version chooses its own)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")}
    env["PYTHONPATH"] = str(root)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def floor_s(root: Path) -> dict:
    """Exec to the end of `import time` and to the end of `import bridge.daemon`, s; the latter's VmHWM."""
    env = _env(root)
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", _FLOOR_INTERPRETER], cwd=root, env=env, capture_output=True,
                         text=True, check=True, timeout=60).stdout
    interp = float(out.strip()) - t0
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", _FLOOR_IMPORT], cwd=root, env=env, capture_output=True,
                         text=True, check=True, timeout=120).stdout
    r = json.loads(out.strip().splitlines()[-1])
    if not Path(r["bridge_file"]).resolve().is_relative_to(root.resolve()):
        raise RuntimeError(f"{root}: imported bridge from {r['bridge_file']}, not from this tree")
    return {"interpreter_s": interp, "import_daemon_s": r["done_mono_s"] - t0, "import_hwm_kb": r["hwm_kb"]}


def _first_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    """The trace's header and its whole rows so far."""
    try:
        text = path.read_text()
    except OSError:
        return [], []
    lines = text.split("\n")[:-1]           # the last piece is empty or a row still being written
    if not lines:
        return [], []
    head = lines[0].split(",")
    return head, [r.split(",") for r in lines[1:] if r.count(",") == len(head) - 1]


def _wait(pred, timeout_s: float, alive) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        if not alive():
            return pred()
        time.sleep(0.01)
    return pred()


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_once(root: Path, config: str, tmp: Path, flight_s: float, router_port: int | None) -> dict:
    """One daemon of one version on one config, against its own vehicle: first tick, control, VmHWM."""
    env = _env(root)
    uport = harness.free_udp_port()
    vargs = [sys.executable, "-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{uport}"]
    over: dict[str, dict] = {"log": {"summary_period_s": 3600.0}}
    ready = [("udp", uport)]
    if config == "bridge-can.toml":
        hub = harness.free_tcp_port()
        vargs += ["--can", "--can-hub", str(hub)]
        over["can"] = {"port": hub}
        ready.append(("tcp", hub))
    else:
        over["mavlink"] = {"endpoint": f"udpout:127.0.0.1:{uport}"}
    if config == "bridge-zenoh.toml":
        over["zenoh"] = {"connect": [f"tcp/127.0.0.1:{router_port}"]}
    cfg = harness.write_config(tmp / "bridge.toml", base=root / "config" / config, **over)
    trace, log = tmp / "trace.csv", tmp / "daemon.log"
    with open(tmp / "vehicle.log", "w") as vlog:
        vehicle = subprocess.Popen(vargs, cwd=root, env=env, stdout=vlog, stderr=subprocess.STDOUT)
    daemon = None
    try:
        if not _wait(lambda: all(listening(*r) for r in ready), 30, lambda: vehicle.poll() is None):
            raise RuntimeError(f"{root.name} {config}: the vehicle did not bind {ready}: "
                               f"{(tmp / 'vehicle.log').read_text()[-1500:]}")
        with open(log, "w") as dlog:
            t_exec = time.monotonic()
            daemon = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg),
                                       "--trace", str(trace), "--duration", str(flight_s + START_TIMEOUT_S + 30)],
                                      cwd=root, env=env, stdout=dlog, stderr=subprocess.STDOUT)
        alive = lambda: daemon.poll() is None      # noqa: E731
        if not _wait(lambda: len(_first_rows(trace)[1]) >= 1, START_TIMEOUT_S, alive):
            raise RuntimeError(f"{root.name} {config}: no first tick within {START_TIMEOUT_S:g} s "
                               f"(exit {daemon.poll()}): {log.read_text()[-1500:]}")
        head, rows = _first_rows(trace)
        first_mono = float(rows[0][head.index("tx_mono_s")])
        fly_until = first_mono + flight_s
        _wait(lambda: time.monotonic() >= fly_until, flight_s + 5, alive)
        hwm, rss = hwm_kb(daemon.pid), rss_kb(daemon.pid)
        if hwm is None or not alive():
            raise RuntimeError(f"{root.name} {config}: the daemon exited in flight (exit {daemon.poll()}): "
                               f"{log.read_text()[-1500:]}")
        head, rows = _first_rows(trace)
        i_u = head.index("u_c_n")
        ctl = next((float(r[head.index("tx_mono_s")]) for r in rows if r[i_u] != "nan"), None)
    finally:
        if daemon is not None:
            _stop(daemon)
        _stop(vehicle)
    return {"first_tick_s": first_mono - t_exec, "in_control_s": None if ctl is None else ctl - t_exec,
            "hwm_kb": hwm, "rss_kb": rss}


def _med(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def _spread(xs: list, fmt: str, scale: float = 1.0) -> str:
    """'median (min-max)' of the values, scaled."""
    xs = [x * scale for x in xs if x is not None]
    if not xs:
        return "n/a"
    return f"{statistics.median(xs):{fmt}} ({min(xs):{fmt}}-{max(xs):{fmt}})"


def _verdict(value: float | None, target: float, unit: str) -> str:
    if value is None:
        return f"target <= {target:g} {unit}: no figure"
    return f"target <= {target:g} {unit}: {'met' if value <= target else 'MISSED'}"


def bench_startup(opts) -> dict:
    """The daemon's start: from exec to its first tick, and its peak resident memory in flight, for
    each shipped config, before and after the import-cost work, against issue 16's targets."""
    quick = getattr(opts, "quick", False)
    runs = getattr(opts, "startup_runs", None) or (1 if quick else 5)
    flight_s = getattr(opts, "startup_flight_s", None) or (2.0 if quick else 8.0)
    tmp = Path(tempfile.mkdtemp(prefix="bench-startup-"))
    versions = [("after", ROOT)]
    old = export(BEFORE, tmp / "before")
    if old is not None:
        versions.insert(0, ("before", old))
    for _, root in versions:        # bytecode first: a version's first run must not pay for compiling it
        for pkg in ("bridge", "controller", "sim"):
            compileall.compile_dir(str(root / pkg), quiet=1)
    res = {v: {"floor": [], **{c: [] for c in CONFIGS}} for v, _ in versions}
    failures: list[str] = []
    zport = harness.free_tcp_port()
    with open(tmp / "router.log", "w") as rlog:
        router = subprocess.Popen([sys.executable, "-m", "bridge.watch", "watch", "--listen", f"tcp/127.0.0.1:{zport}",
                                   "--quiet"], cwd=ROOT, env=_env(ROOT), stdout=rlog, stderr=subprocess.STDOUT)
    try:
        if not _wait(lambda: listening("tcp", zport), 30, lambda: router.poll() is None):
            raise RuntimeError(f"depth-watch did not listen on tcp/127.0.0.1:{zport}: "
                               f"{(tmp / 'router.log').read_text()[-1500:]}")
        n = 0
        for k in range(runs):
            for label, root in versions:
                res[label]["floor"].append(floor_s(root))
            for config in CONFIGS:
                # alternate which version goes first from one round to the next
                for label, root in (versions if k % 2 == 0 else versions[::-1]):
                    d = tmp / f"run{n:03d}"
                    d.mkdir()
                    n += 1
                    try:
                        res[label][config].append(run_once(root, config, d, flight_s, zport))
                    except RuntimeError as e:      # a run that failed is counted and shown, not fatal
                        failures.append(f"{label} {config}: {e}")
                        print(f"startup: run failed: {failures[-1][:2000]}", file=sys.stderr, flush=True)
    finally:
        _stop(router)
    rows = []
    verdicts = {}
    for label, _ in versions:
        fl = res[label]["floor"]
        rows += [(f"{label}: interpreter start (exec to `import time` done)",
                  _spread([f["interpreter_s"] for f in fl], ".3f"), "s", f"floor; {runs} runs: median (min-max)"),
                 (f"{label}: exec to `import bridge.daemon` done",
                  _spread([f["import_daemon_s"] for f in fl], ".3f"), "s", "floor"),
                 (f"{label}: VmHWM of `import bridge.daemon` alone",
                  _spread([f["import_hwm_kb"] for f in fl], ".1f", 1e3 / MB), "MB", "floor")]
        for config in CONFIGS:
            rs = res[label][config]
            ft = [r["first_tick_s"] for r in rs]
            hw = [r["hwm_kb"] for r in rs]
            ctl = [r["in_control_s"] for r in rs]
            v_ft = _verdict(_med(ft), TARGET_FIRST_TICK_S, "s")
            if len(rs) < runs:
                v_ft += f"; {runs - len(rs)} of {runs} runs failed (see failures in bench.json)"
            rows.append((f"{label}: {config} first tick after exec", _spread(ft, ".3f"), "s", v_ft))
            rows.append((f"{label}: {config} in control after exec", _spread(ctl, ".2f"), "s",
                         f"no target; in control within {flight_s:g} s of the first tick in "
                         f"{sum(c is not None for c in ctl)} of {len(ctl)} runs"))
            tgt = TARGET_PEAK_RSS_MB.get(config)
            hmed = _med(hw)
            v_rss = _verdict(None if hmed is None else hmed * 1e3 / MB, tgt, "MB") if tgt else "no target"
            rows.append((f"{label}: {config} peak RSS (VmHWM) after {flight_s:g} s of flight",
                         _spread(hw, ".1f", 1e3 / MB), "MB", v_rss))
            if label == "after":
                verdicts[config] = {"first_tick": v_ft, "peak_rss": v_rss}
    if len(versions) == 2:
        for config in CONFIGS:
            b, a = res["before"][config], res["after"][config]
            fb, fa = _med([r["first_tick_s"] for r in b]), _med([r["first_tick_s"] for r in a])
            hb, ha = _med([r["hwm_kb"] for r in b]), _med([r["hwm_kb"] for r in a])
            if None in (fb, fa, hb, ha):
                rows.append((f"before / after: {config}", "n/a", "", "every run of one version failed"))
                continue
            rows.append((f"before / after: {config} first tick, peak RSS",
                         f"{fb:.2f} / {fa:.2f} s, {hb * 1e3 / MB:.1f} / {ha * 1e3 / MB:.1f} MB", "",
                         f"after/before {fa / fb:.2f}, {ha / hb:.2f}"))
    else:
        rows.append(("before", "skipped", "", f"commit {BEFORE} not in this clone"))
    return {"rows": rows, "before_commit": BEFORE if old is not None else None, "runs": runs, "failures": failures,
            "flight_s": flight_s, "results": res, "verdicts": verdicts,
            "targets": {"first_tick_s": TARGET_FIRST_TICK_S, "peak_rss_mb": TARGET_PEAK_RSS_MB}}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, dest="startup_runs")
    ap.add_argument("--flight-s", type=float, dest="startup_flight_s")
    ap.add_argument("--quick", action="store_true")
    r = bench_startup(ap.parse_args())
    for row in r["rows"]:
        print(" | ".join(str(x) for x in row))
