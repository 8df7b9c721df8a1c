"""Identify the vehicle from a flight log: ``depth-sim identify LOG``.

The log gives, per control tick, the commands sent (thruster PWM, ballast
-1/0/+1) and the depth measured.  The heave model of sim/plant.py, with the
actuator imperfections of its ``[actuators]`` keys, is simulated against the
logged commands and its parameters are those that make the predicted
measurement, the depth ``delay_s`` before each sample was taken, match the
logged one in least squares (scipy.optimize.least_squares).  Two simulators,
both tested against HeavePlant: ``simulate_linear`` (exact for held
commands: the heave and the thrust's lag as first-order recursions run by
scipy.signal.lfilter, the tank's recursion exact per step and held at its
limits), and ``simulate`` (RK4 per tick, with the surface) for a log that
comes near it; both vectorised over parameter sets, so a Jacobian is one
batched run.  Each parameter's 95 % interval comes from the Jacobian at
the optimum: a sandwich covariance that holds for correlated residuals
(``_std_errors``), plus what the commands' uncertain timing does to the
prediction (``_timing_sensitivity``).

The fit runs in two stages:

1. equation error: both sides of the heave equation through one low-pass
   filter (a state-variable filter, scipy.signal: the depth's derivatives
   without differentiating its noise), linear in its unknowns, solved by
   linear least squares for each candidate thruster dead band and command
   delay.  It gives the starting point and the dead band, which is a
   discrete thing at PWM steps of 10 (every dead band between the largest
   PWM level that gives no force and the smallest that gives some makes the
   same vehicle), so it is chosen here and not by the gradient search;
2. output error: the simulated model against the measured depth, every
   parameter the log excites free.

What a depth log cannot tell.  Every force in the heave equation is
unknown (thrust, ballast water, buoyancy) and so is the mass: scaling M,
beta and all forces by one factor gives the same depth.  One of them must be
given, the *anchor* (default: the down thrust per PWM percent, from the
template vehicle: a datasheet or bench figure); the others are fitted
relative to it.  The split of M into dry and added mass is not in heave
either: the dry mass is kept from the template.  A parameter the log does
not excite (no ballast command: no ballast flow; ballast used over too
small a depth span: no depth dependence; an interval wider than the value)
is reported as not identifiable, with the reason, and left at its
template value or off in the vehicle file written.

SI units, depth and force positive down, PWM positive down.
"""
from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from bridge.common.config import load_toml
from bridge.common.errors import FlightLogError

from .plant import VehicleParams

Z95 = 1.959963984540054          # two-sided 95 % of the normal
# When the thrusters take a command, against the time the log says it was sent: a standard
# deviation.  ArduSub applies an override at its next 400 Hz loop (MAIN_LOOP_RATE), a wait
# uniform over 2.5 ms: 2.5 ms / sqrt(12).  A slower autopilot loop or a jittery link is more.
COMMAND_TIMING_S = 0.0025 / math.sqrt(12.0)

# --- the log ---------------------------------------------------------------------------------


@dataclass
class FlightData:
    """One log as the fit sees it: per tick the time, the commands sent from then on and the depth
    measured (NaN where none), with the measurement's age at the tick when the log records it."""

    t_s: np.ndarray
    depth_m: np.ndarray
    pwm_cmd: np.ndarray
    ballast_cmd: np.ndarray
    sample_age_s: np.ndarray
    kind: str                      # jsonl | tlog | daemon-trace | vehicle-trace | scenario-trace
    source: str
    true_depth: bool = False       # the depth is the plant's own state (no sensor in between)
    notes: list = field(default_factory=list)

    def __post_init__(self):
        n = len(self.t_s)
        for name in ("depth_m", "pwm_cmd", "ballast_cmd", "sample_age_s"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{self.source}: column {name} has {len(getattr(self, name))} rows, t_s {n}")
        if n < 20:
            raise ValueError(f"{self.source}: {n} ticks with a time; the fit needs at least 20")
        if np.any(np.diff(self.t_s) <= 0):
            i = int(np.argmax(np.diff(self.t_s) <= 0))
            raise ValueError(f"{self.source}: time does not increase at row {i + 1} "
                             f"(t_s {self.t_s[i]!r} then {self.t_s[i + 1]!r})")
        if np.count_nonzero(np.isfinite(self.depth_m)) < 20:
            raise ValueError(f"{self.source}: fewer than 20 ticks with a depth")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def _fnum(x) -> float:
    if x is None or x == "":
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def read_jsonl(path: str | Path) -> FlightData:
    """The daemon's flight log (bridge/flightlog.py): its tick records, and those of the files
    it rotated into (``<stem>.1.jsonl``, ...), in order."""
    path = Path(path)
    files = [path]
    m = re.fullmatch(r"(.*?)(\.\d+)?\.jsonl", path.name)
    if m and not m.group(2):
        rot = sorted(path.parent.glob(f"{m.group(1)}.*.jsonl"),
                     key=lambda p: int(p.name[len(m.group(1)) + 1:-6]) if p.name[len(m.group(1)) + 1:-6].isdigit()
                     else -1)
        files += [p for p in rot if p.name[len(m.group(1)) + 1:-6].isdigit()]
    t, z, pwm, bal, age = [], [], [], [], []
    for f in files:
        with open(f) as fh:
            for lineno, line in enumerate(fh, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    if fh.read(1) == "":            # a last line cut by a crash: the rest is good
                        break
                    raise FlightLogError(f"{f}:{lineno}: not a JSON line") from None
                if rec.get("type") != "tick":
                    continue
                try:
                    # the tick ran (read its sample, sent its commands) at its deadline plus its lateness
                    late = _fnum(rec.get("lateness_s"))
                    t.append(float(rec["t_s"]) + (0.0 if math.isnan(late) else late))
                    pwm.append(int(rec["pwm_cmd"]))
                    bal.append(int(rec["ballast_cmd"]))
                except (KeyError, TypeError, ValueError) as e:
                    raise FlightLogError(f"{f}:{lineno}: tick record without a usable {e}") from None
                z.append(_fnum(rec.get("depth_m")))
                a = _fnum(rec.get("sample_age_s"))
                age.append(0.0 if math.isnan(a) else a)
    if not t:
        raise FlightLogError(f"{path}: no tick records")
    return _data(t, z, pwm, bal, age, "jsonl", str(path))


def _data(t, z, pwm, bal, age, kind, source, true_depth=False) -> FlightData:
    try:
        return FlightData(np.asarray(t, float), np.asarray(z, float), np.asarray(pwm, int),
                          np.asarray(bal, int), np.asarray(age, float), kind, source, true_depth)
    except ValueError as e:
        raise FlightLogError(str(e)) from None


def read_csv(path: str | Path, max_rate_hz: float = 20.0) -> FlightData:
    """A CSV trace: the daemon's ``--trace`` (bridge/trace.py), the simulated vehicle's
    (sim/vehicle_trace.py: the true depth, at the physics rate, thinned to ``max_rate_hz``) or an
    offline scenario's (sim/scenarios.write_csv).  Needs t_s, depth_m, pwm_cmd, ballast_cmd."""
    path = Path(path)
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        cols = rd.fieldnames or []
        missing = [c for c in ("t_s", "depth_m", "pwm_cmd", "ballast_cmd") if c not in cols]
        if missing:
            raise FlightLogError(f"{path}: a CSV trace needs the columns t_s, depth_m, pwm_cmd, ballast_cmd; "
                           f"missing {', '.join(missing)} (has {', '.join(cols) or 'no header'})")
        rows = list(rd)
    if "sample_age_s" in cols:
        kind, true_depth = "daemon-trace", False
    elif "setpoint_m" in cols:
        kind, true_depth = "scenario-trace", True
    else:
        kind, true_depth = "vehicle-trace", True
    t, z, pwm, bal, age = [], [], [], [], []
    last_t = -math.inf
    for i, r in enumerate(rows, 2):
        try:
            ti = float(r["t_s"])
            p, b = int(float(r["pwm_cmd"])), int(float(r["ballast_cmd"]))
        except (TypeError, ValueError):
            raise FlightLogError(f"{path}:{i}: t_s, pwm_cmd or ballast_cmd is not a number") from None
        if ti - last_t < 1.0 / max_rate_hz - 1e-9 and (not pwm or (p == pwm[-1] and b == bal[-1])):
            continue                      # thinned: a row the held commands do not need
        last_t = ti
        late = _fnum(r.get("lateness_s"))
        t.append(ti + (0.0 if math.isnan(late) else late))
        z.append(_fnum(r["depth_m"]))
        pwm.append(p)
        bal.append(b)
        a = _fnum(r.get("sample_age_s"))
        age.append(0.0 if math.isnan(a) else a)
    return _data(t, z, pwm, bal, age, kind, str(path), true_depth)


@dataclass(frozen=True)
class TlogMap:
    """How the daemon's MAVLink traffic carries depth and commands (its [depth], [thrusters] and
    [ballast] sections; the defaults are the daemon's)."""

    depth_source: str = "SCALED_PRESSURE2"
    surface_pressure_hpa: float = 1013.25
    water_density_kg_m3: float = 1025.0
    g_m_s2: float = 9.81
    thruster_channel: int = 3
    above_neutral: str = "up"
    ballast_method: str = "relay"
    valve_relay: int = 0
    pump_relay: int = 1
    servo: int = 9
    servo_eject_us: int = 1100
    servo_stop_us: int = 1500
    servo_inject_us: int = 1900

    @classmethod
    def from_daemon_config(cls, path: str | Path) -> "TlogMap":
        """The mapping of the daemon config the flight was flown with (already checked by the
        daemon then): the keys it sets, the daemon's defaults (this class's) for the rest.  Read
        as plain TOML, since the simulator does not import the daemon's own modules."""
        raw = load_toml(path)
        d, t, b = (raw.get(s, {}) for s in ("depth", "thrusters", "ballast"))
        dflt = cls()
        chans = t.get("channels", [dflt.thruster_channel])
        return cls(d.get("source", dflt.depth_source), d.get("surface_pressure_hpa", dflt.surface_pressure_hpa),
                   d.get("water_density_kg_m3", dflt.water_density_kg_m3), d.get("g_m_s2", dflt.g_m_s2),
                   chans[0] if chans else dflt.thruster_channel, t.get("above_neutral", dflt.above_neutral),
                   b.get("method", dflt.ballast_method), b.get("valve_relay", dflt.valve_relay),
                   b.get("pump_relay", dflt.pump_relay), b.get("servo", dflt.servo),
                   b.get("servo_eject_us", dflt.servo_eject_us), b.get("servo_stop_us", dflt.servo_stop_us),
                   b.get("servo_inject_us", dflt.servo_inject_us))


def read_tlog(path: str | Path, mapping: TlogMap = TlogMap()) -> FlightData:
    """The daemon's .tlog (pymavlink): one tick per RC_CHANNELS_OVERRIDE it sent, with the ballast
    state its last DO_SET_RELAY (or DO_SET_SERVO) commands set and the newest depth message."""
    from bridge.common import mavlink_codec as mc
    mu = mc.load_mavutil()
    mp = mapping
    try:
        conn = mu.mavlink_connection(str(path), dialect=mc.DIALECT)
    except OSError as e:
        raise FlightLogError(f"{path}: {e.strerror or e}") from None
    sign = -1 if mp.above_neutral == "up" else 1
    relays = {mp.valve_relay: 0, mp.pump_relay: 0}
    ballast = 0
    depth, depth_t = math.nan, math.nan
    t, z, pwm, bal, age = [], [], [], [], []
    t0 = None
    clock: list[tuple[float, float]] = []       # (tlog time, the autopilot's time_boot_ms) of depth messages
    want = ["RC_CHANNELS_OVERRIDE", "COMMAND_LONG", mp.depth_source]
    try:
        while True:
            msg = conn.recv_match(type=want)
            if msg is None:
                break
            ts = float(getattr(msg, "_timestamp", 0.0))
            if t0 is None:
                t0 = ts
            typ = msg.get_type()
            if typ == mp.depth_source:
                boot = getattr(msg, "time_boot_ms", None)
                if boot is not None:
                    clock.append((ts, boot / 1000.0))
                if typ == "SCALED_PRESSURE2":
                    depth = mc.pressure_to_depth_m(msg.press_abs, mp.surface_pressure_hpa,
                                                   mp.water_density_kg_m3, mp.g_m_s2)
                elif typ == "GLOBAL_POSITION_INT":
                    depth = mc.relative_alt_to_depth_m(msg.relative_alt)
                else:
                    depth = mc.vfr_alt_to_depth_m(msg.alt)
                depth_t = ts
            elif typ == "COMMAND_LONG":
                if msg.command == mc.mavlink.MAV_CMD_DO_SET_RELAY and mp.ballast_method == "relay":
                    inst = int(msg.param1)
                    if inst in relays:
                        relays[inst] = int(msg.param2)
                        ballast = mc.relays_to_ballast(bool(relays[mp.valve_relay]), bool(relays[mp.pump_relay]))
                elif msg.command == mc.mavlink.MAV_CMD_DO_SET_SERVO and mp.ballast_method == "servo" \
                        and int(msg.param1) == mp.servo:
                    ballast = mc.servo_us_to_ballast(int(msg.param2), mp.servo_eject_us, mp.servo_stop_us,
                                                     mp.servo_inject_us)
            else:
                us = getattr(msg, f"chan{mp.thruster_channel}_raw")
                if not 800 <= us <= 2200:          # ignore / release: the autopilot's, not a command
                    continue
                pct = int(round(sign * mc.us_to_pwm_pct(us)))
                if t and ts - t0 <= t[-1]:
                    ts = t0 + t[-1] + 1e-6         # two frames in one tlog microsecond
                t.append(ts - t0)
                pwm.append(pct)
                bal.append(ballast)
                z.append(depth)
                age.append(0.0 if math.isnan(depth_t) else ts - depth_t)
    except Exception as e:          # pymavlink's own parse errors on a damaged file
        if not t:
            raise FlightLogError(f"{path}: not a readable tlog ({e})") from None
    if not t:
        raise FlightLogError(f"{path}: no RC_CHANNELS_OVERRIDE on channel {mp.thruster_channel} (the daemon's "
                       f"thruster commands); is it the daemon's tlog, and the channel right?")
    # The tlog's stamps are the wall clock; the vehicle's time is the autopilot's boot clock (a
    # simulated vehicle run faster than real time has the two apart): map one onto the other.
    scale = 1.0
    if len(clock) >= 10:
        cw, cb = np.array(clock).T
        if np.ptp(cw) > 0:
            scale = float(np.polyfit(cw - cw[0], cb, 1)[0])
    if not 0.01 < scale < 1000.0:
        scale = 1.0
    t = [x * scale for x in t]
    age = [x * scale for x in age]
    d = _data(t, z, pwm, bal, age, "tlog", str(path))
    if abs(scale - 1.0) > 0.01:
        d.notes.append(f"the tlog's wall-clock times are scaled by {scale:.4g} to the autopilot's clock "
                       f"(a simulated vehicle run faster than real time)")
    return d


def read_log(path: str | Path, mapping: TlogMap | None = None) -> FlightData:
    """Any of the logs, chosen by the file's name: .jsonl, .tlog, or .csv."""
    p = Path(path)
    if not p.is_file():
        raise FlightLogError(f"{p}: no such file")
    if p.suffix == ".jsonl":
        return read_jsonl(p)
    if p.suffix == ".tlog":
        return read_tlog(p, mapping or TlogMap())
    if p.suffix == ".csv":
        return read_csv(p)
    raise FlightLogError(f"{p}: unknown log type {p.suffix!r}; expected .jsonl (flight log), .tlog or .csv (trace)")


# --- the model -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    scale: float                 # its typical size: the search's unit and a finite-difference step
    lo: float
    hi: float
    off: float | None = None     # the value that switches the imperfection off (None: none)
    resolve: float = 0.0         # an interval wider than this (and than the value) is not identification
    doc: str = ""


PARAMS = (
    Param("mass_kg", "kg", 50.0, 1.0, 2e4, doc="M = M_I + M_A"),
    Param("damping_n_s_m", "N s/m", 10.0, 0.0, 1e4, doc="beta"),
    Param("net_buoyancy_kg", "kg", 0.01, -1.0, 1.0, doc="nabla rho - M_I, positive floats up"),
    Param("thrust_up_n_per_pct", "N/%", 0.3, 1e-4, 100.0, doc="thrust per PWM percent, pwm < 0"),
    Param("thrust_down_n_per_pct", "N/%", 0.3, 1e-4, 100.0, doc="thrust per PWM percent, pwm > 0"),
    Param("thruster_lag_s", "s", 0.1, 0.0, 5.0, 0.0, 0.05, "first-order lag of the thrust"),
    Param("ballast_inflow_kg_s", "kg/s", 1e-4, 0.0, 1.0, None, 1e-5, "valve inflow at the surface"),
    Param("inflow_gain_1_m", "1/m", 0.05, 0.0, 1.0, 0.0, 0.02, "inflow(z) = q_in (1 + gain z)"),
    Param("ballast_outflow_kg_s", "kg/s", 1e-4, 0.0, 1.0, None, 1e-5, "pump outflow at the surface"),
    Param("outflow_loss_1_m", "1/m", 0.05, 0.0, 1.0, 0.0, 0.02, "outflow(z) = q_out max(0, 1 - loss z)"),
    Param("pump_delay_s", "s", 1.0, 0.0, 60.0, 0.0, 0.5, "the pump moves no water this long after eject"),
    Param("tank_leak_1_s", "1/s", 5e-3, 0.0, 1.0, None, 2e-3, "k of eq. (15)"),
    Param("delay_s", "s", 0.1, 0.0, 2.0, 0.0, 0.05, "the depth sensor's delay"),
    Param("z0_m", "m", 1.0, 0.0, 1e4, doc="depth at the log's start"),
    Param("w0_m_s", "m/s", 0.1, -5.0, 5.0, doc="heave speed at the log's start"),
)
PARAM = {p.name: p for p in PARAMS}
NAMES = tuple(p.name for p in PARAMS)
ANCHORS = ("thrust_down_n_per_pct", "thrust_up_n_per_pct", "mass_kg", "ballast_inflow_kg_s", "ballast_outflow_kg_s")


def vehicle_values(vp: VehicleParams, delay_s: float = 0.0) -> dict[str, float]:
    """The model's parameters of a VehicleParams (the contract's 0 = "as alpha" resolved)."""
    g = lambda name, default=0.0: float(getattr(vp, name, default) or 0.0)  # noqa: E731
    return {
        "mass_kg": vp.mass_inertial_kg + vp.mass_added_kg, "damping_n_s_m": vp.damping_n_s_m,
        "net_buoyancy_kg": vp.net_buoyancy_kg,
        "thrust_up_n_per_pct": g("thrust_up_n_per_pct") or vp.alpha2_n,
        "thrust_down_n_per_pct": g("thrust_down_n_per_pct") or vp.alpha2_n,
        "thruster_lag_s": g("thruster_lag_s"),
        "ballast_inflow_kg_s": g("ballast_inflow_kg_s") or vp.alpha1_kg_s, "inflow_gain_1_m": g("inflow_gain_1_m"),
        "ballast_outflow_kg_s": g("ballast_outflow_kg_s") or vp.alpha1_kg_s,
        "outflow_loss_1_m": g("outflow_loss_1_m"), "pump_delay_s": g("pump_delay_s"),
        "tank_leak_1_s": vp.tank_leak_1_s if vp.tank_model == "leaky" else 0.0,
        "delay_s": delay_s, "z0_m": 0.0, "w0_m_s": 0.0,
    }


@dataclass(frozen=True)
class Fixed:
    """What the fit does not search: the tank's limits and first content, gravity, the dead band."""

    tank_min_kg: float = 0.0
    tank_max_kg: float = 0.35
    tank_initial_kg: float = 0.0
    dead_band_pct: float = 0.0
    g_m_s2: float = 9.81


def thrust_n(pwm, dead_band_pct, up, down):
    """Force of the PWM commands (broadcast): none within the dead band, else the gain of its side."""
    pwm = np.asarray(pwm, float)
    gain = np.where(pwm < 0, up, down)
    return np.where(np.abs(pwm) <= dead_band_pct, 0.0, gain * pwm)


def _pump_since(t: np.ndarray, ballast: np.ndarray) -> np.ndarray:
    """Per tick: how long the eject command has been in force at the tick's start (0 elsewhere)."""
    since = np.zeros(len(t))
    start = None
    for i, b in enumerate(ballast):
        if b < 0:
            if start is None:
                start = t[i]
            since[i] = t[i] - start
        else:
            start = None
    return since


def simulate(data: FlightData, P: dict[str, np.ndarray], fx: Fixed) -> np.ndarray:
    """The depth at every tick time and one step after the last, (B, N + 1), for B parameter sets.

    Eq. (14)-(15) of sim/plant.py with the imperfections of its [actuators] keys: the thrust
    of the dead band and up/down gains through a first-order lag (solved exactly over the
    tick, as its input is held), the valve's inflow growing and the pump's outflow falling
    with depth, the pump's start delay (the share of the tick after it), the leak, the tank's
    limits and the surface.  One RK4 step per tick of at most 0.1 s (more when longer).
    """
    t = data.t_s
    n = len(t)
    h_all = np.empty(n)
    h_all[:-1] = np.diff(t)
    h_all[-1] = float(np.median(h_all[:-1]))
    pw = data.pwm_cmd
    bal = data.ballast_cmd
    since = _pump_since(t, bal)
    M, beta, nb = P["mass_kg"], P["damping_n_s_m"], P["net_buoyancy_kg"]
    F = thrust_n(pw[None, :], fx.dead_band_pct, P["thrust_up_n_per_pct"][:, None],
                 P["thrust_down_n_per_pct"][:, None])                      # (B, N)
    lam = np.maximum(P["thruster_lag_s"], 1e-9)
    qin, gin = P["ballast_inflow_kg_s"], P["inflow_gain_1_m"]
    qout, lout = P["ballast_outflow_kg_s"], P["outflow_loss_1_m"]
    dpump, k = P["pump_delay_s"], P["tank_leak_1_s"]
    g, mmin, mmax = fx.g_m_s2, fx.tank_min_kg, fx.tank_max_kg
    B = len(M)
    z = P["z0_m"].astype(float).copy()
    w = P["w0_m_s"].astype(float).copy()
    m = np.full(B, float(fx.tank_initial_kg))
    f = np.zeros(B)                    # the thrusters at rest before the log (as the plant starts)
    out = np.empty((B, n + 1))
    out[:, 0] = z
    gb = g * nb

    def deriv(z, w, m, ft, b, act):
        mc = np.clip(m, mmin, mmax)
        if b > 0:
            q = qin * (1.0 + gin * z)
        elif b < 0:
            q = -qout * np.maximum(0.0, 1.0 - lout * z) * act
        else:
            q = 0.0
        dm = q - k * mc
        dm = np.where(((mc <= mmin) & (dm < 0.0)) | ((mc >= mmax) & (dm > 0.0)), 0.0, dm)
        acc = (-beta * w + g * mc - gb + ft) / (M + mc)
        acc = np.where((z <= 0.0) & (w <= 0.0) & (acc < 0.0), 0.0, acc)
        return w, acc, dm

    for i in range(n):
        hi = h_all[i]
        nsub = max(1, int(math.ceil(hi / 0.1 - 1e-9)))
        h = hi / nsub
        b = bal[i]
        Fi = F[:, i]
        for j in range(nsub):
            if b < 0:
                s0 = since[i] + j * h
                act = np.clip((s0 + h - dpump) / h, 0.0, 1.0)
            else:
                act = 1.0
            x = h / lam
            e_half = np.exp(-0.5 * x)
            e_full = e_half * e_half
            # The stage-1 force is set so that RK4's Simpson weights integrate the exponential exactly
            # (f itself when the lag is long against the step, the new force when it is short: no lag
            # gives the held force over the whole tick).
            a = 6.0 * (1.0 - e_full) / x - 4.0 * e_half - e_full
            f0, fh, f1 = Fi + (f - Fi) * a, Fi + (f - Fi) * e_half, Fi + (f - Fi) * e_full
            k1z, k1w, k1m = deriv(z, w, m, f0, b, act)
            k2z, k2w, k2m = deriv(z + 0.5 * h * k1z, w + 0.5 * h * k1w, m + 0.5 * h * k1m, fh, b, act)
            k3z, k3w, k3m = deriv(z + 0.5 * h * k2z, w + 0.5 * h * k2w, m + 0.5 * h * k2m, fh, b, act)
            k4z, k4w, k4m = deriv(z + h * k3z, w + h * k3w, m + h * k3m, f1, b, act)
            z = z + h / 6.0 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
            w = w + h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
            m = np.clip(m + h / 6.0 * (k1m + 2.0 * k2m + 2.0 * k3m + k4m), mmin, mmax)
            at_top = z < 0.0
            w = np.where(at_top & (w < 0.0), 0.0, w)
            z = np.where(at_top, 0.0, z)
            f = f1
        out[:, i + 1] = z
    return out


def _grid(data: FlightData):
    """An even grid over the log at its tick period, with the commands in force at each point.

    The period is the slope of the tick times against their tick numbers (a skipped tick counts
    one more), so that the grid stays on the ticks from the first to the last: neither a skewed
    jitter (which moves the median) nor a skipped tick (which moves the mean) lets it drift.
    The grid's phase is the ticks' median offset from it, not the first tick's time: a late first
    tick (a daemon's first tick runs while it is still starting) would put every command of the
    grid that late.
    """
    t = data.t_s
    dt = float(np.median(np.diff(t)))
    t0 = float(t[0])
    for _ in range(3):                    # the numbering from the period, the period from the numbering
        k = np.round((t - t0) / dt)
        if k[-1] <= 0:
            break
        dt = float(np.polyfit(k, t - t0, 1)[0])
        t0 = t0 + float(np.median(t - t0 - dt * k))
    n = int(math.floor((t[-1] - t0) / dt + 1e-6)) + 1
    tu = t0 + dt * np.arange(n)
    # each point takes the commands of its own tick: the last one within half a period after it
    idx = np.clip(np.searchsorted(t, tu + 0.5 * dt, side="right") - 1, 0, len(t) - 1)
    return tu, dt, data.pwm_cmd[idx], data.ballast_cmd[idx], idx


def _modal_zoh(u: np.ndarray, dt: float, terms) -> np.ndarray:
    """Response, at the grid points from rest, of sum_i r_i / (s - p_i) to u held over each step:
    each real pole is one exact first-order recursion (scipy.signal.lfilter)."""
    from scipy.signal import lfilter
    y = np.zeros(len(u))
    for r, p in terms:
        if p == 0.0:
            e, g = 1.0, r * dt
        else:
            e = math.exp(p * dt)
            g = r * math.expm1(p * dt) / p
        y[1:] += lfilter([g], [1.0, -e], u[:-1])
    return y


def _heave_terms(M: float, beta: float, lag_s: float):
    """Partial fractions (residue, pole) of the depth per newton: 1/(s (M s + beta)), and through
    the thrust's lag 1/((lag s + 1) s (M s + beta)); distinct poles (a lag equal to M/beta is
    moved by a part in 1e6)."""
    a = beta / M
    heave = [(1.0 / beta, 0.0), (-1.0 / beta, -a)]
    if lag_s <= 1e-6:
        return heave, heave
    c = 1.0 / lag_s
    if abs(c - a) < 1e-6 * a:
        c = a * (1.0 + 1e-6)
    k = c / M                                      # 1/(M lag) = c/M
    lagged = [(k / (a * c), 0.0), (-k / (a * (c - a)), -a), (k / (c * (c - a)), -c)]
    return heave, lagged


def _tank_path(q: np.ndarray, e: float, g: float, m0: float, lo: float, hi: float, k: float) -> np.ndarray:
    """The tank's water at the grid points, m[j+1] = e m[j] + g q[j] (exact for a held flow and the
    leak), held at a limit while the flow pushes beyond it: (n + 1,)."""
    from scipy.signal import lfilter
    n = len(q)
    m = np.empty(n + 1)
    m[0] = m0
    j = 0
    tol = 1e-12
    while j < n:
        seg, _ = lfilter([g], [1.0, -e], q[j:], zi=[e * m[j]])
        bad = np.flatnonzero((seg < lo - tol) | (seg > hi + tol))
        if len(bad) == 0:
            m[j + 1:] = seg
            break
        i = int(bad[0])
        m[j + 1:j + 1 + i] = seg[:i]
        p = j + 1 + i
        lim = lo if seg[i] < lo else hi
        m[p] = lim
        # held at the limit while the flow and the leak push beyond it
        while p < n and ((lim == lo and q[p] - k * lo <= 0.0) or (lim == hi and q[p] - k * hi >= 0.0)):
            m[p + 1] = lim
            p += 1
        j = p
    return m


class _Grid:
    """The even grid of a log, with what every simulation on it reuses."""

    def __init__(self, data: FlightData):
        self.t, self.dt, self.pwm, self.bal, _ = _grid(data)
        self.since = _pump_since(self.t, self.bal)
        ok = np.isfinite(data.depth_m)
        self.depth = np.interp(self.t, data.t_s[ok], data.depth_m[ok])
        self.tg = np.append(self.t, self.t[-1] + self.dt)


def simulate_linear(data: FlightData, P: dict[str, np.ndarray], fx: Fixed, grid: _Grid | None = None):
    """The same model as ``simulate`` on an even grid, fast: (grid times, depth (B, n + 1)).

    The thrust's lag and the heave, linear, are one transfer function from the held thrust to
    the depth, 1/((lag s + 1) s (M s + beta)), and the water's weight g (m - nb) enters through
    1/(s (M s + beta)); both are run exactly for inputs held over each step, as sums of
    first-order recursions (scipy.signal.lfilter).  The tank's recursion, exact over each step
    too, is held at its limits; the flows' depth is the measured depth.  What it leaves out
    against ``simulate``: the water's share of the inertia (m/M, under 1 %) and the surface, so
    it is used only for a log that stays below it.
    """
    gr = grid or _Grid(data)
    dt, pw, bal = gr.dt, gr.pwm, gr.bal
    n = len(gr.t)
    B = len(P["mass_kg"])
    F = thrust_n(pw[None, :], fx.dead_band_pct, P["thrust_up_n_per_pct"][:, None],
                 P["thrust_down_n_per_pct"][:, None])
    zf = gr.depth
    qin = P["ballast_inflow_kg_s"][:, None] * (1.0 + P["inflow_gain_1_m"][:, None] * zf[None, :])
    act = np.clip((gr.since[None, :] + dt - P["pump_delay_s"][:, None]) / dt, 0.0, 1.0)
    qout = P["ballast_outflow_kg_s"][:, None] * np.maximum(0.0, 1.0 - P["outflow_loss_1_m"][:, None] * zf[None, :])
    q = np.where(bal[None, :] > 0, qin, np.where(bal[None, :] < 0, -qout * act, 0.0))
    Z = np.empty((B, n + 1))
    tt = dt * np.arange(n + 1)
    for b in range(B):
        k = float(P["tank_leak_1_s"][b])
        e = math.exp(-k * dt)
        gk = -math.expm1(-k * dt) / k if k > 0 else dt
        if fx.tank_initial_kg > fx.tank_min_kg or np.any(bal != 0):
            m = _tank_path(q[b], e, gk, fx.tank_initial_kg, fx.tank_min_kg, fx.tank_max_kg, k)
        else:
            m = np.full(n + 1, float(fx.tank_initial_kg))
        G = fx.g_m_s2 * (0.5 * (m[:-1] + m[1:]) - P["net_buoyancy_kg"][b])
        M, beta = float(P["mass_kg"][b]), max(float(P["damping_n_s_m"][b]), 1e-6)
        heave, lagged = _heave_terms(M, beta, float(P["thruster_lag_s"][b]))
        u_f = np.append(F[b], F[b, -1])   # the thrusters at rest before the log (as the plant starts)
        u_g = np.append(G, G[-1])
        z = _modal_zoh(u_f, dt, lagged) + _modal_zoh(u_g, dt, heave)
        T = M / beta
        Z[b] = P["z0_m"][b] + P["w0_m_s"][b] * T * -np.expm1(-tt / T) + z
    return gr.tg, Z


def predict(data: FlightData, P: dict[str, np.ndarray], fx: Fixed, engine: str = "auto",
            grid: _Grid | None = None) -> np.ndarray:
    """The depth each logged sample should read, (B, N): the simulated depth delay_s + its age
    before the tick (the depth at the log's start before that).  engine: rk4 (``simulate``),
    linear (``simulate_linear``) or auto: linear, and rk4 for the parameter sets whose linear
    depth goes more than 1 cm above the surface (where only rk4 holds the vehicle at it)."""
    t_rk = np.append(data.t_s, data.t_s[-1] + (data.t_s[-1] - data.t_s[-2]))
    if engine == "rk4":
        tg, Z = t_rk, simulate(data, P, fx)
        rows = []
    else:
        tg, Z = simulate_linear(data, P, fx, grid)
        # (a centimetre is let pass: an iterate of the search, not a vehicle held at the surface)
        rows = np.flatnonzero(np.min(Z, axis=1) < -0.01) if engine == "auto" else []
    Y = np.empty((Z.shape[0], len(data.t_s)))
    if len(rows):
        Zr = simulate(data, {k: v[rows] for k, v in P.items()}, fx)
        for i, b in enumerate(rows):
            Y[b] = np.interp(data.t_s - data.sample_age_s - P["delay_s"][b], t_rk, Zr[i])
    for b in range(Z.shape[0]):
        if b not in rows:
            Y[b] = np.interp(data.t_s - data.sample_age_s - P["delay_s"][b], tg, Z[b])
    return Y


# --- stage 1: equation error -----------------------------------------------------------------


@dataclass
class DeadBand:
    value_pct: float               # the largest |PWM| level flown that gives no force (0: none)
    below_pct: float               # the smallest |PWM| level flown above it (its upper bound; inf: none)
    residual_by_candidate: dict    # the equation error's rms residual (m/s^2) for each dead band tried


def _uniform(data: FlightData):
    """The depth on an even grid at the median tick (interpolated where missing) for the filters."""
    tu, dt, pu, bu, _ = _grid(data)
    ok = np.isfinite(data.depth_m)
    zu = np.interp(tu, data.t_s[ok] - data.sample_age_s[ok], data.depth_m[ok])
    return tu, zu, pu, bu, dt


def equation_error(data: FlightData, fx: Fixed, template: dict[str, float], anchor: str, anchor_value: float,
                   filter_s: float = 0.5, shifts_s=(0.0, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8)) -> tuple[dict, DeadBand]:
    """Starting values, the dead band and the thrust's delay from the heave equation, linear in
    its unknowns once each side is passed through the same low-pass F(s) = 1/(filter_s s + 1)^3
    (a state-variable filter: s^2 F and s F give the depth's derivatives without differentiating
    the noise, and as both sides are filtered alike the smoothing biases nothing):

        s^2 F z = -(beta/M) s F z + (down/M) F pwm+ + (up/M) F pwm- - (g nb/M) F 1 + (g/M) s F m_t

    with pwm+- the commands beyond a candidate dead band, shifted by a candidate delay (what the
    sensor's delay and the thrust's lag together do), and m_t the tank the template's flows would
    give (s their scale).  Linear least squares for each candidate; the one with the smallest
    residual wins.  The dead band candidates are the |PWM| levels the log flies.
    """
    from scipy.signal import cont2discrete, lfilter
    tu, zu, pu, bu, dt = _uniform(data)
    den = np.polymul(np.polymul([filter_s, 1.0], [filter_s, 1.0]), [filter_s, 1.0])

    def filt(num, x):
        b, a, _ = cont2discrete((num, den), dt, method="bilinear")
        return lfilter(np.ravel(b), a, x - (x[0] if num != [1.0] else 0.0))

    zdd = filt([1.0, 0.0, 0.0], zu)
    zd = filt([1.0, 0.0], zu)
    F = lambda x: filt([1.0], np.asarray(x, float))  # noqa: E731
    # the tank as the template's flows would fill it (its shape; the scale is fitted)
    mt = np.zeros(len(tu))
    m = fx.tank_initial_kg
    q_in, q_out, k = template["ballast_inflow_kg_s"], template["ballast_outflow_kg_s"], template["tank_leak_1_s"]
    for i in range(len(tu)):
        mt[i] = m
        q = q_in if bu[i] > 0 else -q_out if bu[i] < 0 else 0.0
        m = min(max(m + dt * (q - k * m), fx.tank_min_kg), fx.tank_max_kg)
    win = int(round(8 * filter_s / dt))          # the filters' start transient, left out
    w0 = float(np.clip((zu[min(5, len(zu) - 1)] - zu[0]) / (min(5, len(zu) - 1) * dt), -1.0, 1.0))
    n = len(tu)
    keep = (zu > 0.05) & (np.arange(n) > win) & (np.arange(n) < n - win)
    if np.count_nonzero(keep) < 20:
        keep = np.ones(n, bool)
    levels = sorted({abs(int(x)) for x in pu.tolist() if x != 0})
    candidates = [0.0] + [float(lv) for lv in levels[:-1]]       # the largest level must give force
    best = None
    table = {}
    for db in candidates:
        for sh in shifts_s:
            j = np.clip(np.arange(n) - int(round(sh / dt)), 0, n - 1)
            ps = pu[j].astype(float)
            on = np.abs(ps) > db
            cols = [zd, F(np.ones(n)), F(np.where(on & (ps > 0), ps, 0.0)), F(np.where(on & (ps < 0), ps, 0.0))]
            if np.ptp(mt) > 0:
                cols.append(fx.g_m_s2 * F(mt))
            A = np.column_stack(cols)[keep]
            coef, *_ = np.linalg.lstsq(A, zdd[keep], rcond=None)
            rms = float(np.sqrt(np.mean((A @ coef - zdd[keep]) ** 2)))
            table[(db, sh)] = rms
            if best is None or rms < best[0]:
                best = (rms, db, sh, coef)
    _, db, sh, coef = best
    c = dict(zip(["a", "d", "dn", "up", "s"], coef))
    above = [float(lv) for lv in levels if lv > db]
    dead = DeadBand(db, above[0] if above else math.inf,
                    {f"{d:g}": min(v for (dd, _), v in table.items() if dd == d) for d in candidates})
    start = dict(template)
    M = template["mass_kg"]
    if anchor == "mass_kg":
        M = anchor_value
    elif anchor == "thrust_down_n_per_pct" and c["dn"] > 0:
        M = anchor_value / c["dn"]
    elif anchor == "thrust_up_n_per_pct" and c["up"] > 0:
        M = anchor_value / c["up"]
    elif anchor in ("ballast_inflow_kg_s", "ballast_outflow_kg_s") and c.get("s", 0) > 0:
        M = anchor_value / (c["s"] * template[anchor])
    if M > 0 and math.isfinite(M):
        start["mass_kg"] = M
        if -c["a"] * M > 0:
            start["damping_n_s_m"] = -c["a"] * M
        start["net_buoyancy_kg"] = float(np.clip(-c["d"] * M / fx.g_m_s2, -0.5, 0.5))
        for key, cc in (("thrust_down_n_per_pct", c["dn"]), ("thrust_up_n_per_pct", c["up"])):
            if cc > 0:
                start[key] = cc * M
        if 0.2 < c.get("s", 0.0) * M < 5.0:
            for q in ("ballast_inflow_kg_s", "ballast_outflow_kg_s"):
                start[q] = template[q] * c["s"] * M
    start[anchor] = anchor_value
    start["delay_s"] = sh
    start["thruster_lag_s"] = 0.05
    ok = np.isfinite(data.depth_m)
    start["z0_m"] = float(data.depth_m[ok][0])
    start["w0_m_s"] = w0
    return start, dead


# --- stage 2: output error -------------------------------------------------------------------


@dataclass
class Estimate:
    name: str
    value: float
    lo: float | None = None        # 95 % interval
    hi: float | None = None
    status: str = "fitted"         # fitted | anchor | not identifiable | assumed
    reason: str = ""
    unit: str = ""
    at_depth_m: float | None = None   # a flow identified at one depth only: that depth

    def line(self) -> str:
        if self.status == "fitted":
            return (f"{self.name:24s} {_g(self.value):>11s} {self.unit:6s} 95 % [{_g(self.lo)}, {_g(self.hi)}]"
                    + (f"  ({self.reason})" if self.reason else ""))
        if self.status == "not identifiable":
            return f"{self.name:24s} {'-':>11s} {self.unit:6s} not identifiable from this log: {self.reason}"
        return f"{self.name:24s} {_g(self.value):>11s} {self.unit:6s} {self.status}: {self.reason}"


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


@dataclass
class FitResult:
    data: FlightData
    estimates: dict[str, Estimate]
    values: dict[str, float]          # the model's every parameter (fitted, anchor or held)
    fixed: Fixed
    dead_band: DeadBand
    residual_rms_m: float
    n_samples: int
    predicted_m: np.ndarray
    template: VehicleParams
    anchor: str
    notes: list[str] = field(default_factory=list)

    def report(self) -> str:
        d = self.data
        head = (f"{d.source}: {d.kind}, {len(d.t_s)} ticks over {d.duration_s:.1f} s, {self.n_samples} depth samples\n"
                f"fit residual: rms {self.residual_rms_m * 1000:.2f} mm (measured - predicted depth)\n")
        body = "\n".join(e.line() for e in self.estimates.values())
        notes = "".join(f"\nnote: {n}" for n in self.notes)
        return head + body + notes + "\n"

    def as_dict(self) -> dict[str, Any]:
        return {"log": self.data.source, "kind": self.data.kind, "ticks": len(self.data.t_s),
                "duration_s": self.data.duration_s, "residual_rms_m": self.residual_rms_m,
                "anchor": self.anchor, "notes": self.notes,
                "dead_band_residual_by_candidate": self.dead_band.residual_by_candidate,
                "parameters": {k: vars(e) for k, e in self.estimates.items()}}


def _structural(data: FlightData, fx: Fixed, db: DeadBand) -> dict[str, str]:
    """Parameters the log cannot excite at all, with the reason."""
    why: dict[str, str] = {}
    pw, bal, z = data.pwm_cmd, data.ballast_cmd, data.depth_m
    active = np.abs(pw) > fx.dead_band_pct
    if not np.any(active & (pw < 0)):
        why["thrust_up_n_per_pct"] = "no upward thruster command beyond the dead band"
    if not np.any(active & (pw > 0)):
        why["thrust_down_n_per_pct"] = "no downward thruster command beyond the dead band"
    if np.count_nonzero(np.diff(np.where(active, pw, 0)) != 0) < 2:
        why["thruster_lag_s"] = "fewer than two thrust changes"
    for cmd, flow, depth_term, label in ((1, "ballast_inflow_kg_s", "inflow_gain_1_m", "inject"),
                                         (-1, "ballast_outflow_kg_s", "outflow_loss_1_m", "eject")):
        on = bal == cmd
        if not np.any(on):
            why[flow] = f"no ballast {label} command"
            why[depth_term] = f"no ballast {label} command"
            continue
        zz = z[on & np.isfinite(z)]
        span = float(np.ptp(zz)) if len(zz) else 0.0
        if span < 1.0:
            why[depth_term] = f"{label} used over {span:.2f} m of depth only (needs 1 m or more)"
    if not np.any(bal < 0):
        why["pump_delay_s"] = "no ballast eject command"
    first_in = int(np.argmax(bal > 0)) if np.any(bal > 0) else len(bal)
    if np.any(bal < 0) and fx.tank_initial_kg <= fx.tank_min_kg and not np.any(bal[first_in:] < 0):
        for k in ("ballast_outflow_kg_s", "outflow_loss_1_m", "pump_delay_s"):
            why.setdefault(k, "eject only while the tank is empty (no inject before it): no water moved")
    if fx.tank_initial_kg <= fx.tank_min_kg and not np.any(bal > 0):
        why["tank_leak_1_s"] = "the tank never holds water (no inject)"
    if data.true_depth:
        why["delay_s"] = "the log holds the plant's true depth, not a sensor's"
    return why


def _std_errors(J: np.ndarray, resid: np.ndarray, n_free: int, timing=None) -> np.ndarray:
    """Standard errors of a least-squares fit that stay honest when its residuals are correlated.

    A depth log's residuals are not white: what the model misses (a command applied a little
    late, a flow that is not quite first order) leaves an error that persists for seconds, and
    cov = s^2 (J^T J)^-1, which counts every sample as independent, then states intervals many
    times too narrow.  The covariance here is the sandwich (J^T J)^-1 S (J^T J)^-1 with S the
    long-run covariance of the score J_i r_i, estimated with Newey and West's Bartlett weights
    over a bandwidth chosen by Andrews' (1991) AR(1) rule from the residuals' lag-one
    correlation; with white residuals it is s^2 (J^T J)^-1 again.  Through the SVD of J: a
    parameter on a direction the log does not see (a singular value under 1e-9 of the largest)
    gets inf, where a pseudo-inverse would give it none.

    timing, if given: blocks T (N, c) of how each uncertain command time moves each predicted
    sample per standard deviation of that time (``_timing_sensitivity``); their share,
    J+ T T^T J+^T summed over the blocks, is added to the covariance: an error in the model's
    input the residual cannot show.
    """
    n = len(resid)
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    blind = S <= 1e-9 * S[0]
    e = resid - resid.mean()
    rho = float(np.clip(np.dot(e[1:], e[:-1]) / max(np.dot(e, e), 1e-300), -0.99, 0.99))
    alpha = 4.0 * rho ** 2 / ((1.0 - rho) ** 2 * (1.0 + rho) ** 2)
    lags = int(min(n // 4, math.ceil(1.1447 * (alpha * n) ** (1.0 / 3.0))))
    # the score in the SVD's coordinates: J = U S Vt, so (J^T J)^-1 J^T r = V S^-1 U^T r
    g = U[:, ~blind] * resid[:, None]
    long_run = g.T @ g
    for lag in range(1, lags + 1):
        c = g[lag:].T @ g[:-lag]
        long_run += (1.0 - lag / (lags + 1)) * (c + c.T)
    long_run *= n / max(n - n_free, 1)                       # the degrees of freedom the fit used
    A = Vt[~blind].T / S[~blind]
    var = np.einsum("ij,jk,ik->i", A, long_run, A)
    for block in timing or ():
        var = var + np.sum((A @ (U[:, ~blind].T @ block)) ** 2, axis=1)
    touched = np.any(np.abs(Vt[blind]) > 1e-6, axis=0) if np.any(blind) else np.zeros(J.shape[1], bool)
    return np.where(touched, math.inf, np.sqrt(np.maximum(var, 0.0)))


def _timing_sensitivity(data: FlightData, values: dict[str, float], fx: Fixed, grid: "_Grid", ok: np.ndarray,
                        sigma_s: float, block_elements: int = 2_000_000):
    """How much each thrust change's uncertain time moves each predicted sample, per sigma_s of
    that time: (N, c) blocks of the C changes, at most block_elements each (a long log has
    thousands of changes: the whole (N, C) matrix would not fit in memory).

    The log has the time each command was sent, not when the thrusters took it: the autopilot
    applies it at its next loop (ArduSub: 400 Hz), after the link's own jitter.  A change from
    force F0 to F1 taken d late is, to first order, an extra impulse (F0 - F1) d at the change,
    and the depth answers with the impulse response of the lagged heave, 1/((lag s + 1) s (M s +
    beta)); the sample i reads it at its own time (less its age and the sensor's delay).
    Ballast changes are left out: few, and their water moves the depth over seconds.
    """
    if sigma_s <= 0.0:
        return []
    dt = grid.dt
    F = thrust_n(grid.pwm, fx.dead_band_pct, values["thrust_up_n_per_pct"], values["thrust_down_n_per_pct"])
    j = np.flatnonzero(np.diff(F) != 0) + 1
    if len(j) == 0:
        return []
    _, lagged = _heave_terms(values["mass_kg"], max(values["damping_n_s_m"], 1e-6), values["thruster_lag_s"])
    pulse = np.zeros(len(grid.t) + 1)
    pulse[0] = 1.0 / dt                           # a unit impulse, spread over the first step
    h = _modal_zoh(pulse, dt, lagged)              # the depth per N s of impulse, at lags 0, dt, 2 dt, ...
    lag_grid = dt * np.arange(len(h))
    tau = (data.t_s - data.sample_age_s - values["delay_s"])[ok]
    c = (F[j - 1] - F[j]) * sigma_s
    step = max(1, block_elements // max(len(tau), 1))
    return (np.interp(tau[:, None] - grid.t[j[i:i + step]][None, :], lag_grid, h, left=0.0) * c[None, i:i + step]
            for i in range(0, len(j), step))


def identify(data: FlightData, template: VehicleParams | None = None, anchor: str = "thrust_down_n_per_pct",
             anchor_value: float | None = None, tank_initial_kg: float = 0.0, max_nfev: int = 100,
             command_timing_s: float = COMMAND_TIMING_S) -> FitResult:
    """Fit the model to a log (module docstring): estimates with 95 % intervals, the residual."""
    from scipy.optimize import least_squares
    from scipy.stats import chi2
    template = template or VehicleParams()
    if anchor not in ANCHORS:
        raise ValueError(f"anchor {anchor!r} is not one of {', '.join(ANCHORS)}")
    tmpl = vehicle_values(template)
    if anchor_value is None:
        anchor_value = tmpl[anchor]
    fx0 = Fixed(template.tank_min_kg, template.tank_max_kg, tank_initial_kg, 0.0, template.g_m_s2)
    start, db = equation_error(data, fx0, tmpl, anchor, anchor_value)
    fx = Fixed(fx0.tank_min_kg, fx0.tank_max_kg, tank_initial_kg, db.value_pct, template.g_m_s2)
    held = _structural(data, fx, db)
    notes = list(data.notes)
    if anchor in held:
        raise ValueError(f"the anchor {anchor} cannot be used with this log: {held[anchor]}; choose another "
                         f"with --anchor ({', '.join(a for a in ANCHORS if a not in held)})")
    values = {k: float(np.clip(start[k], PARAM[k].lo, PARAM[k].hi)) for k in NAMES}
    for k, why in held.items():
        values[k] = tmpl[k] if PARAM[k].off is None else PARAM[k].off
    ok = np.isfinite(data.depth_m)
    y = data.depth_m[ok]
    grid = _Grid(data)

    def run(free, x_rows):
        P = {k: np.full(len(x_rows), values[k]) for k in NAMES}
        for j, k in enumerate(free):
            P[k] = x_rows[:, j] * PARAM[k].scale
        return predict(data, P, fx, grid=grid)[:, ok]

    def jac_of(free, x, hi):
        """Forward differences, every column in one batched simulation (backwards at an upper bound)."""
        steps = 1e-4 * np.maximum(np.abs(x), 1.0)
        X = np.repeat(x[None, :], len(free) + 1, axis=0)
        st = np.where(x + steps > hi, -steps, steps)
        X[1:] += np.diag(st)
        Yb = run(free, X)
        return ((Yb[1:] - Yb[0]) / st[:, None]).T

    def fit(free):
        x0 = np.array([values[k] / PARAM[k].scale for k in free])
        lo = np.array([PARAM[k].lo / PARAM[k].scale for k in free])
        hi = np.array([PARAM[k].hi / PARAM[k].scale for k in free])
        x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

        def fun(x):
            return run(free, x[None, :])[0] - y

        def jac(x):
            return jac_of(free, x, hi)

        r = least_squares(fun, x0, jac=jac, bounds=(lo, hi), x_scale=1.0, max_nfev=max_nfev, method="trf")
        return r

    free = [k for k in NAMES if k not in held and k != anchor]
    if data.true_depth:
        free = [k for k in free if k != "delay_s"]
        values["delay_s"] = 0.0
    # a parameter that moves no predicted depth at the start is not in this log at all
    x_start = np.array([values[k] / PARAM[k].scale for k in free])
    col = np.linalg.norm(jac_of(free, x_start, np.array([PARAM[k].hi / PARAM[k].scale for k in free])), axis=0)
    for k, c in zip(list(free), col):
        if not c > 1e-9 * col.max():
            held[k] = "changing it changes no predicted depth of this log"
            free.remove(k)
    def solve(free):
        """First without the pump's delay (a search from no delay can wander off along the ridge
        where a later, faster pump empties the tank as soon), then everything from there; the
        better wins.  Returns the result, the parameters it freed and their 95 % half-widths."""
        staged = [k for k in free if k != "pump_delay_s"]
        r = fit(staged)
        for j, k in enumerate(staged):
            values[k] = float(r.x[j] * PARAM[k].scale)
        if len(staged) < len(free):
            first = dict(values)
            r_all = fit(free)
            if r_all.cost <= r.cost:
                r = r_all
                for j, k in enumerate(free):
                    values[k] = float(r.x[j] * PARAM[k].scale)
            else:
                values.update(first)
                free = staged
                held["pump_delay_s"] = "freeing it does not lower the residual (held off)"
        timing = None if data.true_depth else _timing_sensitivity(data, values, fx, grid, ok, command_timing_s)
        se = _std_errors(r.jac, r.fun, len(free), timing)
        return r, free, dict(zip(free, Z95 * se * np.array([PARAM[k].scale for k in free])))

    # Stage 1 gives the thrust's lag and the sensor's delay together, as one shift (it starts the
    # delay at all of it); on a slow vehicle the two act alike and a search from there can stop at
    # no lag.  The shift split evenly is a second start; the start whose fit is better is searched.
    shift = values["delay_s"] + values["thruster_lag_s"]
    if "delay_s" in free and "thruster_lag_s" in free and shift > 2 * values["thruster_lag_s"]:
        base, tried = dict(values), []
        for lag in (base["thruster_lag_s"], 0.5 * shift):
            values.update(base, thruster_lag_s=lag, delay_s=shift - lag)
            tried.append((fit([k for k in free if k != "pump_delay_s"]).cost, lag))
        values.update(base)
        lag = min(tried)[1]
        values["thruster_lag_s"], values["delay_s"] = lag, shift - lag
    r, free, half = solve(free)
    # A flow's depth dependence the log leaves open is left out, and the fit made again: the flow
    # is then the flow at the depth the log used it at.
    open_terms = [k for k in ("inflow_gain_1_m", "outflow_loss_1_m") if k in half
                  and not half[k] <= max(abs(values[k]), PARAM[k].resolve)]
    if open_terms:
        for k in open_terms:
            held[k] = (f"its 95 % interval +-{half[k]:.3g} {PARAM[k].unit} is wider than the value "
                       f"{values[k]:.3g} and than {PARAM[k].resolve:g} {PARAM[k].unit}")
            values[k] = 0.0
        r, free, half = solve([k for k in free if k not in open_terms])
    # An imperfection the log leaves wide open is not identified (it stays in the fit, so the
    # others' intervals carry the doubt; the vehicle file keeps it off).
    stat_held: dict[str, str] = {}
    for k in free:
        pr = PARAM[k]
        if not math.isfinite(half[k]):
            stat_held[k] = "the log does not move the prediction along it (its interval is unbounded)"
        elif pr.resolve and half[k] > max(abs(values[k]), pr.resolve):
            stat_held[k] = (f"its 95 % interval +-{half[k]:.3g} {pr.unit} is wider than the value "
                            f"{values[k]:.3g} and than {pr.resolve:g} {pr.unit}")
    resid = r.fun
    rms = float(np.sqrt(np.mean(resid ** 2)))
    est: dict[str, Estimate] = {}
    for k in NAMES:
        pr = PARAM[k]
        if k in stat_held:
            est[k] = Estimate(k, values[k], max(pr.lo, values[k] - half[k]), min(pr.hi, values[k] + half[k]),
                              status="not identifiable", reason=stat_held[k], unit=pr.unit)
        elif k in half:
            est[k] = Estimate(k, values[k], max(pr.lo, values[k] - half[k]), min(pr.hi, values[k] + half[k]),
                              unit=pr.unit)
        elif k == anchor:
            est[k] = Estimate(k, values[k], status="anchor", reason="given (every force and the mass scale "
                              "together in heave: one must be known)", unit=pr.unit)
        elif k in held:
            est[k] = Estimate(k, values[k], status="not identifiable", reason=held[k], unit=pr.unit)
        else:
            est[k] = Estimate(k, values[k], status="assumed", reason="held", unit=pr.unit)
    # a flow whose depth dependence the log cannot see is the flow at the depth it was used at
    for cmd, flow, term in ((1, "ballast_inflow_kg_s", "inflow_gain_1_m"), (-1, "ballast_outflow_kg_s",
                                                                            "outflow_loss_1_m")):
        on = (data.ballast_cmd == cmd) & ok
        if est[flow].status == "fitted" and est[term].status == "not identifiable" and np.any(on):
            zm = float(np.mean(data.depth_m[on]))
            est[flow].reason = f"at {zm:.2f} m, the mean depth it was used at ({term} not identifiable)"
            est[flow].at_depth_m = zm
    # the dead band: a discrete choice at the PWM levels flown
    if db.below_pct == math.inf and db.value_pct == 0.0:
        est["thruster_dead_band_pct"] = Estimate("thruster_dead_band_pct", 0.0, status="not identifiable",
                                                 reason="no thruster level with force", unit="%")
    else:
        est["thruster_dead_band_pct"] = Estimate(
            "thruster_dead_band_pct", db.value_pct, db.value_pct, db.below_pct, unit="%",
            status="fitted", reason="PWM levels flown: every value in [largest with no force, smallest with "
                                    "force) gives the same vehicle")
    # the sensor's noise: the residual's spread (a bound: model error adds to it)
    dof = max(len(y) - len(free), 1)
    ssr = float(np.sum(resid ** 2))
    if data.true_depth:
        est["noise_m"] = Estimate("noise_m", 0.0, status="not identifiable",
                                  reason="the log holds the plant's true depth, not a sensor's", unit="m")
    else:
        est["noise_m"] = Estimate("noise_m", math.sqrt(ssr / dof), math.sqrt(ssr / chi2.ppf(0.975, dof)),
                                  math.sqrt(ssr / chi2.ppf(0.025, dof)), unit="m")
        notes.append("noise_m is the residual's standard deviation: what the model does not explain counts as "
                     "noise, so it bounds the sensor's noise from above")
    notes.append(f"dry mass M_I {template.mass_inertial_kg:g} kg is kept from the template: heave sees only "
                 f"M = M_I + M_A")
    notes.append(f"the tank holds {tank_initial_kg:g} kg at the log's start (assumed); its limits "
                 f"[{template.tank_min_kg:g}, {template.tank_max_kg:g}] kg are the template's")
    P1 = {k: np.array([values[k]]) for k in NAMES}
    pred = predict(data, P1, fx)[0]
    return FitResult(data, est, dict(values), fx, db, rms, int(len(y)), pred, template, anchor, notes)


# --- outputs ---------------------------------------------------------------------------------


def fitted_vehicle(res: FitResult) -> VehicleParams:
    """The template with what the fit identified (the rest as the template has it)."""
    v, e, vp = res.values, res.estimates, res.template
    names = {f.name for f in fields(VehicleParams)}

    def ident(k):
        return e[k].status in ("fitted", "anchor")

    ch: dict[str, Any] = {}
    if ident("mass_kg"):
        ch["mass_added_kg"] = max(0.0, v["mass_kg"] - vp.mass_inertial_kg)
    for k in ("damping_n_s_m", "net_buoyancy_kg"):
        if ident(k):
            ch[k] = v[k]
    if ident("tank_leak_1_s") and vp.tank_model == "leaky":
        ch["tank_leak_1_s"] = v["tank_leak_1_s"]
    up, dn = v["thrust_up_n_per_pct"], v["thrust_down_n_per_pct"]
    ups, dns = ident("thrust_up_n_per_pct"), ident("thrust_down_n_per_pct")
    if ups or dns:
        ch["alpha2_n"] = 0.5 * (up + dn) if ups and dns else (up if ups else dn)
    qi, qo = v["ballast_inflow_kg_s"], v["ballast_outflow_kg_s"]
    qis, qos = ident("ballast_inflow_kg_s"), ident("ballast_outflow_kg_s")
    if qis or qos:
        ch["alpha1_kg_s"] = 0.5 * (qi + qo) if qis and qos else (qi if qis else qo)
    imperf = {"thrust_up_n_per_pct": up if ups else None, "thrust_down_n_per_pct": dn if dns else None,
              "thruster_dead_band_pct": e["thruster_dead_band_pct"].value
              if e["thruster_dead_band_pct"].status == "fitted" else None,
              "ballast_inflow_kg_s": qi if qis else None, "ballast_outflow_kg_s": qo if qos else None}
    for k in ("thruster_lag_s", "inflow_gain_1_m", "outflow_loss_1_m", "pump_delay_s"):
        imperf[k] = v[k] if ident(k) else None
    for k, x in imperf.items():
        if x is not None and k in names:
            ch[k] = x
    if (ups or dns) and "thrust_table_n" in names:
        ch["thrust_table_n"] = ()         # a table would replace the gains identified
    ch = {k: x for k, x in ch.items() if k in names}
    return vp.with_(**ch)


def _toml_value(x) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        return repr(float(f"{x:.6g}")) if math.isfinite(x) else "nan"
    if isinstance(x, str):
        return json.dumps(x)
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in x) + "]"
    if x is None:
        return '"auto"'
    raise TypeError(f"no TOML for {x!r}")


def dump_toml(doc: dict[str, dict[str, Any]], comments: dict[tuple[str, str], str] | None = None,
              header: str = "") -> str:
    """Sections of scalars and lists as TOML, a comment after the keys that have one."""
    comments = comments or {}
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    for sec, keys in doc.items():
        out.append("")
        out.append(f"[{sec}]")
        for k, x in keys.items():
            line = f"{k} = {_toml_value(x)}"
            c = comments.get((sec, k))
            out.append(f"{line:40s} # {c}" if c else line)
    return "\n".join(out) + "\n"


def vehicle_toml(res: FitResult, template_path: str | Path | None = None) -> str:
    """The template vehicle file's sections with the identified values, each commented with its
    interval, or why it stays as the template has it; loads with sim.vehicle_config.load_vehicle."""
    import tomllib
    from .vehicle_config import DEFAULT_VEHICLE_FILE
    path = Path(template_path) if template_path else DEFAULT_VEHICLE_FILE
    doc = tomllib.loads(path.read_text())
    vp = fitted_vehicle(res)
    e = res.estimates
    comments: dict[tuple[str, str], str] = {}

    def note(k):
        x = e[k]
        if x.status == "fitted":
            at = f" at {x.at_depth_m:.1f} m (its depth dependence not identified)" if x.at_depth_m is not None else ""
            return f"identified{at}, 95 % [{_g(x.lo)}, {_g(x.hi)}] {x.unit}"
        return f"{x.status}: {x.reason}" if x.status != "not identifiable" else f"template: {x.reason}"

    for name in ("mass_added_kg", "damping_n_s_m", "net_buoyancy_kg"):
        doc["vehicle"][name] = getattr(vp, name)
    comments[("vehicle", "mass_added_kg")] = f"M - M_I; M {note('mass_kg')}"
    comments[("vehicle", "damping_n_s_m")] = note("damping_n_s_m")
    comments[("vehicle", "net_buoyancy_kg")] = note("net_buoyancy_kg")
    doc.setdefault("tank", {})["leak_1_s"] = vp.tank_leak_1_s
    comments[("tank", "leak_1_s")] = note("tank_leak_1_s")
    act = doc.setdefault("actuators", {})
    act["alpha1_kg_s"], act["alpha2_n"] = vp.alpha1_kg_s, vp.alpha2_n
    comments[("actuators", "alpha2_n")] = "mean of the up and down thrust gains"
    comments[("actuators", "alpha1_kg_s")] = "mean of the inflow and outflow"
    from .vehicle_config import SCHEMA
    act_keys = {k.name for s in SCHEMA if s.name == "actuators" for k in s.keys}
    for k in ("thruster_dead_band_pct", "thrust_up_n_per_pct", "thrust_down_n_per_pct", "thruster_lag_s",
              "ballast_inflow_kg_s", "inflow_gain_1_m", "ballast_outflow_kg_s", "outflow_loss_1_m", "pump_delay_s"):
        if k in act_keys and hasattr(vp, k):
            act[k] = getattr(vp, k)
            comments[("actuators", k)] = note(k)
    sitl = doc.setdefault("sitl", {})
    for k in ("noise_m", "delay_s"):
        if e[k].status == "fitted":
            sitl[k] = max(0.0, e[k].value)
        comments[("sitl", k)] = note(k)
    header = (f"Vehicle identified by depth-sim identify from {res.data.source}\n"
              f"({res.data.kind}, {res.data.duration_s:.0f} s; fit residual rms {res.residual_rms_m * 1000:.2f} mm;\n"
              f"anchor {res.anchor} = {res.values[res.anchor]:.4g}). Everything else: the template {path}.")
    return dump_toml(doc, comments, header)


def plot_fit(res: FitResult, path: str | Path) -> None:
    """Measured against predicted depth, the residual, and the commands (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = res.data
    ok = np.isfinite(d.depth_m)
    fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True,
                           gridspec_kw={"height_ratios": [3, 1.2, 1.2, 0.8]})
    ax[0].plot(d.t_s[ok], d.depth_m[ok], ".", ms=2, color="0.5", label="measured")
    ax[0].plot(d.t_s, res.predicted_m, "C0", lw=1.2, label="predicted (identified model)")
    ax[0].invert_yaxis()
    ax[0].set_ylabel("depth [m]")
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_title(f"{Path(d.source).name}: fit residual rms {res.residual_rms_m * 1000:.2f} mm")
    ax[1].plot(d.t_s[ok], (d.depth_m - res.predicted_m)[ok] * 1000, "C3", lw=0.6)
    ax[1].set_ylabel("residual [mm]")
    ax[2].step(d.t_s, d.pwm_cmd, "C3", where="post", lw=0.8)
    ax[2].set_ylabel("thruster PWM [%]")
    ax[3].step(d.t_s, d.ballast_cmd, "C4", where="post", lw=0.8)
    ax[3].set_yticks([-1, 0, 1], ["eject", "stop", "inject"])
    ax[3].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def cmd_identify(args) -> int:
    """depth-sim identify LOG: print the estimates, write JSON, Markdown, PNG and the vehicle file."""
    import sys
    from .vehicle_config import load_vehicle
    tmpl_vp, _ = load_vehicle(args.template)
    mapping = TlogMap.from_daemon_config(args.bridge_config) if args.bridge_config else TlogMap()
    try:
        data = read_log(args.log, mapping)
        if not (math.isfinite(args.command_timing_s) and 0.0 <= args.command_timing_s <= 1.0):
            raise ValueError(f"--command-timing-s {args.command_timing_s}: must be within 0..1 s")
        res = identify(data, tmpl_vp, anchor=args.anchor, anchor_value=args.anchor_value,
                       tank_initial_kg=args.initial_tank_kg, command_timing_s=args.command_timing_s)
    except (FlightLogError, ValueError) as e:
        print(f"depth-sim identify: {e}", file=sys.stderr)
        return 2
    print(res.report(), end="")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify.json").write_text(json.dumps(res.as_dict(), indent=2, default=float) + "\n")
    (out / "identify.md").write_text(markdown_table(res))
    plot_fit(res, out / "fit.png")
    vpath = Path(args.vehicle_out) if args.vehicle_out else out / "vehicle.toml"
    vpath.write_text(vehicle_toml(res, args.template))
    load_vehicle(vpath)                         # what is written must load
    print(f"wrote {vpath}, {out / 'identify.json'}, {out / 'identify.md'}, {out / 'fit.png'}")
    return 0


def markdown_table(res: FitResult) -> str:
    rows = ["| parameter | value | 95 % interval | unit | status |", "|---|---|---|---|---|"]
    for e in res.estimates.values():
        iv = f"[{_g(e.lo)}, {_g(e.hi)}]" if e.status == "fitted" else ""
        val = _g(e.value) if e.status != "not identifiable" else "-"
        st = e.status + (f": {e.reason}" if e.reason and e.status != "fitted" else "")
        rows.append(f"| {e.name} | {val} | {iv} | {e.unit} | {st} |")
    return (f"Fit of `{res.data.source}` ({res.data.kind}, {res.data.duration_s:.0f} s): residual rms "
            f"{res.residual_rms_m * 1000:.2f} mm\n\n" + "\n".join(rows) + "\n")


def add_arguments(ap) -> None:
    ap.add_argument("log", help="the daemon's flight log (.jsonl), its .tlog, or a CSV trace (daemon or vehicle)")
    ap.add_argument("--out", default="out/identify", help="directory for identify.json/.md, fit.png, vehicle.toml")
    ap.add_argument("--vehicle-out", help="write the identified vehicle file here (default OUT/vehicle.toml)")
    ap.add_argument("--template", help="vehicle file whose values the log does not identify are kept "
                                       "(default config/vehicle.toml)")
    ap.add_argument("--anchor", default="thrust_down_n_per_pct", choices=ANCHORS,
                    help="the one force (or the mass) taken as known: heave scales all of them together "
                         "(default: the down thrust per PWM percent)")
    ap.add_argument("--anchor-value", type=float, help="its value (default: the template's)")
    ap.add_argument("--initial-tank-kg", type=float, default=0.0, help="water in the tank at the log's start")
    ap.add_argument("--command-timing-s", type=float, default=COMMAND_TIMING_S,
                    help="standard deviation of when the thrusters take a command against when the log says it "
                         f"was sent, counted in the intervals (default {COMMAND_TIMING_S * 1000:.2f} ms: ArduSub's "
                         "400 Hz loop; a simulated vehicle at physics_rate_hz R: 1/(R sqrt 12))")
    ap.add_argument("--bridge-config", help="for a .tlog: the daemon's config (depth source, thruster channel, "
                                            "ballast relays); default the daemon's defaults")
