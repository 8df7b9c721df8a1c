"""The daemon's config file: sections, checks, and the parsed result."""
from __future__ import annotations

import os
import re
import stat
import tempfile
from pathlib import Path
from typing import Any

from .common.config import ACTUATORS, CONFIG_DIR, CONTROLLER, Key, Section, check_design, file_kind, load_toml, validate
from .common.dbc import CAN
from .common.errors import ConfigError, EndpointError, OptionError, SigningKeyError
from .failsafe import ACTIONS, FailsafeConfig
from .transports import BACKENDS

DEPTH_SOURCES = ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT", "VFR_HUD", "CAN")
ACTUATOR_SINKS = ("mavlink", "can")
SETPOINT_SOURCES = ("fixed", "profile", "paper", "mavlink", "zenoh")

MAVLINK = Section("mavlink", (
    Key("endpoint", str, "", doc="link to the autopilot, e.g. udpout:127.0.0.1:14551 (\"\": no MAVLink)"),
    Key("gcs_endpoint", str, "", doc="optional second link for a ground station (\"\": none)"),
    Key("system_id", int, 255, 1, 255, doc="ArduSub honours RC overrides only from SYSID_MYGCS (255)"),
    Key("component_id", int, 191, 1, 255, doc="MAV_COMP_ID_ONBOARD_COMPUTER"),
    Key("autopilot_system_id", int, 1, 1, 255,
        doc="system id of the autopilot whose heartbeats and depth are read (its SYSID_THISMAV)"),
    Key("autopilot_component_id", int, 1, 0, 255,
        doc="its component id (1: the autopilot; 0: any component of that system)"),
    Key("signing_key_file", str, "", doc="MAVLink 2 signing key (64 hex digits or a passphrase), mode 600 (\"\": off)"),
    Key("accept_unsigned_telemetry", bool, True,
        doc="with a key: still accept unsigned telemetry (heartbeats, depth); commands must always be signed"),
    Key("arm", bool, False, doc="arm the vehicle at start (MAV_CMD_COMPONENT_ARM_DISARM), checking the ACK; "
                                "ArduSub boots disarmed and gives no thrust until armed"),
    Key("mode", str, "", choices=("", "MANUAL", "STABILIZE", "ACRO"),
        doc="set this flight mode at start (MAV_CMD_DO_SET_MODE; \"\": leave the mode alone); the daemon "
            "commands thrust only in a mode where channel 3 is direct heave"),
    Key("rc_echo_rate_hz", float, 4.3, 0.0, 50.0,
        doc="ask for RC_CHANNELS at this rate and compare the thrust channel with what was sent, to see "
            "another writer (a topside joystick); 0: do not watch.  Keep it off the loop rate's "
            "harmonics (4.3 Hz against 10 or 20 Hz ticks): an echo locked to just after the daemon's own "
            "write would show the other writer almost never"),
    Key("pilot_release_s", float, 5.0, 0.5, 600.0,
        doc="after another writer was seen on the thrust channel, take it back once the channel has "
            "rested at neutral this long"),
    Key("peer", str, "", doc="on a udpin endpoint: the autopilot's address host:port, the only sender "
                             "listened to (\"\": the address its first valid heartbeat comes from)"),
    Key("gcs_peer", str, "", doc="on a udpin gcs_endpoint: the ground station's address host:port "
                                 "(\"\": the address the first valid heartbeat comes from)"),
    Key("receive", str, "per_tick", choices=("per_tick", "on_arrival"),
        doc="per_tick: read the UDP sockets once at each tick, arrival times from the kernel "
            "(one wake-up per tick); on_arrival: wake for every datagram (serial and TCP links always do)"),
))

DEPTH = Section("depth", (
    Key("source", str, "SCALED_PRESSURE2", choices=DEPTH_SOURCES,
        doc="where the depth comes from: a MAVLink message of the autopilot, or the CAN DEPTH frame"),
    Key("system_id", int, 1, 1, 255, doc="sender of the depth messages"),
    Key("component_id", int, 1, 0, 255,
        doc="component id of the depth messages' sender (0: any component of system_id)"),
    Key("surface_pressure_hpa", float, 1013.25, 800.0, 1200.0,
        doc="absolute pressure at the surface, for depth from pressure (see surface_pressure_from_vehicle)"),
    Key("water_density_kg_m3", float, 1025.0, 990.0, 1050.0,
        doc="water density for depth from pressure: 1025 sea water, 997 fresh"),
    Key("g_m_s2", float, 9.81, 9.7, 9.9,
        doc="gravity for depth from pressure"),
    Key("min_m", float, -1.0, -100.0, 0.0, doc="valid range: lower end"),
    Key("max_m", float, 1000.0, 0.1, 11000.0, doc="valid range: upper end"),
    Key("max_rate_m_s", float, 3.0, 0.01, 100.0, doc="plausible rate of change"),
    Key("timeout_s", float, 1.0, 0.05, 60.0,
        doc="a sample older than this is not used; the floor of the timeout that follows the measured rate"),
    Key("timeout_periods", float, 2.5, 1.0, 100.0,
        doc="the stale timeout is at least this many periods of the depth message's measured rate"),
    Key("rate_hz", float, 20.0, 0.0, 200.0,
        doc="ask the autopilot for the depth message at this rate (MAV_CMD_SET_MESSAGE_INTERVAL), and again "
            "when the measured rate falls; 0: do not ask"),
    Key("surface_pressure_from_vehicle", bool, True,
        doc="take the surface pressure from the autopilot's BAROn_GND_PRESS of the depth sensor where it "
            "answers (surface_pressure_hpa otherwise)"),
    Key("check_source", bool, True,
        doc="check that the depth message is the depth sensor: BARO_PRIMARY, and pressure against "
            "GLOBAL_POSITION_INT where both arrive; a dry source is refused"),
))

SETPOINT = Section("setpoint", (
    Key("source", str, "fixed", choices=SETPOINT_SOURCES,
        doc="fixed: depth_m; profile: profile_file; paper: the paper's profile; mavlink or zenoh: commanded from the GCS or shore"),
    Key("depth_m", float, 5.0, 0.0, 11000.0, doc="fixed setpoint, and the initial one for mavlink"),
    Key("profile_file", str, "", doc="CSV time_s,depth_m for source = profile (relative to this file)"),
    Key("min_m", float, 0.0, 0.0, 11000.0,
        doc="the shallowest setpoint accepted from any source"),
    Key("max_m", float, 100.0, 0.0, 11000.0,
        doc="the deepest setpoint accepted from any source"),
    Key("mavlink_system_id", int, 255, 1, 255,
        doc="source = mavlink: setpoints are taken from this system id only"),
    Key("mavlink_component_id", int, 190, 0, 255,
        doc="... and this component id (190: a ground station; 0: any component of that system)"),
))

THRUSTERS = Section("thrusters", (
    Key("channels", list, [3], 1, 18, item_type=int, doc="RC_CHANNELS_OVERRIDE channels of the vertical jets"),
    Key("above_neutral", str, "up", choices=("down", "up"),
        doc="what a PWM above 1500 us does; ArduSub's throttle channel (the default): up"),
))

OUTPUTS = Section("outputs", (
    Key("actuators", str, "mavlink", choices=ACTUATOR_SINKS, doc="which bus carries the ballast and thruster commands"),
))

# Telemetry to shore and commands from shore (see the Zenoh issue).
ZENOH = Section("zenoh", (
    Key("enabled", bool, False,
        doc="publish telemetry and events to shore over Zenoh, and answer status queries"),
    Key("vehicle", str, "auv1", doc="the vehicle's name in the key space auv/<vehicle>/..."),
    Key("mode", str, None, choices=("client", "peer", "router"), nullable=True,
        doc="Zenoh mode; omitted: the config file's, else client"),
    Key("connect", list, None, item_type=str, nullable=True,
        doc="endpoints to connect to; omitted: the config file's, else tcp/127.0.0.1:7447"),
    Key("listen", list, None, item_type=str, nullable=True,
        doc="endpoints to listen on; omitted: the config file's, else none"),
    Key("config_file", str, "", doc="a Zenoh json5 config (auth, ACL, TLS), relative to this file's folder"),
    Key("lease_s", float, 2.0, 0.5, 60.0, doc="transport lease: a frozen vehicle is noticed after this long"),
    Key("multicast_scouting", bool, False, doc="discovery by UDP multicast (off: endpoints only)"),
    Key("gossip", bool, False, doc="gossip scouting through routers (off: endpoints only)"),
    Key("telemetry_rate_hz", float, 0.0, 0.0, 1000.0, doc="telemetry records per second; 0: one per tick"),
    Key("queue_size", int, 256, 1, 100000, doc="records waiting for the publisher thread; the oldest is dropped"),
    Key("commands", bool, False, doc="accept setpoint/hold/resume from shore (needs auth and ACL)"),
))

BALLAST = Section("ballast", (
    Key("method", str, "relay", choices=("relay", "servo"),
        doc="relay: two relays (valve inject, pump eject, MAV_CMD_DO_SET_RELAY); servo: one output (MAV_CMD_DO_SET_SERVO)"),
    Key("valve_relay", int, 0, 0, 15,
        doc="method = relay: the relay instance of the inlet valve (inject)"),
    Key("pump_relay", int, 1, 0, 15,
        doc="method = relay: the relay instance of the pump (eject)"),
    Key("servo", int, 9, 1, 32,
        doc="method = servo: the autopilot output driving the ballast"),
    Key("servo_eject_us", int, 1100, 800, 2200,
        doc="method = servo: pulse width for eject (-1)"),
    Key("servo_stop_us", int, 1500, 800, 2200,
        doc="method = servo: pulse width for stop (0)"),
    Key("servo_inject_us", int, 1900, 800, 2200,
        doc="method = servo: pulse width for inject (+1)"),
    Key("refresh_s", float, 1.0, 0.1, 60.0, doc="re-send the ballast state this often"),
    Key("trim_when_disarmed", bool, False,
        doc="keep running the controller and apply its ballast command while the vehicle is disarmed "
            "(thrust stays neutral, and the PI then integrates what the thrusters would have taken); "
            "off: ballast stopped and the controller frozen"),
    Key("ack_timeout_s", float, 1.0, 0.05, 10.0,
        doc="a ballast command not acknowledged (COMMAND_ACK) within this is counted and sent again"),
))

FAILSAFE = Section("failsafe", (
    Key("depth_action", str, "surface", choices=ACTIONS,
        doc="what the daemon does while it has no fresh, plausible depth"),
    Key("max_depth_m", float, 100.0, 0.1, 11000.0,
        doc="deeper than this is a failsafe (clears max_depth_hysteresis_m shallower)"),
    Key("max_depth_hysteresis_m", float, 1.0, 0.0, 100.0,
        doc="the max-depth failsafe clears this much shallower than max_depth_m"),
    Key("max_depth_action", str, "surface", choices=ACTIONS,
        doc="what the daemon does below max_depth_m"),
    Key("heartbeat_timeout_s", float, 3.0, 0.5, 60.0,
        doc="no autopilot HEARTBEAT for this long is a failsafe"),
    Key("heartbeat_action", str, "neutral", choices=ACTIONS,
        doc="what the daemon does while the autopilot's heartbeat is lost"),
    Key("recovery_s", float, 2.0, 0.0, 600.0, doc="a cause must stay clear this long"),
    Key("startup_timeout_s", float, 10.0, 0.0, 600.0,
        doc="at start, wait this long for the first depth sample and heartbeat before a failsafe"),
    Key("surface_pwm_pct", int, 0, -100, 0, doc="thrust during 'surface' (0: neutral; negative is up)"),
    Key("depth_frozen_s", float, 0.0, 0.0, 600.0,
        doc="a depth reading unchanged, bit for bit, this long is a stuck sensor (0: off; for a sensor "
            "whose noise is above its resolution, so a good reading always moves)"),
    Key("depth_frozen_action", str, "surface", choices=ACTIONS,
        doc="what the daemon does while the depth reading is frozen (see depth_frozen_s)"),
    Key("reset_after_s", float, 30.0, 0.0, 3600.0,
        doc="a hold (the controller frozen, not in control) longer than this resets the controller when "
            "control returns; a shorter one resumes from the frozen state"),
))

LOG = Section("log", (
    Key("summary_period_s", float, 10.0, 0.5, 3600.0,
        doc="log a one-line summary (depth, commands, failsafe, counters) this often"),
    Key("dir", str, "", doc="flight log directory (\"\": none); relative to the working directory"),
    Key("max_bytes", int, 50_000_000, 10_000, 10**12, doc="rotate a flight log file beyond this size"),
    Key("flush_s", float, 0.5, 0.05, 1.0, doc="the flight log reaches the kernel at least this often"),
))

# `depth-bridge commission`: the manoeuvre's plan (bridge/commission.py flies it; docs/commissioning.md).
# The band is checked against [setpoint] and [failsafe] only when a manoeuvre is flown
# (commission.plan_from_config), so a config that never commissions is not refused for its defaults.
_PWM_LEVEL = "a multiple of [actuators] pwm_step_pct"
COMMISSION = Section("commission", (
    Key("depth_min_m", float, 2.0, 0.0, 11000.0,
        doc="the safe band's shallow edge: the excitation flies only while the depth is in the band"),
    Key("depth_max_m", float, 10.0, 0.1, 11000.0,
        doc="the safe band's deep edge, shallower than [failsafe] max_depth_m; leaving the band interrupts "
            "the excitation and the controller brings the vehicle back to the band's middle"),
    Key("settle_tolerance_m", float, 1.0, 0.05, 1000.0,
        doc="the excitation starts (and goes on after an interruption) once the depth has stayed this close "
            "to the band's middle, and still (within half of it of where it was), for settle_dwell_s"),
    Key("settle_dwell_s", float, 5.0, 0.0, 600.0, doc="how long the depth must stay within settle_tolerance_m"),
    Key("settle_timeout_s", float, 300.0, 1.0, 3600.0,
        doc="flying this long without settling ends the manoeuvre (incomplete, neutral)"),
    Key("max_interruptions", int, 3, 0, 100,
        doc="interruptions (band left, a failsafe) after which the rest of the excitation is skipped for the hold"),
    Key("quiet_s", float, 20.0, 0.0, 600.0,
        doc="open-loop neutral (thrust 0, ballast stopped) at the start: the sensor's noise, the buoyancy drift"),
    Key("step_pwm_pct", list, [10, 20, 40, 60], 1, 100, item_type=int,
        doc=f"thrust step amplitudes, each flown down then up ({_PWM_LEVEL}); include one near the dead band"),
    Key("step_s", float, 2.0, 0.1, 120.0,
        doc="each step's length; the excursion is about amplitude x alpha2_n x step_s / damping"),
    Key("step_rest_s", float, 15.0, 0.0, 600.0,
        doc="neutral after each step and each PRBS: the coast to rest (a few M/beta)"),
    Key("prbs_pwm_pct", list, [20, 40, 60], 1, 100, item_type=int,
        doc=f"PRBS amplitudes: one maximum-length sequence of +-A per amplitude ({_PWM_LEVEL})"),
    Key("prbs_bit_s", float, 0.5, 0.05, 60.0, doc="the PRBS's bit time (a multiple of the control period)"),
    Key("prbs_order", int, 6, 3, 10, doc="the PRBS's shift register length n: 2^n - 1 bits per sequence"),
    Key("ballast_inject_s", float, 90.0, 0.0, 3600.0, doc="ballast inject (+1), thrust neutral"),
    Key("ballast_hold_s", float, 60.0, 0.0, 3600.0,
        doc="quiet after the inject and after the eject (the tank's leak, the drift)"),
    Key("ballast_eject_s", float, 120.0, 0.0, 3600.0, doc="ballast eject (-1), thrust neutral"),
    Key("hold_s", float, 30.0, 0.0, 3600.0, doc="the closed-loop controller holds the band's middle at the end"),
), doc="The commissioning manoeuvre's plan (`depth-bridge commission`). Explained in "
       "[commissioning.md](commissioning.md).")

SCHEMA = (MAVLINK, DEPTH, SETPOINT, THRUSTERS, OUTPUTS, BALLAST, FAILSAFE, LOG, CONTROLLER, ACTUATORS, CAN, ZENOH,
          COMMISSION)
DEFAULT_FILE = CONFIG_DIR / "bridge.toml"


class DaemonConfig:
    """The checked config: sections as dicts, plus the objects built from them."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        src = str(self.path)
        doc = load_toml(self.path)
        if not doc:
            # Said as such: with every key at its default, the first complaint would be the
            # missing MAVLink link, which sends the reader looking for a typo in a key.
            what = ("the file is empty (0 bytes)" if self.path.stat().st_size == 0 else
                    "the file holds no sections or keys (only comments and blank lines)")
            raise ConfigError(f"{src}: {what}; a daemon config names at least its link, "
                              f"e.g. [mavlink] endpoint = \"udpout:127.0.0.1:14551\" (see config/bridge.toml)")
        self.raw: dict[str, dict[str, Any]] = validate(doc, SCHEMA, src)
        self.controller = check_design(self.raw, src)
        r = self.raw
        sp = r["setpoint"]
        if sp["min_m"] > sp["max_m"]:
            raise ConfigError(f"{src}: [setpoint] min_m = {sp['min_m']} is above max_m = {sp['max_m']}")
        # Every setpoint the daemon can be given (profile, MAVLink, Zenoh, a parameter) is clamped
        # to [min_m, max_m]: a range reaching deeper than the max-depth failsafe's limit would
        # fly the vehicle into the failsafe and out again, at the setpoint's command.
        limit = r["failsafe"]["max_depth_m"]
        if sp["max_m"] > limit:
            raise ConfigError(f"{src}: [setpoint] max_m = {sp['max_m']:g} is deeper than [failsafe] max_depth_m "
                              f"= {limit:g}; allowed: [setpoint] max_m <= [failsafe] max_depth_m (the setpoint "
                              f"range must lie inside the failsafe's depth limit)")
        self.profile = None
        if sp["source"] == "profile":
            if not sp["profile_file"]:
                raise ConfigError(f"{src}: [setpoint] profile_file is required when source = \"profile\"")
            self.profile_path = (self.path.parent / sp["profile_file"]).resolve()
            # Read now, not when the daemon starts: `check` then refuses a profile a run would.
            from .setpoint import load_profile_csv
            self.profile = load_profile_csv(self.profile_path,
                                            f"{src}: [setpoint] profile_file = {sp['profile_file']!r}: ",
                                            limits=(sp["min_m"], sp["max_m"]))
        elif sp["source"] == "paper":
            if not (sp["min_m"] <= 1.0 and 5.0 <= sp["max_m"]):
                raise ConfigError(f"{src}: [setpoint] source = \"paper\" flies 1..5 m, outside min_m..max_m = "
                                  f"{sp['min_m']:g}..{sp['max_m']:g}; allowed: min_m <= 1 and max_m >= 5")
        elif not sp["min_m"] <= sp["depth_m"] <= sp["max_m"]:
            raise ConfigError(f"{src}: [setpoint] depth_m = {sp['depth_m']:g} is outside min_m..max_m = "
                              f"{sp['min_m']:g}..{sp['max_m']:g}; allowed: min_m <= depth_m <= max_m (a setpoint "
                              f"outside them is refused, never clamped)")
        for key in ("endpoint", "gcs_endpoint"):
            value = r["mavlink"][key]
            problem = endpoint_problem(value) if value else None
            if problem:
                raise ConfigError(f"{src}: [mavlink] {key} = {value!r}: {problem}; allowed: {ENDPOINT_FORMS}")
        for key, link in (("peer", "endpoint"), ("gcs_peer", "gcs_endpoint")):
            value = r["mavlink"][key]
            if not value:
                continue
            if not r["mavlink"][link].startswith("udpin:"):
                raise ConfigError(f"{src}: [mavlink] {key} = {value!r}: a peer is named only for a udpin "
                                  f"{link} (a udpout link talks to its own address alone)")
            problem = endpoint_problem("udpin:" + value)
            if problem:
                raise ConfigError(f"{src}: [mavlink] {key} = {value!r}: {problem}; allowed: HOST:PORT")
        b = r["ballast"]
        if b["method"] == "relay" and b["valve_relay"] == b["pump_relay"]:
            raise ConfigError(f"{src}: [ballast] valve_relay and pump_relay are both {b['valve_relay']}")
        if r["setpoint"]["source"] == "zenoh" and not r["zenoh"]["enabled"]:
            raise ConfigError(f"{src}: [setpoint] source = \"zenoh\" needs [zenoh] enabled = true")
        if r["zenoh"]["enabled"]:
            from .common.zenoh_config import check_daemon_zenoh
            check_daemon_zenoh(r, self.path)
        if not r["mavlink"]["endpoint"]:
            if r["depth"]["source"] != "CAN":
                raise ConfigError(f"{src}: [depth] source = {r['depth']['source']!r} needs a MAVLink link, "
                                  f"but [mavlink] endpoint is empty")
            if r["outputs"]["actuators"] == "mavlink":
                raise ConfigError(f"{src}: [outputs] actuators = \"mavlink\" needs a MAVLink link, "
                                  f"but [mavlink] endpoint is empty")
            if r["setpoint"]["source"] == "mavlink" and not r["mavlink"]["endpoint"]:
                raise ConfigError(f"{src}: [setpoint] source = \"mavlink\" needs a MAVLink link")
        self.can_map = None
        if BACKENDS["can"].used(r):
            self.can_map = check_can(r, src)
        f = r["failsafe"]
        self.failsafe = FailsafeConfig(
            depth_timeout_s=r["depth"]["timeout_s"], depth_action=f["depth_action"],
            max_depth_m=f["max_depth_m"], max_depth_hysteresis_m=f["max_depth_hysteresis_m"],
            max_depth_action=f["max_depth_action"], heartbeat_timeout_s=f["heartbeat_timeout_s"],
            heartbeat_action=f["heartbeat_action"], recovery_s=f["recovery_s"],
            startup_timeout_s=f["startup_timeout_s"], frozen_timeout_s=f["depth_frozen_s"],
            frozen_action=f["depth_frozen_action"])

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.raw[section]


def check_can(r: dict, src: str):
    """The [can] section and its DBC, checked at load: the CanMap, or ConfigError naming the key."""
    from .common.dbc import CanMap, resolve_dbc
    c = r["can"]
    where = f"{src}: [can] "
    if c["reconnect_min_s"] > c["reconnect_max_s"]:
        raise ConfigError(f"{where}reconnect_min_s = {c['reconnect_min_s']} is above reconnect_max_s = "
                          f"{c['reconnect_max_s']}")
    roles = ["status", "heartbeat"]
    if r["depth"]["source"] == "CAN":
        if not c["depth_frame"]:
            raise ConfigError(f"{where}depth_frame is empty, but [depth] source = \"CAN\"")
        roles.append("depth")
    if r["outputs"]["actuators"] == "can":
        for key in ("ballast_frame", "thruster_frame"):
            if not c[key]:
                raise ConfigError(f"{where}{key} is empty, but [outputs] actuators = \"can\"")
        roles += ["ballast", "thruster"]
    # A device or a FIFO named as the DBC would be read for ever or block (cantools opens it
    # as a file): refused from its stat, before it is opened.  What else is wrong with the
    # path (missing, a directory) load_database says.
    dbc = resolve_dbc(c["dbc_file"], src)
    try:
        mode = os.stat(dbc).st_mode
    except OSError:
        mode = None
    if mode is not None and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise ConfigError(f"{where}dbc_file = {c['dbc_file']!r}: {dbc}: cannot read the DBC file: it is a "
                          f"{file_kind(mode)}, not a regular file")
    return CanMap.from_config(c, where, src, roles=tuple(roles))


# --- endpoints: their form, checked at load ------------------------------------------------------

ENDPOINT_FORMS = ("udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial "
                  "device /dev/...[,BAUD], with PORT in [1, 65535]")
_NETWORK_KINDS = ("udpin", "udpout", "udp", "tcp", "tcpin")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with an endpoint's form, or None.

    Only the form: whether the host resolves and a udpin port is free is the
    machine's state, not the file's, and mavlink_codec.check_endpoint asks
    (check_run calls it, as connecting does).
    """
    kind = endpoint.split(":", 1)[0]
    if kind in _NETWORK_KINDS:
        parts = endpoint.split(":")
        if len(parts) != 3:
            return f"expected {kind}:HOST:PORT"
        host, port_s = parts[1], parts[2]
        if not host:
            return "the host is empty"
        if not re.fullmatch(r"[0-9]{1,10}", port_s):
            return f"port {port_s!r} is not a number"
        if not 1 <= int(port_s) <= 65535:
            return f"port {int(port_s)} is outside [1, 65535]"
        return None
    if endpoint.startswith("/dev/"):
        device, comma, baud = endpoint.partition(",")
        if comma and not (re.fullmatch(r"[0-9]{1,8}", baud) and int(baud) > 0):
            return f"baud rate {baud!r} is not a positive integer"
        return None
    return "not a known kind of endpoint"


# --- what a run needs besides the file, checked before it opens a socket -------------------------

def _nearest_existing(p: Path) -> tuple[Path, os.stat_result]:
    """p itself, or the nearest of its parents that exists, with its stat (following symlinks)."""
    for q in (p, *p.parents):
        try:
            return q, os.stat(q)
        except (FileNotFoundError, NotADirectoryError):
            continue
    raise FileNotFoundError(f"no part of {p} exists")


def _probe_write(d: Path) -> str | None:
    """None if a file can be made in directory d, else why not.

    By making one: as root, permission bits allow everything, but a read-only
    mount, an immutable directory or a pseudo file system (/proc) still
    refuses.  tempfile.TemporaryFile is an unnamed O_TMPFILE file where the
    file system has those (nothing appears in d), else one unlinked at once.
    """
    try:
        tempfile.TemporaryFile(dir=d).close()
    except OSError as e:
        return e.strerror or str(e)
    return None


def dir_problem(value: str) -> str | None:
    """Why the flight log cannot be written in directory `value`, or None.

    FlightLog makes the directory with its parents (mkdir -p) and writes files
    in it, so it must be a directory that is writable, or one that can be made
    in the nearest directory above it that exists.
    """
    d = Path(os.path.realpath(value))    # through symlinks, as FlightLog makes it (a dangling one: its target)
    try:
        q, st = _nearest_existing(d)
    except OSError as e:
        return e.strerror or str(e)
    if not stat.S_ISDIR(st.st_mode):
        if q == d:
            return f"it is a {file_kind(st.st_mode)}, not a directory"
        return f"{q} is a {file_kind(st.st_mode)}, not a directory, so no directory can be made under it"
    why = _probe_write(q)
    if why is None:
        return None
    if q == d:
        return f"files cannot be written in it ({why})"
    return f"it does not exist and cannot be made: files cannot be written in {q} ({why})"


def file_problem(value: str) -> str | None:
    """Why a file the daemon opens for writing at `value` (the trace, the stats) cannot be, or None.

    open(..., "w") makes the file but not its directory, so the directory must exist.  A symlink
    is the file it names (open follows it, and makes a dangling one's target).  A FIFO or a socket
    is refused: opening a FIFO blocks until a reader comes (the run would hang at its start, or at
    its exit for --stats), and a socket cannot be opened at all.
    """
    f = Path(os.path.realpath(value))
    try:
        q, st = _nearest_existing(f)
    except OSError as e:
        return e.strerror or str(e)
    if q == f:
        if stat.S_ISDIR(st.st_mode):
            return "it is a directory"
        if stat.S_ISFIFO(st.st_mode) or stat.S_ISSOCK(st.st_mode):
            return f"it is a {file_kind(st.st_mode)}, not a file (opening it would wait for a reader or fail)"
        if not os.access(f, os.W_OK):
            return "it is not writable (permission denied)"
        return None
    if not stat.S_ISDIR(st.st_mode):
        return f"{q} is a {file_kind(st.st_mode)}, not a directory"
    if q != f.parent:
        return f"the directory {f.parent} does not exist"
    why = _probe_write(q)
    return None if why is None else f"files cannot be written in the directory {q} ({why})"


def _same_file(a, b) -> bool:
    """Whether paths a and b name one regular file (through symlinks and hard links); a device
    (--trace /dev/null --stats /dev/null) is no file to overwrite."""
    try:
        if not stat.S_ISREG(os.stat(a).st_mode):
            return False
        return os.path.samefile(a, b)
    except OSError:                      # one of them does not exist (yet): compare the names
        return os.path.realpath(a) == os.path.realpath(b)


def _inputs(cfg: DaemonConfig) -> list[tuple[str, Path]]:
    """The files a run reads beside its config: (what, path)."""
    r, out = cfg.raw, []
    if cfg.profile is not None:
        out.append(("[setpoint] profile_file", cfg.profile_path))
    if r["mavlink"]["signing_key_file"]:
        out.append(("[mavlink] signing_key_file", Path(r["mavlink"]["signing_key_file"])))
    if cfg.can_map is not None and r["can"]["dbc_file"]:
        from .common.dbc import resolve_dbc
        out.append(("[can] dbc_file", resolve_dbc(r["can"]["dbc_file"], cfg.path)))
    if r["zenoh"]["enabled"] and r["zenoh"]["config_file"]:
        from .common.config import resolve_beside
        out.append(("[zenoh] config_file", Path(resolve_beside(r["zenoh"]["config_file"], cfg.path))))
    return out


def check_run(cfg: DaemonConfig, *, lockstep: bool = False, log_dir: str | None = None,
              trace_path: str | None = None, stats_path: str | None = None) -> None:
    """Every check a run makes before it opens a socket, beyond the file's own (DaemonConfig).

    `depth-bridge check` and `depth-bridge run` both call this with the same
    options, so what one refuses the other refuses with the same message, and
    a run refused here has opened no socket and taken no lock.  Raises
    ConfigError (the config's key named), OptionError (a command-line option
    named), both exit 2, or EndpointError (exit 3) when an endpoint's host does
    not resolve or its udpin port is taken.  Makes nothing on disk.
    """
    src = str(cfg.path)
    if lockstep and cfg["depth"]["source"] == "CAN":
        raise ConfigError(f"{src}: [depth] source = 'CAN': --lockstep needs the depth on MAVLink (CAN depth "
                          f"frames carry no sample time); run free (--speedup) over CAN")
    if log_dir is not None:
        if log_dir:
            why = dir_problem(log_dir)
            if why:
                raise OptionError(f"--log-dir {log_dir!r}: {why}; allowed: a writable directory, or one that "
                                  f"can be made (it overrides [log] dir of {src})")
    elif cfg["log"]["dir"]:
        why = dir_problem(cfg["log"]["dir"])
        if why:
            raise ConfigError(f"{src}: [log] dir = {cfg['log']['dir']!r}: {why}; allowed: a writable directory, "
                              f"or one that can be made (\"\": no flight log)")
    for option, value in (("--trace", trace_path), ("--stats", stats_path)):
        if value:
            why = file_problem(value)
            if why:
                raise OptionError(f"{option} {value!r}: {why}; allowed: a writable file in a directory that "
                                  f"exists")
    # The trace and the stats are opened with "w": one that is a file the run reads (a slip of
    # the shell: --trace bridge.toml) would be replaced, and two of them would overwrite each other.
    taken = [(f"the config file {src}", cfg.path)] + [(f"the {what} of {src}", path) for what, path in _inputs(cfg)]
    for option, value in (("--trace", trace_path), ("--stats", stats_path)):
        if not value:
            continue
        for what, path in taken:
            if _same_file(value, path):
                raise OptionError(f"{option} {value!r}: that is {what}, which the run would overwrite; "
                                  f"allowed: a file of its own")
        taken.append((f"the {option} file", value))
    m = cfg["mavlink"]
    if not m["endpoint"]:
        return                           # no MAVLink node: no key is read and no MAVLink socket opened
    from .common.mavlink_codec import check_endpoint, load_signing_key
    if m["signing_key_file"]:
        try:
            load_signing_key(m["signing_key_file"])
        except SigningKeyError as e:
            raise ConfigError(f"{src}: [mavlink] signing_key_file = {m['signing_key_file']!r}: {e}") from None
    for key in ("endpoint", "gcs_endpoint"):
        value = m[key]
        if not value:
            continue
        try:
            check_endpoint(value)        # resolves the host; probes a udpin port (bound and closed again)
        except EndpointError as e:
            raise named_endpoint_error(src, key, value, e) from None


def named_can_error(src: str, c: dict, e: Exception) -> Exception:
    """A CAN bus that cannot be opened, as the config's: "<file>: [can] <keys>: why"."""
    keys = (f"host = {c['host']!r}, port = {c['port']}" if c["interface"] == "socketcand" else
            f"interface = {c['interface']!r}, channel = {c['channel']!r}")
    return type(e)(f"{src}: [can] {keys}: {e}")


def named_endpoint_error(src: str, key: str, value: str, e: EndpointError) -> EndpointError:
    """e ("endpoint '...': why") as the config's: "<file>: [mavlink] <key> = '<value>': why".
    check_run's refusals and the run's own (a serial device or TCP peer that cannot be opened)
    read alike."""
    why = str(e)
    for lead in (f"endpoint {value!r}: ", f"endpoint {value!r} "):
        if why.startswith(lead):
            why = why[len(lead):]
            break
    return type(e)(f"{src}: [mavlink] {key} = {value!r}: {why}")
