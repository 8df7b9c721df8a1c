"""The shore web page under a fleet: 20 telemetry publishers at 10 Hz into depth-watch serve, a headless browser open.

    .venv/bin/python -m bench.shore_web [--n 20] [--rate-hz 10] [--duration 20]
    .venv/bin/python -m bench.run --only shore-web        (one section of make bench)

Real processes on 127.0.0.1: ``depth-watch serve --listen`` is the Zenoh
router; one publisher process plays N vehicles (a liveliness token and a
telemetry record per vehicle per tick, in the daemon's record format,
stamped with the tick's wall time, on absolute deadlines); Debian's
chromium (headless, driven by selenium through Debian's chromedriver) has
the page open.  Over a steady window it measures the server's CPU (from
/proc), the page's frame rate (its requestAnimationFrame count) and the
end-to-end latency from each record's tick time (``wall_time_s``) to the
page's chart update for it (``setData`` in the next animation frame,
measured in the page), and what the server dropped.  Where no chromium is
installed the section says so and measures nothing.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench.procfs import run_s
from sim import harness
from bench.stats import percentile

ROOT = Path(__file__).resolve().parent.parent

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


# --- the publisher process --------------------------------------------------------------------
def publish(n: int, rate_hz: float, router: str) -> None:
    """N vehicles' telemetry at rate_hz until SIGTERM; prints "ready" once its session is open."""
    import math
    import signal

    import zenoh

    from bridge.common.zenoh_config import keys, session_config
    from bridge.transports.zenoh import TELEMETRY_FIELDS, dumps
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    s = zenoh.open(session_config(mode="client", connect=[router], where="bench publisher"))
    names = [f"web{k + 1:02d}" for k in range(n)]
    pubs = [s.declare_publisher(keys(v)["telemetry"], encoding=zenoh.Encoding.APPLICATION_JSON,
                                congestion_control=zenoh.CongestionControl.DROP) for v in names]
    tokens = [s.liveliness().declare_token(keys(v)["alive"]) for v in names]
    print("ready", flush=True)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    k = 0
    while not stop:
        k += 1
        deadline = t0 + k * period
        d = deadline - time.monotonic()
        if d > 0:
            time.sleep(d)
        t_s = k * period
        wall = time.time()
        for j, (v, p) in enumerate(zip(names, pubs)):
            z = 5.0 + 2.0 * math.sin(t_s / 20.0 + j)
            rec = dict.fromkeys(TELEMETRY_FIELDS)
            rec.update({"schema": 1, "kind": "telemetry", "vehicle": v, "seq": k, "t_s": t_s, "wall_time_s": wall,
                        "depth_m": z, "setpoint_m": 5.0, "error_m": 5.0 - z, "ballast_cmd": (k // 50 + j) % 3 - 1,
                        "pwm_cmd": int(round((5.0 - z) * 3)) * 10, "saturated": False, "in_control": True})
            p.put(dumps(rec))
    for t in tokens:
        t.undeclare()
    s.close()


# --- the benchmark --------------------------------------------------------------------------
def _browser_cpu_s(profile: Path) -> float:
    """CPU time of every chromium process of this run (they all carry its --user-data-dir)."""
    mark = f"--user-data-dir={profile}".encode()
    total = 0.0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                if mark not in f.read():
                    continue
        except OSError:
            continue
        total += run_s(int(d)) or 0.0
    return total


def run_shore_web(n: int, rate_hz: float, duration_s: float, tmp: Path, log=print) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    tmp.mkdir(parents=True, exist_ok=True)
    zport, http = harness.free_tcp_port(), harness.free_tcp_port()
    procs = []
    driver = None
    try:
        serve = harness.start(["-m", "bridge.watch", "serve", "--listen", f"tcp/127.0.0.1:{zport}",
                            "--http", f"127.0.0.1:{http}"], log_path=tmp / "serve.log", cwd=ROOT)
        procs.append(serve)
        if not harness.wait_for(lambda: f"127.0.0.1:{http}/" in (tmp / "serve.log").read_text(), 20):
            raise RuntimeError("depth-watch serve did not start: " + (tmp / "serve.log").read_text()[-1000:])
        pub = harness.start(["-m", "bench.shore_web", "--publish", str(n), str(rate_hz), f"tcp/127.0.0.1:{zport}"],
                         log_path=tmp / "publisher.log", cwd=ROOT)
        procs.append(pub)
        if not harness.wait_for(lambda: "ready" in (tmp / "publisher.log").read_text(), 20):
            raise RuntimeError("the publisher did not start: " + (tmp / "publisher.log").read_text()[-1000:])
        o = webdriver.ChromeOptions()
        o.binary_location = CHROMIUM
        for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                  "--window-size=1400,1000", "--no-first-run", "--disable-extensions",
                  "--disable-background-networking", "--disable-sync", f"--user-data-dir={tmp / 'profile'}"):
            o.add_argument(a)
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp / "chromedriver.log")), options=o)
        driver.get(f"http://127.0.0.1:{http}/")
        seen = lambda: driver.execute_script("return window.shore ? window.shore.vehicles.size : 0")  # noqa: E731
        if not harness.wait_for(lambda: seen() >= n, 30):
            raise RuntimeError(f"the page shows {seen()} of {n} vehicles")
        time.sleep(2.0)                             # warm-up: every chart created, the first frames drawn
        driver.execute_script("const s = window.shore.stats; s.frames = 0; s.telemetry = 0; s.latency_ms.length = 0;")
        c0 = driver.execute_script("return fetch('/counters').then(r => r.json())")
        cpu0, pub0, br0, t0 = run_s(serve.pid), run_s(pub.pid), _browser_cpu_s(tmp / "profile"), time.monotonic()
        time.sleep(duration_s)
        st = driver.execute_script("const s = window.shore.stats; return {frames: s.frames, telemetry: s.telemetry, "
                                   "latency_ms: s.latency_ms.slice()}")
        cpu1, pub1, br1, t1 = run_s(serve.pid), run_s(pub.pid), _browser_cpu_s(tmp / "profile"), time.monotonic()
        c1 = driver.execute_script("return fetch('/counters').then(r => r.json())")
        window = t1 - t0
        lat = st["latency_ms"]
        return {
            "n": n, "rate_hz": rate_hz, "window_s": window,
            "server_cpu_pct": 100.0 * (cpu1 - cpu0) / window if None not in (cpu0, cpu1) else None,
            "publisher_cpu_pct": 100.0 * (pub1 - pub0) / window if None not in (pub0, pub1) else None,
            "browser_cpu_pct": 100.0 * (br1 - br0) / window,
            "frames_per_s": st["frames"] / window,
            "records_per_s_page": st["telemetry"] / window,
            "records_per_s_expected": n * rate_hz,
            "records_server": c1.get("telemetry_received", 0) - c0.get("telemetry_received", 0),
            "latency_ms_median": statistics.median(lat) if lat else None,
            "latency_ms_p99": percentile(lat, 0.99) if lat else None,
            "latency_ms_max": max(lat) if lat else None,
            "latency_samples": len(lat),
            "server_dropped": (c1.get("pages_dropped_messages", 0) + c1.get("inbox_dropped", 0))
                              - (c0.get("pages_dropped_messages", 0) + c0.get("inbox_dropped", 0)),
            "browser_errors": [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"],
            "chromium": driver.capabilities.get("browserVersion"),
        }
    finally:
        if driver is not None:
            driver.quit()
        harness.stop_all(procs)


def _f(x, fmt=".1f"):
    return "-" if x is None else format(x, fmt)


def bench_shore_web(opts, log=print) -> dict:
    """The shore web page with 20 vehicles at 10 Hz: server CPU, browser frame rate, tick-to-chart latency."""
    n = int(getattr(opts, "shore_web_n", None) or 20)
    rate = float(getattr(opts, "shore_web_rate_hz", None) or 10.0)
    duration = float(getattr(opts, "shore_web_duration", None) or (5.0 if getattr(opts, "quick", False) else 20.0))
    try:
        import selenium  # noqa: F401
    except ImportError:
        return {"rows": [("shore web page", "skipped", "", "selenium is not installed")], "skipped": True}
    if not CHROMIUM or not CHROMEDRIVER:
        return {"rows": [("shore web page", "skipped", "", "no chromium/chromedriver (apt-get install chromium "
                                                           "chromium-driver)")], "skipped": True}
    tmp = Path(getattr(opts, "shore_web_tmp", None) or tempfile.mkdtemp(prefix="bench-shore-web-"))
    log(f"shore-web: {n} vehicles at {rate:g} Hz, {duration:g} s window")
    r = run_shore_web(n, rate, duration, tmp, log=log)
    what = f"{n} vehicles at {rate:g} Hz, page open in headless chromium {r['chromium']}, {r['window_s']:.0f} s"
    rows = [
        ("shore web: server CPU", _f(r["server_cpu_pct"]), "% of one core", f"depth-watch serve (router too); {what}"),
        ("shore web: browser frame rate", _f(r["frames_per_s"]), "frames/s", "requestAnimationFrame callbacks in the page"),
        ("shore web: browser CPU", _f(r["browser_cpu_pct"]), "% of one core", "every chromium process, headless, no GPU"),
        ("shore web: latency median", _f(r["latency_ms_median"]), "ms", "record's tick wall time to its chart update"),
        ("shore web: latency p99", _f(r["latency_ms_p99"]), "ms", f"{r['latency_samples']} records"),
        ("shore web: latency max", _f(r["latency_ms_max"]), "ms", ""),
        ("shore web: records to the page", _f(r["records_per_s_page"]), "records/s",
         f"of {r['records_per_s_expected']:g} published; server dropped {r['server_dropped']}"),
        ("shore web: publisher CPU", _f(r["publisher_cpu_pct"]), "% of one core", "the N simulated vehicles, one process"),
    ]
    return {"rows": rows, **r, "tmp": str(tmp)}


def main(argv=None) -> int:
    if argv is None and len(sys.argv) == 5 and sys.argv[1] == "--publish":
        publish(int(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", dest="shore_web_n", type=int, default=20, help="vehicles (default 20)")
    ap.add_argument("--rate-hz", dest="shore_web_rate_hz", type=float, default=10.0, help="records per vehicle per s")
    ap.add_argument("--duration", dest="shore_web_duration", type=float, default=20.0, help="window, s (default 20)")
    ap.add_argument("--tmp", dest="shore_web_tmp", help="keep logs here (default: a new temp dir)")
    r = bench_shore_web(ap.parse_args(argv))
    for row in r["rows"]:
        print(" | ".join(str(x) for x in row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
