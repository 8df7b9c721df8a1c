"""The shipped systemd unit: valid, unprivileged, hardened, supervised (Type=notify and a watchdog); and the
daemon flies as an unprivileged user, telling the service manager when it is ready and when it stops."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.common.config import CONFIG_DIR
from bridge.daemon_config import DaemonConfig
from sim import sitl
from tests.test_sd_notify import Listener

pytestmark = pytest.mark.integration
UNIT = CONFIG_DIR / "depth-bridge.service"
NOBODY = 65534
# Every hardening directive of the unit, as it must stay.
HARDENING = {
    "NoNewPrivileges": "true", "CapabilityBoundingSet": "", "AmbientCapabilities": "", "ProtectSystem": "strict",
    "ProtectHome": "true", "PrivateTmp": "true", "PrivateDevices": "true", "ProtectClock": "true",
    "ProtectHostname": "true", "ProtectKernelLogs": "true", "ProtectKernelModules": "true",
    "ProtectKernelTunables": "true", "ProtectControlGroups": "true", "ProtectProc": "invisible", "ProcSubset": "pid",
    "PrivateMounts": "true", "RestrictNamespaces": "true", "RestrictSUIDSGID": "true", "RestrictRealtime": "true",
    "LockPersonality": "true", "RemoveIPC": "true", "UMask": "0027", "SystemCallArchitectures": "native",
    "SystemCallFilter": "@system-service", "SystemCallErrorNumber": "EPERM",
    "RestrictAddressFamilies": "AF_INET AF_INET6 AF_UNIX AF_CAN",
}
FS_GCS_TIMEOUT_S = 2.5      # ArduSub's GCS failsafe, the first of the vehicle's own to act on silent overrides


def directives(text):
    out = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def local_unit(tmp_path):
    """The unit with ExecStart pointing at this checkout's venv (systemd checks it is executable)."""
    exe = Path(sys.executable).parent / "depth-bridge"
    text = UNIT.read_text().replace("/opt/depth-bridge/.venv/bin/depth-bridge", str(exe))
    text = text.replace("/etc/depth-bridge/bridge.toml", str(CONFIG_DIR / "bridge.toml"))
    p = tmp_path / "depth-bridge.service"
    p.write_text(text)
    return p


def test_the_unit_runs_as_a_user_with_no_capabilities():
    d = directives(UNIT.read_text())
    assert d["User"] == ["depthbridge"] and d["Group"] == ["depthbridge"]
    assert d["CapabilityBoundingSet"] == [""] and d["AmbientCapabilities"] == [""]
    assert d["NoNewPrivileges"] == ["true"]
    assert "2 3" in d["RestartPreventExitStatus"][0]       # a bad config is not restarted in a loop
    assert d["KillSignal"] == ["SIGTERM"]                   # the signal that sends neutral, then exits 0


def test_the_unit_keeps_every_hardening_directive():
    d = directives(UNIT.read_text())
    assert {k: d.get(k) for k in HARDENING} == {k: [v] for k, v in HARDENING.items()}


def test_the_unit_is_supervised_with_a_watchdog_the_loop_can_keep():
    """Type=notify, only the daemon may notify, and a watchdog whose ping interval (half of it) is
    many loop periods of every shipped config, and no shorter than the vehicle's own failsafe."""
    d = directives(UNIT.read_text())
    assert d["Type"] == ["notify"] and d["NotifyAccess"] == ["main"]
    watchdog_s = float(d["WatchdogSec"][0])
    assert watchdog_s / 2 >= FS_GCS_TIMEOUT_S
    for path in sorted(CONFIG_DIR.glob("bridge*.toml")):
        period_s = 1.0 / DaemonConfig(path).controller.rate_hz
        assert watchdog_s / 2 >= 10 * period_s, path
    assert "Restart" in d and d["Restart"] == ["on-failure"]  # a watchdog kill is a failure: restarted


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_unit_and_rates_its_exposure_low(tmp_path):
    unit = local_unit(tmp_path)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "Unknown" not in r.stderr, r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True,
                       text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout + r.stderr)
    assert m, r.stdout[-500:] + r.stderr[-500:]
    # systemd's scale: 0 safe .. 10 exposed; "OK" is below 2 (the unit as first written scored 8.3).
    assert float(m.group(1)) < 2.0, m.group(0)


def interpreter_for_nobody(drop):
    """This venv's Python, or, where it lives under a directory only root may enter (a pyenv in
    /root), the system's Python of the same version with this venv's packages on its path."""
    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", HOME="/nonexistent")
    site = [p for p in sys.path if p.endswith("site-packages") and p.startswith(sys.prefix)]
    v = f"python{sys.version_info.major}.{sys.version_info.minor}"
    for exe, extra in ((sys.executable, {}),
                       (f"/usr/bin/{v}", {"PYTHONPATH": os.pathsep.join([str(root), *site])})):
        e = dict(env, **extra)
        try:
            r = subprocess.run([exe, "-c", "import numpy, scipy, pymavlink, bridge.daemon"], preexec_fn=drop, env=e,
                               cwd=str(root), capture_output=True, timeout=60)
        except OSError:
            continue
        if r.returncode == 0:
            return exe, e
    pytest.skip("no Python interpreter this venv's packages work with is reachable by an unprivileged user")


@pytest.mark.skipif(os.geteuid() != 0, reason="switching to an unprivileged user needs root to start with")
def test_the_daemon_flies_as_an_unprivileged_user(tmp_path):
    """As under the unit: a user with no capabilities, a flight log directory of its own."""
    import tempfile
    tmp_path = Path(tempfile.mkdtemp(prefix="depth-bridge-nobody-"))   # pytest's own tmp is root's only
    tmp_path.chmod(0o755)
    try:
        _fly_as_nobody(tmp_path)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


def _fly_as_nobody(tmp_path):
    logdir = tmp_path / "log"
    logdir.mkdir()
    os.chown(logdir, NOBODY, NOBODY)
    port = sitl.free_udp_port()
    cfg = sitl.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                            setpoint={"source": "fixed", "depth_m": 3.0}, log={"summary_period_s": 5.0})
    cfg.chmod(0o644)
    vehicle = sitl.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}", "--initial-depth",
                          "1", "--speedup", "5", "--json", str(tmp_path / "vehicle.json")],
                         log_path=tmp_path / "vehicle.log")

    def drop():
        os.setgroups([])
        os.setgid(NOBODY)
        os.setuid(NOBODY)

    # The service manager's notify socket, which the unprivileged daemon must be able to write to.
    notify = Listener(str(tmp_path / "notify"))
    (tmp_path / "notify").chmod(0o666)
    bridge = None
    blog = open(tmp_path / "bridge.log", "w")
    try:
        python, env = interpreter_for_nobody(drop)
        bridge = subprocess.Popen([python, "-m", "bridge.cli", "run", "--config", str(cfg), "--speedup", "5",
                                   "--log-dir", str(logdir)], preexec_fn=drop,
                                  env=dict(env, NOTIFY_SOCKET=str(tmp_path / "notify"), PYTHONUNBUFFERED="1"),
                                  cwd=str(Path(__file__).parent.parent), stdout=blog, stderr=subprocess.STDOUT)
        assert notify.wait(lambda m: m == "READY=1", 60.0) is not None, (tmp_path / "bridge.log").read_text()
        # Flying: more than 25 records in the flight log (it reaches the disk every [log] flush_s).
        assert sitl.wait_for(lambda: sum(sum(1 for _ in open(p)) for p in logdir.glob("*.jsonl")) > 25, 60.0)
        status = Path(f"/proc/{bridge.pid}/status").read_text()
        uids = re.search(r"^Uid:\s+(.*)$", status, re.M).group(1).split()
        caps = re.search(r"^CapEff:\s+(\S+)$", status, re.M).group(1)
        assert bridge.poll() is None, (tmp_path / "bridge.log").read_text()[-2000:]
        mark = len(notify.messages)
        bridge.send_signal(signal.SIGTERM)
        assert notify.wait(lambda m: m == "STOPPING=1", 15.0, since=mark) is not None
        bridge.wait(timeout=15)
    finally:
        if bridge is not None and bridge.poll() is None:
            bridge.kill()
            bridge.wait()
        blog.close()
        sitl.stop(vehicle)
        notify.close()
    out = (tmp_path / "bridge.log").read_text()
    assert set(uids) == {str(NOBODY)} and int(caps, 16) == 0, out[-2000:]
    assert bridge.returncode == 0, out[-2000:]
    v = json.loads((tmp_path / "vehicle.json").read_text())
    assert v["counters"]["overrides_received"] > 20 and v["counters"]["commands_accepted"] >= 1
    logs = list(logdir.glob("*.jsonl"))
    assert logs and all(p.stat().st_uid == NOBODY for p in logs)
    assert sum(1 for _ in open(logs[0])) > 20
