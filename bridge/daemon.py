"""depth-bridge: the fixed-rate loop that flies the depth.

Each tick, on absolute deadlines of the monotonic clock (no drift):
take the newest valid depth sample (none older than the timeout), update
the failsafes, step the controller, send the quantised commands, record
the tick.  Between ticks the MAVLink node handles what arrives.

In lockstep mode (for deterministic SITL runs) a tick happens when the
simulated vehicle delivers a new depth sample, and mission time is the
tick count times the period.
"""
from __future__ import annotations

import gc
import logging
import math
import select
import signal
import statistics
import sys
import time
from array import array
from dataclasses import replace

from controller import make_controller
from .common.clock import Clock
from .common.config import controller_params
from .common.dbc import FAILSAFE_CODES
from .common.errors import ConfigError
from .common.mavlink_codec import mavlink
from .common.ratelog import RateGate
from .daemon_config import DaemonConfig
from .depth import DepthValidator
from .instance_lock import InstanceLock, vehicle_key
from .failsafe import HOLD, Failsafes
from .params import BY_NAME, PARAMS, from_wire, to_wire
from .sd_notify import Supervision, status_line
from .setpoint import Setpoint
from .transports import CommandResult, TickRecord, Transport, build_transports

log = logging.getLogger("depth-bridge")


def _safe_counters(t) -> dict:
    try:
        return t.counters()
    except Exception as e:          # another transport's bookkeeping must not break the status answer
        return {"error": repr(e)}


TRACE_COLUMNS = ("t_s", "setpoint_m", "depth_m", "heave_m_s", "tank_kg", "u_c_n", "u1_kg_s", "u2_n",
                 "ballast_cmd", "pwm_cmd", "saturated", "failsafe", "sample_age_s", "lateness_s",
                 "samples_accepted", "sample_rx_mono_s", "start_mono_s", "tx_mono_s")
SOURCE_CHECK_WAIT_S = 2.0  # control waits at most this long after the first sample for the depth-source check
RATE_CHECK_S = 1.0         # how often the stale timeout is re-derived from the measured depth rate
LOCKSTEP_READY_S = 10.0    # lockstep waits at most this long (wall) for the vehicle to be ready before tick 0
EXIT_REFUSED = 2           # the configured depth source was refused at start (as a bad config)
GIL_SWITCH_S = 0.0005
DEFER_MAX_S = 0.1          # input read at each tick is still read this often between slow ticks
# A tick this late (wall seconds) means the loop was stopped or starved: it heard nothing meanwhile.
STALL_S = 0.25
SETPOINT_EVENT_S = 1.0     # setpoint changes and refusals: at most one log line and event a second each


class Window:
    """The last n values (tick lateness), in memory allocated once.

    A deque of floats grows by about 32 bytes a value until it is full (hours
    at 10 Hz), which a soak test cannot tell from a leak; this does not grow.
    """

    def __init__(self, n: int):
        self.n = n
        self.count = 0
        self._a = array("d", bytes(8 * n))

    def append(self, x: float) -> None:
        self._a[self.count % self.n] = x
        self.count += 1

    def order_stats(self, fractions) -> list[float]:
        """The values at index int(f n) (clamped) of the sorted window, 0.0 when empty.

        Without making a Python float of every value: sorting 100,000 of them
        for each summary line left the allocator 1 to 3 MB larger each time
        the window had grown (seen in the soak as resident memory in steps).
        """
        n = min(self.count, self.n)
        if not n:
            return [0.0 for _ in fractions]
        import numpy as np        # only here (the stats at exit, a benchmark): the daemon runs without it
        a = np.frombuffer(self._a, dtype=np.float64, count=n)
        idx = [min(n - 1, int(n * f)) for f in fractions]
        part = np.partition(a, idx)
        return [float(part[i]) for i in idx]

    def recent(self, k: int) -> list[float]:
        """The last k values, oldest first (one C-level copy: safe to call from another thread)."""
        k = min(k, self.count, self.n)
        i = self.count % self.n
        if k <= i:
            return self._a[i - k:i].tolist()
        return self._a[self.n - (k - i):].tolist() + self._a[:i].tolist()


class Daemon:
    _sd: Supervision | None = None      # systemd's notify protocol, set by run() under a Type=notify unit

    def __init__(self, cfg: DaemonConfig, *, speedup: float = 1.0, lockstep: bool = False,
                 duration_s: float | None = None, trace_path: str | None = None, log_dir: str | None = None,
                 stats_path: str | None = None, commission=None, instance_lock: InstanceLock | None = None):
        # One daemon per vehicle: the lock first, before any socket is opened (or taken already,
        # by `depth-bridge run`, before its endpoint checks).
        if instance_lock is None:
            instance_lock = InstanceLock(vehicle_key(cfg))
            instance_lock.acquire()
        self._instance = instance_lock
        try:
            self._build(cfg, speedup, lockstep, duration_s, trace_path, log_dir, stats_path, commission)
        except BaseException:
            self._instance.release()
            raise

    def _build(self, cfg, speedup, lockstep, duration_s, trace_path, log_dir, stats_path, commission) -> None:
        self.cfg = cfg
        self.stats_path = stats_path
        self.clock = Clock(speedup)
        self.lockstep = lockstep
        self.duration_s = duration_s
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.ctrl = make_controller(cfg.controller)
        self.setpoint = Setpoint(cfg)
        # A commissioning manoeuvre (bridge/commission.py), or None: its excitation replaces the
        # controller's output where the controller would fly; the controller flies the band's middle.
        self.commission = commission
        if commission is not None:
            self.setpoint.set_external(commission.setpoint_m)
        d = cfg["depth"]
        self.validator = DepthValidator(d["min_m"], d["max_m"], d["max_rate_m_s"], d["timeout_s"])
        self.failsafes = Failsafes(cfg.failsafe)
        # Heartbeats are timed on the mission clock, except in lockstep, where
        # mission time runs as fast as the ticks and the autopilot's heartbeat
        # keeps wall time: there it is wall time (times the speedup).
        self.hb_clock = Clock(speedup) if lockstep else self.clock
        self.transports = build_transports(cfg, self)        # the BACKENDS the config uses, in order
        # The MAVLink node (bridge/transports/mavlink.py), if any, also carries the daemon's
        # parameters, heartbeat and the autopilot's state: its hooks are the daemon's.
        self.node = next((t for t in self.transports if t.name == "mavlink"), None)
        if self.node is not None:
            self.node.on_param_list = self.param_list
            self.node.on_param_set = self.param_set
            self.node.on_setpoint = self.external_setpoint
            self.node.on_vehicle_change = self._on_vehicle_change
            self.node.on_autopilot_text = self._on_autopilot_text
            self.node.on_start_failed = lambda reason: self.event("start_refused", reason, "critical")
            self.node.on_pilot_override = self._on_pilot_override
        log_dir = log_dir if log_dir is not None else cfg["log"]["dir"]
        self.flightlog = None
        if log_dir:
            from .flightlog import FlightLog
            self.flightlog = FlightLog(log_dir, cfg["log"]["max_bytes"], cfg["log"]["flush_s"])
            self.flightlog.on_report = self._report_log_write
            self.transports.append(self.flightlog)
            if self.node is not None:
                self.node.set_frame_sink(self.flightlog.frame)
        by_name = {t.name: t for t in self.transports}
        want = cfg["outputs"]["actuators"]
        if want not in by_name:
            raise ConfigError(f"{cfg.path}: [outputs] actuators = {want!r} but no {want} transport is configured")
        self.actuators = by_name[want]
        self._fd_handlers = {}
        self._fd_owners = []
        for t in self.transports:
            h = t.fds()
            if h:
                self._fd_handlers.update(h)
                self._fd_owners.append(t)
        self.running = False
        self.stop_reason = ""
        # Loop statistics.
        self.ticks = 0
        self.overruns = 0
        self.skipped_ticks = 0
        self.stale_ticks = 0
        self.lateness = Window(100_000)
        self.max_lateness_s = 0.0
        self.last_out = None
        self.last_cmd = (0, 0)
        self.last_setpoint_m = float("nan")
        self.mission_t0: float | None = None      # the setpoint profile's t = 0: the first valid sample
        # Holding is not resetting: while not in control the controller is frozen, and
        # it resumes from where it was unless the hold was long or the vehicle surfaced.
        self.held_since_s: float | None = None
        # The last stall of the loop (mission times): what the vehicle said meanwhile may be lost
        # (a receive buffer smaller than the stall drops the newest datagrams), so silence is
        # timed on the time the loop was there to hear it (see _awake_age).
        self._blind: tuple[float, float] | None = None
        self._stepped_sample_n = -1             # validator.accepted when the controller last stepped
        self.setpoints_accepted = self.setpoints_refused = 0
        self._input_gate = RateGate(SETPOINT_EVENT_S)  # setpoint logs and events an outsider can drive
        self._held_surface = False
        self.controller_resets = 0
        self.resumes = 0
        self.controlled = False                   # thrust or ballast commanded by the controller at least once
        self.exit_code = 0
        self._source_ready = self.node is None or self.node.source_check is None
        self._first_sample_t: float | None = None
        self._next_rate_check_s = 0.0
        self.depth_timeout_s = cfg.failsafe.depth_timeout_s
        self.depth_rate_hz: float | None = None
        self._tick_listeners = [t for t in self.transports if type(t).on_tick is not Transport.on_tick]
        self._servicers = [t for t in self.transports if type(t).service is not Transport.service]
        self._trace = None
        if trace_path:
            # Written by its own thread: a disk error never reaches the loop (see trace.py).
            from .trace import TraceWriter
            self._trace = TraceWriter(trace_path, ",".join(TRACE_COLUMNS) + "\n")
            self._trace.on_report = self._report_log_write
            self.transports.append(self._trace)      # started, serviced (its reports), counted, closed
            self._servicers.append(self._trace)

    # -- parameters ---------------------------------------------------------------
    def param_list(self):
        return [(p.name, to_wire(p, self.cfg[p.section][p.key])) for p in PARAMS]

    def param_set(self, name: str, x: float) -> tuple[bool, str]:
        p = BY_NAME.get(name)
        if p is None:
            return False, f"unknown param {name}"
        try:
            value = from_wire(p, x)
        except ValueError as e:
            log.warning("param %s refused: %s", name, e)
            return False, str(e)
        old = self.cfg[p.section][p.key]
        self.cfg[p.section][p.key] = value
        try:
            self._apply_params(p.section)
        except (ValueError, ConfigError) as e:
            self.cfg[p.section][p.key] = old
            log.warning("param %s = %g refused: %s", name, x, e)
            return False, f"{name} refused: {e}"
        log.info("param %s: %r -> %r", name, old, value)
        self.event("param", f"param {name}: {old!r} -> {value!r}")
        return True, ""

    def _apply_params(self, section: str) -> None:
        if section in ("controller", "actuators"):
            self.ctrl.retune(controller_params(self.cfg.raw))      # bumpless; raises if unsound
        elif section == "failsafe" or section == "depth":
            f, d = self.cfg["failsafe"], self.cfg["depth"]
            if self.cfg["setpoint"]["max_m"] > f["max_depth_m"]:
                raise ValueError("FS_MAX_DEPTH shallower than SP_MAX")
            self.failsafes.reconfigure(replace(self.failsafes.cfg, max_depth_m=f["max_depth_m"],
                                               heartbeat_timeout_s=f["heartbeat_timeout_s"],
                                               depth_timeout_s=d["timeout_s"]))
            self.validator.reseed_after_s = d["timeout_s"]
            self.depth_timeout_s = d["timeout_s"]
            self._next_rate_check_s = 0.0           # re-derived from the measured rate at the next tick
        elif section == "setpoint":
            sp = self.cfg["setpoint"]
            if sp["min_m"] > sp["max_m"]:
                raise ValueError("SP_MIN above SP_MAX")
            if sp["max_m"] > self.cfg["failsafe"]["max_depth_m"]:
                raise ValueError("SP_MAX deeper than FS_MAX_DEPTH")
            if not sp["min_m"] <= sp["depth_m"] <= sp["max_m"]:
                raise ValueError("SP_DEPTH outside SP_MIN..SP_MAX")
            lo, hi = self.setpoint.planned_range()
            if self.setpoint.source in ("fixed", "mavlink"):
                lo = hi = sp["depth_m"]
            if lo < sp["min_m"] or hi > sp["max_m"]:
                raise ValueError(f"the setpoint planned ({lo:g}..{hi:g} m) would fall outside SP_MIN..SP_MAX")
            self.setpoint.min_m, self.setpoint.max_m = sp["min_m"], sp["max_m"]
            if self.setpoint.source in ("fixed", "mavlink"):
                self.setpoint.external_m = sp["depth_m"]

    def external_setpoint(self, depth_m: float, origin: str = "mavlink") -> tuple[bool, float, str]:
        """A setpoint from a bus: taken only from the source the config names, and only inside
        [setpoint] min_m..max_m: anything else is refused, the same on every bus, never clamped.

        Call it from the loop thread (a transport with its own threads queues
        the command and applies it in ``service``).  Returns (accepted, depth
        in force, reason).  A flood costs a comparison per message: the log and
        the events say at most one of each kind a second (SETPOINT_EVENT_S),
        with a count of the ones held back."""
        sp = self.setpoint
        if self.commission is not None:
            return self._refuse_setpoint(depth_m, origin, f"setpoint from {origin} refused: a commissioning "
                                                          f"manoeuvre is flying (only a shore hold, which stops it)")
        if sp.source != origin:
            return self._refuse_setpoint(depth_m, origin,
                                         f"setpoint from {origin} ignored: [setpoint] source is {sp.source}")
        if not math.isfinite(depth_m):
            return self._refuse_setpoint(depth_m, origin, f"setpoint {depth_m} from {origin} refused: not a finite "
                                                          f"depth")
        if not sp.min_m <= depth_m <= sp.max_m:
            return self._refuse_setpoint(depth_m, origin,
                                         f"setpoint {depth_m:g} m from {origin} refused: outside [setpoint] "
                                         f"min_m..max_m = {sp.min_m:g}..{sp.max_m:g} m")
        z, _ = sp.set_external(depth_m)
        self.setpoints_accepted += 1
        ok, held, _ = self._input_gate.allow("setpoint")
        if ok:
            more = f" ({held} more changes in between)" if held else ""
            log.info("setpoint from %s: %.2f m%s", origin, z, more)
            self.event("setpoint", f"setpoint {z:.2f} m from {origin}{more}")
        return True, z, "ok"

    def _refuse_setpoint(self, depth_m: float, origin: str, reason: str) -> tuple[bool, float, str]:
        self.setpoints_refused += 1
        ok, held, _ = self._input_gate.allow("setpoint_refused")
        if ok:
            more = f" ({held} more refused in between)" if held else ""
            log.warning("%s%s", reason, more)
            self.event("setpoint_refused", reason + more, "warning")
        return False, self.last_setpoint_m, reason

    # -- shore: commands and status (called by a shore link in the loop thread) -------------
    def shore_command(self, name: str, args: dict, t_s: float, origin: str = "zenoh") -> CommandResult:
        """A command from shore, its form already checked by the link (bridge.common.zenoh_config.parse_command):
        ``setpoint`` {"depth_m": z} (refused above the surface or deeper than [failsafe] max_depth_m),
        ``hold`` (the current valid sample's depth; refused without one), ``resume`` (the configured
        [setpoint] depth_m).  What passes goes through ``external_setpoint``, which applies the
        [setpoint] source and min_m..max_m rules as for every bus.  Call it from the loop thread."""
        if name == "setpoint":
            z = args["depth_m"]
            limit = self.cfg["failsafe"]["max_depth_m"]
            if z < 0.0:
                return self._refuse_shore("out_of_range", f"depth_m = {z:g}: above the surface "
                                                          f"(depth is positive down)", z)
            if z > limit:
                return self._refuse_shore("out_of_range", f"depth_m = {z:g}: deeper than the max-depth "
                                                          f"failsafe [failsafe] max_depth_m = {limit:g}", z)
        elif name == "hold" and self.commission is not None:
            # Commissioning: a hold stops the manoeuvre; the daemon then stops to neutral.
            self.commission.stop(t_s, f"shore hold from {origin}")
            self._commission_news()
            return CommandResult(True, "ok: commissioning stopped, neutral", self.last_setpoint_m)
        elif name == "hold":
            s = self.validator.latest
            if s is None or t_s - s.t_s > self.cfg["depth"]["timeout_s"]:
                return self._refuse_shore("no_sample", "no valid depth sample to hold")
            z = s.depth_m
        elif name == "resume":
            z = self.cfg["setpoint"]["depth_m"]
        else:
            raise ValueError(f"unknown shore command {name!r}")
        accepted, in_force, reason = self.external_setpoint(z, origin=origin)
        return CommandResult(accepted, reason, in_force, z)

    def _refuse_shore(self, kind: str, reason: str, requested_m: float | None = None) -> CommandResult:
        return CommandResult(False, reason, self.last_setpoint_m, requested_m, kind)

    def status(self) -> dict:
        """The daemon's part of the shore status document (docs/shore.md, "Status reply"), from its
        own state; the link adds its envelope (schema, vehicle, times, the last record) and its own
        config section.  Call it from the loop thread."""
        c = self.cfg
        lat = sorted(self.lateness.recent(1000))
        n = len(lat)
        return {
            "failsafe_causes": sorted(k for k, on in self.failsafes.active.items() if on),
            "mission_started": self.mission_t0 is not None,
            "autopilot": self.autopilot_status(),
            "config": {
                # the values in force: a MAVLink PARAM_SET changes them in cfg
                "file": str(c.path), "allocation": c["controller"]["allocation"], "rate_hz": c.controller.rate_hz,
                "speedup": self.clock.speedup, "lockstep": self.lockstep,
                "k_pi": c["controller"]["k_pi"], "tau_pi_s": c["controller"]["tau_pi_s"],
                "tau_f_s": c["controller"]["tau_f_s"],
                "depth_source": c["depth"]["source"], "actuators": c["outputs"]["actuators"],
                "setpoint": {k: c["setpoint"][k] for k in ("source", "depth_m", "min_m", "max_m")},
                "failsafe": {k: c["failsafe"][k] for k in ("max_depth_m", "depth_action", "heartbeat_action",
                                                           "heartbeat_timeout_s")},
            },
            "counters": {
                "loop": {"ticks": self.ticks, "overruns": self.overruns, "skipped_ticks": self.skipped_ticks,
                         "stale_ticks": self.stale_ticks, "lateness_max_s": self.max_lateness_s,
                         "lateness_median_s_last1000": lat[n // 2] if n else None,
                         "lateness_p99_s_last1000": lat[min(n - 1, int(n * 0.99))] if n else None},
                "samples_accepted": self.validator.accepted,
                "samples_rejected": dict(self.validator.rejected),
                "failsafe_entries": dict(self.failsafes.entries),
                "transports": {t.name: _safe_counters(t) for t in self.transports},
            },
        }

    def event(self, kind: str, text: str, severity: str = "info") -> None:
        for t in self.transports:
            try:
                t.on_event(kind, text, severity)
            except Exception as e:        # a sink's failure is logged, never raised into the loop
                log.error("%s: event not delivered: %r", t.name, e)

    def _report_log_write(self, kind: str, text: str, severity: str) -> None:
        """A log's write failure or its end (flight log, trace), once each: an event (and so a
        STATUSTEXT: MavlinkNode.on_event sends one for these kinds)."""
        self.event(kind, text, severity)

    # -- the autopilot's own state ------------------------------------------------------
    def _on_vehicle_change(self, text: str) -> None:
        log.info("autopilot: %s", text)
        self.event("vehicle", f"autopilot {text}", "notice")

    def _on_autopilot_text(self, severity: int, text: str) -> None:
        sev = "critical" if severity <= mavlink.MAV_SEVERITY_CRITICAL else \
            "warning" if severity <= mavlink.MAV_SEVERITY_WARNING else "info"
        self.event("autopilot_text", text, sev)

    def _on_pilot_override(self, active: bool, detail: str) -> None:
        tr = self.failsafes.set_external("pilot_override", active, detail)
        if tr is not None:
            self._report_failsafe(tr)

    def _vehicle_holds(self) -> None:
        """The autopilot's arming and mode as hold causes: thrust only armed, in a direct-heave mode.
        Commands on CAN do not pass through the autopilot, so there they do not hold."""
        node = self.node
        if node is None or not node.commands_on_mavlink:
            return
        reason = node.autopilot.hold_reason()
        fs = self.failsafes
        for cause in ("vehicle_disarmed", "vehicle_mode"):
            want = reason == cause
            if fs.active[cause] != want:
                detail = f"autopilot {node.autopilot.describe()}"
                tr = fs.set_external(cause, want, detail)
                if tr is not None:
                    self._report_failsafe(tr)

    def _check_source(self, t_s: float) -> None:
        """The depth-source check's verdict: refused at start (exit 2), a failsafe once flying."""
        node = self.node
        chk = node.source_check if node is not None else None
        if chk is None:
            return
        if chk.verdict is not None and not self.failsafes.active["depth_source_suspect"]:
            if not self.controlled:
                log.error("depth source refused: %s", chk.verdict)
                self.event("depth_source_refused", f"depth source refused: {chk.verdict}", "critical")
                self.exit_code = EXIT_REFUSED
                self.stop_reason = "depth source refused"
                self.running = False
            tr = self.failsafes.set_external("depth_source_suspect", True, chk.verdict)
            if tr is not None:
                self._report_failsafe(tr)
        if not self._source_ready:
            # Control waits for the check's first answers: BARO_PRIMARY (answered or given
            # up), and a few pairs of the two depth messages, or SOURCE_CHECK_WAIT_S.
            waited = self._first_sample_t is not None and t_s - self._first_sample_t >= SOURCE_CHECK_WAIT_S
            if waited or (node.params_settled and chk.settled and chk.sensor_present is not None):
                self._source_ready = True

    def ready_to_fly(self) -> bool:
        """Lockstep's first tick waits for this: the autopilot heard, the start sequence over,
        the vehicle armed in a direct-heave mode (with commands through it), the source checked."""
        node = self.node
        if node is None:
            return True
        ap = node.autopilot
        if not ap.seen or not node.params_settled:
            return False
        if node.commands_on_mavlink and not (ap.heave_ok or node.start_seq.failed):
            return False
        chk = node.source_check
        return chk is None or chk.settled

    def _follow_depth_rate(self, now_s: float) -> None:
        """The stale timeout follows the depth message's measured rate, the config's as its floor."""
        if self.node is None or now_s < self._next_rate_check_s:
            return
        self._next_rate_check_s = now_s + RATE_CHECK_S
        rate = self.node.depth_rate_hz(now_s)
        self.depth_rate_hz = rate
        meter = self.node.depth_meter
        if meter is None or meter.last_t is None or now_s - meter.last_t > self.depth_timeout_s:
            return          # the stream stopped: an outage must not lengthen the timeout that sees it
        rate = meter.interval_rate_hz()
        floor = self.cfg["depth"]["timeout_s"]
        want = floor if not rate else max(floor, self.cfg["depth"]["timeout_periods"] / rate)
        if abs(want - self.depth_timeout_s) > 0.15 * self.depth_timeout_s:
            log.info("depth message at %.1f Hz: stale timeout %.2f s (config floor %g s)", rate or 0.0, want, floor)
            self.depth_timeout_s = want
            self.failsafes.reconfigure(replace(self.failsafes.cfg, depth_timeout_s=want))
            self.validator.reseed_after_s = want

    def poll(self, max_wait_s: float) -> None:
        """Wait for input on any transport until max_wait_s (wall) has passed, and handle it.

        When no transport needs waking for its input (they read it at each tick),
        this sleeps; at rates under 1/DEFER_MAX_S it still reads every DEFER_MAX_S,
        so a ground station's request waits no longer than that."""
        fds = self._fd_handlers
        wake = False
        for t in self._fd_owners:            # a plain loop: no generator allocated per tick
            if t.wake_on_input:
                wake = True
                break
        if not fds or not wake:
            if max_wait_s > DEFER_MAX_S and fds:
                time.sleep(DEFER_MAX_S)
                for h in fds.values():
                    h()
            else:
                time.sleep(max(0.0, max_wait_s))
            return
        try:
            ready, _, _ = select.select(list(fds), [], [], max(0.0, max_wait_s))
        except (OSError, ValueError) as e:
            log.error("select failed: %r", e)
            time.sleep(min(max(0.0, max_wait_s), 0.01))
            return
        for fd in ready:
            fds[fd]()

    # -- the loop ---------------------------------------------------------------------
    def _stop(self, signum, frame) -> None:
        self.running = False
        self.stop_reason = signal.Signals(signum).name

    def run(self) -> int:
        signal.signal(signal.SIGINT, self._stop)
        signal.signal(signal.SIGTERM, self._stop)
        # Under a Type=notify unit: READY, WATCHDOG and STATUS after ticks, STOPPING on the way
        # out.  None without $NOTIFY_SOCKET, and then nothing is sent.
        self._sd = Supervision.from_env()
        c = self.cfg
        log.info("depth-bridge: %s at %g Hz, depth from %s, setpoint %s, ballast by %s, speedup %g%s",
                 c.controller.allocation, c.controller.rate_hz, c["depth"]["source"], self.setpoint.source,
                 "CAN" if c["outputs"]["actuators"] == "can" else c["ballast"]["method"], self.clock.speedup,
                 ", lockstep" if self.lockstep else "")
        self.running = True
        self._next_summary_s = self.cfg["log"]["summary_period_s"]
        # Everything built so far (modules, design, sockets) is permanent: move it out of
        # the collector's reach, so a full collection walks only what the run allocates.
        gc.collect()
        gc.freeze()
        # The flight log's writer and the CAN and Zenoh receive threads run Python too.
        # When the loop wakes for a deadline it waits for the GIL until the holder's
        # switch interval ends: 5 ms by default, more than a 400 Hz period.  Half a
        # millisecond bounds that wait (one of the changes make bench's before-after
        # section measures: 400 Hz overruns 12 -> 6 in a minute).
        sys.setswitchinterval(GIL_SWITCH_S)
        self.clock.restart()
        self.hb_clock.restart()
        try:
            for t in self.transports:
                t.start()
            self._heartbeat(mavlink.MAV_STATE_BOOT)
            self.event("start", f"depth-bridge started: {c.controller.allocation} at {c.controller.rate_hz:g} Hz")
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_clocked()
        finally:
            self._safe_stop()
        return self.exit_code

    def _run_clocked(self) -> None:
        clock, T = self.clock, self.period_s
        k = 0
        # With --duration, the last tick is the one at the duration: a stall across the end
        # skips only the ticks that were due, never past it.
        k_last = None if self.duration_s is None else round(self.duration_s / T)
        next_hb = 0.0
        while self.running:
            deadline = k * T
            wait = clock.wall_until(deadline)
            while wait > 0 and self.running:
                self.poll(wait)
                wait = clock.wall_until(deadline)
            if not self.running:
                break
            now = clock.now()
            late = now - deadline
            if late > STALL_S * clock.speedup:
                self._blind = (deadline, now)    # stopped or starved from at least the deadline to now
            if late > T:                       # missed one or more deadlines: count, skip, no burst
                missed = int(late // T)
                if k_last is not None:
                    missed = min(missed, max(k_last - k, 0))
                self.overruns += 1
                self.skipped_ticks += missed
                k += missed
                deadline = k * T
                late = now - deadline
            self.tick(deadline, late)
            k += 1
            if now >= next_hb:
                self._heartbeat(self._mav_state())
                next_hb += 1.0
            if self._after_tick(deadline):
                break

    def _run_lockstep(self) -> None:
        T = self.period_s
        k = 0
        next_hb_wall = time.monotonic()
        wall_timeout = self.cfg["depth"]["timeout_s"] / self.clock.speedup
        # Before the first tick: the vehicle ready to fly (armed, streams, source checked), so the
        # trace starts where an offline run starts.  The vehicle repeats its first sample meanwhile.
        ready_by = time.monotonic() + LOCKSTEP_READY_S
        while self.running and not self.ready_to_fly() and time.monotonic() < ready_by:
            if time.monotonic() >= next_hb_wall:
                self._heartbeat(self._mav_state())
                next_hb_wall += 1.0
            for t in self._servicers:
                t.service(self.clock.now())
            self.poll(0.02)
        if not self.ready_to_fly():
            log.warning("lockstep: the vehicle was not ready to fly within %g s; starting anyway", LOCKSTEP_READY_S)
        self._source_ready = True
        first = self.validator.latest is not None
        while self.running:
            t_wait_end = time.monotonic() + wall_timeout
            if first:
                first = False             # the sample heard while getting ready is the first tick's
                self.validator.fresh = True
            else:
                self.validator.fresh = False
            while self.running and not self.validator.fresh:
                if time.monotonic() >= next_hb_wall:
                    self._heartbeat(self._mav_state())
                    next_hb_wall += 1.0
                left = t_wait_end - time.monotonic()
                if left <= 0:
                    if self.validator.latest is None:
                        # The run starts with the vehicle's first sample, however late
                        # it comes: a tick before it would shift the whole trace.
                        t_wait_end = time.monotonic() + wall_timeout
                        continue
                    break
                self.validator.duplicate = False
                self.poll(min(left, 0.05))
                if self.validator.duplicate and self.last_out is not None:
                    self._send(*self.last_cmd, k * T, force_ballast=False)   # our command was lost: again
            if not self.running:
                break
            t = k * T
            self.tick(t, 0.0)
            k += 1
            if self._after_tick(t):
                break

    def _after_tick(self, t_s: float) -> bool:
        """The summary line when due, systemd's notifications, and the duration limit, for both
        loops; True: stop."""
        if self._sd is not None:
            # A tick with no usable sample counts as stale, so fewer stale ticks than ticks means
            # some tick had a valid sample; having returned, it sent its commands.
            self._sd.after_tick(self.ticks, self.stale_ticks < self.ticks, self._sd_status)
        if t_s >= self._next_summary_s:
            self.summary()
            self._next_summary_s += self.cfg["log"]["summary_period_s"]
        if self.duration_s is not None and t_s >= self.duration_s:
            self.stop_reason = "duration reached"
            return True
        return False

    def tick(self, t_s: float, lateness_s: float) -> None:
        self.ticks += 1
        for t in self._servicers:
            t.service(t_s)
        self.lateness.append(lateness_s)
        if lateness_s > self.max_lateness_s:
            self.max_lateness_s = lateness_s
        sample = self.validator.latest
        # Ages are taken at the moment the tick runs (its deadline plus its lateness): a
        # sample that arrived after the deadline but before the tick is young, not negative.
        now_s = t_s + lateness_s
        age = None if sample is None else now_s - sample.t_s
        # Before the first sample (or heartbeat) the vehicle is waiting, not failing:
        # commands are neutral, and only after startup_timeout_s is it a failsafe.
        grace = self.cfg.failsafe.startup_timeout_s
        # The failsafes time silence on the time the loop was there to hear it: after a stall
        # whose newest datagrams the kernel dropped, the sample in hand is old (and not flown
        # on), but the vehicle was not silent.  Control holds until a new sample comes.
        age_fs = self._awake_age(sample.t_s, now_s) if age is not None else (0.0 if t_s < grace else t_s)
        hb_now = self.hb_clock.now() if self.lockstep else now_s
        # Every transport that has heard the vehicle must keep hearing it: with depth on
        # MAVLink and commands on CAN, a dead CAN bus is a lost vehicle too.
        hb_t = None
        for t in self.transports:
            h = t.vehicle_heard_t
            if h is not None and (hb_t is None or h < hb_t):
                hb_t = h
        hb_age = (hb_now - hb_t if self.lockstep else self._awake_age(hb_t, hb_now)) if hb_t is not None else \
            (0.0 if hb_now < grace else hb_now)
        self._follow_depth_rate(now_s)
        usable = sample is not None and age is not None and age <= self.depth_timeout_s
        if usable and self._first_sample_t is None:
            self._first_sample_t = t_s
        depth = sample.depth_m if usable else None
        frozen_s = self._awake_age(self.validator.changed_t, now_s) if usable else None
        for tr in self.failsafes.update(t_s, age_fs, depth, hb_age, frozen_s):
            self._report_failsafe(tr)
        self._vehicle_holds()
        self._check_source(t_s)
        action = self.failsafes.action()
        if not usable:
            self.stale_ticks += 1
        # Trim with the ballast while disarmed, if the config says so: the controller runs and
        # only its thrust is dropped.  Every other hold freezes it.
        trim = (action == HOLD and self.cfg["ballast"]["trim_when_disarmed"] and usable
                and self.failsafes.active["vehicle_disarmed"] and not self.failsafes.active["pilot_override"])
        control = trim or (usable and self._source_ready and action not in ("neutral", "surface", HOLD))
        excite = None
        if self.commission is not None:
            excite = self.commission.tick(t_s, depth, control and not trim)
            self._commission_news()
        if self.mission_t0 is None and control:
            # The mission (a profile's t = 0) starts when the daemon first has the vehicle:
            # a valid sample, the source checked, the vehicle armed in a direct-heave mode.
            self.mission_t0 = t_s
            log.info("in control at %.2f m: the setpoint profile starts now", sample.depth_m)
        t_mission = 0.0 if self.mission_t0 is None else t_s - self.mission_t0
        zd = self.setpoint(t_mission)
        self.last_setpoint_m = zd
        if not control:
            if action == "surface":
                ballast, pwm = -1, self.cfg["failsafe"]["surface_pwm_pct"]
                self._held_surface = True
            else:
                ballast, pwm = 0, 0
            out = None
            if self.held_since_s is None:
                self.held_since_s = t_s            # the controller is frozen from here: not stepped
        elif excite is not None:
            ballast, pwm = excite                  # the commissioning excitation, open loop
            out = None
            if self.held_since_s is None:
                self.held_since_s = t_s            # frozen meanwhile, and resumed as after a hold
        else:
            if self.held_since_s is not None:
                self._resume(t_s)
            lead = self.ctrl.preview_s         # a controller that looks ahead along a planned setpoint
            ahead = self.setpoint.ahead(t_mission, lead) if lead else None
            # A sample already stepped on (the depth message is slower than the loop): the
            # controller is told, so an estimator predicts rather than folding it in twice.
            n = self.validator.accepted
            out = self.ctrl.step(zd, sample.depth_m, ahead, n != self._stepped_sample_n)
            self._stepped_sample_n = n
            ballast, pwm = out.ballast_cmd, out.pwm_cmd
            if trim:
                pwm = 0
            self.controlled = True
        self.last_out = out
        self._send(ballast, pwm, t_s)
        self.actuators.check(t_s)
        if self._trace:
            # On the monotonic clock, for the latency benchmark: when the sample came, when
            # this tick began (its deadline plus its lateness), when its commands had left.
            to_mono = self.clock.to_monotonic
            rx = to_mono(sample.t_s) if sample is not None else math.nan
            self._write_trace(t_s, zd, depth, out, ballast, pwm, action, age, lateness_s, rx, to_mono(now_s),
                              time.monotonic())
        if self._tick_listeners:
            rec = TickRecord(t_s, zd, depth, out, ballast, pwm, action, age, lateness_s, self.depth_rate_hz,
                             self.node.autopilot.describe() if self.node is not None else None)
            for t in self._tick_listeners:
                t.on_tick(rec)

    def _awake_age(self, t_event: float, now_s: float) -> float:
        """now_s - t_event, less the part of it the loop spent stalled (the last stall)."""
        age = now_s - t_event
        b = self._blind
        if b is not None and t_event < b[1]:
            age -= b[1] - max(b[0], t_event)
        return age

    def _commission_news(self) -> None:
        """The commissioning manoeuvre's events, logged and sent; once it is done, the daemon stops."""
        cm = self.commission
        for kind, text, severity in cm.take_events():
            log.log(logging.WARNING if severity == "warning" else logging.INFO, "%s", text)
            self.event(kind, text, severity)
        if cm.done and self.running:
            self.running = False
            self.stop_reason = f"commissioning {cm.result}"

    def _sd_status(self) -> str:
        """systemd's STATUS= line: the failsafe action and its causes, the depth, the setpoint."""
        fs = self.failsafes
        sample = self.validator.latest
        return status_line(fs.action(), [c for c, on in fs.active.items() if on],
                           None if sample is None else sample.depth_m, self.last_setpoint_m)

    def _resume(self, t_s: float) -> None:
        """Control returns after a hold: bumpless from the frozen state, or afresh if the situation
        changed (a hold longer than [failsafe] reset_after_s, or a surfacing that moved the ballast)."""
        held = t_s - self.held_since_s
        self.held_since_s = None
        if not self.controlled:
            return                               # the first control: nothing was frozen
        if held > self.cfg["failsafe"]["reset_after_s"] or self._held_surface:
            why = "the ballast was driven to surface" if self._held_surface else \
                f"held {held:.1f} s, over reset_after_s {self.cfg['failsafe']['reset_after_s']:g} s"
            self.ctrl.reset()
            self.controller_resets += 1
            log.info("control resumes with the controller reset (%s)", why)
            self.event("control_resumed", f"control resumed, controller reset ({why})", "notice")
        else:
            self.resumes += 1
            log.info("control resumes from the frozen controller after %.1f s", held)
            self.event("control_resumed", f"control resumed after {held:.1f} s, controller as it was", "notice")
        self._held_surface = False

    def _send(self, ballast: int, pwm: int, t_s: float, force_ballast: bool = False) -> None:
        self.last_cmd = (ballast, pwm)
        self.actuators.send_commands(ballast, pwm, t_s, force=force_ballast)

    def _heartbeat(self, state: int) -> None:
        if self.node is not None:
            self.node.heartbeat(state)

    def _write_trace(self, t, zd, depth, out, ballast, pwm, action, age, late, rx_mono, start_mono, tx_mono) -> None:
        nan = math.nan
        if out is None:
            uc = u1 = u2 = nan
            sat = 0
        else:
            uc, u1, u2, sat = out.u_c_n, out.u1_kg_s, out.u2_n, int(out.saturated)
        self._trace.write(f"{t!r},{zd!r},{nan if depth is None else depth!r},nan,nan,{uc!r},{u1!r},{u2!r},"
                          f"{ballast},{pwm},{sat},{FAILSAFE_CODES[action]},"
                          f"{nan if age is None else age!r},{late!r},{self.validator.accepted},{rx_mono!r},"
                          f"{start_mono!r},{tx_mono!r}\n")

    def _report_failsafe(self, tr) -> None:
        if tr.entered:
            action = self.failsafes._action_of(tr.cause)
            log.warning("failsafe entered: %s, action %s (%s)", tr.cause, action, tr.detail)
            self.event("failsafe_entered", f"FAILSAFE {tr.cause}: {action}", "critical")
        else:
            log.info("failsafe cleared: %s (%s)", tr.cause, tr.detail)
            self.event("failsafe_cleared", f"failsafe {tr.cause} cleared", "notice")

    def _mav_state(self) -> int:
        a = self.failsafes.action()
        if a in ("neutral", "surface"):
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE

    def stats(self, order_stats: bool = True) -> dict:
        """The loop's statistics; ``order_stats`` False skips the whole window's median and p99
        (the summary line shows the last 1000 ticks' median instead)."""
        med, p99 = self.lateness.order_stats((0.5, 0.99)) if order_stats else (None, None)
        return {
            "ticks": self.ticks, "overruns": self.overruns, "skipped_ticks": self.skipped_ticks,
            "stale_ticks": self.stale_ticks,
            "lateness_median_s": med,
            "lateness_p99_s": p99,
            "lateness_max_s": self.max_lateness_s,
            "samples_accepted": self.validator.accepted,
            "samples_rejected": dict(self.validator.rejected),
            "failsafe_entries": dict(self.failsafes.entries),
            "controller_resets": self.controller_resets, "bumpless_resumes": self.resumes,
            "setpoints_accepted": self.setpoints_accepted, "setpoints_refused": self.setpoints_refused,
            "autopilot": self.autopilot_status(),
            "transports": {t.name: t.counters() for t in self.transports},
        }

    def autopilot_status(self) -> dict | None:
        """The autopilot as the daemon sees it (None without MAVLink): for status and telemetry."""
        node = self.node
        if node is None:
            return None
        ap = node.autopilot
        return {"heard": ap.seen, "armed": ap.armed, "mode": ap.mode, "heave_direct": ap.heave_ok,
                "depth_rate_hz": self.depth_rate_hz,
                "depth_rate_requested_hz": node.depth_stream.rate_hz if node.depth_stream else None,
                "depth_timeout_s": self.depth_timeout_s,
                "stream_requests": node.depth_stream.requests if node.depth_stream else 0,
                "surface_pressure_hpa": node.surface_pressure_hpa, "surface_pressure_from": node.surface_pressure_source,
                "pilot_override": node.echo is not None and node.echo.active,
                "start": "failed: " + node.start_seq.failed if node.start_seq.failed else
                         ("done" if node.start_seq.done else "pending"),
                "controller_resets": self.controller_resets, "bumpless_resumes": self.resumes}

    def summary(self) -> None:
        s = self.stats(order_stats=False)
        lat = self.lateness.recent(1000)
        med = statistics.median(lat) * 1e3 if lat else 0.0
        sample = self.validator.latest
        rej = sum(s["samples_rejected"].values())
        b, p = self.last_cmd
        veh = ""
        if self.node is not None:
            r = self.depth_rate_hz
            veh = f" | vehicle {self.node.autopilot.describe()}, depth at {'?' if r is None else f'{r:.1f}'} Hz"
        refused = sum(t.refused() for t in self.transports)
        log.info("t=%.0f s ticks %d overruns %d lateness med %.2f ms max %.2f ms | depth %s sp %.2f m | "
                 "ballast %+d pwm %+d | samples ok %d rejected %d | frames refused %d | failsafe %s%s",
                 self.ticks * self.period_s, s["ticks"], s["overruns"], med, s["lateness_max_s"] * 1e3,
                 f"{sample.depth_m:.2f} m" if sample else "none", self.last_setpoint_m,
                 b, p, s["samples_accepted"], rej, refused, self.failsafes.action() or "none", veh)

    def close(self) -> None:
        """Close the transports and drop the instance lock, sending nothing (alone: a daemon
        built but never run; a run's exit path, _safe_stop, sends neutral first)."""
        for t in reversed(self.transports):
            try:
                t.close()
            except Exception as e:
                log.error("%s: close failed: %r", t.name, e)
        self._instance.release()

    def _write_stats(self, stats: dict) -> None:
        """--stats at exit.  A disk that is full (or a path that broke since the start) is said
        and not raised: the run is over, neutral was sent, and its stats are in the log line above;
        an error here would turn a clean stop into a traceback and exit 1 (a crash to systemd)."""
        import json
        text = json.dumps(stats | {"stop_reason": self.stop_reason, "period_s": self.period_s}, indent=1)
        try:
            with open(self.stats_path, "w") as f:
                f.write(text)
        except OSError as e:
            log.error("--stats %s: not written: %s (the stats are in the line above)", self.stats_path,
                      e.strerror or e)

    def _safe_stop(self) -> None:
        """Neutral thrusters and stopped ballast, sent more than once (UDP), on every exit path."""
        if self._sd is not None:
            self._sd.stopping(self.stop_reason or "exit")      # STOPPING=1 (it never raises)
        try:
            for _ in range(3):
                self.actuators.send_neutral()
                time.sleep(0.01)
            # Then hand the thrust channels back.  ArduSub keeps an expired override's last value
            # (neutral, just sent); releasing makes the autopilot's own inputs count again.
            self.actuators.release()
        except Exception as e:          # still exit: docs/ardusub.md says what the autopilot does then
            log.error("could not send the neutral commands: %r", e)
        try:
            if self.commission is not None and not self.commission.done:
                last_t = max(0, self.ticks - 1 + self.skipped_ticks) * self.period_s   # the last tick's time
                self.commission.stop(last_t, self.stop_reason or "exit")
                self._commission_news()
            self._heartbeat(mavlink.MAV_STATE_POWEROFF)
            self.event("stop", f"depth-bridge stopped ({self.stop_reason or 'exit'}): neutral", "notice")
        except Exception as e:
            log.error("could not report the stop: %r", e)
        self.close()                    # the trace first (it was added last), the lock last
        # After the transports closed: their counters include what left while closing
        # (the stop event, the flight log's last records).
        stats = self.stats()
        log.info("stopped (%s): %s", self.stop_reason or "exit", stats)
        if self.stats_path:
            self._write_stats(stats)
        if self._sd is not None:
            self._sd.close()
