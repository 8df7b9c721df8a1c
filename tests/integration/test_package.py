"""The installed package: the wheel, in a new venv outside the checkout, runs every command.

The module's fixture builds the wheel from a copy of the sources (so the build
leaves nothing in the checkout), makes a venv in a temporary directory and
installs the wheel into it without its dependencies.  The dependencies come
from this interpreter's site-packages, named in a .pth file: a path in a .pth
file is added to the module search path, but the .pth files inside it are not run, so the
checkout's editable finder is not active there and ``bridge``, ``sim``,
``controller`` and the shipped data can only come from the wheel.  Every
command runs from that venv's bin/ with a temporary working directory.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from bridge.common.config import CONFIG_DIR, SHIPPED_SUFFIXES, resolve_beside
from bridge.daemon_config import SCHEMA
from sim import harness

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
DAEMON_SECTIONS = {s.name for s in SCHEMA}
SHIPPED_NAMES = sorted(p.name for p in (ROOT / "config").iterdir() if p.is_file() and p.suffix in SHIPPED_SUFFIXES)
STEP_TIMEOUT_S = 120.0      # a bound for one command on a busy machine, not an expectation


class Installed:
    """The new venv: its commands, its site-packages, and a working directory outside the checkout."""

    def __init__(self, base: Path, wheel: Path, venv: Path, site: Path):
        self.base, self.wheel, self.venv, self.site = base, wheel, venv, site
        self.shipped = site / "bridge" / "shipped"
        self.cwd = base / "work"
        self.cwd.mkdir()
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
        self.env = dict(env, PYTHONUNBUFFERED="1", MAVLINK20="1")

    def bin(self, name: str) -> str:
        return str(self.venv / "bin" / name)

    def run(self, name: str, *args: str, timeout_s: float = STEP_TIMEOUT_S) -> subprocess.CompletedProcess:
        return subprocess.run([self.bin(name), *args], cwd=self.cwd, env=self.env, capture_output=True, text=True,
                              timeout=timeout_s)

    def start(self, name: str, *args: str, log: Path) -> subprocess.Popen:
        return harness.start(list(args), log_path=log, program=self.bin(name), env=self.env, cwd=self.cwd)


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=STEP_TIMEOUT_S, **kw)
    assert r.returncode == 0, f"{cmd}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    base = tmp_path_factory.mktemp("package")
    assert not base.resolve().is_relative_to(ROOT), f"{base} is inside the checkout"
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "out", "build", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", ".hypothesis"))
    # No network: the build uses this venv's setuptools (the test extra pins one new enough).
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
          "-w", str(base / "dist"), str(src)])
    (wheel,) = (base / "dist").glob("*.whl")
    venv = base / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    _run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--no-deps",
          "--no-index", "-q", str(wheel)])
    site = Path(_run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=base).stdout.strip())
    (site / "checkout-venv-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return Installed(base, wheel, venv, site)


def _daemon_configs(folder: Path) -> list[Path]:
    """The daemon configs among a folder's TOML files: every table one of the daemon's sections."""
    out = []
    for p in sorted(folder.glob("*.toml")):
        tables = set(tomllib.loads(p.read_text()))
        if tables and tables <= DAEMON_SECTIONS:
            out.append(p)
    return out


def _uses_can(path: Path) -> bool:
    doc = tomllib.loads(path.read_text())
    return doc.get("depth", {}).get("source") == "CAN" or doc.get("outputs", {}).get("actuators") == "can"


def test_a_relative_file_is_read_beside_the_config_then_from_the_shipped_data(tmp_path):
    cfg, name = tmp_path / "bridge.toml", "zenoh-shore-router.json5"
    assert resolve_beside(name, cfg) == CONFIG_DIR / name
    (tmp_path / name).write_text("{}\n")
    assert resolve_beside(name, cfg) == tmp_path / name
    assert resolve_beside("absent.json5", cfg) == tmp_path / "absent.json5"      # the refusal names this one
    assert resolve_beside(tmp_path / "elsewhere.json5", cfg) == tmp_path / "elsewhere.json5"


def test_the_wheel_carries_every_module_of_the_checkout(installed):
    # A subpackage left out of pyproject's list installs without error and fails at its first
    # import on the vehicle: every .py file under the three packages must be in the wheel.
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    modules = sorted(str(p.relative_to(ROOT)) for top in ("bridge", "controller", "sim")
                     for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)
    assert "controller/parts/preview.py" in modules
    assert [m for m in modules if m not in names] == []
    r = installed.run("python", "-c", "import controller.parts, controller.ardusub, controller.composed")
    assert r.returncode == 0, r.stderr


def test_the_wheel_carries_the_shipped_data_as_bridge_shipped_and_no_top_level_config(installed):
    names = zipfile.ZipFile(installed.wheel).namelist()
    data = sorted(n.removeprefix("bridge/shipped/") for n in names
                  if n.startswith("bridge/shipped/") and not n.endswith(".py"))
    assert data == SHIPPED_NAMES
    assert "bridge/shipped/__init__.py" in names
    assert not [n for n in names if n.startswith("config/")]
    assert not (installed.site / "config").exists()


def test_the_commands_import_the_wheel_not_the_checkout(installed):
    probe = ("import importlib.util, json, bridge, controller, sim, bridge.common.config as c; "
             "print(json.dumps({'files': [bridge.__file__, controller.__file__, sim.__file__], "
             "'config_dir': str(c.CONFIG_DIR), 'top_level_config': importlib.util.find_spec('config') is not None}))")
    r = installed.run("python", "-c", probe)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    for f in got["files"]:
        assert Path(f).is_relative_to(installed.site), got
    assert Path(got["config_dir"]) == installed.shipped
    assert not got["top_level_config"]


def test_scenario_with_the_default_vehicle_flies_as_in_the_checkout(installed):
    r = installed.run("depth-sim", "scenario", "paper-neutral")
    assert r.returncode == 0, r.stderr
    here = _run([sys.executable, "-m", "sim.cli", "scenario", "paper-neutral"], cwd=ROOT)
    # The figures, not the run's speed (the "(N x real time)" at the end of the line).
    figures = [re.sub(r"\s*\([^)]*real time\)", "", line) for line in (r.stdout, here.stdout)]
    assert "paper-neutral" in figures[0] and figures[0] == figures[1]


def test_check_passes_on_every_shipped_daemon_config(installed, hub):
    configs = _daemon_configs(installed.shipped)
    assert {p.name for p in configs} >= {"bridge.toml", "bridge-can.toml", "bridge-zenoh.toml"}
    for cfg in configs:
        if _uses_can(cfg):
            # The shipped file with only the hub's port changed, in a folder without the DBC:
            # dbc_file = "auv.dbc" resolves to the shipped DBC.
            cfg = harness.write_config(installed.base / cfg.name, base=cfg, can={"port": hub.port})
            assert not (cfg.parent / "auv.dbc").exists()
        r = installed.run("depth-bridge", "check", "--config", str(cfg))
        assert r.returncode == 0, f"{cfg}: {r.stderr}"
        assert r.stdout.startswith(f"{cfg}: ok")


def test_init_writes_the_shipped_files_refuses_to_overwrite_and_the_copies_pass_check(installed, hub):
    dest = installed.base / "etc-depth-bridge"
    r = installed.run("depth-bridge", "init", str(dest))
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"wrote {dest / n}" for n in SHIPPED_NAMES]
    for n in SHIPPED_NAMES:
        assert (dest / n).read_bytes() == (installed.shipped / n).read_bytes()

    edited = dest / "bridge.toml"
    edited.write_text(edited.read_text() + "\n# edited\n")
    again = installed.run("depth-bridge", "init", str(dest))
    assert again.returncode == 2 and again.stdout == ""
    assert "already exist" in again.stderr and "--force" in again.stderr and str(edited) in again.stderr
    assert edited.read_text().endswith("# edited\n")
    forced = installed.run("depth-bridge", "init", "--force", str(dest))
    assert forced.returncode == 0 and forced.stdout == r.stdout
    assert edited.read_bytes() == (installed.shipped / "bridge.toml").read_bytes()

    copies = _daemon_configs(dest)
    assert [p.name for p in copies] == [p.name for p in _daemon_configs(installed.shipped)]
    for cfg in copies:
        if _uses_can(cfg):          # the hub's port changed in place: the DBC beside the copy is read
            text = cfg.read_text()
            assert "port = 29536" in text
            cfg.write_text(text.replace("port = 29536", f"port = {hub.port}"))
        c = installed.run("depth-bridge", "check", "--config", str(cfg))
        assert c.returncode == 0, f"{cfg}: {c.stderr}"


def test_vehicle_and_a_short_run_of_the_daemon_on_an_init_copy(installed, tmp_path):
    h = installed.run("depth-sim", "vehicle", "--help")
    assert h.returncode == 0 and "usage: depth-sim vehicle" in h.stdout
    w = installed.run("depth-watch", "--help")
    assert w.returncode == 0 and "usage: depth-watch" in w.stdout

    dest = tmp_path / "conf"
    assert installed.run("depth-bridge", "init", str(dest)).returncode == 0
    port = harness.free_udp_port()
    cfg = harness.write_config(dest / "bridge.toml", base=dest / "bridge.toml",
                            mavlink={"endpoint": f"udpout:127.0.0.1:{port}"})
    speedup, duration_s = 10.0, 20.0
    vlog, blog, vjson, trace = (tmp_path / n for n in ("vehicle.log", "bridge.log", "vehicle.json", "bridge.csv"))
    vehicle = installed.start("depth-sim", "vehicle", "--endpoint", f"udpin:127.0.0.1:{port}",
                              "--speedup", str(speedup), "--json", str(vjson), log=vlog)
    bridge = None
    try:
        # Its ready line: the vehicle has opened its endpoint and logs what it flies.
        assert harness.wait_for(lambda: re.search(r"vehicle \d+/\d+ on ", vlog.read_text()) or vehicle.poll() is not None,
                             STEP_TIMEOUT_S), vlog.read_text()
        assert vehicle.poll() is None, vlog.read_text()
        bridge = installed.start("depth-bridge", "run", "--config", str(cfg), "--speedup", str(speedup),
                                 "--duration", str(duration_s), "--trace", str(trace), log=blog)
        bridge.wait(STEP_TIMEOUT_S)
        assert bridge.returncode == 0, blog.read_text()
    finally:
        if bridge is not None:
            harness.stop(bridge)
        vrc = harness.stop(vehicle)
    assert vrc == 0, vlog.read_text()
    rows = harness.read_trace(trace)
    in_control = [u for u in rows["u_c_n"] if math.isfinite(u)]
    assert in_control, blog.read_text()
    assert rows["t_s"][-1] <= duration_s + 1e-6
    summary = json.loads(vjson.read_text())
    assert summary, vlog.read_text()
