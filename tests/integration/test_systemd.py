"""The shipped systemd unit: valid, unprivileged, hardened, supervised (Type=notify and a watchdog); and the
daemon flies as an unprivileged user, telling the service manager when it is ready and when it stops."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.common.config import CONFIG_DIR
from bridge.daemon_config import DaemonConfig
from bridge.sd_notify import STATUS_MIN_S
from sim import harness
from tests.support.systemd import Listener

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
    # A bad config, a bad endpoint, a second daemon for the vehicle: not restarted in a loop.
    assert set(d["RestartPreventExitStatus"][0].split()) >= {"2", "3", "4"}
    assert "/run/lock" in " ".join(d["ReadWritePaths"])       # the instance lock's file, shared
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
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", HOME="/nonexistent")
    site = sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")})      # this venv's packages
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
    port = harness.free_udp_port()
    cfg = harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                            setpoint={"source": "fixed", "depth_m": 3.0}, log={"summary_period_s": 5.0})
    cfg.chmod(0o644)
    vehicle = harness.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}", "--initial-depth",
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
                                  cwd=str(Path(__file__).resolve().parents[2]), stdout=blog, stderr=subprocess.STDOUT)
        assert notify.wait(lambda m: m == "READY=1", 60.0) is not None, (tmp_path / "bridge.log").read_text()
        # Flying: more than 25 records in the flight log (it reaches the disk every [log] flush_s).
        assert harness.wait_for(lambda: sum(sum(1 for _ in open(p)) for p in logdir.glob("*.jsonl")) > 25, 60.0)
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
        harness.stop(vehicle)
        notify.close()
    out = (tmp_path / "bridge.log").read_text()
    assert set(uids) == {str(NOBODY)} and int(caps, 16) == 0, out[-2000:]
    assert bridge.returncode == 0, out[-2000:]
    v = json.loads((tmp_path / "vehicle.json").read_text())
    assert v["counters"]["overrides_received"] > 20 and v["counters"]["commands_accepted"] >= 1
    logs = list(logdir.glob("*.jsonl"))
    assert logs and all(p.stat().st_uid == NOBODY for p in logs)
    assert sum(1 for _ in open(logs[0])) > 20


ROOT = Path(__file__).resolve().parents[2]


# -- the daemon under a real notify socket ---------------------------------------------------------
def process_state(pid: int) -> str:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2]


@pytest.mark.integration
def test_the_daemon_notifies_systemd_ready_watchdog_status_stopping(tmp_path):
    sockdir = tmp_path if len(str(tmp_path)) < 80 else Path(tempfile.mkdtemp(prefix="sdn-"))
    listener = Listener(str(sockdir / "notify"))
    watchdog_s = 0.5
    port = harness.free_udp_port()
    cfg = harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                            setpoint={"source": "fixed", "depth_m": 3.0},
                            failsafe={"startup_timeout_s": 60.0, "recovery_s": 1.0},
                            log={"summary_period_s": 5.0})
    env = dict(os.environ, PYTHONUNBUFFERED="1", NOTIFY_SOCKET=str(sockdir / "notify"),
               WATCHDOG_USEC=str(int(watchdog_s * 1e6)))
    env.pop("WATCHDOG_PID", None)
    # As systemd gives it: WATCHDOG_PID names the daemon's own pid (the shell's, kept by exec).
    log = open(tmp_path / "bridge.log", "w")
    bridge = subprocess.Popen(["/bin/sh", "-c", 'WATCHDOG_PID=$$; export WATCHDOG_PID; exec "$0" "$@"',
                               sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--speedup", "5",
                               "--trace", str(tmp_path / "bridge.csv")],
                              env=env, cwd=str(ROOT), stdout=log, stderr=subprocess.STDOUT)
    vehicle = None
    try:
        # The loop ticks with no vehicle yet: it pings and says so, but it is not ready.
        first_ping = listener.wait(lambda m: m == "WATCHDOG=1", 60.0)
        assert first_ping is not None, (tmp_path / "bridge.log").read_text()
        first_status = listener.wait(lambda m: m.startswith("STATUS="), 10.0)
        assert first_status is not None and "depth none" in listener.messages[first_status][1]
        listener.pump(0.0)
        assert not listener.times("READY=1")

        # The vehicle, with a depth dropout over [15, 25) s of its time (3 to 5 s of wall time at 5x).
        t_vehicle = time.monotonic()
        vehicle = harness.start(["-m", "sim.cli", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}",
                              "--initial-depth", "2", "--speedup", "5", "--fault", "depth-dropout:15:25"],
                             log_path=tmp_path / "vehicle.log")
        i_ready = listener.wait(lambda m: m == "READY=1", 60.0)
        assert i_ready is not None, (tmp_path / "bridge.log").read_text()[-3000:]
        t_ready = listener.messages[i_ready][0]
        assert t_ready > t_vehicle and listener.times("READY=1") == [t_ready]

        # The dropout shows in STATUS, and so does its end.
        i_stale = listener.wait(lambda m: m.startswith("STATUS=") and "depth_stale" in m, 60.0, since=i_ready)
        assert i_stale is not None, [m for _, m in listener.messages if m.startswith("STATUS=")]
        assert "failsafe surface (" in listener.messages[i_stale][1]
        i_clear = listener.wait(lambda m: m.startswith("STATUS=") and "depth_stale" not in m, 60.0, since=i_stale)
        assert i_clear is not None, [m for _, m in listener.messages if m.startswith("STATUS=")]

        # Pings at about the requested rate: never more often than every half period, and
        # typically well inside the period.
        pings = listener.times("WATCHDOG=1", i_ready, i_clear)
        span_s = pings[-1] - pings[0]
        assert len(pings) >= 4 and len(pings) - 1 <= span_s / (watchdog_s / 2) + 1
        assert watchdog_s / 2 * 0.9 <= float(np.median(np.diff(pings))) < watchdog_s
        statuses = [t for t, m in listener.messages if m.startswith("STATUS=")]
        assert np.all(np.diff(statuses) >= STATUS_MIN_S * 0.9)

        # A stalled loop stops pinging: stopped for four watchdog periods, not one ping.
        os.kill(bridge.pid, signal.SIGSTOP)
        assert harness.wait_for(lambda: process_state(bridge.pid) == "T", 10.0)
        listener.pump(0.0)                       # what was sent before the stop is already queued
        mark = len(listener.messages)
        listener.pump(4 * watchdog_s)
        assert listener.times("WATCHDOG=1", mark) == []
        os.kill(bridge.pid, signal.SIGCONT)
        mark = len(listener.messages)
        assert listener.wait(lambda m: m == "WATCHDOG=1", 10.0, since=mark) is not None
        i = listener.wait(lambda m: m == "WATCHDOG=1", 10.0, since=len(listener.messages))
        assert i is not None                     # and goes on

        # SIGTERM: STOPPING=1, then neutral, exit 0.
        bridge.send_signal(signal.SIGTERM)
        mark = len(listener.messages)
        assert listener.wait(lambda m: m == "STOPPING=1", 15.0, since=mark) is not None
        assert bridge.wait(15.0) == 0
    finally:
        if bridge.poll() is None:
            os.kill(bridge.pid, signal.SIGCONT)
            bridge.kill()
            bridge.wait()
        log.close()
        if vehicle is not None:
            harness.stop(vehicle)
        listener.close()
    out = (tmp_path / "bridge.log").read_text()
    assert "READY=1" in out and "watchdog 0.5 s" in out
    # READY=1 came after the first tick with a valid depth sample had sent its commands, and
    # the daemon had ticked without depth before it (it was not sent at start).
    tr = harness.read_trace(tmp_path / "bridge.csv")
    good = np.flatnonzero(np.isfinite(tr["depth_m"]))
    assert good.size and good[0] > 0
    assert tr["tx_mono_s"][good[0]] <= t_ready
    assert tr["tx_mono_s"][0] < listener.messages[first_ping][0] + 1e-3
