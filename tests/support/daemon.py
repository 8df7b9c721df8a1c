"""The daemon as the integration tests run it: its config on a vehicle's UDP port, its answer, its exit."""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from bridge.common.mavlink_codec import mavlink
from sim import harness
from tests.support.mavlink import recv_until


def bridge_cfg(tmp_path, port, name="bridge.toml", **over):
    over.setdefault("mavlink", {})["endpoint"] = f"udpout:127.0.0.1:{port}"
    over.setdefault("log", {}).setdefault("summary_period_s", 5.0)
    return harness.write_config(tmp_path / name, **over)


def wait_daemon(gcs, timeout_s=10.0):
    """Send GCS heartbeats (as a GCS does, so the daemon learns our address) until it answers."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = recv_until(gcs, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, 0.3)
        if m is not None:
            return m
    return None


def wait_exit(p, timeout_s):
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        return None


# Test-only hooks for a daemon child (tests/support/child_hooks/sitecustomize.py): a small UDP
# receive buffer, emulated wall-clock steps.
HOOKS_PATH = str(Path(__file__).resolve().parent / "child_hooks")


def hooked_env(**variables) -> dict:
    """extra_env for harness.start: the hooks directory first on PYTHONPATH, and their variables."""
    path = os.pathsep.join(p for p in (HOOKS_PATH, os.environ.get("PYTHONPATH", "")) if p)
    return {"PYTHONPATH": path, **{k: str(v) for k, v in variables.items()}}
