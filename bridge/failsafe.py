"""Failsafes as a small pure state machine: causes, actions, hysteresis.

Each tick the daemon reports what it sees (sample age, depth, autopilot
heartbeat age, how long the depth reading has not changed).  A cause
becomes active at once when its limit is crossed; it clears only after its
condition has been clear for ``recovery_s`` (and, for the maximum depth,
once the vehicle is ``hysteresis_m`` above the limit).  The action in force
is the most severe of the active ones.

``update`` runs every tick, so it allocates nothing unless a cause changes
state (measured in ``make bench``, section tick).
"""
from __future__ import annotations

from dataclasses import dataclass

ACTIONS = ("warn", "neutral", "surface")        # what a config may choose, in order of severity
# "hold": thrust neutral and the controller frozen (not reset) while the vehicle is not
# the daemon's to fly; it ranks between warn and neutral and is never a config choice.
HOLD = "hold"
_RANK = {a: i for i, a in enumerate(("warn", HOLD, "neutral", "surface"))}
CAUSES = ("depth_stale", "depth_over_max", "heartbeat_lost", "depth_frozen")
# Causes decided outside this machine (from the autopilot's own state), set with set_external:
# they enter and clear at once, with no recovery delay, since each is a state the autopilot
# reports, not a noisy measurement.
VEHICLE_CAUSES = ("vehicle_disarmed", "vehicle_mode", "pilot_override")
SOURCE_CAUSES = ("depth_source_suspect",)
ALL_CAUSES = CAUSES + VEHICLE_CAUSES + SOURCE_CAUSES
# The action in force as a number (the trace's failsafe column, the CAN heartbeat's signal):
# bridge/common/dbc.py's FAILSAFE_CODES.
_NONE: tuple = ()


@dataclass(frozen=True)
class FailsafeConfig:
    depth_timeout_s: float = 1.0
    depth_action: str = "surface"
    max_depth_m: float = 100.0
    max_depth_hysteresis_m: float = 1.0
    max_depth_action: str = "surface"
    heartbeat_timeout_s: float = 3.0
    heartbeat_action: str = "neutral"
    recovery_s: float = 2.0
    startup_timeout_s: float = 10.0
    frozen_timeout_s: float = 0.0                 # 0: the stuck-sensor check is off
    frozen_action: str = "surface"


@dataclass(frozen=True)
class Transition:
    cause: str
    entered: bool          # True: entry, False: exit
    detail: str


class Failsafes:
    def __init__(self, cfg: FailsafeConfig):
        self.cfg = cfg
        self.active: dict[str, bool] = {c: False for c in ALL_CAUSES}
        self._clear_since: dict[str, float | None] = {c: None for c in ALL_CAUSES}
        self.entries = {c: 0 for c in ALL_CAUSES}
        self._worst: str | None = None
        self.reconfigure(cfg)

    def _action_of(self, cause: str) -> str:
        return self._actions[cause]

    def reconfigure(self, cfg: FailsafeConfig) -> None:
        """New limits and actions (a parameter write); the state carries over."""
        self.cfg = cfg
        self._actions = {"depth_stale": cfg.depth_action, "depth_over_max": cfg.max_depth_action,
                         "heartbeat_lost": cfg.heartbeat_action, "depth_frozen": cfg.frozen_action,
                         "depth_source_suspect": cfg.depth_action}
        for c in VEHICLE_CAUSES:
            self._actions[c] = HOLD
        self._recompute()

    def set_external(self, cause: str, on: bool, detail: str) -> Transition | None:
        """A vehicle or source cause the daemon decided; the transition, or None if no change."""
        if self.active[cause] == on:
            return None
        self.active[cause] = on
        if on:
            self.entries[cause] += 1
        self._recompute()
        return Transition(cause, on, detail)

    def holding(self, cause: str) -> bool:
        return self.active[cause]

    def action(self) -> str | None:
        """The most severe action among active causes, or None (normal control)."""
        return self._worst

    def _recompute(self) -> None:
        worst = None
        for cause, on in self.active.items():
            if on:
                a = self._actions[cause]
                if worst is None or _RANK[a] > _RANK[worst]:
                    worst = a
        self._worst = worst

    def update(self, now_s: float, sample_age_s: float | None, depth_m: float | None,
               heartbeat_age_s: float | None, frozen_s: float | None = None):
        """Advance the state machine one tick; returns the transitions (usually none)."""
        c = self.cfg
        seen = None                   # what the details report, built only on a transition
        out = _NONE
        stale = sample_age_s is None or sample_age_s > c.depth_timeout_s
        e = self._step("depth_stale", stale, not stale, now_s)
        if e is not None:
            seen = (sample_age_s, depth_m, heartbeat_age_s, frozen_s)
            out += (Transition("depth_stale", e, self._detail("depth_stale", *seen)),)
        if depth_m is not None or self.active["depth_over_max"]:
            over = depth_m is not None and depth_m > c.max_depth_m and not stale
            under = depth_m is not None and depth_m < c.max_depth_m - c.max_depth_hysteresis_m
            e = self._step("depth_over_max", over, under, now_s)
            if e is not None:
                seen = seen or (sample_age_s, depth_m, heartbeat_age_s, frozen_s)
                out += (Transition("depth_over_max", e, self._detail("depth_over_max", *seen)),)
        hb_lost = heartbeat_age_s is None or heartbeat_age_s > c.heartbeat_timeout_s
        e = self._step("heartbeat_lost", hb_lost, not hb_lost, now_s)
        if e is not None:
            seen = seen or (sample_age_s, depth_m, heartbeat_age_s, frozen_s)
            out += (Transition("heartbeat_lost", e, self._detail("heartbeat_lost", *seen)),)
        if c.frozen_timeout_s > 0:
            frozen = frozen_s is not None and frozen_s > c.frozen_timeout_s and not stale
            moving = frozen_s is not None and frozen_s <= c.frozen_timeout_s and not stale
            e = self._step("depth_frozen", frozen, moving, now_s)
            if e is not None:
                seen = seen or (sample_age_s, depth_m, heartbeat_age_s, frozen_s)
                out += (Transition("depth_frozen", e, self._detail("depth_frozen", *seen)),)
        if out:
            self._recompute()
        return out

    def _step(self, cause: str, trigger: bool, clear: bool, now_s: float) -> bool | None:
        """One cause's hysteresis: True on entry, False on exit, None when nothing changed."""
        if not self.active[cause]:
            if trigger:
                self.active[cause] = True
                self._clear_since[cause] = None
                self.entries[cause] += 1
                return True
        elif clear:
            since = self._clear_since[cause]
            if since is None:
                since = self._clear_since[cause] = now_s
            if now_s - since >= self.cfg.recovery_s:
                self.active[cause] = False
                self._clear_since[cause] = None
                return False
        elif self._clear_since[cause] is not None:
            self._clear_since[cause] = None
        return None

    def _detail(self, cause, age, depth, hb_age, frozen_s) -> str:
        c = self.cfg
        if cause == "depth_stale":
            a = "none" if age is None else f"{age:.2f} s"
            return f"depth sample age {a} (limit {c.depth_timeout_s:g} s)"
        if cause == "depth_over_max":
            return f"depth {depth:.2f} m (limit {c.max_depth_m:g} m)" if depth is not None else "depth unknown"
        if cause == "depth_frozen":
            f = "unknown" if frozen_s is None else f"{frozen_s:.2f} s"
            return f"depth reading unchanged for {f} (limit {c.frozen_timeout_s:g} s)"
        a = "none" if hb_age is None else f"{hb_age:.1f} s"
        return f"autopilot heartbeat age {a} (limit {c.heartbeat_timeout_s:g} s)"
