"""The fleet benchmark's code path on a small fleet: three vehicles, three 10 Hz daemons, one depth-watch.

Real processes on 127.0.0.1 (depth-watch is the Zenoh router; multicast
scouting and gossip off everywhere), started one pair at a time, about
10 s of steady state, then stopped; about 25 s here.
"""
import os

import pytest

from bench.fleet import _listening, run_fleet

pytestmark = [pytest.mark.integration, pytest.mark.timing]


def test_three_vehicles_at_10_hz_no_overrun_no_telemetry_lost(tmp_path):
    r = run_fleet(3, 10.0, tmp_path, settle_s=1.0)
    names = ["fleet01", "fleet02", "fleet03"]
    detail = (r["why_failed"], [(d["vehicle"], d["window_overruns"], d["records_made"], d["records_received"],
                                d["seqs_missing"])
                                for d in r["daemons"]])
    assert r["passed"], detail
    assert r["vehicles_seen_by_watch"] == names
    assert r["overruns_window"] == 0, detail
    assert r["records_lost"] == 0 and r["records_made"] > 0, detail
    for d in r["daemons"]:
        # One record per tick, every one received once, in a window of about 100 ticks.
        assert d["stats"] and d["records_made"] == d["ticks"] == d["records_received"], d
        assert d["records_duplicated"] == 0 and d["put_errors"] == 0 and d["records_dropped_queue"] == 0, d
        assert 95 <= d["window_ticks"] <= 105 and d["window_lateness_max_ms"] < 100.0, d
    # CPU and memory were measured for every process, over the steady window only.
    procs = r["processes"]
    assert sorted(p["cls"] for p in procs) == ["daemon"] * 3 + ["vehicle"] * 3 + ["watch"]
    assert all(p["cpu_pct"] is not None and 0.0 <= p["cpu_pct"] < 50.0 for p in procs), procs
    assert all(p["rss_kb_mean"] > 10_000 for p in procs), procs
    assert 9.5 < r["window_s"] < 12.0
    # Everything stopped on SIGINT (none had to be killed), no process left, the router's port closed.
    codes = r["exit_codes"]
    assert all(c is not None for c in [*codes["daemons"].values(), *codes["vehicles"].values(), codes["watch"]]), codes
    for p in procs:
        assert not os.path.exists(f"/proc/{p['pid']}") or _zombie_or_gone(p["pid"]), p
    assert not _listening("tcp", r["zenoh_port"])


def _zombie_or_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True
