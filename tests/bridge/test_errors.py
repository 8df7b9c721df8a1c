"""One exception tree (bridge/common/errors.py): every error class of bridge/ and sim/ is there, under BridgeError."""
from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

from bridge.common import errors

ROOT = Path(__file__).resolve().parents[2]
TREE = [c for _, c in inspect.getmembers(errors, inspect.isclass) if c.__module__ == errors.__name__]


def _exception_classes_defined(path: Path) -> list[str]:
    """Classes whose bases name an exception (``...Error``, ``...Exception``, a class of errors.py)."""
    own = {c.__name__ for c in TREE}
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ClassDef):
            bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
            if any(b.endswith(("Error", "Exception")) or b in own for b in bases):
                out.append(node.name)
    return out


def test_no_error_class_is_defined_outside_the_tree():
    stray = []
    for folder in ("bridge", "sim"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path == Path(errors.__file__).resolve():
                continue
            stray += [f"{path.relative_to(ROOT)}: {name}" for name in _exception_classes_defined(path)]
    assert not stray, "error classes outside bridge/common/errors.py:\n" + "\n".join(stray)


@pytest.mark.parametrize("cls", TREE, ids=lambda c: c.__name__)
def test_every_error_is_a_bridge_error(cls):
    assert issubclass(cls, errors.BridgeError)


def test_the_built_in_bases_callers_catch_are_kept():
    for cls in (errors.ConfigError, errors.OptionError, errors.EndpointError, errors.CanBusError,
                errors.SigningKeyError, errors.OutputError, errors.CommandError):
        assert issubclass(cls, ValueError), cls
    for cls in (errors.AlreadyRunning, errors.SessionError):
        assert issubclass(cls, RuntimeError), cls
    assert issubclass(errors.OptionError, errors.ConfigError)
    assert issubclass(errors.CanBusError, errors.EndpointError)
    assert issubclass(errors.SigningKeyError, errors.EndpointError)
