"""make demo's orchestration: Ctrl-C stops everything, no process left behind."""
import os
import select
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.integration


def _children(pid):
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    st = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout.strip()
    return bool(st) and not st.startswith("Z")


def test_ctrl_c_stops_the_demo_and_both_processes(tmp_path):
    # A terminal's Ctrl-C sends SIGINT to the whole foreground process group.
    # SIGINT back to its default in the child: a suite started in the background (nohup ... &)
    # hands its children SIGINT ignored, and Python then installs no KeyboardInterrupt.
    p = subprocess.Popen([sys.executable, "-m", "sim.demo", "--out", str(tmp_path)], start_new_session=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    kids = []
    end = time.monotonic() + 15
    while time.monotonic() < end and len(kids) < 2:
        time.sleep(0.2)
        kids = _children(p.pid)
    assert len(kids) == 2, "the demo should run the vehicle and the daemon as two processes"
    # Interrupted in flight: once the daemon says it has the vehicle (the demo shows its log).
    seen, end = [], time.monotonic() + 30
    while time.monotonic() < end and not any("in control at" in ln for ln in seen):
        if select.select([p.stdout], [], [], 0.5)[0]:
            line = p.stdout.readline()
            if not line:
                break
            seen.append(line)
    assert any("in control at" in ln for ln in seen), "".join(seen)
    os.killpg(p.pid, signal.SIGINT)
    out, _ = p.communicate(timeout=15)
    out = "".join(seen) + out
    assert p.returncode == 130, out
    assert "interrupted" in out
    time.sleep(0.2)
    assert not any(_alive(k) for k in kids), "a child process was left behind"
