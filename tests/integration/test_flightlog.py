"""The flight log: ticks, events and raw MAVLink, readable after a SIGKILL."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim import harness
from tests.support.daemon import bridge_cfg

pytestmark = pytest.mark.integration
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


@pytest.mark.timing        # one record per 0.1 s with no gap: a tick skipped by a loaded machine is a gap
def test_flight_log_survives_sigkill_and_tlog_reads_with_mavlogdump(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "5")
    logdir = tmp_path / "flight"
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 4.0})
    b = procs.bridge(cfg, "--speedup", "5", "--log-dir", str(logdir))

    def ticks_logged():
        files = list(logdir.glob("flight-*.jsonl"))
        return files and files[0].read_text().count('"type":"tick"') >= 150
    assert harness.wait_for(ticks_logged, 60, 0.1), procs.log("bridge")   # 15 s of mission, flushed
    killed_at = time.time()
    b.send_signal(signal.SIGKILL)
    b.wait(5)
    jsonl = sorted(logdir.glob("flight-*.jsonl"))
    tlog = sorted(logdir.glob("flight-*.tlog"))
    assert len(jsonl) == 1 and len(tlog) == 1
    lines = jsonl[0].read_text().splitlines()
    recs = [json.loads(x) for x in lines[:-1]]          # the last line may be cut by the kill
    ticks = [r for r in recs if r["type"] == "tick"]
    events = [r for r in recs if r["type"] == "event"]
    assert events and events[0]["kind"] == "start"
    # Nothing lost in between: one record per 0.1 s tick, no gap.
    dts = {round(b["t_s"] - a["t_s"], 6) for a, b in zip(ticks, ticks[1:])}
    assert dts == {0.1}
    # Flushed every 0.5 s wall: at most the last ~0.6 s (3 s of mission, 30 ticks) can be missing.
    ran_s = (killed_at - events[0]["unix_time_s"]) * 5
    assert len(ticks) >= ran_s * 10 - 30 - 5
    assert all(abs(t["pwm_cmd"]) <= 100 and t["pwm_cmd"] % 10 == 0 for t in ticks)
    assert any(t["depth_m"] is not None for t in ticks)
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", "RC_CHANNELS_OVERRIDE,SCALED_PRESSURE2",
                          str(tlog[0])], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    sent = out.stdout.count("RC_CHANNELS_OVERRIDE")
    got = out.stdout.count("SCALED_PRESSURE2")
    assert sent >= len(ticks) * 0.9 and got >= len(ticks) * 0.9     # both directions, 20 Hz sensor vs 10 Hz ticks


def test_flight_log_rotates_by_size(procs, tmp_path):
    port = harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "10")
    logdir = tmp_path / "flight"
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 4.0},
                     log={"max_bytes": 20000})
    b = procs.bridge(cfg, "--speedup", "10", "--duration", "60", "--log-dir", str(logdir),
                     "--stats", str(tmp_path / "stats.json"))
    assert b.wait(20) == 0
    files = sorted(logdir.glob("flight-*.jsonl"))
    assert len(files) >= 3
    assert all(f.stat().st_size <= 20000 + 300 for f in files)       # one line of slack
    n = sum(1 for f in files for line in f.read_text().splitlines() if '"type":"tick"' in line)
    ran = json.loads((tmp_path / "stats.json").read_text())["ticks"]
    assert n == ran and ran >= 0.9 * 600, (n, ran)                    # every tick run, none lost in rotation
