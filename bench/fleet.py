"""Fleet benchmark: N simulated vehicles and N daemons on this machine, one depth-watch on shore.

    .venv/bin/python -m bench.fleet --n 1,5,10,20,30 --duration 30 [--retries 1] [--out out/bench]

For each N in an increasing list: one depth-watch as the Zenoh router
(tcp/127.0.0.1, a free port) printing every item it receives as a JSON
line; then, one pair at a time, a simulated vehicle (`depth-sim vehicle`,
real time) and its daemon (`depth-bridge run`, 10 Hz, Zenoh telemetry as a
client of that router, vehicle name fleetNN), each pair on its own free
UDP port. The next pair starts only once depth-watch has seen the previous
daemon in control, so the start-up imports (numpy, scipy, pymavlink, about
a second of CPU each) happen one at a time and before the measurement
window. After all are up and a short settle, the window (--duration s)
runs: the daemons' counters are read through their status queryables at
both ends (overruns in the window), the CPU of every process from
/proc/PID/stat at both ends, RSS from /proc/PID/status every few seconds.
Then everything is stopped cleanly: daemons SIGINT (they write --stats
JSON), then vehicles, then depth-watch; a process that does not exit in
time is SIGKILLed with its process group.

An N passes when no daemon overran in the steady window, no telemetry
record was lost (records_queued, one per tick, in each daemon's --stats
against the distinct records depth-watch received from it) and depth-watch
saw every vehicle. Overruns over the whole run (start-up of the other
pairs and shutdown included), exit codes and alarming log lines (FATAL,
Traceback) are reported beside the verdict, not in it. The benchmark
stops after the first N that fails (after --retries reruns of it).

For bench/run.py: `"fleet": bench_fleet` in BENCHMARKS; it reads
opts.fleet_n ("1,5,10"), opts.fleet_duration and opts.fleet_retries with
getattr, so any namespace works (with --quick: N 1 and 3, 10 s).

Everything listens on and sends to 127.0.0.1 only; every Zenoh session has
multicast scouting and gossip off.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.procfs import cpu_s, pss_kb, rss_kb, thread_cpu_s
from bench.procfs import listening as _listening
from bench.stats import percentile
from sim import harness

ROOT = Path(__file__).resolve().parent.parent

ZENOH_TOML = harness.CONFIG_DIR / "bridge-zenoh.toml"
RATE_HZ = 10.0


def machine_mem_used_mb() -> float:
    """MemTotal - MemAvailable, MB."""
    m = {}
    with open("/proc/meminfo") as f:
        for line in f:
            k, v = line.split(":", 1)
            m[k] = int(v.split()[0])
    return (m["MemTotal"] - m["MemAvailable"]) / 1024


def machine_cpu() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return sum(v) - idle, sum(v)


def loadavg() -> list[float]:
    with open("/proc/loadavg") as f:
        return [float(x) for x in f.read().split()[:3]]


class Ports:
    """Free 127.0.0.1 ports, never the same one twice in a run."""

    def __init__(self):
        self.used: set[tuple[str, int]] = set()

    def get(self, proto: str) -> int:
        for _ in range(100):
            p = harness.free_tcp_port() if proto == "tcp" else harness.free_udp_port()
            if (proto, p) not in self.used:
                self.used.add((proto, p))
                return p
        raise RuntimeError("no free port")


# --- what depth-watch printed -------------------------------------------------------------
class WatchLog:
    """Reads depth-watch's --json output as it grows: per vehicle, the telemetry received."""

    def __init__(self, path: Path):
        self.path = path
        self.pos = 0
        self.buf = b""
        self.tel: dict[str, list[tuple]] = {}        # vehicle -> [(seq, wall_time_s, t_s, lateness_s, in_control)]
        self.in_control: dict[str, float] = {}       # vehicle -> wall time of its first in-control record
        self.events: dict[str, list[str]] = {}
        self.alive: dict[str, str] = {}
        self.bad_lines = 0

    def poll(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                chunk = f.read()
        except OSError:
            return
        self.pos += len(chunk)
        data = self.buf + chunk
        lines = data.split(b"\n")
        self.buf = lines.pop()                       # an incomplete last line waits for the rest
        for line in lines:
            if not line.startswith(b"{"):
                continue
            try:
                item = json.loads(line)
            except ValueError:
                self.bad_lines += 1
                continue
            kind, r = item.get("kind"), item.get("record") or {}
            name = str(item.get("key", "")).split("/")[1] if "key" in item else r.get("vehicle", "?")
            if kind == "telemetry":
                self.tel.setdefault(name, []).append(
                    (r.get("seq"), r.get("wall_time_s"), r.get("t_s"), r.get("lateness_s"), r.get("in_control")))
                if r.get("in_control") and name not in self.in_control:
                    self.in_control[name] = r.get("wall_time_s") or time.time()
            elif kind == "event":
                self.events.setdefault(name, []).append(r.get("event"))
            elif kind in ("alive", "gone"):
                self.alive[name] = kind


# --- the processes: sim/harness.py's harness -------------------------------------------------------
def _start(cls: str, name: str, args: list[str], log: Path) -> subprocess.Popen:
    """A process of the fleet, logging to `log`, in its own session and process group: signals from the
    terminal do not reach it (we stop it, in order), and stopping it takes any child with it."""
    p = harness.start(args, log_path=log, name=name, cwd=ROOT, start_new_session=True)
    p.cls = cls
    return p


def _alive(p: subprocess.Popen) -> bool:
    return p.poll() is None


class StatusClient:
    """A Zenoh client of the fleet's router, for the daemons' status queryables (nothing subscribed)."""

    def __init__(self, zport: int):
        import zenoh
        from bridge.common.zenoh_config import _get, session_config
        zc = session_config(mode="client", connect=[f"tcp/127.0.0.1:{zport}"])
        assert _get(zc, "scouting/multicast/enabled") is False and _get(zc, "scouting/gossip/enabled") is False
        self.s = zenoh.open(zc)

    def status(self, names: list[str], timeout_s: float = 5.0) -> dict[str, dict]:
        out = {}
        for r in self.s.get("auv/*/depth/status", timeout=timeout_s):
            if r.ok is not None:
                try:
                    doc = json.loads(r.ok.payload.to_string())
                except ValueError:
                    continue
                out[doc.get("vehicle")] = doc
        for n in names:                              # anyone the wildcard missed, one by one
            if n not in out:
                for r in self.s.get(f"auv/{n}/depth/status", timeout=timeout_s):
                    if r.ok is not None:
                        out[n] = json.loads(r.ok.payload.to_string())
        return out

    def close(self) -> None:
        try:
            self.s.close()
        except Exception:
            pass


def _vehicle_name(i: int) -> str:
    return f"fleet{i + 1:02d}"


def run_fleet(n: int, duration_s: float, tmp: Path, settle_s: float = 2.0, up_timeout_s: float = 30.0,
              rss_every_s: float = 5.0, log=print) -> dict:
    """One fleet of n pairs and a depth-watch: start staggered, measure duration_s of steady state, stop."""
    tmp.mkdir(parents=True, exist_ok=True)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN and threading.current_thread() is threading.main_thread():
        # Started in the background (`&`, nohup): SIGINT is ignored here, and an ignored signal stays
        # ignored across exec, so depth-watch and the vehicles would never see our SIGINT (and a
        # daemon not until it installs its handler). A caught signal is reset to the default on exec.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    ports = Ports()
    zport = ports.get("tcp")
    # A bound on every process's life, should this harness be killed before its finally runs.
    life_s = 60.0 + n * (up_timeout_s + 5.0) + settle_s + duration_s + 120.0
    watch_out = tmp / "watch.jsonl"
    wl = WatchLog(watch_out)
    watch: subprocess.Popen | None = None
    vehicles: list[subprocess.Popen] = []
    daemons: list[subprocess.Popen] = []
    names = [_vehicle_name(i) for i in range(n)]
    status: StatusClient | None = None
    res: dict = {"n": n, "duration_s": duration_s, "rate_hz": RATE_HZ, "zenoh_port": zport, "tmp": str(tmp),
                 "loadavg_before": loadavg()}
    failure = None
    t_begin = time.monotonic()
    codes_d, codes_v, code_w = {}, {}, None
    try:
        watch = _start("watch", "watch", ["-m", "bridge.watch", "--listen", f"tcp/127.0.0.1:{zport}", "--json",
                                        "--duration", f"{life_s:.0f}"], watch_out)
        if not harness.wait_for(lambda: _listening("tcp", zport) or not _alive(watch), 20, 0.05) or not _alive(watch):
            raise RuntimeError(f"depth-watch did not listen on tcp/127.0.0.1:{zport}: "
                               f"{watch.log.read_text()[-1500:]}")
        status = StatusClient(zport)
        for i, name in enumerate(names):
            uport = ports.get("udp")
            depth = 2.0 + (i % 7)
            v = _start("vehicle", name, ["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{uport}",
                                       "--initial-depth", f"{depth:g}", "--duration", f"{life_s:.0f}",
                                       "--json", str(tmp / f"vehicle-{name}.json")], tmp / f"vehicle-{name}.log")
            vehicles.append(v)
            if not harness.wait_for(lambda: _listening("udp", uport) or not _alive(v), 20, 0.05) or not _alive(v):
                raise RuntimeError(f"vehicle {name} did not bind udp 127.0.0.1:{uport}: {v.log.read_text()[-1500:]}")
            cfg = harness.write_config(
                tmp / f"bridge-{name}.toml", base=ZENOH_TOML,
                mavlink={"endpoint": f"udpout:127.0.0.1:{uport}"},
                setpoint={"source": "fixed", "depth_m": 5.0},
                controller={"rate_hz": RATE_HZ},
                log={"summary_period_s": 3600.0},
                zenoh={"enabled": True, "vehicle": name, "mode": "client",
                       "connect": [f"tcp/127.0.0.1:{zport}"], "listen": [],
                       "multicast_scouting": False, "gossip": False})
            d = _start("daemon", name, ["-m", "bridge.cli", "run", "--config", str(cfg), "--duration",
                                      f"{life_s:.0f}", "--stats", str(tmp / f"stats-{name}.json")],
                     tmp / f"bridge-{name}.log")
            daemons.append(d)

            def up():
                wl.poll()
                return name in wl.in_control or not _alive(d) or not _alive(v)

            harness.wait_for(up, up_timeout_s, 0.1)
            if name not in wl.in_control:
                raise RuntimeError(f"daemon {name} not seen in control by depth-watch within {up_timeout_s:g} s "
                                   f"(daemon {'alive' if _alive(d) else 'exited'}): {d.log.read_text()[-1500:]}")
        res["startup_s"] = time.monotonic() - t_begin
        log(f"  N={n}: all {n} daemons in control after {res['startup_s']:.1f} s; settling {settle_s:g} s")
        time.sleep(settle_s)
        everyone = [watch, *vehicles, *daemons]
        # PSS once, before the window: smaps_rollup walks every page table (milliseconds a process).
        pss = {id(p): pss_kb(p.pid) for p in everyone}
        # --- the steady window ---
        st0 = status.status(names)
        res["loadavg_window_start"] = loadavg()
        m0, w0 = machine_cpu(), time.time()
        t0 = time.monotonic()
        c0 = {id(p): cpu_s(p.pid) for p in everyone}
        th0 = {id(p): thread_cpu_s(p.pid) for p in everyone}
        me0 = cpu_s(os.getpid())
        rss: dict[int, list[int]] = {id(p): [] for p in everyone}
        mem_used = []
        next_rss = t0
        while True:
            now = time.monotonic()
            if now >= next_rss:
                for p in everyone:
                    r = rss_kb(p.pid)
                    if r is not None:
                        rss[id(p)].append(r)
                mem_used.append(machine_mem_used_mb())
                next_rss += rss_every_s
            if now - t0 >= duration_s:
                break
            dead = [p.name for p in everyone if not _alive(p)]
            if dead:
                failure = f"exited during the window: {', '.join(dead)}"
                break
            time.sleep(min(0.5, max(0.0, t0 + duration_s - now)))
        t1 = time.monotonic()
        c1 = {id(p): cpu_s(p.pid) for p in everyone}
        th1 = {id(p): thread_cpu_s(p.pid) for p in everyone}
        me1 = cpu_s(os.getpid())
        m1, w1 = machine_cpu(), time.time()
        res["loadavg_window_end"] = loadavg()
        st1 = status.status(names)
        win = t1 - t0
        res.update(window_s=win, window_wall=(w0, w1), machine_mem_used_mb_max=max(mem_used) if mem_used else None,
                   machine_busy_pct=100.0 * (m1[0] - m0[0]) / max(1, m1[1] - m0[1]),
                   harness_cpu_pct=100.0 * (me1 - me0) / win if me0 is not None and me1 is not None else None)
        procs_fig = []
        for p in everyone:
            a, b = c0[id(p)], c1[id(p)]
            rs = rss[id(p)]
            split: dict[str, float] = {}            # CPU in the window by kind of thread
            for tid, (kind, c) in th1[id(p)].items():
                split[kind] = split.get(kind, 0.0) + 100.0 * (c - th0[id(p)].get(tid, (kind, 0.0))[1]) / win
            procs_fig.append({"cls": p.cls, "name": p.name, "pid": p.pid,
                              "cpu_pct": 100.0 * (b - a) / win if a is not None and b is not None else None,
                              "cpu_pct_by_thread": split, "threads": len(th1[id(p)]),
                              "rss_kb_mean": statistics.mean(rs) if rs else None, "rss_kb_max": max(rs) if rs else None,
                              "pss_kb": pss[id(p)]})
        res["processes"] = procs_fig
        res["status_window"] = {nm: {"start": (st0.get(nm) or {}).get("counters", {}).get("loop"),
                                     "end": (st1.get(nm) or {}).get("counters", {}).get("loop")} for nm in names}
    except Exception as e:
        failure = f"{type(e).__name__}: {e}"
    finally:
        if status is not None:
            status.close()
        # Daemons first (their last records and stop events still reach depth-watch), then the
        # vehicles, then depth-watch, which has received everything by then.
        ts = time.monotonic()
        codes_d = harness.stop_all(daemons, 20.0, signal.SIGINT)
        td = time.monotonic()
        time.sleep(1.0)
        codes_v = harness.stop_all(vehicles, 10.0, signal.SIGINT)
        tv = time.monotonic()
        if watch is not None:
            code_w = harness.stop_all([watch], 10.0, signal.SIGINT)["watch"]
        res["stop_s"] = {"daemons": td - ts, "vehicles": tv - td - 1.0, "watch": time.monotonic() - tv}
    res["exit_codes"] = {"daemons": codes_d, "vehicles": codes_v, "watch": code_w}
    res["total_wall_s"] = time.monotonic() - t_begin
    wl.poll()
    return _figures(res, names, tmp, wl, failure)


def _figures(res: dict, names: list[str], tmp: Path, wl: WatchLog, failure: str | None) -> dict:
    """Per daemon and per class figures, and the verdict."""
    per = []
    w0, w1 = res.get("window_wall", (None, None))
    for nm in names:
        f = tmp / f"stats-{nm}.json"
        st = json.loads(f.read_text()) if f.exists() else None
        zc = (st or {}).get("transports", {}).get("zenoh", {})
        recs = wl.tel.get(nm, [])
        seqs = [r[0] for r in recs if isinstance(r[0], int)]
        distinct = len(set(seqs))
        published = zc.get("records_published")
        # Every record the loop handed to the publisher (one per tick), whether or not it got out:
        # records_published is snapshotted before the Zenoh transport is closed, so it can miss the
        # last record or two that the close still flushes; the made count cannot.
        made = zc.get("records_queued")
        sw = res.get("status_window", {}).get(nm, {})
        s0, s1 = sw.get("start"), sw.get("end")
        win_over = (s1["overruns"] - s0["overruns"]) if s0 and s1 else None
        win_ticks = (s1["ticks"] - s0["ticks"]) if s0 and s1 else None
        # Lateness of the ticks in the window, from the telemetry records (each carries its tick's lateness).
        lw = [r[3] for r in recs if w0 is not None and r[1] is not None and w0 <= r[1] <= w1
              and isinstance(r[3], (int, float))]
        per.append({
            "vehicle": nm, "stats": st is not None, "exit_code": res["exit_codes"]["daemons"].get(nm),
            "ticks": (st or {}).get("ticks"), "overruns": (st or {}).get("overruns"),
            "skipped_ticks": (st or {}).get("skipped_ticks"),
            "lateness_median_ms": st["lateness_median_s"] * 1e3 if st else None,
            "lateness_p99_ms": st["lateness_p99_s"] * 1e3 if st else None,
            "lateness_max_ms": st["lateness_max_s"] * 1e3 if st else None,
            "window_ticks": win_ticks, "window_overruns": win_over,
            "window_lateness_median_ms": statistics.median(lw) * 1e3 if lw else None,
            "window_lateness_p99_ms": percentile(lw, 0.99) * 1e3 if lw else None,
            "window_lateness_max_ms": max(lw) * 1e3 if lw else None,
            "records_made": made, "records_published": published, "records_received": len(seqs),
            "records_received_distinct": distinct, "records_duplicated": len(seqs) - distinct,
            "records_lost": (made - distinct) if made is not None else None,
            "records_unsent_no_session": zc.get("records_unsent_no_session"),
            "records_dropped_queue": zc.get("records_dropped_queue"), "put_errors": zc.get("put_errors"),
            "put_max_ms": zc["put_max_s"] * 1e3 if "put_max_s" in zc else None,
            "seq_max_received": max(seqs) if seqs else None,
            # Which records did not arrive (seq counts from 1): the first, the last, or between.
            "seqs_missing": sorted(set(range(1, made + 1)) - set(seqs))[:20] if made else None,
        })
    res["daemons"] = per
    res["vehicles_seen_by_watch"] = sorted(wl.tel)

    def agg(cls):
        ps = [p for p in res.get("processes", []) if p["cls"] == cls]
        cpu = [p["cpu_pct"] for p in ps if p["cpu_pct"] is not None]
        rs = [p["rss_kb_mean"] for p in ps if p["rss_kb_mean"] is not None]
        pss_ = [p["pss_kb"] for p in ps if p.get("pss_kb") is not None]
        split: dict[str, float] = {}
        for p in ps:
            for k, x in p.get("cpu_pct_by_thread", {}).items():
                split[k] = split.get(k, 0.0) + x / len(ps)
        return {"count": len(ps), "cpu_pct_by_thread_mean": split,
                "cpu_pct_mean": statistics.mean(cpu) if cpu else None,
                "cpu_pct_max": max(cpu) if cpu else None, "cpu_pct_sum": sum(cpu) if cpu else None,
                "rss_mb_mean": statistics.mean(rs) / 1024 if rs else None,
                "pss_mb_mean": statistics.mean(pss_) / 1024 if pss_ else None,
                "rss_mb_max": max(p["rss_kb_max"] for p in ps if p["rss_kb_max"]) / 1024 if rs else None}

    res["by_class"] = {c: agg(c) for c in ("daemon", "vehicle", "watch")}

    def tot(key):
        xs = [d[key] for d in per]
        return None if any(x is None for x in xs) else sum(xs)

    def mx(key):
        xs = [d[key] for d in per if d[key] is not None]
        return max(xs) if xs else None

    res.update(overruns_window=tot("window_overruns"), overruns_whole_run=tot("overruns"),
               skipped_ticks_whole_run=tot("skipped_ticks"), records_lost=tot("records_lost"),
               records_made=tot("records_made"),
               records_published=tot("records_published"), records_received=tot("records_received_distinct"),
               records_unsent_no_session=tot("records_unsent_no_session"),
               window_lateness_p99_ms_max=mx("window_lateness_p99_ms"),
               window_lateness_max_ms=mx("window_lateness_max_ms"),
               window_lateness_median_ms_median=statistics.median(
                   [d["window_lateness_median_ms"] for d in per if d["window_lateness_median_ms"] is not None] or [0]),
               lateness_p99_ms_max=mx("lateness_p99_ms"), lateness_max_ms=mx("lateness_max_ms"),
               put_max_ms=mx("put_max_ms"))
    why = []
    if failure:
        why.append(failure)
    if res["overruns_window"] is None:
        why.append("no window counters from some daemon")
    elif res["overruns_window"]:
        why.append(f"{res['overruns_window']} overrun(s) in the window")
    if res["records_lost"] is None:
        why.append("no stats from some daemon")
    elif res["records_lost"]:
        why.append(f"{res['records_lost']} telemetry record(s) lost")
    # How the processes ended is reported beside the verdict, not in it: a daemon that stopped with
    # its stats written has done its job; one killed before that fails above (no stats).
    bad = {k: c for k, c in res["exit_codes"]["daemons"].items() if c != 0}
    bad |= {f"vehicle {k}": c for k, c in res["exit_codes"]["vehicles"].items() if c != 0}
    if res["exit_codes"]["watch"] != 0:
        bad["watch"] = res["exit_codes"]["watch"]
    fatal = {}
    for f in sorted(tmp.glob("*.log")):
        text = f.read_text(errors="replace")
        for marker in ("FATAL", "Traceback", "did not stop"):
            if marker in text:
                fatal.setdefault(f.stem, []).append(marker)
    res["unclean_exits"] = bad                  # name -> exit code (None: killed after the timeout)
    res["log_alarms"] = fatal                   # log file -> markers found
    missing = [nm for nm in names if nm not in wl.tel]
    if missing:
        why.append(f"depth-watch never saw {', '.join(missing)}")
    res["passed"] = not why
    res["why_failed"] = "; ".join(why)
    return res


# --- the benchmark -------------------------------------------------------------------------
def _ns(opts) -> list[int]:
    v = getattr(opts, "fleet_n", None) or getattr(opts, "n", None)
    if v is None:
        return [1, 3] if getattr(opts, "quick", False) else [1, 5, 10, 20, 30, 40]
    return sorted({int(x) for x in str(v).split(",") if x.strip()}) if isinstance(v, str) else sorted(set(v))


def _f(x, fmt=".2f"):
    return "-" if x is None else f"{x:{fmt}}"


def _rows(r: dict, tag: str) -> list[tuple]:
    c = r["by_class"]
    d, v, w = c["daemon"], c["vehicle"], c["watch"]
    la = r.get("loadavg_window_start") or r["loadavg_before"]
    split = ", ".join(f"{k} {x:.2f}" for k, x in sorted(d.get("cpu_pct_by_thread_mean", {}).items(),
                                                        key=lambda kv: -kv[1]) if x >= 0.05)
    return [
        (f"N={r['n']}{tag} verdict", "pass" if r["passed"] else "FAIL", "",
         r["why_failed"] or f"{r.get('window_s', 0):.0f} s steady window after {r.get('startup_s', 0):.0f} s "
                            f"staggered start-up"),
        (f"N={r['n']}{tag} overruns window / whole run", f"{r['overruns_window']} / {r['overruns_whole_run']}", "",
         f"all daemons; skipped ticks whole run {r['skipped_ticks_whole_run']}"),
        (f"N={r['n']}{tag} lateness median / p99 / max, window", f"{_f(r['window_lateness_median_ms_median'])} / "
         f"{_f(r['window_lateness_p99_ms_max'])} / {_f(r['window_lateness_max_ms'])}", "ms",
         f"median of the daemons' medians, worst p99, worst max; whole run p99 {_f(r['lateness_p99_ms_max'])}, "
         f"max {_f(r['lateness_max_ms'])}"),
        (f"N={r['n']}{tag} telemetry lost", r["records_lost"], "records",
         f"received by depth-watch {r['records_received']} of {r['records_made']} made (one per tick; "
         f"{r['records_published']} published by the stats' snapshot, {r['records_unsent_no_session']} unsent "
         f"for want of a session)"),
        (f"N={r['n']}{tag} CPU per daemon / vehicle, watch", f"{_f(d['cpu_pct_mean'])} / {_f(v['cpu_pct_mean'])}, "
         f"{_f(w['cpu_pct_mean'])}", "% of a core",
         f"steady window; max daemon {_f(d['cpu_pct_max'])}, vehicle {_f(v['cpu_pct_max'])}; machine busy "
         f"{_f(r.get('machine_busy_pct'), '.1f')} % of {os.cpu_count()} cores; harness {_f(r.get('harness_cpu_pct'))}"),
        (f"N={r['n']}{tag} CPU per daemon by thread", split or "-", "% of a core",
         "main = the loop; py-thread = the Zenoh publisher (and other Python threads); the rest Zenoh's runtime"),
        (f"N={r['n']}{tag} unclean exits", len(r.get("unclean_exits", {})), "processes",
         ", ".join(f"{k}: {c}" for k, c in r.get("unclean_exits", {}).items()) or "every process exited 0 on SIGINT"),
        (f"N={r['n']}{tag} RSS per daemon / vehicle / watch", f"{_f(d['rss_mb_mean'], '.1f')} / "
         f"{_f(v['rss_mb_mean'], '.1f')} / {_f(w['rss_mb_mean'], '.1f')}", "MB",
         f"RSS mean over the window; PSS (shared pages divided, just before it) {_f(d.get('pss_mb_mean'), '.1f')} / "
         f"{_f(v.get('pss_mb_mean'), '.1f')} / {_f(w.get('pss_mb_mean'), '.1f')} MB; machine memory in use "
         f"{_f(r.get('machine_mem_used_mb_max'), '.0f')} MB; load average {la[0]:.2f} at the window's start"),
    ]


def bench_fleet(opts, log=print) -> dict:
    """The largest fleet (pairs of vehicle and 10 Hz daemon, one depth-watch) with no overrun and no loss."""
    ns = _ns(opts)
    duration = float(getattr(opts, "fleet_duration", None) or getattr(opts, "duration", None)
                     or (10.0 if getattr(opts, "quick", False) else 30.0))
    retries = int(getattr(opts, "fleet_retries", None) or getattr(opts, "retries", 0) or 0)
    base = Path(getattr(opts, "fleet_tmp", None) or tempfile.mkdtemp(prefix="bench-fleet-"))
    runs, rows = [], []
    largest = 0
    for n in ns:
        for attempt in range(retries + 1):
            log(f"fleet N={n} (attempt {attempt + 1}), load average {loadavg()}")
            r = run_fleet(n, duration, base / f"n{n}-{attempt + 1}", log=log)
            r["attempt"] = attempt + 1
            runs.append(r)
            rows += _rows(r, "" if attempt == 0 else f" (rerun {attempt})")
            log(f"  N={n}: {'pass' if r['passed'] else 'FAIL: ' + r['why_failed']}; overruns window "
                f"{r['overruns_window']}, whole {r['overruns_whole_run']}; lost {r['records_lost']}; "
                f"p99 {_f(r['window_lateness_p99_ms_max'])} ms, max {_f(r['window_lateness_max_ms'])} ms; "
                f"machine {_f(r.get('machine_busy_pct'), '.0f')} %")
            if r["passed"]:
                break
        if not runs[-1]["passed"]:
            break
        largest = n
    rows.append(("largest passing N", largest, "vehicles",
                 f"10 Hz daemons, {duration:g} s window each, N tried: {', '.join(str(r['n']) for r in runs)}"))
    return {"rows": rows, "largest_passing_n": largest, "ns_requested": ns, "duration_s": duration,
            "runs": runs, "tmp": str(base)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", default="1,5,10,20,30,40", help="fleet sizes to try, increasing (default 1,5,10,20,30,40)")
    ap.add_argument("--duration", type=float, default=30.0, help="steady window per fleet, s (default 30)")
    ap.add_argument("--retries", type=int, default=0, help="rerun a failing N this many times before stopping")
    ap.add_argument("--out", help="write fleet.json and fleet.md into this directory")
    ap.add_argument("--tmp", dest="fleet_tmp", help="keep configs, logs and stats here (default: a new temp dir)")
    opts = ap.parse_args(argv)
    # SIGTERM / SIGHUP to the harness: unwind through the finally blocks, which stop every process.
    def interrupted(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, interrupted)
    res = bench_fleet(opts, log=lambda m: print(m, file=sys.stderr, flush=True))
    table = "| figure | value | unit | note |\n|---|---|---|---|\n" + "".join(
        f"| {a} | {b} | {c} | {d} |\n" for a, b, c, d in res["rows"])
    print(table, end="")
    if opts.out:
        out = Path(opts.out)
        out.mkdir(parents=True, exist_ok=True)
        doc = {k: v for k, v in res.items() if k != "rows"} | {"table_rows": res["rows"],
                                                               "cpu_count": os.cpu_count()}
        (out / "fleet.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
        (out / "fleet.md").write_text(table)
    print(f"logs, configs and stats in {res['tmp']}", file=sys.stderr)
    return 0 if res["largest_passing_n"] >= max(res["ns_requested"]) else 1


if __name__ == "__main__":
    sys.exit(main())
