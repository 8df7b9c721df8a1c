"""TOML configuration: a schema as data, checked in one place.

A bad file is refused at start with the file, the key, the value and what
is allowed.  Both the daemon and the simulator read their files through
this module, so one vehicle file means the same thing to both.
"""
from __future__ import annotations

import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from .errors import ConfigError

REQUIRED = object()


def _shipped_dir() -> Path:
    """The folder of the shipped configs: the package bridge.shipped, found with importlib.resources.

    pyproject.toml installs the repository's config/ as bridge.shipped; an
    editable install maps the package to config/ itself, so a checkout reads
    its own files.  A checkout that is only on sys.path, not installed, has
    nothing mapping that name, and its config/ is found beside bridge/.
    """
    from importlib import resources
    try:
        where = resources.files("bridge.shipped")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "config"
    return Path(where)      # pip installs packages as folders on disk, never zipped


CONFIG_DIR = _shipped_dir()
# The kinds of file shipped in CONFIG_DIR, as pyproject.toml's package-data for bridge.shipped:
# daemon and vehicle configs, the DBC, the Zenoh json5 files and the systemd unit.
SHIPPED_SUFFIXES = (".toml", ".dbc", ".json5", ".service")


def shipped_files() -> list[Path]:
    """The shipped data files in CONFIG_DIR, sorted by name (what `depth-bridge init` copies)."""
    return sorted(p for p in CONFIG_DIR.iterdir() if p.is_file() and p.suffix in SHIPPED_SUFFIXES)


def resolve_beside(name: str | Path, config_path: str | Path | None) -> Path:
    """A file a config names (the [zenoh] config_file; dbc.resolve_dbc does the same for the DBC):
    as given if absolute, else beside that config file, else in the shipped data (CONFIG_DIR); if
    neither holds it, the path beside the config, so a refusal names the file the reader would look for."""
    p = Path(name)
    if p.is_absolute():
        return p
    if config_path is None:
        return CONFIG_DIR / p
    beside = Path(config_path).parent / p
    if beside.exists() or not (CONFIG_DIR / p).exists():
        return beside
    return CONFIG_DIR / p


@dataclass(frozen=True)
class Key:
    name: str
    type: type | tuple[type, ...]
    default: Any = REQUIRED
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    doc: str = ""
    nullable: bool = False
    item_type: type | None = None      # for lists

    def allowed(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        tname = _type_name(self.type)
        if self.item_type is not None:
            tname = f"a list of {_type_name(self.item_type)}"
        if self.min is not None and self.max is not None:
            return f"{tname} in [{self.min:g}, {self.max:g}]"
        if self.min is not None:
            return f"{tname} >= {self.min:g}"
        if self.max is not None:
            return f"{tname} <= {self.max:g}"
        return tname


@dataclass(frozen=True)
class Section:
    name: str
    keys: tuple[Key, ...]
    required: bool = False
    doc: str = ""

    def key(self, name: str) -> Key:
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(name)


def _type_name(t) -> str:
    if isinstance(t, tuple):
        return " or ".join(_type_name(x) for x in t)
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false",
            list: "a list"}.get(t, t.__name__)


def _check_value(where: str, k: Key, value: Any) -> Any:
    def bad(problem: str) -> ConfigError:
        return ConfigError(f"{where}{k.name} = {value!r}: {problem}; allowed: {k.allowed()}")

    if value is None or (k.nullable and value == "auto"):
        if k.nullable:
            return None
        raise bad("a value is required")
    want = k.type if isinstance(k.type, tuple) else (k.type,)
    # TOML integers are accepted where a float is wanted; bools never pass as numbers.
    if isinstance(value, bool) and bool not in want:
        raise bad("wrong type")
    if float in want and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:            # TOML integers have no size limit in tomllib
            raise bad("not a finite number") from None
    if not isinstance(value, want):
        raise bad("wrong type")
    if isinstance(value, float) and not math.isfinite(value):
        raise bad("not a finite number")
    if k.choices is not None and value not in k.choices:
        raise bad("not an allowed choice")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if k.min is not None and value < k.min:
            raise bad("below the minimum")
        if k.max is not None and value > k.max:
            raise bad("above the maximum")
    if isinstance(value, list) and k.item_type is not None:
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, k.item_type):
                raise bad(f"item {i} is not {_type_name(k.item_type)}")
            if k.min is not None and item < k.min or k.max is not None and item > k.max:
                raise bad(f"item {i} out of range")
    return value


def validate(data: dict, schema: Iterable[Section], source: str) -> dict[str, dict[str, Any]]:
    """Check a parsed TOML document against the schema and fill in defaults."""
    sections = {s.name: s for s in schema}
    out: dict[str, dict[str, Any]] = {}
    for name in data:
        if name not in sections:
            raise ConfigError(f"{source}: unknown section [{name}]; known sections: "
                              + ", ".join(f"[{n}]" for n in sections))
        if not isinstance(data[name], dict):
            raise ConfigError(f"{source}: {name} must be a section [{name}], got {data[name]!r}")
    for name, sec in sections.items():
        given = data.get(name)
        if given is None and sec.required:
            raise ConfigError(f"{source}: missing required section [{name}]")
        given = given or {}
        where = f"{source}: [{name}] "
        known = {k.name for k in sec.keys}
        for key in given:
            if key not in known:
                raise ConfigError(f"{where}unknown key {key!r}; known keys: " + ", ".join(sorted(known)))
        vals: dict[str, Any] = {}
        for k in sec.keys:
            if k.name in given:
                vals[k.name] = _check_value(where, k, given[k.name])
            elif k.default is REQUIRED:
                if name not in data and not sec.required:
                    vals[k.name] = None
                    continue
                raise ConfigError(f"{where}missing required key {k.name!r} ({k.allowed()})")
            else:
                vals[k.name] = k.default
        out[name] = vals
    return out


MAX_CONFIG_BYTES = 1 << 20      # a config (TOML, profile CSV) larger than this is refused, not read


def file_kind(mode: int) -> str:
    """What a stat mode is, in words: for a refusal that says why a path is not usable."""
    for test, name in ((stat.S_ISREG, "regular file"), (stat.S_ISDIR, "directory"),
                       (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
                       (stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISSOCK, "socket"), (stat.S_ISLNK, "symlink")):
        if test(mode):
            return name
    return "special file"


def read_regular_file(path: str | Path, what: str, max_bytes: int = MAX_CONFIG_BYTES) -> bytes:
    """The bytes of a regular file of at most max_bytes, or ConfigError("<path>: ...") saying why not.

    A device (/dev/zero: endless) or a FIFO (blocks until a writer comes) is
    refused from os.stat before it is opened; the open is non-blocking and
    checked again with fstat, so a FIFO put in its place between the two does
    not hang the program either, and at most max_bytes + 1 bytes are read.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        raise ConfigError(f"{p}: no such {what}") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the {what}: {e.strerror or e}") from None

    def check(st) -> None:
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{p}: is a directory, not a {what}")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{p}: is a {file_kind(st.st_mode)}, not a regular file; the {what} must be "
                              f"a regular file")
        if st.st_size > max_bytes:
            raise ConfigError(f"{p}: is {st.st_size} bytes; allowed: a {what} of at most {max_bytes} bytes")

    check(st)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such {what}") from None
    except OSError as e:                 # unreadable: permissions, ...
        raise ConfigError(f"{p}: cannot read the {what}: {e.strerror or e}") from None
    with os.fdopen(fd, "rb") as f:
        check(os.fstat(f.fileno()))
        try:
            data = f.read(max_bytes + 1)
        except OSError as e:
            raise ConfigError(f"{p}: cannot read the {what}: {e.strerror or e}") from None
    if len(data) > max_bytes:            # it grew after the stat
        raise ConfigError(f"{p}: is over {max_bytes} bytes; allowed: a {what} of at most {max_bytes} bytes")
    return data


def load_toml(path: str | Path) -> dict:
    p = Path(path)
    data = read_regular_file(p, "config file")
    if data.startswith(b"\xef\xbb\xbf"):
        # Some editors save one; tomllib then says only "Invalid statement (at line 1, column 1)".
        raise ConfigError(f"{p}: not valid TOML: the file starts with a byte-order mark (EF BB BF); "
                          f"allowed: UTF-8 without a BOM (save it again as plain UTF-8)")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: not UTF-8 text ({e.reason} at byte {e.start})") from None


def load(path: str | Path, schema: Iterable[Section]) -> dict[str, dict[str, Any]]:
    return validate(load_toml(path), schema, str(path))


# --- the sections shared by the daemon and the simulator --------------------

def _option_keys(section: str) -> tuple[Key, ...]:
    """One Key per controller option of the section, from its declaration (controller/options.py)."""
    from controller.design import OPTIONS
    return tuple(Key(o.name, o.type, o.default, o.min, o.max, o.choices, o.doc, o.nullable)
                 for o in OPTIONS if o.section == section)


CONTROLLER = Section("controller", _option_keys("controller"))
ACTUATORS = Section("actuators", _option_keys("actuators"))


def controller_params(cfg: dict[str, dict[str, Any]], source: str = "config"):
    """ControllerParams from the [controller] and [actuators] sections (a key left out: its default)."""
    from controller.design import OPTIONS, ControllerParams
    a = cfg["actuators"]
    if a["pwm_max_pct"] % a["pwm_step_pct"]:
        raise ConfigError(f"{source}: [actuators] pwm_max_pct = {a['pwm_max_pct']} is not a multiple of "
                          f"pwm_step_pct = {a['pwm_step_pct']}")
    values = {o.name: cfg[o.section].get(o.name, o.default) for o in OPTIONS}
    lo, hi, m0 = values["tank_min_kg"], values["tank_max_kg"], values["tank_initial_kg"]
    if not lo < hi:
        raise ConfigError(f"{source}: [actuators] tank_max_kg = {hi} must be above tank_min_kg = {lo}")
    if not lo <= m0 <= hi:
        raise ConfigError(f"{source}: [actuators] tank_initial_kg = {m0} is outside [tank_min_kg, tank_max_kg] "
                          f"= [{lo:g}, {hi:g}]")
    return ControllerParams(**values)


def check_design(cfg: dict, source: str):
    """Build the controller's design and refuse it, naming the file, if it is not sound.

    The controller the parameters select (controller.make_controller) is
    built once, so an option set it would refuse (the complementary check
    of the weights, a feedforward without a model, ...) is refused here,
    at load time, with the file named.
    """
    from controller import make_controller
    from controller.design import ComplementaryError, make_discrete
    params = controller_params(cfg, source)
    try:
        make_discrete(params)
    except ComplementaryError as e:
        raise ConfigError(f"{source}: [controller] {e}") from None
    try:
        make_controller(params)
    except ValueError as e:
        raise ConfigError(f"{source}: [controller] {e}") from None
    return params
