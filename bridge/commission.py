"""The commissioning manoeuvre: a short open-loop excitation the daemon flies in a safe depth band.

Pure: no I/O and no clock (the daemon passes the mission time); it imports the standard library and
the floor's errors only.  PWM is positive down, as everywhere in the daemon.  Two parts:

- ``Schedule``, the excitation as a function of its own time:
  ``step(t) -> (ballast_cmd, pwm_cmd)``, or None where the controller flies
  (the final hold) or past the end.  Phases, in order:

  ``quiet_start``                    neutral, open loop: the sensor's noise, the buoyancy offset's drift
  ``step_down_A``, ``rest_down_A``,  for each A of ``step_pwm_pct``: a thrust step down, a coast to rest,
  ``step_up_A``, ``rest_up_A``       the same step up (the up and down gains, the dead band, M and beta)
  ``prbs_A``, ``rest_prbs_A``        for each A of ``prbs_pwm_pct``: a PRBS of +-A (M, beta, the lag)
  ``inject``, ``inject_hold``,       ballast in, quiet, out, quiet (the flows, the leak, the tank's limits)
  ``eject``, ``eject_hold``
  ``hold``                           the closed-loop controller holds the band's middle

  A step and its opposite carry the same impulse, so for a linear heave
  (M z'' + beta z' = F) the vehicle ends where it started: the steps do not
  walk it out of the band.

- ``Commission``, the manoeuvre around it, stepped once per tick with the
  depth and whether the daemon may fly (no failsafe, a usable sample, the
  vehicle armed in a direct-heave mode):

  ``settle``   the controller brings the vehicle to the band's middle; the excitation starts once the
               depth has stayed within ``settle_tolerance_m`` of it for ``settle_dwell_s``;
  ``excite``   the schedule's phases, one after another;
  ``recover``  the depth left the band, or a failsafe pre-empted: the phase is interrupted, and the
               controller brings the vehicle back to the middle (a settle again).  After a failsafe
               (a passing cause) the interrupted phase starts over.  After a band exit it is not
               flown again (it would leave again), nor is any later phase of its thrust block (steps,
               or PRBS) of the same or a larger amplitude (they go further); the excitation resumes
               with the next phase.  After more than ``max_interruptions`` interruptions the rest of
               the excitation is skipped and the manoeuvre ends with the hold;
  ``done``     neutral; the daemon stops.

Why the controller, not neutral, when the band is left: the excitation
leaves the vehicle moving, and perhaps heavier (water in the tank).
Neutral thrust would let it coast on, and sink on with the water, beyond
the band towards the max-depth failsafe; only the controller brings it
back.  Where the depth itself is not to be trusted, a failsafe holds, and
then the failsafe's action applies, never the excitation.

Every phase start and end, every interruption and the outcome are events
(``take_events``), with the mission time in the text (``t_s=...``) so the
flight log's events line up with its ticks (their ``t_s``).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

from .common.errors import ConfigError

NEUTRAL = (0, 0)
_EPS_S = 1e-9              # mission times are k * period: a phase's end lands on its tick, not one after
EVENT_KINDS = ("commission_phase", "commission_interrupted", "commission_end")

# Fibonacci LFSR taps per register length, the first of each in the table scipy.signal.max_len_seq
# uses (scipy/signal/_max_len_seq.py): with a seed of ones this gives the same sequence.  Written
# here, not imported: the daemon never loads scipy (about 100 MB resident; tests/integration/test_import_cost.py),
# and the generator is ten lines.  tests/bridge/test_commission_plan.py checks it against scipy.
_TAPS = {3: (2,), 4: (3,), 5: (3,), 6: (5,), 7: (6,), 8: (7, 6, 1), 9: (5,), 10: (7,)}
PRBS_ORDERS = tuple(_TAPS)


def max_len_seq(order: int) -> list[int]:
    """The maximum-length sequence of 2**order - 1 bits (0/1) of an ``order``-bit register,
    seeded with ones: scipy.signal.max_len_seq(order)[0]."""
    taps = _TAPS[order]
    state = [1] * order
    seq = []
    idx = 0
    for _ in range(2 ** order - 1):
        feedback = state[idx]
        seq.append(feedback)
        for t in taps:
            feedback ^= state[(t + idx) % order]
        state[idx] = feedback
        idx = (idx + 1) % order
    return seq


def prbs_signs(order: int) -> tuple[int, ...]:
    """The m-sequence as +-1, cyclically shifted so its running sum stays nearest zero.

    Every cyclic shift of an m-sequence is one, with the same spectrum and
    balance (one more +1 than -1).  The running sum is how far the thrust
    has pushed the vehicle (in bit impulses): the shift with the smallest
    largest |running sum| wanders least (the first such shift)."""
    s = [2 * b - 1 for b in max_len_seq(order)]
    n = len(s)
    best, best_k = None, 0
    for k in range(n):
        run, worst = 0, 0
        for i in range(n):
            run += s[(k + i) % n]
            if abs(run) > worst:
                worst = abs(run)
        if best is None or worst < best:
            best, best_k = worst, k
    return tuple(s[best_k:] + s[:best_k])


@dataclass(frozen=True)
class Plan:
    """What the manoeuvre flies: the [commission] section's keys (bridge/daemon_config.py declares and
    documents each, with its default: ``default_plan``), and the [actuators] quantisation."""

    depth_min_m: float
    depth_max_m: float
    settle_tolerance_m: float
    settle_dwell_s: float
    settle_timeout_s: float
    max_interruptions: int
    quiet_s: float
    step_pwm_pct: tuple[int, ...]
    step_s: float
    step_rest_s: float
    prbs_pwm_pct: tuple[int, ...]
    prbs_bit_s: float
    prbs_order: int
    ballast_inject_s: float
    ballast_hold_s: float
    ballast_eject_s: float
    hold_s: float
    pwm_step_pct: int = 10                 # [actuators]: the quantisation the amplitudes must respect
    pwm_max_pct: int = 100

    @property
    def middle_m(self) -> float:
        return 0.5 * (self.depth_min_m + self.depth_max_m)

    def __post_init__(self):
        object.__setattr__(self, "step_pwm_pct", tuple(self.step_pwm_pct))
        object.__setattr__(self, "prbs_pwm_pct", tuple(self.prbs_pwm_pct))
        if not self.depth_min_m < self.depth_max_m:
            raise ValueError(f"depth_min_m = {self.depth_min_m:g} is not shallower than depth_max_m = "
                             f"{self.depth_max_m:g}; allowed: depth_min_m < depth_max_m")
        half = 0.5 * (self.depth_max_m - self.depth_min_m)
        if self.settle_tolerance_m >= half:
            raise ValueError(f"settle_tolerance_m = {self.settle_tolerance_m:g} is not less than half the band "
                             f"({half:g} m); allowed: below {half:g} (the excitation must start inside the band)")
        if self.prbs_order not in _TAPS:
            raise ValueError(f"prbs_order = {self.prbs_order}; allowed: one of {PRBS_ORDERS}")
        for key in ("step_pwm_pct", "prbs_pwm_pct"):
            amps = getattr(self, key)
            if len(set(amps)) != len(amps):
                raise ValueError(f"{key} = {list(amps)}: an amplitude appears twice; allowed: distinct amplitudes "
                                 f"(each names its phases)")
            for a in amps:
                if not 0 < a <= self.pwm_max_pct or a % self.pwm_step_pct:
                    raise ValueError(f"{key} = {list(getattr(self, key))}: {a} is not a PWM level the daemon "
                                     f"sends; allowed: multiples of [actuators] pwm_step_pct = {self.pwm_step_pct} "
                                     f"up to [actuators] pwm_max_pct = {self.pwm_max_pct}")


PLAN_KEYS = tuple(f.name for f in fields(Plan) if f.name not in ("pwm_step_pct", "pwm_max_pct"))


def default_plan(**changes) -> Plan:
    """The plan of the [commission] defaults, with some keys changed."""
    from .daemon_config import COMMISSION
    return Plan(**({k.name: k.default for k in COMMISSION.keys} | changes))


def plan_from_config(cfg, src: str | None = None) -> Plan:
    """The plan of a daemon config (``DaemonConfig``, or anything indexable by section): its
    [commission] section, checked against the config's quantisation, setpoint range and max-depth
    failsafe.  ConfigError names the file, section, key, value and what is allowed.

    Checked here, when a manoeuvre is to be flown, not when the file is loaded: a config that never
    commissions must not be refused for a band its [commission] defaults put below its max depth."""
    src = src or str(getattr(cfg, "path", "config"))
    c, a = cfg["commission"], cfg["actuators"]
    try:
        plan = Plan(**{k: c[k] for k in PLAN_KEYS}, pwm_step_pct=a["pwm_step_pct"], pwm_max_pct=a["pwm_max_pct"])
        Schedule(plan)
    except ValueError as e:
        raise ConfigError(f"{src}: [commission] {e}") from None
    period_s = 1.0 / cfg["controller"]["rate_hz"]
    ticks = plan.prbs_bit_s / period_s
    if plan.prbs_pwm_pct and (ticks < 1.0 - 1e-9 or abs(ticks - round(ticks)) > 1e-6):
        raise ConfigError(f"{src}: [commission] prbs_bit_s = {plan.prbs_bit_s:g} is not a whole number of control "
                          f"periods (1 / [controller] rate_hz = {period_s:g} s); allowed: a multiple of {period_s:g}")
    sp, fs = cfg["setpoint"], cfg["failsafe"]
    if not sp["min_m"] <= plan.depth_min_m or not plan.depth_max_m <= sp["max_m"]:
        raise ConfigError(f"{src}: [commission] depth_min_m..depth_max_m = {plan.depth_min_m:g}..{plan.depth_max_m:g} "
                          f"m is not inside [setpoint] min_m..max_m = {sp['min_m']:g}..{sp['max_m']:g} m; allowed: a "
                          f"band inside the setpoint range (the controller flies the band's middle as its setpoint)")
    if not plan.depth_max_m < fs["max_depth_m"]:
        raise ConfigError(f"{src}: [commission] depth_max_m = {plan.depth_max_m:g} is not shallower than [failsafe] "
                          f"max_depth_m = {fs['max_depth_m']:g}; allowed: a band above the max-depth failsafe")
    return plan


@dataclass(frozen=True)
class Phase:
    name: str
    kind: str              # "quiet", "step", "prbs", "ballast" (open loop) or "hold" (the controller)
    start_s: float         # on the schedule's clock
    duration_s: float
    ballast_cmd: int = 0
    pwm_cmd: int = 0       # a step's PWM; a PRBS's amplitude
    signs: tuple[int, ...] = ()   # a PRBS: +-1 per bit (+1: pwm_cmd, down)
    bit_s: float = 0.0
    block: str = ""        # "step" or "prbs": the thrust block a phase (and the rest after it) belongs to
    amplitude_pct: int = 0  # the block's amplitude for that phase

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def command(self, tau_s: float) -> tuple[int, int] | None:
        """The commands tau_s into the phase (None: the controller's)."""
        if self.kind == "hold":
            return None
        if self.kind == "prbs":
            i = min(int(tau_s / self.bit_s + _EPS_S), len(self.signs) - 1)
            return 0, self.signs[i] * self.pwm_cmd
        return self.ballast_cmd, self.pwm_cmd

    def describe(self) -> str:
        if self.kind == "hold":
            return "kind=hold (closed loop)"
        if self.kind == "prbs":
            return (f"kind=prbs ballast=0 pwm=+-{self.pwm_cmd} bit_s={self.bit_s:g} bits={len(self.signs)}")
        return f"kind={self.kind} ballast={self.ballast_cmd} pwm={self.pwm_cmd}"


class Schedule:
    """The excitation's phases, laid end to end from t = 0; ``step(t)`` is the command at t."""

    def __init__(self, plan: Plan):
        self.plan = plan
        phases: list[Phase] = []

        def add(name, kind, duration_s, **kw):
            if duration_s > 0:
                start = phases[-1].end_s if phases else 0.0
                phases.append(Phase(name, kind, start, duration_s, **kw))

        p = plan
        add("quiet_start", "quiet", p.quiet_s)
        for a in p.step_pwm_pct:
            block = {"block": "step", "amplitude_pct": a}
            add(f"step_down_{a}", "step", p.step_s, pwm_cmd=a, **block)
            add(f"rest_down_{a}", "quiet", p.step_rest_s, **block)
            add(f"step_up_{a}", "step", p.step_s, pwm_cmd=-a, **block)
            add(f"rest_up_{a}", "quiet", p.step_rest_s, **block)
        if p.prbs_pwm_pct:
            signs = prbs_signs(p.prbs_order)
            for a in p.prbs_pwm_pct:
                block = {"block": "prbs", "amplitude_pct": a}
                add(f"prbs_{a}", "prbs", len(signs) * p.prbs_bit_s, pwm_cmd=a, signs=signs, bit_s=p.prbs_bit_s,
                    **block)
                add(f"rest_prbs_{a}", "quiet", p.step_rest_s, **block)
        add("inject", "ballast", p.ballast_inject_s, ballast_cmd=1)
        add("inject_hold", "quiet", p.ballast_hold_s)
        add("eject", "ballast", p.ballast_eject_s, ballast_cmd=-1)
        add("eject_hold", "quiet", p.ballast_hold_s)
        add("hold", "hold", p.hold_s)
        if not phases:
            raise ValueError("the plan has no phase: every duration (quiet_s, step_s, ..., hold_s) is 0 or "
                             "its amplitude list is empty; allowed: at least one phase")
        self.phases: tuple[Phase, ...] = tuple(phases)
        self.total_s = phases[-1].end_s

    def index_at(self, t_s: float) -> int | None:
        """The phase in force at t (its start included, its end not), or None outside [0, total)."""
        if not 0.0 <= t_s < self.total_s:
            return None
        for i, ph in enumerate(self.phases):
            if t_s < ph.end_s:
                return i
        return None

    def step(self, t_s: float) -> tuple[int, int] | None:
        """(ballast_cmd, pwm_cmd) at t on the schedule's clock; None in the hold and outside it."""
        i = self.index_at(t_s)
        if i is None:
            return None
        ph = self.phases[i]
        return ph.command(t_s - ph.start_s)

    def table(self) -> list[str]:
        """One line per phase: for ``depth-bridge commission --show-plan``."""
        return [f"{ph.start_s:8.1f} s  {ph.duration_s:6.1f} s  {ph.name:<16} {ph.describe()}" for ph in self.phases]


class Commission:
    """The manoeuvre's state: settle, excite (phase by phase), recover, done.  One ``tick`` per tick."""

    def __init__(self, plan: Plan):
        self.plan = plan
        self.schedule = Schedule(plan)
        self.setpoint_m = plan.middle_m
        self.state = "settle"
        self.phase_i = 0                  # the phase flown, or the one to fly after a settle
        self.phase_t0 = 0.0               # when it started (mission time)
        self.interruptions = 0
        self.phases_done = 0
        self.excitation_s = 0.0           # open-loop time of the phases that ran to their end
        self.skipped: list[str] = []      # the phases not flown (band exits, too many interruptions)
        self.complete = False
        self.result = ""                  # how it ended, once done
        self._settle_t0: float | None = None
        self._within_since: float | None = None
        self._within_z = 0.0              # the depth where the dwell began
        self._events: list[tuple[str, str, str]] = []
        self._centre_why = f"before phase {self.schedule.phases[0].name}"

    @property
    def done(self) -> bool:
        return self.state == "done"

    @property
    def phase(self) -> Phase | None:
        ph = self.schedule.phases
        return ph[self.phase_i] if self.phase_i < len(ph) else None

    def take_events(self) -> list[tuple[str, str, str]]:
        """(kind, text, severity) of what happened since the last call, oldest first."""
        ev, self._events = self._events, []
        return ev

    def _event(self, kind: str, text: str, severity: str = "info") -> None:
        self._events.append((kind, text, severity))

    # -- the tick -----------------------------------------------------------------
    def tick(self, t_s: float, depth_m: float | None, flying: bool) -> tuple[int, int] | None:
        """This tick's (ballast_cmd, pwm_cmd) in place of the controller's, or None: the controller
        flies (settle, recover, hold) or, when not ``flying``, the failsafe's action applies.

        ``flying``: the daemon would fly the controller this tick (a usable sample, no failsafe, no
        hold, no pilot override).  When it would not, an open-loop phase is interrupted at once."""
        if self.state == "done":
            return NEUTRAL
        if not flying or depth_m is None:
            if self.state == "excite":
                self._interrupt(t_s, "a failsafe or hold pre-empted it", band=False)
            self._within_since = None
            return None
        if self.state != "excite":
            return self._settle(t_s, depth_m)
        ph = self.phase
        p = self.plan
        if ph.kind != "hold" and not p.depth_min_m <= depth_m <= p.depth_max_m:
            self._interrupt(t_s, f"depth {depth_m:.2f} m left the band {p.depth_min_m:g}..{p.depth_max_m:g} m",
                            band=True)
            return None
        while t_s - self.phase_t0 >= ph.duration_s - _EPS_S:
            # The next phase starts when this one was due to end, so the phases keep their lengths
            # (to a tick) however the ticks fall.
            end = self.phase_t0 + ph.duration_s
            self._event("commission_phase", f"phase {ph.name} end t_s={end:.3f} outcome=done")
            self.phases_done += 1
            if ph.kind != "hold":
                self.excitation_s += ph.duration_s
            self.phase_i += 1
            ph = self.phase
            if ph is None:
                if self.skipped:
                    self._finish(t_s, False, self._skipped_text())
                else:
                    self._finish(t_s, True, "complete")
                return NEUTRAL
            self._start_phase(end)
        return ph.command(t_s - self.phase_t0)

    def _centre(self, state: str, why: str) -> None:
        """From the next tick the controller flies to the band's middle: "settle" (before the first
        phase), "recover" (after an interruption)."""
        self.state = state
        self._centre_why = why
        self._settle_t0 = self._within_since = None

    def _settle(self, t_s: float, depth_m: float) -> tuple[int, int] | None:
        """The controller flies to the band's middle; the next (or interrupted) phase starts once there."""
        p = self.plan
        if self._settle_t0 is None:
            self._settle_t0 = t_s
            self._event("commission_centre", f"centring start t_s={t_s:.3f} {self._centre_why}: the controller "
                                             f"flies to {self.setpoint_m:g} m")
        if abs(depth_m - self.setpoint_m) <= p.settle_tolerance_m:
            # Settled: near the middle, and still.  The dwell starts again whenever the depth has moved
            # more than half the tolerance from where it began, so a vehicle coasting through (after
            # the dive, say) is not taken for one at rest: its mean speed over the dwell is under
            # settle_tolerance_m / (2 settle_dwell_s).
            if self._within_since is None or abs(depth_m - self._within_z) > 0.5 * p.settle_tolerance_m:
                self._within_since, self._within_z = t_s, depth_m
            if t_s - self._within_since >= p.settle_dwell_s - _EPS_S:
                self._event("commission_centre", f"centring end t_s={t_s:.3f} after {t_s - self._settle_t0:.1f} s")
                self.state = "excite"
                self._settle_t0 = self._within_since = None
                self._start_phase(t_s)
                return self.phase.command(0.0)
        else:
            self._within_since = None
        if t_s - self._settle_t0 > p.settle_timeout_s:
            self._finish(t_s, False, f"the vehicle did not settle (within settle_tolerance_m = "
                                     f"{p.settle_tolerance_m:g} m of {self.setpoint_m:g} m, and still, for "
                                     f"settle_dwell_s = {p.settle_dwell_s:g} s) in settle_timeout_s = "
                                     f"{p.settle_timeout_s:g} s")
            return NEUTRAL
        return None

    def _start_phase(self, t_s: float) -> None:
        ph = self.phase
        self.phase_t0 = t_s
        self._event("commission_phase", f"phase {ph.name} start t_s={t_s:.3f} duration_s={ph.duration_s:g} "
                                        f"{ph.describe()}")

    def _interrupt(self, t_s: float, why: str, band: bool) -> None:
        ph = self.phase
        phases = self.schedule.phases
        self.interruptions += 1
        self._event("commission_phase", f"phase {ph.name} end t_s={t_s:.3f} outcome=interrupted", "warning")
        i = self.phase_i
        last = len(phases) - 1 if phases[-1].kind == "hold" else len(phases)     # the hold, or the end
        if ph.kind == "hold":
            nxt = i                           # the controller's own phase: flown again
        elif self.interruptions > self.plan.max_interruptions:
            nxt = last
        elif band:
            # Not this phase again, nor a later one of its thrust block at the same or a larger
            # amplitude: each would take the vehicle at least as far.
            nxt = i + 1
            while nxt < last and ph.block and phases[nxt].block == ph.block and \
                    phases[nxt].amplitude_pct >= ph.amplitude_pct:
                nxt += 1
        else:
            nxt = i                           # a failsafe passes: the phase starts over
        skipped = [p.name for p in phases[i:nxt]]
        self.skipped += skipped
        self.phase_i = nxt
        if nxt == i:
            then = f"phase {ph.name} starts over"
        elif self.phase is None:
            then = f"the excitation ends (skipped: {', '.join(skipped)})"
        else:
            more = (f"; more than max_interruptions = {self.plan.max_interruptions}"
                    if self.interruptions > self.plan.max_interruptions else "")
            then = f"it resumes with phase {self.phase.name} (skipped: {', '.join(skipped)}{more})"
        self._event("commission_interrupted",
                    f"commissioning interrupted t_s={t_s:.3f} in phase {ph.name}: {why}; the controller brings "
                    f"the vehicle back to {self.setpoint_m:g} m, then {then}", "warning")
        self._centre("recover", f"after the interruption of phase {ph.name}")
        if self.phase is None:
            self._finish(t_s, False, self._skipped_text())

    def _skipped_text(self) -> str:
        return (f"{len(self.skipped)} phases skipped ({', '.join(self.skipped)}) after {self.interruptions} "
                f"interruptions")

    def _finish(self, t_s: float, complete: bool, why: str) -> None:
        self.state = "done"
        self.complete = complete
        self.result = why if complete else f"incomplete: {why}"
        self._event("commission_end", f"commissioning {self.result} t_s={t_s:.3f} phases_done={self.phases_done}/"
                                      f"{len(self.schedule.phases)} interruptions={self.interruptions}",
                    "notice" if complete else "warning")

    def stop(self, t_s: float, why: str) -> None:
        """Stopped from outside (a signal, a shore hold): the phase in force ends, and the manoeuvre."""
        if self.state == "done":
            return
        if self.state == "excite":
            self._event("commission_phase", f"phase {self.phase.name} end t_s={t_s:.3f} outcome=stopped", "warning")
        self._finish(t_s, False, f"stopped ({why})")

    def summary(self) -> str:
        """The line printed at the end."""
        return (f"commissioning {self.result or 'not finished'}: {self.phases_done} of {len(self.schedule.phases)} "
                f"phases, {self.excitation_s:.0f} s of excitation, {self.interruptions} interruptions, band "
                f"{self.plan.depth_min_m:g}..{self.plan.depth_max_m:g} m")
