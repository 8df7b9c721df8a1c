"""Before and after: the benchmark issue's fixes, measured against the code before them, in one run.

The fixes (each measured here, not argued):

* the MAVLink node no longer decodes messages it does not act on (a single
  frame's ID is read from its header) nor keeps mavutil's message table;
* the failsafe state machine allocates nothing on a quiet tick;
* the lateness window is one preallocated array, not a growing deque;
* the loop bounds its wait for the GIL (switch interval 0.5 ms, from 5 ms);
* the MAVLink sockets are read once per tick, with the kernel's arrival
  stamps, instead of waking the loop for every datagram.

The earlier code is exported from git (``BEFORE``, the last commit before
them) into a temporary directory and run with the same Python, the same
packages and the same benchmark functions; the two versions alternate so
that the machine's drift falls on both.  Registered in bench/run.py as
"before-after".
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import io
from pathlib import Path

from bench.daemon_bench import run_loop

ROOT = Path(__file__).resolve().parent.parent

BEFORE = "f38a4cc"


def export(commit: str, dest: Path) -> Path | None:
    """The tree of a commit, or None if this clone does not have it (a shallow clone)."""
    try:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit], capture_output=True,
                             check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError, subprocess.TimeoutExpired):
        return None
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(dest)
    return dest


def tick_us(root: Path) -> tuple[float, float]:
    """(daemon tick median, bare step + send median) in us, from that version's own bench_tick."""
    code = ("import json, types; from bench.daemon_bench import bench_tick; import statistics as s; "
            "r = bench_tick(types.SimpleNamespace(quick=False)); "
            "print(json.dumps([s.median(r['tick_us']), s.median(r['bare_us'])]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=str(root), env=dict(os.environ, PYTHONPATH=str(root)),
                         capture_output=True, text=True, timeout=600, check=True).stdout
    return tuple(json.loads(out.strip().splitlines()[-1]))


def bench_before_after(opts) -> dict:
    quick = getattr(opts, "quick", False)
    tmp = Path(tempfile.mkdtemp(prefix="bench-before-after-"))
    old = export(BEFORE, tmp / "before")
    if old is None:
        return {"rows": [("before/after", "skipped", "", f"commit {BEFORE} not in this clone")], "skipped": True}
    versions = (("before", old), ("after", ROOT))
    plan = [(10, 6 if quick else 30), (400, 6 if quick else 60)]
    res = {v: {"tick_us": [], "bare_us": []} for v, _ in versions}
    for label, root in versions:
        t, b = tick_us(root)
        res[label]["tick_us"].append(t)
        res[label]["bare_us"].append(b)
    for rate, dur in plan:
        for label, root in versions:
            d = tmp / f"{label}-{rate}"
            d.mkdir()
            r = run_loop(rate, dur, d, code_root=root)
            res[label][f"loop_{rate}"] = {k: r[k] for k in ("ticks", "overruns", "skipped_ticks", "lateness_median_ms",
                                                             "lateness_p99_ms", "lateness_max_ms", "cpu_pct_of_core",
                                                             "rss_kb_first", "rss_kb_last")}
    b, a = res["before"], res["after"]
    tb, ta = statistics.median(b["tick_us"]), statistics.median(a["tick_us"])
    # The tick against the same run's bare step + send: the machine's speed cancels.
    rb, ra = tb / statistics.median(b["bare_us"]), ta / statistics.median(a["bare_us"])
    c10b, c10a = b["loop_10"]["cpu_pct_of_core"], a["loop_10"]["cpu_pct_of_core"]
    l4b, l4a = b["loop_400"], a["loop_400"]
    rows = [
        ("daemon tick median, before / after", f"{tb:.2f} / {ta:.2f}", "us", f"after/before {ta / tb:.2f}"),
        ("daemon tick / bare step+send, before / after", f"{rb:.2f} / {ra:.2f}", "x", ""),
        ("CPU at 10 Hz, before / after", f"{c10b:.2f} / {c10a:.2f}", "% of a core",
         f"after/before {c10a / c10b:.2f}" if c10b else ""),
        ("400 Hz overruns, before / after", f"{l4b['overruns']} / {l4a['overruns']}", "",
         f"of {l4b['ticks']} / {l4a['ticks']} ticks"),
        ("400 Hz lateness p99 / max, before", f"{l4b['lateness_p99_ms']:.3f} / {l4b['lateness_max_ms']:.2f}", "ms", ""),
        ("400 Hz lateness p99 / max, after", f"{l4a['lateness_p99_ms']:.3f} / {l4a['lateness_max_ms']:.2f}", "ms", ""),
        ("RSS growth over the 400 Hz run, before / after",
         f"{l4b['rss_kb_last'] - l4b['rss_kb_first']} / {l4a['rss_kb_last'] - l4a['rss_kb_first']}", "kB", ""),
    ]
    return {"rows": rows, "before_commit": BEFORE, "results": res}


if __name__ == "__main__":
    import types
    r = bench_before_after(types.SimpleNamespace(quick="--quick" in sys.argv))
    print(json.dumps(r, indent=1, default=str))
