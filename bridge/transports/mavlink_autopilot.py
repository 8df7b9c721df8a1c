"""The daemon's view of an ArduSub autopilot: small state machines, no I/O.

Each part owns its state and is driven by decoded messages and the
daemon's clock; the MAVLink node (bridge/transports/mavlink.py) feeds them and
sends what they ask for.

* ``AutopilotState``: armed, flight mode and system status from HEARTBEAT,
  and whether channel 3 is direct heave thrust (``heave_ok``).
* ``RateMeter`` and ``StreamRequest``: the depth message asked for at the
  configured rate with SET_MESSAGE_INTERVAL, the rate actually received
  measured, and asked again when it falls (a ground station's
  REQUEST_DATA_STREAM resets ArduSub's stream group to its default).
* ``ChannelEcho``: another writer on the thrust channel, seen in RC_CHANNELS'
  echo of the value the autopilot uses (a topside joystick's MANUAL_CONTROL
  rewrites channel 3 on every message).
* ``DepthSourceCheck``: is the configured depth message the depth sensor?
  BARO_PRIMARY against the SCALED_PRESSUREn instance, and the pressure and
  position depths compared where both arrive (a dry internal barometer in
  SCALED_PRESSURE2 reads about 0 m; relative_alt is 0 with no depth sensor).
* ``StartSequence``: the optional set-mode and arm at start, with the ACKs.
"""
from __future__ import annotations

from array import array

from ..common.ardusub import HEAVE_DIRECT_MODES, SCALED_PRESSURE_INSTANCE, is_armed, mode_name
from ..common.mavlink_codec import mavlink


class AutopilotState:
    """What the autopilot's HEARTBEAT says about arming and mode."""

    def __init__(self):
        self.seen = False
        self.armed = False
        self.custom_mode: int | None = None
        self.system_status: int | None = None

    def update(self, base_mode: int, custom_mode: int, system_status: int) -> list[str]:
        """Take one HEARTBEAT; returns a description of each change (empty when none)."""
        armed = is_armed(base_mode)
        changes = []
        if not self.seen or armed != self.armed:
            changes.append("armed" if armed else "disarmed")
        if not self.seen or custom_mode != self.custom_mode:
            changes.append(f"mode {mode_name(custom_mode)}")
        self.seen, self.armed, self.custom_mode, self.system_status = True, armed, custom_mode, system_status
        return changes

    @property
    def mode(self) -> str | None:
        return None if self.custom_mode is None else mode_name(self.custom_mode)

    @property
    def heave_ok(self) -> bool:
        """Armed, in a mode where channel 3 is the heave thrust itself."""
        return self.seen and self.armed and self.custom_mode in HEAVE_DIRECT_MODES

    def accepted(self, command: int, mode: int | None) -> list[str]:
        """An ACCEPTED arm or set-mode ACK of ours: ArduSub has armed, or changed mode, before its
        next HEARTBEAT says so (up to a second later).  Returns the changes, as ``update`` does."""
        changes = []
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and not self.armed:
            self.armed = True
            changes.append("armed (COMMAND_ACK)")
        elif command == mavlink.MAV_CMD_DO_SET_MODE and mode is not None and mode != self.custom_mode:
            self.custom_mode = mode
            changes.append(f"mode {mode_name(mode)} (COMMAND_ACK)")
        return changes

    def hold_reason(self) -> str | None:
        """Why thrust must not be commanded now (None: it may)."""
        if not self.seen:
            return None            # no heartbeat yet: the heartbeat failsafe's business
        if not self.armed:
            return "vehicle_disarmed"
        if self.custom_mode not in HEAVE_DIRECT_MODES:
            return "vehicle_mode"
        return None

    def describe(self) -> str:
        if not self.seen:
            return "not heard"
        return f"{'armed' if self.armed else 'disarmed'} {self.mode}"


class RateMeter:
    """How often one message arrives: arrivals counted over the last ``window_s``.

    Kept in a ring of fixed size (no allocation per arrival); a rate above
    size / window_s reads as that bound, which is far above any depth stream.
    """

    def __init__(self, window_s: float = 5.0, size: int = 512):
        self.window_s = window_s
        self._t = array("d", bytes(8 * size))
        self._n = 0
        self.first_t: float | None = None
        self.last_t: float | None = None

    def arrive(self, t_s: float) -> None:
        self._t[self._n % len(self._t)] = t_s
        self._n += 1
        if self.first_t is None:
            self.first_t = t_s
        self.last_t = t_s

    def interval_rate_hz(self) -> float | None:
        """The rate from the intervals between the arrivals in the window ending at the last one
        (not at now: a stream that stopped keeps the rate it had)."""
        if self.last_t is None:
            return None
        lo = self.last_t - self.window_s
        size = len(self._t)
        k, oldest = 0, self.last_t
        for i in range(max(0, self._n - size), self._n):
            t = self._t[i % size]
            if t > lo:
                k += 1
                oldest = min(oldest, t)
        return (k - 1) / (self.last_t - oldest) if k >= 3 and self.last_t > oldest else None

    def rate_hz(self, now_s: float) -> float | None:
        """Arrivals per second over the window ending now; None before any arrival."""
        if self.first_t is None:
            return None
        span = min(self.window_s, now_s - self.first_t)
        if span <= 0:
            return None
        lo = now_s - span
        k = 0
        oldest = None
        size = len(self._t)
        for i in range(max(0, self._n - size), self._n):
            t = self._t[i % size]
            if t > lo:
                k += 1
                if oldest is None or t < oldest:
                    oldest = t
        if k < 3:
            return None if now_s - self.first_t < self.window_s else k / span     # too early to tell
        # Intervals between the arrivals in the window, and the count over the window: the
        # first is exact while the stream runs, the second falls when it stops.
        return min((k - 1) / (self.last_t - oldest), k / span) if self.last_t > oldest else k / span


class StreamRequest:
    """One message kept at the rate asked with MAV_CMD_SET_MESSAGE_INTERVAL.

    Asked once the autopilot is heard; asked again when the measured rate
    stays under ``low_fraction`` of the request for ``settle_s`` after the
    last request (a GCS's REQUEST_DATA_STREAM put the group back to its
    default), and no more often than every ``settle_s``.  A refused request
    (an ACK other than ACCEPTED) is retried only every ``refused_retry_s``.
    """

    def __init__(self, msg_name: str, rate_hz: float, *, low_fraction: float = 0.7, settle_s: float = 3.0,
                 refused_retry_s: float = 30.0, meter: RateMeter | None = None):
        self.msg_name = msg_name
        self.msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{msg_name}")
        self.rate_hz = rate_hz
        self.low_fraction = low_fraction
        self.settle_s = settle_s
        self.refused_retry_s = refused_retry_s
        self.meter = meter or RateMeter()
        self.sent_t: float | None = None
        self.requests = 0
        self.last_result: int | None = None

    @property
    def interval_us(self) -> float:
        return 1e6 / self.rate_hz

    CHECK_S = 1.0          # the measured rate is looked at this often (it counts a window of arrivals)

    _checked_t = -1e300

    def due(self, now_s: float) -> bool:
        """Should the request be sent now?  Cheap on most ticks: the rate is counted once a second."""
        if self.sent_t is None:
            return True
        since = now_s - self.sent_t
        if self.last_result is not None and self.last_result != mavlink.MAV_RESULT_ACCEPTED:
            return since >= self.refused_retry_s
        if since < self.settle_s or now_s - self._checked_t < self.CHECK_S:
            return False
        self._checked_t = now_s
        r = self.meter.rate_hz(now_s)
        return r is None or r < self.low_fraction * self.rate_hz

    def sent(self, now_s: float) -> None:
        self.sent_t = now_s
        self.requests += 1

    def acked(self, result: int) -> None:
        self.last_result = result


class ChannelEcho:
    """Another writer on one RC channel, from RC_CHANNELS' echo of the value in force.

    The echo must equal one of the last ``keep`` values the daemon sent (a
    second of overrides at 10 Hz, and more: an echo comes back late on a busy
    machine or at a speedup, so the match is by value, not by time).  The
    daemon's thrust moves in 40 us steps; a joystick's values are not those.
    ``enter_n`` mismatching echoes among the last ``window`` make it active:
    not "in a row", since the two writers interleave and an echo of ours
    between the joystick's would otherwise reset the count for ever.  While
    active (the daemon leaves the channel alone) it clears once the echo has
    rested at neutral for ``release_s``.
    """

    def __init__(self, channel: int, *, keep: int = 30, enter_n: int = 3, window: int = 8,
                 release_s: float = 5.0, neutral_us: int = 1500):
        if not 1 <= enter_n <= window:
            raise ValueError(f"enter_n {enter_n} must be in 1..window ({window})")
        self.channel = channel
        self.enter_n = enter_n
        self.window = window
        self._recent = 0               # the last `window` echoes, one bit each: 1 = not ours
        self.release_s = release_s
        self.neutral_us = neutral_us
        self._us = array("l", bytes(array("l").itemsize * keep))
        self._n = 0
        self.active = False
        self._neutral_since: float | None = None
        self.last_echo_us: int | None = None
        self.mismatches = 0

    def sent(self, t_s: float, us: int) -> None:
        self._us[self._n % len(self._us)] = us
        self._n += 1

    def forget(self) -> None:
        """Nothing of ours is in force any more (the daemon left the channel alone)."""
        self._n = 0
        self._recent = 0

    def _matches(self, us: int) -> bool:
        n = min(self._n, len(self._us))
        for i in range(n):
            if self._us[i] == us:
                return True
        return False

    def echo(self, t_s: float, us: int) -> bool | None:
        """Take one echo; True when the state became active, False when it cleared, else None."""
        self.last_echo_us = us
        if self.active:
            if us == self.neutral_us:
                if self._neutral_since is None:
                    self._neutral_since = t_s
                if t_s - self._neutral_since >= self.release_s:
                    self.active = False
                    self._neutral_since = None
                    self._recent = 0
                    return False
            else:
                self._neutral_since = None
            return None
        if self._n < 2:
            return None                # nothing of ours in force yet
        mask = (1 << self.window) - 1
        if self._matches(us):
            self._recent = (self._recent << 1) & mask
            return None
        self.mismatches += 1
        self._recent = ((self._recent << 1) | 1) & mask
        if self._recent.bit_count() >= self.enter_n:
            self.active = True
            self._neutral_since = None
            return True
        return None


class DepthSourceCheck:
    """Is the configured depth message the depth sensor?  Decided from what the autopilot says.

    * ``BARO_PRIMARY`` (the depth sensor's baro instance, ArduSub makes the
      first water-type sensor primary) must be the instance the configured
      SCALED_PRESSUREn carries.
    * Where the pressure depth and GLOBAL_POSITION_INT's both arrive: a
      pressure depth within ``surface_m`` of 0 while the position depth is
      over ``deep_m`` is a dry barometer; a relative_alt of exactly 0 while
      the pressure says deeper than ``deep_m`` is no depth sensor.  Needs
      ``pairs`` such readings in a row.
    ``verdict`` is None while nothing says the source is wrong, else the reason.
    """

    def __init__(self, source: str, *, surface_m: float = 0.15, deep_m: float = 1.0, pairs: int = 5):
        self.source = source
        self.surface_m, self.deep_m, self.pairs = surface_m, deep_m, pairs
        self.baro_primary: int | None = None
        self.pressure_m: float | None = None
        self.position_m: float | None = None
        self.position_raw_mm: int | None = None
        self._run = 0
        self._run_kind: str | None = None
        self.verdict: str | None = None

    sensor_present: bool | None = None

    @property
    def settled(self) -> bool:
        """Has the check an answer for now: a verdict, or both depths seen and not suspicious?
        (SYS_STATUS, at 2 Hz, is waited for separately: see ``sensor_present``.)"""
        return self.verdict is not None or (self.pressure_m is not None and self.position_m is not None
                                            and self._run == 0)

    def on_sys_status(self, sensors_present: int) -> str | None:
        """ArduSub reports ABSOLUTE_PRESSURE present in SYS_STATUS only when a depth sensor was
        detected at boot (it overrides the generic barometer bit); without one relative_alt is 0."""
        self.sensor_present = bool(sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE)
        if not self.sensor_present and self.verdict is None:
            self.verdict = (f"the autopilot reports no depth sensor (SYS_STATUS without ABSOLUTE_PRESSURE): "
                            f"{self.source} carries no depth (GLOBAL_POSITION_INT.relative_alt is 0)")
        return self.verdict

    def on_baro_primary(self, instance: int) -> str | None:
        self.baro_primary = instance
        want = SCALED_PRESSURE_INSTANCE.get(self.source)
        if want is not None and instance != want:
            carried = [n for n, i in SCALED_PRESSURE_INSTANCE.items() if i == instance]
            where = f"it is in {carried[0]}" if carried else "it is in no SCALED_PRESSURE message"
            self.verdict = (f"{self.source} carries baro instance {want}, but the autopilot's depth sensor is "
                            f"instance {instance} (BARO_PRIMARY = {instance}; {where}): {self.source} is not the "
                            f"depth sensor; set [depth] source = \"GLOBAL_POSITION_INT\"")
        return self.verdict

    def on_pressure_depth(self, depth_m: float) -> str | None:
        self.pressure_m = depth_m
        self._new_p = True
        return self._judge()

    def on_position(self, relative_alt_mm: int, depth_m: float) -> str | None:
        self.position_raw_mm, self.position_m = relative_alt_mm, depth_m
        self._new_q = True
        return self._judge()

    _new_p = _new_q = False

    def _judge(self) -> str | None:
        """Once both depths have a reading newer than the last pair judged."""
        p, q = self.pressure_m, self.position_m
        if not (self._new_p and self._new_q) or self.verdict is not None:
            return self.verdict
        self._new_p = self._new_q = False
        kind = None
        if self.source.startswith("SCALED_PRESSURE") and abs(p) < self.surface_m and q > self.deep_m:
            kind = "dry"
        elif self.source == "GLOBAL_POSITION_INT" and self.position_raw_mm == 0 and p > self.deep_m:
            kind = "zero"
        if kind is None or kind != self._run_kind:
            self._run = 0
        self._run_kind = kind
        if kind is None:
            return None
        self._run += 1
        if self._run >= self.pairs:
            if kind == "dry":
                self.verdict = (f"{self.source} reads {p:.2f} m while GLOBAL_POSITION_INT reads {q:.2f} m: "
                                f"{self.source} looks like a dry internal barometer, not the depth sensor")
            else:
                self.verdict = (f"GLOBAL_POSITION_INT.relative_alt is 0 while the pressure reads {p:.2f} m: the "
                                f"autopilot has no depth sensor behind it")
        return self.verdict


class StartSequence:
    """[mavlink] mode and arm at start: one command at a time, each until its ACK, a few tries.

    ``next_command`` gives (command id, params) to send, or None; ``on_ack``
    takes the autopilot's answer.  A refusal ends the sequence with a reason
    that quotes the autopilot's last STATUSTEXT (the pre-arm check's words).
    """

    RETRY_S = 2.0
    TRIES = 3

    def __init__(self, mode: int | None, arm: bool):
        self.mode, self.arm = mode, arm
        self.done = mode is None and not arm
        self.failed: str | None = None
        self._pending: int | None = None
        self._sent_t = 0.0
        self._tries = 0
        self.last_text = ""

    def next_command(self, now_s: float, state: AutopilotState) -> tuple[int, tuple] | None:
        if self.done or self.failed or not state.seen:
            return None
        if self.mode is not None and state.custom_mode != self.mode:
            cmd, params = mavlink.MAV_CMD_DO_SET_MODE, (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.mode)
        elif self.arm and not state.armed:
            cmd, params = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,)
        else:
            self.done = True
            return None
        if self._pending == cmd and now_s - self._sent_t < self.RETRY_S:
            return None                  # answered or not, the heartbeat will say
        if self._pending != cmd:
            self._tries = 0
        if self._tries >= self.TRIES:
            what = "arming" if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM else f"mode {mode_name(self.mode)}"
            self.failed = f"{what}: no effect after {self.TRIES} tries (no ACK, or the HEARTBEAT never showed it)"
            return None
        self._pending, self._sent_t = cmd, now_s
        self._tries += 1
        return cmd, params

    @property
    def pending(self) -> int | None:
        """The command last sent and not yet seen to take effect."""
        return self._pending

    def on_ack(self, command: int, result: int) -> str | None:
        """The ACK of one of ours; returns the failure reason if it was refused."""
        if command != self._pending:
            return None
        if result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
            return None
        name = mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else str(result)
        what = "arming" if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM else f"mode {mode_name(self.mode)}"
        self.failed = f"{what} refused by the autopilot: {name.removeprefix('MAV_RESULT_')}"
        return self.failed

    @property
    def reason(self) -> str | None:
        """Why the sequence failed, with the autopilot's own words (its STATUSTEXT may come just
        after the ACK, so this is read when the failure is reported, not when the ACK came)."""
        if self.failed is None:
            return None
        return self.failed + (f" ({self.last_text})" if self.last_text and "refused" in self.failed else "")
