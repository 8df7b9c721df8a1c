"""The daemon as a MAVLink component: depth in, commands out, and good manners.

Depth source and actuator sink for the loop, plus what a companion
component owes the rest of the system: a 1 Hz HEARTBEAT, the PARAM
protocol, STATUSTEXT, and a COMMAND_ACK for every command addressed to it.

Single-threaded, in the loop thread.  With ``[mavlink] receive = "per_tick"``
(the default, on UDP) the loop does not wake for input: each tick reads
what the sockets hold (``service``), and every datagram's arrival time is
the kernel's receive stamp, so a sample's age is what it would have been had
the loop woken for it.  With "on_arrival" (and always on serial and TCP
links, and in lockstep) the loop wakes for every datagram (``fds``).  A
flood that fills a tick's share (DRAIN_MAX per link) switches to waking on
arrival until the backlog is gone.  Nothing here blocks.  A bad packet is
counted and logged once per kind, never raised.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque

from ..common.ardusub import PARAM_BARO_PRIMARY, gnd_press_param, mode_number
from ..common.counters import Counters
from ..common.errors import ConfigError, EndpointError, SigningKeyError
from ..common.mavlink_codec import (RC_IGNORE, FastDecoder, ballast_to_relays, ballast_to_servo_us, connect,
                                    decode_datagram, frame_msgid, is_checked, is_datagram, link_fd,
                                    load_signing_key, mavlink, msg_ids, override_channels, pressure_to_depth_m,
                                    pwm_pct_to_us, relative_alt_to_depth_m, setup_signing, vfr_alt_to_depth_m,
                                    whole_frames)
from ..common.ratelog import RateLimitedLog
from ..depth import DepthValidator
from . import ActuatorSink, Transport
from .mavlink_autopilot import AutopilotState, ChannelEcho, DepthSourceCheck, RateMeter, StartSequence, StreamRequest
from .mavlink_udp import ArrivalClock, UdpPeer, enable_rx_stamps, last_rx_realtime_s

log = logging.getLogger("depth-bridge")

# The messages _dispatch acts on (besides the configured depth source); any other
# message ID is counted as rx_unused without being decoded.
HANDLED = ("HEARTBEAT", "COMMAND_ACK", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "COMMAND_LONG",
           "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT", "RC_CHANNELS", "PARAM_VALUE", "SYS_STATUS")
# The depth messages compared with each other by the depth-source check.
CROSS_CHECKED = ("SCALED_PRESSURE2", "GLOBAL_POSITION_INT")
PARAM_READ_RETRY_S = 1.0
PARAM_READ_TRIES = 3
TEXT_LOG_PER_S = 5.0      # the autopilot's STATUSTEXT: at most this many log lines a second, the rest counted
DRAIN_MAX = 256          # messages handled per poll pass, so a flood cannot hold a tick
FRAMES_MAX = 128         # frames parsed of one datagram (1500 bytes hold at most 125); the rest is dropped
DROP_MAX = 65536         # foreign and junk datagrams dropped per pass (cheaply: they are not parsed)
BACKLOG_MAX = 16384      # ... and after a stall of the loop, so what came meanwhile is all read at once
GCS_PEERS_MAX = 4        # ground stations heard on one udpin gcs_endpoint
STALL_S = 0.25           # wall seconds between passes that make a stall
_ALL = 0
SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
# The daemon's events the autopilot (and every ground station on the links) is told of.
STATUSTEXT_EVENTS = frozenset({"failsafe_entered", "failsafe_cleared", "stop", "setpoint_refused",
                               "depth_source_refused", "log_write_failed", "log_write_resumed",
                               "can_two_senders", "can_two_senders_cleared"})


class MavlinkNode(Transport, ActuatorSink):
    name = "mavlink"

    def _connect(self, cfg, key: str, endpoint: str):
        """connect(), its refusal naming the config's file and key (a serial device or a TCP peer
        that cannot be opened is found only here: check_run does not open them)."""
        try:
            return connect(endpoint, self.sysid, self.compid)
        except EndpointError as e:
            from ..daemon_config import named_endpoint_error
            raise named_endpoint_error(str(getattr(cfg, "path", "the config")), key, endpoint, e) from None

    @classmethod
    def build(cls, cfg, daemon) -> "MavlinkNode":
        return cls(cfg, daemon.validator, daemon.clock.now, lockstep=daemon.lockstep,
                   heartbeat_stamp=daemon.hb_clock.now, from_monotonic=daemon.clock.from_monotonic)

    def __init__(self, cfg, validator: DepthValidator, stamp, *, lockstep: bool = False, heartbeat_stamp=None,
                 from_monotonic=None):
        """``stamp()``: the daemon's clock now; ``from_monotonic(t)``: a time.monotonic() on
        it (without it, arrival times are ``stamp()`` at reading, never the kernel's)."""
        m = cfg["mavlink"]
        self.cfg = cfg
        self.sysid, self.compid = m["system_id"], m["component_id"]
        self.ap_sys, self.ap_comp = m["autopilot_system_id"], m["autopilot_component_id"]
        d = cfg["depth"]
        self.depth_source = d["source"]
        self.depth_sys, self.depth_comp = d["system_id"], d["component_id"]
        self._p0, self._rho, self._g = d["surface_pressure_hpa"], d["water_density_kg_m3"], d["g_m_s2"]
        self.validator = validator
        self.stamp = stamp                      # daemon clock for arrival times
        self.heartbeat_stamp = heartbeat_stamp or stamp
        self.lockstep = lockstep
        self.links = []
        try:
            for key in ("endpoint", "gcs_endpoint"):
                if m[key]:
                    self.links.append(self._connect(cfg, key, m[key]))
        except BaseException:
            for c in self.links:
                c.close()
            raise
        self.ap = self.links[0]
        # UDP links talk to and hear one peer each (the autopilot; the ground station).
        self.peers = {}
        for c, peer, places in zip(self.links, (m["peer"], m["gcs_peer"]), (1, GCS_PEERS_MAX)):
            if is_datagram(c):
                self.peers[c] = UdpPeer(c, peer, relock_after_s=cfg["failsafe"]["heartbeat_timeout_s"],
                                        max_peers=places)
        self._fds = {link_fd(c): c for c in self.links}
        self._arrivals = ArrivalClock()
        self._rx_addr = None                    # the sender of the datagram being handled
        self._last_pass_mono: dict = {}
        # Arrival times from the kernel, on UDP links in clocked runs (lockstep uses the
        # vehicle's own stamps).  Receiving once per tick needs them on every link.
        self._from_mono = None if lockstep else from_monotonic
        self._kstamp = {c: self._from_mono is not None and is_datagram(c) and enable_rx_stamps(c.port)
                        for c in self.links}
        self.per_tick = m["receive"] == "per_tick" and not lockstep and all(self._kstamp.values())
        if m["receive"] == "per_tick" and not lockstep and not self.per_tick:
            log.info("[mavlink] receive = per_tick needs UDP links with kernel receive stamps: "
                     "waking for every message instead")
        self._backlog = False
        self._rx_t = 0.0                        # arrival of the datagram being handled, daemon clock
        self._rx_conn = None                    # ... or the link to ask the kernel for it
        self.signing = bool(m["signing_key_file"])
        if self.signing:
            try:
                key = load_signing_key(m["signing_key_file"])
            except SigningKeyError as e:
                self.close()
                raise ConfigError(f"{cfg.path}: [mavlink] {e}") from None
            unsigned_ok = m["accept_unsigned_telemetry"]
            for c in self.links:
                setup_signing(c, key, lambda name: unsigned_ok, self._refused_unsigned)
            del key
        self._counters = Counters()
        # The depth source is a MAVLink message unless depth comes from another bus ("CAN").
        depth_msgs = {self.depth_source} if hasattr(mavlink, f"MAVLINK_MSG_ID_{self.depth_source}") else set()
        # The autopilot as a real ArduSub: armed and mode from its HEARTBEAT, the depth stream
        # asked for and measured, the thrust channel's echo, the depth source checked.
        self.autopilot = AutopilotState()
        # Arming and the mode matter only when the thrust goes through the autopilot.
        on_mavlink = cfg["outputs"]["actuators"] == "mavlink"
        self.start_seq = StartSequence(mode_number(m["mode"]) if m["mode"] and on_mavlink else None,
                                       m["arm"] and on_mavlink)
        if (m["arm"] or m["mode"]) and not on_mavlink:
            log.info("[mavlink] arm and mode are left alone: the commands go on CAN, not through the autopilot")
        self._start_failed_reported = False
        self.depth_stream = None
        self.depth_meter = RateMeter() if depth_msgs else None       # measured whether asked for or not
        self.streams: list[StreamRequest] = []
        if depth_msgs and d["rate_hz"] > 0:
            self.depth_stream = StreamRequest(self.depth_source, d["rate_hz"], meter=self.depth_meter)
            self.streams.append(self.depth_stream)
        self.commands_on_mavlink = cfg["outputs"]["actuators"] == "mavlink"
        self.echo = None
        if self.commands_on_mavlink and m["rc_echo_rate_hz"] > 0 and not lockstep:
            self.echo = ChannelEcho(cfg["thrusters"]["channels"][0], release_s=m["pilot_release_s"])
            self._rc_stream = StreamRequest("RC_CHANNELS", m["rc_echo_rate_hz"])
            self.streams.append(self._rc_stream)
        self._echo_field = f"chan{cfg['thrusters']['channels'][0]}_raw"
        self._last_stream_req: StreamRequest | None = None
        self.source_check = None
        self._surface_from_vehicle = d["surface_pressure_from_vehicle"]
        self.surface_pressure_source = "config"
        self._param_reads: dict[str, list] = {}      # autopilot parameter -> [last sent, tries]
        if depth_msgs and d["check_source"] and self.depth_source in CROSS_CHECKED:
            self.source_check = DepthSourceCheck(self.depth_source)
            depth_msgs |= set(CROSS_CHECKED)
        if depth_msgs and (d["check_source"] or self._surface_from_vehicle):
            self._param_reads[PARAM_BARO_PRIMARY] = [None, 0]
        self._text_tokens = TEXT_LOG_PER_S
        self._text_t = 0.0
        self._wanted = msg_ids({*depth_msgs, *HANDLED})
        # The depth message, 10-50 times a second, skips pymavlink's message objects; not
        # with signing, whose checks (and unsigned-frame policy) stay pymavlink's.
        self._fast = FastDecoder(self.depth_source) if depth_msgs and not self.signing else None
        self._logged_kinds: set[str] = set()
        self.rlog = RateLimitedLog(log)
        sp = cfg["setpoint"]
        self._setpoint_from = (sp["mavlink_system_id"], sp["mavlink_component_id"])
        self.ap_heartbeat_t: float | None = None
        self.last_stamp_ms = -1
        # Hooks the daemon fills in.
        self.on_param_list = lambda: []
        self.on_param_set = lambda name, value: (False, "no parameters")
        self.on_setpoint = lambda depth_m: None
        self.on_vehicle_change = lambda text: None           # armed/mode changes, as "armed", "mode ALT_HOLD"
        self.on_autopilot_text = lambda severity, text: None  # the autopilot's own STATUSTEXT
        self.on_start_failed = lambda reason: None            # [mavlink] arm/mode refused
        self.on_pilot_override = lambda active, detail: None  # another writer on the thrust channel
        # Actuator output.
        t = cfg["thrusters"]
        self.thruster_channels = list(t["channels"])
        # ArduSub's throttle: above 1500 us is up; this project's PWM: positive is down.
        self._pwm_sign = -1 if t["above_neutral"] == "up" else 1
        b = cfg["ballast"]
        self.ballast_cfg = b
        self.ballast_sent: int | None = None
        self.ballast_sent_t = -math.inf
        self.pending_acks: deque = deque()
        self.ack_problems = 0

    def _refused_unsigned(self, name: str) -> None:
        self._counters.inc("unsigned_refused")
        kind = "unsigned:" + name
        if kind not in self._logged_kinds:
            self._logged_kinds.add(kind)
            log.warning("ignored unsigned or wrongly signed %s (further ones are counted)", name)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"unsigned {name} ignored")

    # -- logging bad input once per kind --------------------------------------
    def _bad(self, kind: str, detail: str) -> None:
        self._counters.inc("bad_" + kind)
        self.rlog.warning("bad_" + kind, "ignored %s: %s (counted as bad_%s)", kind, detail, kind)

    # -- receive ----------------------------------------------------------------
    def set_frame_sink(self, sink) -> None:
        """Every frame sent or received goes to sink(bytes, unix_s) as well (the flight log's .tlog).

        A message sent on every link (HEARTBEAT, STATUSTEXT, a PARAM_VALUE after a write) is
        logged once, as sent to the autopilot; what goes to one ground-station link alone is logged."""
        self._frame_sink = sink
        for c in self.links:
            primary = c is self.ap
            c.mav.set_send_callback(lambda m, s=sink, p=primary: (p or not self._fanout) and s(m.get_msgbuf()))

    _frame_sink = None
    _fanout = False            # True while one message is being sent on every link

    def fds(self):
        return {fd: (lambda c=conn: self._drain(c)) for fd, conn in self._fds.items()}

    @property
    def wake_on_input(self) -> bool:
        """Should the loop wake for this node's sockets between ticks?"""
        return not self.per_tick or self._backlog

    def service(self, t_s: float) -> None:
        if self.per_tick:
            backlog = False
            for c in self.links:
                backlog |= self._drain(c)
            self._backlog = backlog
        if self.autopilot.seen:
            self._housekeeping(t_s)

    # -- what a companion asks of a real ArduSub --------------------------------
    def _housekeeping(self, now_s: float) -> None:
        """Once the autopilot is heard: the start sequence, the stream requests, the parameter reads."""
        seq = self.start_seq
        nxt = seq.next_command(now_s, self.autopilot)
        if nxt is not None:
            cmd, params = nxt
            p = list(params) + [0.0] * (7 - len(params))
            self.ap.mav.command_long_send(self.ap_sys, self.ap_comp, cmd, 0, *p)
            self._counters.inc("start_commands_sent")
            log.info("asking the autopilot: %s %s", mavlink.enums["MAV_CMD"][cmd].name, params)
        if seq.failed and not self._start_failed_reported:
            self._start_failed_reported = True
            log.error("%s", seq.reason)
            self.statustext(mavlink.MAV_SEVERITY_ERROR, seq.reason)
            self.on_start_failed(seq.reason)
        for st in self.streams:
            if st.due(now_s) and (not self.lockstep or st.requests == 0):
                if st.requests:
                    r = st.meter.rate_hz(now_s)
                    log.info("%s arrives at %s, asked for %g Hz: asking again (a ground station may have reset "
                             "the stream)", st.msg_name, "no rate" if r is None else f"{r:.1f} Hz", st.rate_hz)
                    self._counters.inc("stream_rerequests")
                self.ap.mav.command_long_send(self.ap_sys, self.ap_comp, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                              st.msg_id, st.interval_us, 0, 0, 0, 0, 0)
                st.sent(now_s)
                self._last_stream_req = st
        for name, state in self._param_reads.items():
            sent, tries = state
            if tries == -1 or (sent is not None and now_s - sent < PARAM_READ_RETRY_S):
                continue                     # given up, or waiting for the answer
            if tries < PARAM_READ_TRIES:
                self.ap.mav.param_request_read_send(self.ap_sys, self.ap_comp, name.encode(), -1)
                state[0], state[1] = now_s, tries + 1
            else:
                state[1] = -1
                log.warning("the autopilot did not answer PARAM_REQUEST_READ %s: %s", name,
                            "the depth source is not checked against BARO_PRIMARY" if name == PARAM_BARO_PRIMARY
                            else f"surface pressure stays {self._p0:g} hPa from the config")

    @property
    def surface_pressure_hpa(self) -> float:
        """The surface pressure depths are taken from: the autopilot's, once it answered, else the config's."""
        return self._p0

    @property
    def params_settled(self) -> bool:
        """Every parameter read of the autopilot answered, or given up."""
        return all(tries == -1 for _sent, tries in self._param_reads.values())

    def depth_rate_hz(self, now_s: float) -> float | None:
        """The measured rate of the depth message (None: not measured, or depth not on MAVLink)."""
        return None if self.depth_meter is None else self.depth_meter.rate_hz(now_s)

    def _param_value_in(self, msg) -> None:
        """A PARAM_VALUE from the autopilot, answering one of our reads."""
        name = msg.param_id
        if name not in self._param_reads:
            return
        del self._param_reads[name]
        v = msg.param_value
        if name == PARAM_BARO_PRIMARY:
            inst = int(round(v))
            log.info("autopilot BARO_PRIMARY = %d (the depth sensor's baro instance)", inst)
            if self.source_check is not None:
                self.source_check.on_baro_primary(inst)
            if self._surface_from_vehicle:
                self._param_reads[gnd_press_param(inst)] = [None, 0]
        elif name.startswith("BARO") and name.endswith("_GND_PRESS"):
            hpa = v / 100.0
            if 800.0 <= hpa <= 1200.0:
                log.info("surface pressure from the autopilot's %s: %.2f hPa (config %.2f hPa)", name, hpa, self._p0)
                self._p0 = hpa
                self.surface_pressure_source = name
            else:
                log.warning("autopilot %s = %g Pa is not a surface pressure: keeping %.2f hPa from the config",
                            name, v, self._p0)

    def _statustext_in(self, msg) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text = text.rstrip("\x00")
        self._counters.inc("autopilot_texts")
        if "arm" in text.lower():
            self.start_seq.last_text = text
        now = time.monotonic()
        self._text_tokens = min(TEXT_LOG_PER_S, self._text_tokens + (now - self._text_t) * TEXT_LOG_PER_S)
        self._text_t = now
        if self._text_tokens >= 1.0:
            self._text_tokens -= 1.0
            level = logging.WARNING if msg.severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
            log.log(level, "autopilot says: %s", text)
        else:
            self._counters.inc("autopilot_texts_not_logged")
        self.on_autopilot_text(msg.severity, text)

    def _rc_channels_in(self, msg) -> None:
        if self.echo is None:
            return
        self._rc_stream.meter.arrive(self._arrival_t())
        us = getattr(msg, self._echo_field, None)
        if us is None or us in (0, RC_IGNORE):
            return
        change = self.echo.echo(self._arrival_t(), us)
        if change is not None:
            detail = (f"channel {self.echo.channel} reads {us} us, not what the daemon sent: another writer "
                      f"(a topside joystick?); the daemon leaves the channel alone" if change else
                      f"channel {self.echo.channel} at rest for {self.echo.release_s:g} s: the daemon takes it back")
            self.on_pilot_override(change, detail)

    def _arrival_t(self) -> float:
        """The daemon-clock arrival time of the datagram being handled (asked of the kernel once:
        only the depth source and heartbeats need it, before the next datagram is read)."""
        if self._rx_t is None:
            self._rx_t = self._arrival(self._rx_conn)
        return self._rx_t

    def _arrival(self, conn) -> float:
        """The daemon-clock arrival time of the datagram just read from conn."""
        if self._kstamp[conn]:
            rt = last_rx_realtime_s(conn.port)
            if rt is not None:
                return self._from_mono(self._arrivals.to_monotonic(rt))
        return self.stamp()

    def _drain(self, conn) -> bool:
        """Handle what this link has received, bounded per pass so a flood cannot hold a
        tick; True if the bound was reached (more may be waiting).

        After a stall of the loop (a stopped process, a starved machine) the bound is
        BACKLOG_MAX: what came meanwhile is read at once, so the newest sample is in
        hand before anything is judged stale."""
        datagrams = is_datagram(conn)
        peer = self.peers.get(conn)
        now_mono = time.monotonic()
        last = self._last_pass_mono.get(conn, now_mono)
        self._last_pass_mono[conn] = now_mono
        budget = BACKLOG_MAX if now_mono - last > STALL_S else DRAIN_MAX
        if self._kstamp[conn] and self._arrivals.begin(conn):
            self._counters.inc("clock_steps")
            self.rlog.warning("clock_step", "the wall clock stepped by %+.3f s: arrival times are kept on the "
                              "monotonic clock", self._arrivals.step_s)
        handled = dropped_n = 0
        latest_sp = None
        foreign0 = peer.foreign if peer is not None else 0
        emptied = False
        while handled < budget:
            try:
                if datagrams:
                    # Drops (foreign senders, junk) cost a read and a compare each and have
                    # their own, larger bound: a flood must not pile up in the kernel's queue
                    # ahead of the peer's datagrams.
                    left = DROP_MAX - dropped_n - (peer.foreign - foreign0 if peer is not None else 0)
                    if left <= 0:
                        break
                    if peer is not None:
                        got = peer.recv(left)
                    else:
                        raw = conn.recv()
                        got = (raw, ("", 0)) if raw else None
                    if got is None:
                        emptied = peer is None or dropped_n + peer.foreign - foreign0 < DROP_MAX
                        break
                    data, addr = got
                    end, frames = whole_frames(data, FRAMES_MAX)
                    if not frames:
                        dropped_n += 1
                        self._counters.inc("rx_junk")         # not a MAVLink frame: not parsed
                        self.rlog.warning("junk", "ignored datagrams that are not MAVLink (from %s:%d; counted as "
                                          "rx_junk)", addr[0], addr[1])
                        continue
                    if frame_msgid(data) == SETPOINT_ID:
                        # Only the newest setpoint of a pass can matter: keep it, decode it once
                        # at the end.  A setpoint flood then costs a header read per message.
                        dropped_n += 1
                        self._counters.inc("setpoints_rx")
                        src = (data[5], data[6]) if data[0] == 0xFD else (data[3], data[4])
                        want_sys, want_comp = self._setpoint_from
                        if src[0] != want_sys or want_comp not in (_ALL, src[1]):
                            self._foreign_setpoint(*src)
                            continue
                        latest_sp = (bytes(data), addr)
                        if self._frame_sink is not None:
                            self._frame_sink(latest_sp[0], last_rx_realtime_s(conn.port) if self._kstamp[conn]
                                             else None)
                        continue
                    # The budget counts frames, not datagrams: one datagram may carry FRAMES_MAX.
                    handled += frames
                    cut = len(data) - end
                    data = bytes(data[:end]) if cut else bytes(data)
                    self._rx_addr = addr
                    msgs, dropped, skipped = decode_datagram(conn, data, self._wanted, post=False, fast=self._fast)
                    if not skipped:
                        self._rx_conn, self._rx_t = conn, None     # taken when a handler asks
                    if dropped or cut:
                        self._bad("truncated", f"{dropped + cut} bytes after the datagram's whole frames")
                    unix = None
                    if self._frame_sink is not None and self._kstamp[conn]:
                        unix = last_rx_realtime_s(conn.port)      # the tlog's time: the arrival
                    if skipped:
                        self._counters.inc("rx_unused")
                        if peer is not None:
                            peer.heard(addr)
                        if self._frame_sink is not None:
                            self._frame_sink(skipped, unix)
                        continue
                    if msgs and peer is not None:
                        peer.heard(addr)
                        if conn is not self.ap and any(is_checked(m) for m in msgs):
                            self._offer_peer(conn, False)      # a ground station: any frame whose CRC checked
                else:
                    msg = conn.recv_msg()
                    if msg is None:
                        emptied = True
                        break
                    handled += 1
                    self._rx_conn, self._rx_t, self._rx_addr = None, self.stamp(), None
                    unix = None
                    msgs = [msg]
            except Exception as e:          # pymavlink raises on some malformed input
                if "signature" in str(e).lower():
                    self._counters.inc("bad_signature")
                else:
                    self._bad("decode_error", repr(e))
                continue
            for msg in msgs:
                if self._frame_sink is not None and msg.get_type() != "BAD_DATA":
                    self._frame_sink(msg.get_msgbuf(), unix)
                try:
                    self._dispatch(conn, msg)
                except Exception as e:      # a handler bug must not take the loop down
                    self._bad("handler_error", f"{msg.get_type()}: {e!r}")
        if latest_sp is not None:
            self._rx_addr = latest_sp[1]
            self._rx_conn, self._rx_t = conn, None
            try:
                for msg in decode_datagram(conn, latest_sp[0], None, post=False)[0]:
                    self._dispatch(conn, msg)
            except Exception as e:
                self._bad("decode_error", repr(e))
        if peer is not None and peer.foreign != foreign0:
            # Datagrams from other senders, dropped unread (UdpPeer.recv): counted, and told
            # at a bounded rate, once per pass at most.
            self._counters.inc("rx_foreign", peer.foreign - foreign0)
            a = peer.last_foreign
            self.rlog.warning("foreign_" + conn.address, "ignored datagrams from %s:%d on %s: the link listens "
                              "to its peer %s:%d (counted as rx_foreign)", a[0], a[1], conn.address, *peer.peer)
        if self._kstamp[conn]:
            self._arrivals.end(conn, emptied)
        return not emptied

    def _offer_peer(self, conn, autopilot: bool) -> None:
        """A valid frame on conn: the autopilot's heartbeat on its link; any valid frame on the
        ground-station link (MAVLink's CRC and, with signing, the signature make it valid)."""
        peer = self.peers.get(conn)
        if peer is None or self._rx_addr is None:
            return
        if (conn is self.ap) != autopilot:
            return
        took = peer.offer(self._rx_addr)
        if took is None:
            return
        self._counters.inc("peer_locks")
        who = "the autopilot" if autopilot else "a ground station"
        if took == ():
            log.info("%s: listening to %s:%d (%s's heartbeat came from there); other senders are ignored",
                     conn.address, *self._rx_addr, who)
        else:
            log.warning("%s: %s:%d silent for %g s; listening to %s:%d instead (%s's valid heartbeat)",
                        conn.address, *took, peer.relock_after_s, *self._rx_addr, who)

    def _dispatch(self, conn, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._bad("bad_data", "unparseable bytes")
            return
        self._counters.inc("rx")
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == self.depth_source:
            if (src_sys, src_comp) != (self.depth_sys, self.depth_comp):
                self.validator.reject("wrong_source")
                return
            self._depth(msg)
            if self.source_check is not None:
                self._cross_check(msg)
        elif mtype in CROSS_CHECKED:
            if self.source_check is not None and (src_sys, src_comp) == (self.depth_sys, self.depth_comp):
                self._cross_check(msg)
        elif mtype == "HEARTBEAT":
            if (src_sys, src_comp) == (self.ap_sys, self.ap_comp):
                self._offer_peer(conn, True)
                if self.ap_heartbeat_t is None:
                    log.info("autopilot %d/%d heartbeat seen (type %d)", src_sys, src_comp, msg.type)
                self.ap_heartbeat_t = self.vehicle_heard_t = (self.heartbeat_stamp() if self.lockstep
                                                              else self._arrival_t())
                changes = self.autopilot.update(msg.base_mode, msg.custom_mode, msg.system_status)
                if changes:
                    self.on_vehicle_change(", ".join(changes))
        elif mtype == "COMMAND_ACK":
            if (src_sys, src_comp) == (self.ap_sys, self.ap_comp):
                self._ack(msg)
        elif mtype == "STATUSTEXT":
            if src_sys == self.ap_sys and src_comp == self.ap_comp:
                self._statustext_in(msg)
        elif mtype == "RC_CHANNELS":
            if (src_sys, src_comp) == (self.ap_sys, self.ap_comp):
                self._rc_channels_in(msg)
        elif mtype == "PARAM_VALUE":
            if (src_sys, src_comp) == (self.ap_sys, self.ap_comp):
                self._param_value_in(msg)
        elif mtype == "SYS_STATUS":
            if self.source_check is not None and (src_sys, src_comp) == (self.ap_sys, self.ap_comp):
                self.source_check.on_sys_status(msg.onboard_control_sensors_present)
        elif mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_me(msg):
                getattr(self, "_" + mtype.lower())(conn, msg)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg):
                self._counters.inc("commands_rx")
                conn.mav.command_ack_send(msg.command, mavlink.MAV_RESULT_UNSUPPORTED, 0, 0, src_sys, src_comp)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg):
                want_sys, want_comp = self._setpoint_from
                if src_sys != want_sys or want_comp not in (_ALL, src_comp):
                    self._foreign_setpoint(src_sys, src_comp)
                    return
                self._setpoint(msg)

    def _foreign_setpoint(self, src_sys: int, src_comp: int) -> None:
        self._counters.inc("setpoints_foreign")
        want_sys, want_comp = self._setpoint_from
        self.rlog.warning("setpoint_foreign", "ignored a setpoint from %d/%d: [setpoint] takes them from %d/%d only "
                          "(counted as setpoints_foreign)", src_sys, src_comp, want_sys, want_comp)

    def _for_me(self, msg) -> bool:
        """MAVLink's routing rule: a broadcast (system 0), or our system and our component or all (0)."""
        ts = msg.target_system
        return ts == _ALL or (ts == self.sysid and msg.target_component in (self.compid, _ALL))

    def _cross_check(self, msg) -> None:
        """The depth source against the other depth message (the check only reads, never feeds the loop)."""
        chk = self.source_check
        if msg.get_type() == "SCALED_PRESSURE2":
            if math.isfinite(msg.press_abs):
                chk.on_pressure_depth(pressure_to_depth_m(msg.press_abs, self._p0, self._rho, self._g))
        else:
            chk.on_position(msg.relative_alt, relative_alt_to_depth_m(msg.relative_alt))

    def _depth(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "SCALED_PRESSURE2":
            z = pressure_to_depth_m(msg.press_abs, self._p0, self._rho, self._g)
        elif mtype == "GLOBAL_POSITION_INT":
            z = relative_alt_to_depth_m(msg.relative_alt)
        else:
            z = vfr_alt_to_depth_m(msg.alt)
        stamp_ms = getattr(msg, "time_boot_ms", -1)
        if self.lockstep:
            if stamp_ms == self.last_stamp_ms:
                self.validator.duplicate = True
                return
            t = stamp_ms / 1000.0
        else:
            t = self._arrival_t()
        if self.depth_meter is not None and not self.lockstep:
            self.depth_meter.arrive(t)
        reason = self.validator.offer(t, z, stamp_ms)
        if reason is None:
            self.last_stamp_ms = stamp_ms
        else:
            self.rlog.warning("depth_" + reason, "depth sample rejected (%s): %r m from %s (counted)", reason, z, mtype)

    def _setpoint(self, msg) -> None:
        if msg.type_mask & mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE:
            self._bad("setpoint_z_ignored", "SET_POSITION_TARGET_LOCAL_NED with z ignored")
            return
        # NED z is positive down: a depth.  NaN and infinity too go to the daemon, which refuses
        # them as it refuses 1e38 (counted, logged, an event and a STATUSTEXT), on every bus.
        self.on_setpoint(float(msg.z))

    # -- PARAM protocol ---------------------------------------------------------
    def _param_value(self, conn, name: str, value: float, index: int, count: int) -> None:
        conn.mav.param_value_send(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, count, index)

    def _param_request_list(self, conn, msg) -> None:
        plist = self.on_param_list()
        for i, (name, value) in enumerate(plist):
            self._param_value(conn, name, value, i, len(plist))

    def _param_request_read(self, conn, msg) -> None:
        plist = self.on_param_list()
        names = [n for n, _ in plist]
        pid = msg.param_id
        if msg.param_index >= 0:
            i = msg.param_index if msg.param_index < len(plist) else None
        else:
            i = names.index(pid) if pid in names else None
        if i is None:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"unknown param {pid or msg.param_index}")
            return
        self._param_value(conn, plist[i][0], plist[i][1], i, len(plist))

    def _param_set(self, conn, msg) -> None:
        pid = msg.param_id
        ok, text = self.on_param_set(pid, float(msg.param_value))
        plist = self.on_param_list()
        names = [n for n, _ in plist]
        if pid not in names:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"unknown param {pid}")
            return
        if not ok:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, text)
        i = names.index(pid)
        # Answered with the value now in force, whether or not the write was taken.
        self._fanout = True
        try:
            for link in self.links:
                self._param_value(link, pid, plist[i][1], i, len(plist))
        finally:
            self._fanout = False

    # -- send ---------------------------------------------------------------------
    def heartbeat(self, state: int) -> None:
        self._fanout = True
        try:
            for c in self.links:
                c.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state)
        finally:
            self._fanout = False

    def statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT on every link; a text over 50 characters in MAVLink 2 chunks (id, chunk_seq)."""
        data = text.encode("utf-8", "replace")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
        if len(chunks) > 1:
            self._text_id = self._text_id % 65535 + 1
        tid = self._text_id if len(chunks) > 1 else 0
        self._counters.inc("statustext_sent")
        self._fanout = True
        try:
            for c in self.links:
                for seq, chunk in enumerate(chunks):
                    c.mav.statustext_send(severity, chunk, tid, seq)
                if len(chunks) > 1 and len(chunks[-1]) == 50:
                    c.mav.statustext_send(severity, b"", tid, len(chunks))   # the terminating empty chunk
        finally:
            self._fanout = False

    _text_id = 0

    # -- the Transport and ActuatorSink roles ------------------------------------------
    def send_commands(self, ballast_cmd: int, pwm_cmd: int, t_s: float, force: bool = False) -> None:
        self.send_thrusters(pwm_cmd, t_s)
        self.send_ballast(ballast_cmd, t_s, force=force)

    @property
    def yielding(self) -> bool:
        """Is channel 3 someone else's now?  Another writer on it, or an armed vehicle in a mode
        where ArduSub's own depth loop reads it as a climb rate (ALT_HOLD, SURFACE, ...)."""
        ap = self.autopilot
        return (self.echo is not None and self.echo.active) or (ap.seen and ap.armed and not ap.heave_ok)

    def check(self, t_s: float) -> None:
        self.check_acks(t_s)

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        if kind in STATUSTEXT_EVENTS:
            sev = {"critical": mavlink.MAV_SEVERITY_CRITICAL, "warning": mavlink.MAV_SEVERITY_WARNING}.get(
                severity, mavlink.MAV_SEVERITY_NOTICE)
            self.statustext(sev, text)

    def counters(self) -> dict:
        return dict(self._counters)

    def send_thrusters(self, pwm_pct: int, t_s: float = math.inf) -> None:
        """One RC_CHANNELS_OVERRIDE; the thrust channels left alone (ignored) while yielding."""
        if self.yielding:
            ch = override_channels(self.thruster_channels, RC_IGNORE)
            if self.echo is not None and not self.echo.active:
                self.echo.forget()            # nothing of ours in force to compare with
        else:
            us = pwm_pct_to_us(self._pwm_sign * pwm_pct)
            ch = override_channels(self.thruster_channels, us)
            if self.echo is not None:
                self.echo.sent(self.stamp() if t_s == math.inf else t_s, us)
        self.ap.mav.rc_channels_override_send(self.ap_sys, self.ap_comp, *ch)

    def release(self) -> None:
        self.release_thrusters()

    def release_thrusters(self) -> None:
        """Give the thrust channels back to the autopilot: 0 releases channels 1-8, UINT16_MAX - 1 9-18."""
        ch = override_channels(self.thruster_channels, 0)
        for c in self.thruster_channels:
            if c > 8:
                ch[c - 1] = RC_IGNORE - 1
        self.ap.mav.rc_channels_override_send(self.ap_sys, self.ap_comp, *ch)

    def send_ballast(self, cmd: int, now_s: float, force: bool = False) -> bool:
        """On change, and refreshed every refresh_s; returns True if it sent."""
        b = self.ballast_cfg
        if not force and cmd == self.ballast_sent and now_s - self.ballast_sent_t < b["refresh_s"]:
            return False
        if self.ap_heartbeat_t is None and not force:
            # Nobody there yet: nothing would answer.  The state goes out with the first tick
            # after the autopilot's heartbeat (ballast_sent is still unset).
            return False
        mav = self.ap.mav
        if b["method"] == "relay":
            valve, pump = ballast_to_relays(cmd)
            # Close first, then open: never both at once.
            order = [(b["valve_relay"], valve), (b["pump_relay"], pump)]
            order.sort(key=lambda x: x[1])
            for inst, state in order:
                mav.command_long_send(self.ap_sys, self.ap_comp, mavlink.MAV_CMD_DO_SET_RELAY, 0,
                                      inst, state, 0, 0, 0, 0, 0)
                self.pending_acks.append((mavlink.MAV_CMD_DO_SET_RELAY, now_s + b["ack_timeout_s"],
                                          f"relay {inst}={state}"))
        else:
            us = ballast_to_servo_us(cmd, b["servo_eject_us"], b["servo_stop_us"], b["servo_inject_us"])
            mav.command_long_send(self.ap_sys, self.ap_comp, mavlink.MAV_CMD_DO_SET_SERVO, 0,
                                  b["servo"], us, 0, 0, 0, 0, 0)
            self.pending_acks.append((mavlink.MAV_CMD_DO_SET_SERVO, now_s + b["ack_timeout_s"],
                                      f"servo {b['servo']}={us}"))
        if self.ap_heartbeat_t is None:
            # The stop on exit before any heartbeat: sent anyway, but nothing will answer it.
            self.pending_acks.clear()
        if len(self.pending_acks) > 64:           # bounded: the oldest are given up
            self.pending_acks.popleft()
            self._counters.inc("ack_missing")
        self.ballast_sent = cmd
        self.ballast_sent_t = now_s
        return True

    def _ack(self, msg) -> None:
        if msg.command in (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE):
            self._counters.inc("start_acks")
            if self.start_seq.on_ack(msg.command, msg.result) is None and msg.result == mavlink.MAV_RESULT_ACCEPTED \
                    and self.start_seq.pending == msg.command:
                changes = self.autopilot.accepted(msg.command, self.start_seq.mode)
                if changes:
                    self.on_vehicle_change(", ".join(changes))
            return
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            st = self._last_stream_req
            if st is not None:
                st.acked(msg.result)
                if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                    self._report_ack(f"SET_MESSAGE_INTERVAL {st.msg_name} refused: result {msg.result}")
            return
        for i, (cmd, deadline, what) in enumerate(self.pending_acks):
            if cmd == msg.command:
                del self.pending_acks[i]
                if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                    self._counters.inc("ack_accepted")
                else:
                    self._counters.inc("ack_refused")
                    self.ack_problems += 1
                    name = mavlink.enums["MAV_RESULT"][msg.result].name if msg.result in mavlink.enums["MAV_RESULT"] else msg.result
                    self._report_ack(f"ballast {what} refused: {name}")
                return
        self._counters.inc("ack_unexpected")

    def check_acks(self, now_s: float) -> None:
        while self.pending_acks and self.pending_acks[0][1] < now_s:
            _, _, what = self.pending_acks.popleft()
            self._counters.inc("ack_missing")
            self.ack_problems += 1
            self._report_ack(f"ballast {what}: no COMMAND_ACK")

    def _report_ack(self, text: str) -> None:
        key = "ack:" + text.split(":")[-1]
        if key not in self._logged_kinds:
            self._logged_kinds.add(key)
            log.warning("%s (further ones are counted)", text)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, text)

    def close(self) -> None:
        for c in self.links:
            try:
                c.close()
            except Exception:
                pass
