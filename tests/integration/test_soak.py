"""A long run at speedup: 20 simulated minutes at 30x, with the flight log on, as deployed.

The figures behind each bound are in bench/soak.py (make bench runs it for 3
simulated hours).  What a leak, a drifting loop or an unbounded queue would
look like here:

* a leak of 60 bytes a tick is 0.7 MB over these 12 000 ticks (0.5 MB after the warm-up);
* a loop on relative sleeps would lose ticks against duration x rate;
* a queue the writer does not keep up with would grow past a few flush
  intervals' worth of records, then lose them.
"""
import threading
from pathlib import Path

import pytest

from bench.daemon_bench import bare_sleep_loop
from bench.soak import run_soak

pytestmark = [pytest.mark.integration, pytest.mark.timing]


def test_twenty_minutes_at_30x_no_growth_no_drift_bounded_queues(tmp_path):
    # The machine's floor beside it, in this process: a bare loop that only sleeps to the same
    # deadlines (3.3 ms at 30x) for the same wall time.  Its overruns are the machine's.
    floor = {}
    bare = threading.Thread(target=lambda: floor.update(bare_sleep_loop(10.0 * 30.0, 1200.0 / 30.0)), daemon=True)
    bare.start()
    r = run_soak(1200.0 / 3600.0, 30.0, Path(tmp_path))
    bare.join(120)
    assert floor, "the bare loop did not finish"
    # The loop: every deadline accounted for, on exact multiples of the period, ending at the duration.
    assert r["ticks"] + r["skipped_ticks"] == r["ticks_expected"], r
    assert r["tick_times_exact"] and r["last_tick_t_s"] == pytest.approx(1200.0)
    # 3.3 ms of wall time is a whole period at 30x: a busy machine costs some (twice what it
    # cost the bare loop, at most), a loop that falls behind would cost most of them.
    assert r["overruns"] <= 0.05 * r["ticks"] + 2 * floor["overruns"], (r["overruns"], floor)
    assert r["lateness_median_last_tenth_ms"] <= r["lateness_median_first_tenth_ms"] + 0.5, r
    # Memory after the warm-up (the first quarter): flat, both processes.
    assert r["daemon_memory"]["growth_kb"] < 384, r["daemon_memory"]
    assert r["vehicle_memory"]["growth_kb"] < 384, r["vehicle_memory"]
    # The flight log kept up: every tick written, nothing lost, the queue drained at each flush
    # (0.5 s of wall time is 150 ticks and about 600 MAVLink frames at 30x).
    assert r["flightlog_lost"] == 0
    assert r["flightlog_tick_lines"] == r["ticks"]
    assert r["flightlog_queue_max"] < 5000, r["flightlog_queue_max"]
