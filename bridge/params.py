"""The daemon's parameters as seen over the MAVLink PARAM protocol.

The table maps each MAVLink name (at most 16 characters) to a config key;
the allowed range is the config schema's, so a GCS and a config file are
held to the same limits.
"""
from __future__ import annotations

from dataclasses import dataclass

from controller.design import ALLOCATIONS
from .common.config import Key
from .daemon_config import SCHEMA

_SECTIONS = {s.name: s for s in SCHEMA}


@dataclass(frozen=True)
class ParamDef:
    name: str
    section: str
    key: str
    writable: bool = True
    enum: tuple[str, ...] | None = None      # value is the index into enum

    @property
    def schema(self) -> Key:
        return _SECTIONS[self.section].key(self.key)


PARAMS: tuple[ParamDef, ...] = (
    ParamDef("CTL_K_PI", "controller", "k_pi"),
    ParamDef("CTL_TAU_PI", "controller", "tau_pi_s"),
    ParamDef("CTL_TAU_F", "controller", "tau_f_s"),
    ParamDef("CTL_K_TANK", "controller", "k_tank_1_s"),
    ParamDef("CTL_AW_POLE", "controller", "aw_pole_1_s"),
    ParamDef("CTL_F_LIM", "controller", "force_limit_n"),            # 0: the actuators' authority
    ParamDef("CTL_ALLOC", "controller", "allocation", enum=ALLOCATIONS),
    ParamDef("CTL_RATE_HZ", "controller", "rate_hz", writable=False),
    ParamDef("ACT_ALPHA1", "actuators", "alpha1_kg_s"),
    ParamDef("ACT_ALPHA2", "actuators", "alpha2_n"),
    ParamDef("SP_DEPTH", "setpoint", "depth_m"),
    ParamDef("SP_MIN", "setpoint", "min_m"),
    ParamDef("SP_MAX", "setpoint", "max_m"),
    ParamDef("FS_MAX_DEPTH", "failsafe", "max_depth_m"),
    ParamDef("FS_DEPTH_TMO", "depth", "timeout_s"),
    ParamDef("FS_HB_TMO", "failsafe", "heartbeat_timeout_s"),
)
BY_NAME = {p.name: p for p in PARAMS}


def to_wire(p: ParamDef, value) -> float:
    if p.enum is not None:
        return float(p.enum.index(value))
    if value is None:
        return 0.0
    return float(value)


def from_wire(p: ParamDef, x: float):
    """The config value for a wire value, or raise ValueError saying why it is refused."""
    if not p.writable:
        raise ValueError(f"{p.name} is read-only")
    if x != x or x in (float("inf"), float("-inf")):
        raise ValueError(f"{p.name} = {x}: not a finite number")
    if p.enum is not None:
        i = int(round(x))
        if i != x or not 0 <= i < len(p.enum):
            raise ValueError(f"{p.name} = {x:g}: allowed 0..{len(p.enum) - 1} ({', '.join(p.enum)})")
        return p.enum[i]
    k = p.schema
    if k.nullable and x == 0.0:
        return None
    if k.min is not None and x < k.min or k.max is not None and x > k.max:
        raise ValueError(f"{p.name} = {x:g}: allowed {k.min:g}..{k.max:g}")
    return int(x) if k.type is int else float(x)
