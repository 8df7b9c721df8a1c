"""The layers: the simulator imports the floor (bridge.common) and the controller, never the daemon's own modules.

Both ends of a link (the daemon in bridge/, the simulated vehicle in sim/)
share what they must agree on through bridge/common/: the codecs, the
config schema engine, the clock, the errors.  A simulator module that
imported the daemon's modules (its config, its transports, its loop) would
test the daemon against itself.  The imports are read from the source
(ast), function-level imports included, so nothing is imported here.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FLOOR = "bridge.common"

# sim/reference.py writes docs/config-reference.md and docs/parameters.md: it documents the
# daemon's own schema and parameter table, so it reads them where they are defined.
ALLOWED = {
    "sim/reference.py": {"bridge.daemon_config", "bridge.params"},
}


def imported_modules(path: Path, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file; ``from P import m`` counts as P.m
    when P is a package of this project (m may be a module)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if (ROOT / mod.replace(".", "/")).is_dir():          # a package: its names may be modules
                out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, mod))
    return out


def _bridge_modules_outside_floor(path: Path, package: str) -> list[str]:
    rel = path.relative_to(ROOT).as_posix()
    bad = []
    for line, mod in imported_modules(path, package):
        if mod != "bridge" and not mod.startswith("bridge."):
            continue
        if mod == FLOOR or mod.startswith(FLOOR + "."):
            continue
        if mod in ALLOWED.get(rel, ()):
            continue
        bad.append(f"{rel}:{line}: imports {mod}")
    return bad


def test_the_simulator_imports_only_the_floor_of_bridge():
    files = sorted((ROOT / "sim").glob("*.py"))
    assert files
    bad = [b for f in files for b in _bridge_modules_outside_floor(f, "sim")]
    assert not bad, "the simulator imports the daemon's own modules:\n" + "\n".join(bad)


def test_the_floor_imports_nothing_of_the_daemon():
    files = sorted((ROOT / "bridge" / "common").glob("*.py"))
    assert files
    bad = [b for f in files for b in _bridge_modules_outside_floor(f, FLOOR)]
    assert not bad, "the floor imports the daemon's own modules:\n" + "\n".join(bad)


def test_the_allowed_exceptions_are_still_needed():
    """An exception that no longer matches an import is stale: remove it rather than keep it."""
    for rel, mods in ALLOWED.items():
        found = {m for _, m in imported_modules(ROOT / rel, rel.split("/")[0])}
        assert mods <= found, f"{rel}: {sorted(mods - found)} are allowed but no longer imported"


def test_the_check_sees_an_import_of_the_daemon(tmp_path):
    """The parser catches the forms an import can take (so a passing check means something)."""
    p = tmp_path / "probe.py"
    p.write_text("import bridge.daemon\nfrom bridge import daemon_config\nfrom bridge.transports.can import X\n"
                 "def f():\n    from bridge.common.dbc import CanMap\n    from bridge.failsafe import HOLD\n")
    mods = [m for _, m in imported_modules(p, "sim")]
    assert mods == ["bridge.daemon", "bridge.daemon_config", "bridge.transports.can", "bridge.common.dbc",
                    "bridge.failsafe"]
