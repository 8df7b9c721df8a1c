"""Failsafes as a small pure state machine: causes, actions, hysteresis.

Each tick the daemon reports what it sees (sample age, depth, autopilot
heartbeat age).  A cause becomes active at once when its limit is crossed;
it clears only after its condition has been clear for ``recovery_s``
(and, for the maximum depth, once the vehicle is ``hysteresis_m`` above
the limit).  The action in force is the most severe of the active ones.
"""
from __future__ import annotations

from dataclasses import dataclass

ACTIONS = ("warn", "neutral", "surface")        # in order of severity
CAUSES = ("depth_stale", "depth_over_max", "heartbeat_lost")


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


@dataclass(frozen=True)
class Transition:
    cause: str
    entered: bool          # True: entry, False: exit
    detail: str


class Failsafes:
    def __init__(self, cfg: FailsafeConfig):
        self.cfg = cfg
        self.active: dict[str, bool] = {c: False for c in CAUSES}
        self._clear_since: dict[str, float | None] = {c: None for c in CAUSES}
        self.entries = {c: 0 for c in CAUSES}

    def _action_of(self, cause: str) -> str:
        c = self.cfg
        return {"depth_stale": c.depth_action, "depth_over_max": c.max_depth_action,
                "heartbeat_lost": c.heartbeat_action}[cause]

    def action(self) -> str | None:
        """The most severe action among active causes, or None (normal control)."""
        worst = None
        for cause, on in self.active.items():
            if on:
                a = self._action_of(cause)
                if worst is None or ACTIONS.index(a) > ACTIONS.index(worst):
                    worst = a
        return worst

    def update(self, now_s: float, sample_age_s: float | None, depth_m: float | None,
               heartbeat_age_s: float | None) -> list[Transition]:
        c = self.cfg
        out: list[Transition] = []
        stale = sample_age_s is None or sample_age_s > c.depth_timeout_s
        over = depth_m is not None and depth_m > c.max_depth_m
        under = depth_m is not None and depth_m < c.max_depth_m - c.max_depth_hysteresis_m
        hb_lost = heartbeat_age_s is None or heartbeat_age_s > c.heartbeat_timeout_s
        tests = {
            # (trigger now, clear condition)
            "depth_stale": (stale, not stale),
            "depth_over_max": (over and not stale, under),
            "heartbeat_lost": (hb_lost, not hb_lost),
        }
        for cause, (trigger, clear) in tests.items():
            if not self.active[cause]:
                if trigger:
                    self.active[cause] = True
                    self._clear_since[cause] = None
                    self.entries[cause] += 1
                    out.append(Transition(cause, True, self._detail(cause, sample_age_s, depth_m, heartbeat_age_s)))
            else:
                if clear:
                    since = self._clear_since[cause]
                    if since is None:
                        since = self._clear_since[cause] = now_s
                    if now_s - since >= c.recovery_s:
                        self.active[cause] = False
                        self._clear_since[cause] = None
                        out.append(Transition(cause, False, self._detail(cause, sample_age_s, depth_m, heartbeat_age_s)))
                else:
                    self._clear_since[cause] = None
        return out

    def _detail(self, cause, age, depth, hb_age) -> str:
        c = self.cfg
        if cause == "depth_stale":
            a = "none" if age is None else f"{age:.2f} s"
            return f"depth sample age {a} (limit {c.depth_timeout_s:g} s)"
        if cause == "depth_over_max":
            return f"depth {depth:.2f} m (limit {c.max_depth_m:g} m)" if depth is not None else "depth unknown"
        a = "none" if hb_age is None else f"{hb_age:.1f} s"
        return f"autopilot heartbeat age {a} (limit {c.heartbeat_timeout_s:g} s)"
