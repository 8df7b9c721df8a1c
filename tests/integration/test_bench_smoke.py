"""The benchmark code itself runs and reports what it claims (figures are make bench's, not asserted here).

A benchmark that only runs under make bench rots unnoticed: this runs the
loop section's own functions, briefly, and checks the shape and sense of
what they return, not how fast anything was.
"""
import math
import types

import pytest

from bench.daemon_bench import bare_sleep_loop, bench_tick, run_loop

pytestmark = pytest.mark.integration


def test_run_loop_reports_ticks_cpu_and_memory(tmp_path):
    r = run_loop(10, 5, tmp_path, mavlink={"receive": "per_tick"})
    assert 45 <= r["ticks"] + r["skipped_ticks"] <= 52, r["ticks"]
    assert math.isfinite(r["cpu_pct_of_core"]) and 0 < r["cpu_pct_of_core"] < 100
    assert r["cpu_s_total"] > 0 and r["rss_kb_first"] > 10_000 and r["rss_kb_last"] > 10_000
    assert r["stale_ticks"] < r["ticks"]            # it flew on samples


def test_the_bare_loop_and_the_tick_bench_measure_something():
    b = bare_sleep_loop(100, 0.5)
    assert 40 <= b["ticks"] + b["overruns"] <= 51 and 0 <= b["lateness_median_ms"] <= b["lateness_max_ms"]
    r = bench_tick(types.SimpleNamespace(quick=True))
    assert len(r["tick_us"]) == 60 and all(t > 0 for t in r["tick_us"])
    assert {row[0] for row in r["rows"]} >= {"daemon tick median", "daemon tick / bare"}


def test_the_flood_bench_drops_every_datagram_it_sends_and_compares_with_a_floor():
    from bench.flood import BATCH, bench_flood
    r = bench_flood(types.SimpleNamespace(quick=True))
    assert r["dropped"] == 10 * BATCH                       # every stranger's datagram counted, none parsed
    assert len(r["node_us"]) == len(r["floor_us"]) == 10
    assert all(x > 0 and math.isfinite(x) for x in r["node_us"] + r["floor_us"])
    assert [row[0] for row in r["rows"]][:3] == ["drop one foreign datagram, median", "bare recvfrom_into, median",
                                                 "drop / bare"]
    # On an open ground-station link a pass over datagrams packed with frames is bounded: pymavlink's
    # parser alone takes over a second for the 20 of them.
    assert sorted(r["gcs_packed_pass_ms"])[len(r["gcs_packed_pass_ms"]) // 2] < 200, r["gcs_packed_pass_ms"]


def test_the_startup_bench_times_the_first_tick_against_its_floors(tmp_path):
    from bench.startup import ROOT, floor_s, run_once
    f = floor_s(ROOT)
    assert 0 < f["interpreter_s"] < f["import_daemon_s"] and f["import_hwm_kb"] > 5_000
    r = run_once(ROOT, "bridge.toml", tmp_path, 1.0, None)
    # exec, then the imports, then the first tick: never before the import floor of the same code
    assert r["first_tick_s"] > f["import_daemon_s"] * 0.5 and math.isfinite(r["first_tick_s"])
    assert r["hwm_kb"] >= r["rss_kb"] > 5_000 and r["hwm_kb"] > f["import_hwm_kb"] * 0.9
    assert r["in_control_s"] is None or r["in_control_s"] >= r["first_tick_s"]


def test_the_report_keeps_every_section_in_order_and_a_quick_run_leaves_it_alone(tmp_path):
    from bench.run import main
    rep = tmp_path / "report"
    fast = ["--step-batch", "20", "--step-batches", "5", "--neutral-repeats", "1", "--out", str(tmp_path / "out"),
            "--report-dir", str(rep)]
    assert main(["--only", "paper-neutral", *fast]) == 0
    assert main(["--only", "step", *fast]) == 0              # a later run of another section: both kept
    text = (rep / "report.md").read_text()
    assert text.startswith("# Benchmark report\n")
    assert text.index("## step\n") < text.index("## paper-neutral\n")     # BENCHMARKS order, not run order
    assert "| step() median |" in text and "| paper-neutral 300 s, median wall |" in text
    first = text
    assert main(["--only", "step", "--quick", *fast]) == 0
    assert (rep / "report.md").read_text() == first          # --quick figures never reach the report
    assert main(["--only", "step", *fast]) == 0
    again = (rep / "report.md").read_text()
    # the layout is the same, line for line; only figures and dates move
    assert [ln.split("|")[1] if ln.startswith("|") else ln[:3] for ln in again.splitlines()] == \
        [ln.split("|")[1] if ln.startswith("|") else ln[:3] for ln in first.splitlines()]
