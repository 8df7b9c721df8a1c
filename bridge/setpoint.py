"""Where the depth setpoint comes from: fixed, a CSV profile, the paper's profile, or MAVLink."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from controller.profiles import PiecewiseLinear, constant, paper_profile
from .common.config import read_regular_file
from .common.errors import ConfigError


def load_profile_csv(path: Path, where: str = "", limits: tuple[float, float] | None = None) -> PiecewiseLinear:
    """A CSV with a header row and columns time_s, depth_m.

    A refusal is "<where><path>: <why>"; the daemon's config passes the file
    and key that name the profile as ``where``.  The profile is read as a
    config is (config.read_regular_file): a regular file, of bounded size.
    With ``limits`` (the config's [setpoint] min_m, max_m) a depth outside
    them is refused with its line: a setpoint is never clamped into range.
    """
    try:
        data = read_regular_file(path, "setpoint profile")
    except ConfigError as e:
        raise ConfigError(f"{where}{e}") from None
    try:
        rows = list(csv.reader(io.StringIO(data.decode("utf-8"), newline="")))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{where}{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except csv.Error as e:               # a NUL byte, a field over the csv module's limit, ...
        raise ConfigError(f"{where}{path}: not a CSV file ({e})") from None
    if not rows or [c.strip() for c in rows[0][:2]] != ["time_s", "depth_m"]:
        raise ConfigError(f"{where}{path}: line 1 must be the header 'time_s,depth_m'")
    times, depths = [], []
    for i, row in enumerate(rows[1:], start=2):
        if not row or not "".join(row).strip():
            continue
        try:
            t, z = float(row[0]), float(row[1])
            if not (math.isfinite(t) and math.isfinite(z)):      # a NaN setpoint passes any clamp
                raise ValueError
        except (ValueError, IndexError):
            raise ConfigError(f"{where}{path}: line {i}: {','.join(row)!r} is not two finite numbers") from None
        if limits is not None and not limits[0] <= z <= limits[1]:
            raise ConfigError(f"{where}{path}: line {i}: depth {z:g} m is outside [setpoint] min_m..max_m = "
                              f"{limits[0]:g}..{limits[1]:g}; allowed: every depth within min_m..max_m (a "
                              f"setpoint outside them is refused, never clamped)")
        times.append(t)
        depths.append(z)
    try:
        return PiecewiseLinear(times, depths)
    except ValueError as e:
        raise ConfigError(f"{where}{path}: {e}") from None


class Setpoint:
    """The commanded depth at mission time t, clamped to the configured limits."""

    def __init__(self, cfg):
        sp = cfg["setpoint"]
        self.min_m, self.max_m = sp["min_m"], sp["max_m"]
        self.source = sp["source"]
        if self.source == "paper":
            self._f = paper_profile
        elif self.source == "profile":
            # Read and checked when the config was loaded (DaemonConfig.profile), so `check` refuses
            # what a run would; a stand-in config without it is read here.
            prof = getattr(cfg, "profile", None)
            self._f = prof if prof is not None else load_profile_csv(cfg.profile_path)
        else:
            self._f = constant(sp["depth_m"])
        self.external_m: float | None = None

    def clamp(self, z: float) -> float:
        return min(max(z, self.min_m), self.max_m)

    def planned_range(self) -> tuple[float, float]:
        """The shallowest and deepest setpoint this source will give without a new command: the
        external one in force, the profile's points (linear between them), the paper's 1..5 m,
        or the fixed depth.  The config refuses a range outside [min_m, max_m], so the clamps
        here hold only against a runtime change of the limits, which is refused too."""
        if self.external_m is not None:
            return self.external_m, self.external_m
        if self.source == "paper":
            return 1.0, 5.0
        if isinstance(self._f, PiecewiseLinear):
            return min(self._f.z), max(self._f.z)
        z = self._f(0.0)
        return z, z

    def set_external(self, depth_m: float) -> tuple[float, bool]:
        """A setpoint from outside (MAVLink): stored clamped; returns it and whether it was clamped."""
        z = self.clamp(depth_m)
        self.external_m = z
        return z, z != depth_m

    def __call__(self, t_s: float) -> float:
        if self.external_m is not None:
            return self.external_m
        return self.clamp(self._f(t_s))

    def ahead(self, t_s: float, lead_s: float) -> float | None:
        """The setpoint planned for t + lead, or None where nothing is planned.

        A profile (or the paper's) is known ahead; a fixed setpoint is too (it
        stays).  A setpoint set from outside (MAVLink, Zenoh) has no future:
        None, and a controller that looks ahead uses the current one.
        """
        if self.external_m is not None:
            return None
        return self.clamp(self._f(t_s + lead_s))
