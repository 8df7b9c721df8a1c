"""Telemetry to shore and commands from shore over Zenoh: the daemon's telemetry sink.

Key space (``bridge.common.zenoh_config.keys``), for vehicle ``V``:

- ``auv/V/depth/telemetry``  one JSON record per tick (or decimated);
- ``auv/V/depth/events``     failsafe entry/exit, setpoint changes, start, stop;
- ``auv/V/depth/status``     queryable: current state, configuration summary, counters;
- ``auv/V/alive``            liveliness token, for as long as the daemon's session lives;
- ``auv/V/depth/cmd/NAME``   queryable (only with ``[zenoh] commands = true``):
  ``setpoint`` {"depth_m": z}, ``hold``, ``resume``.

Nothing here can hold the control loop:

- ``on_tick`` and ``on_event`` (loop thread) append to bounded deques and
  set an Event: about 1.5 us a tick here, no encoding, no I/O.  When the
  publisher falls behind the oldest record is dropped and counted.
- One background thread opens the session (retrying while no router is
  there), encodes the records and puts them, with CongestionControl.DROP,
  so a stalled subscriber or router costs records, never time.
- Queries arrive in Zenoh's threads, which never read the daemon's state.
  A command is checked there (malformed JSON, types, unknown keys are
  refused at once), queued, and handed by ``service``, in the loop thread
  at the start of the next tick, to the daemon's ``shore_command``: what
  a command means (depth limits, hold, resume) is the daemon's policy.
  A status query is queued the same way and answered in the loop thread
  after the next tick, once its commands are out (``on_tick``; before
  the first tick, ``service``): every waiting query from one document
  built then (``Daemon.status`` inside this link's envelope), so an answer
  is the state of the tick just done and comes at most one tick late.
  The publisher thread sends the answers.
- A loop that stops ticking leaves a status query waiting: the publisher
  thread answers it with an error after ``STATUS_WAIT_S`` (or two
  periods, if longer), saying when the last tick was, rather than with
  the daemon's state read from another thread.

The link talks to the daemon only through ``bridge.transports.ShoreEndpoint``.
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque

import zenoh

from ..common.errors import CommandError
from ..common.ratelog import RateLimitedLog
from ..common.zenoh_config import (COMMANDS, SCHEMA_VERSION, daemon_session_config, effective_mode, endpoints, keys,
                                   parse_command, wait_matched)
from . import CommandResult, ShoreEndpoint, TickRecord, Transport

log = logging.getLogger("depth-bridge")

EVENT_QUEUE = 1024
COMMAND_QUEUE = 16
STATUS_QUEUE = 64               # status queries waiting for the next tick; more are refused at once
STATUS_WAIT_S = 1.0             # a status query the loop has not answered by then is answered with an error
OPEN_TIMEOUT_MS = 1000          # a client's open() gives up after this and is retried
RETRY_PERIOD_S = 1.0
MATCH_WAIT_S = 1.0              # after an open, publishing waits this long at most for shore's subscriptions
CLOSE_JOIN_S = 2.0

TELEMETRY_FIELDS = ("schema", "kind", "vehicle", "seq", "t_s", "wall_time_s", "depth_m", "setpoint_m", "error_m",
                    "u_c_n", "u1_kg_s", "u2_n", "ballast_cmd", "pwm_cmd", "saturated", "in_control", "failsafe",
                    "sample_age_s", "lateness_s", "depth_rate_hz", "autopilot")
EVENT_FIELDS = ("schema", "kind", "vehicle", "seq", "t_s", "wall_time_s", "event", "severity", "text")


def _num(x):
    """A float for JSON: None for missing or non-finite values (JSON has no NaN), and
    never -0.0 (an error of exactly zero reads 0.0)."""
    if x is None:
        return None
    x = float(x)
    return x + 0.0 if math.isfinite(x) else None


def telemetry_record(vehicle: str, seq: int, rec: TickRecord, wall_s: float) -> dict:
    out = rec.out
    depth = _num(rec.depth_m)
    sp = _num(rec.setpoint_m)
    if out is not None:
        err, uc, u1, u2, sat = _num(out.error_m), _num(out.u_c_n), _num(out.u1_kg_s), _num(out.u2_n), bool(out.saturated)
    else:
        err = None if depth is None or sp is None else sp - depth
        uc = u1 = u2 = None
        sat = False
    return {"schema": SCHEMA_VERSION, "kind": "telemetry", "vehicle": vehicle, "seq": seq,
            "t_s": _num(rec.t_s), "wall_time_s": wall_s, "depth_m": depth, "setpoint_m": sp, "error_m": err,
            "u_c_n": uc, "u1_kg_s": u1, "u2_n": u2, "ballast_cmd": int(rec.ballast_cmd), "pwm_cmd": int(rec.pwm_cmd),
            "saturated": sat, "in_control": out is not None, "failsafe": rec.failsafe,
            "sample_age_s": _num(rec.sample_age_s), "lateness_s": _num(rec.lateness_s),
            "depth_rate_hz": _num(rec.depth_rate_hz), "autopilot": rec.autopilot}


def dumps(doc: dict) -> str:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False)


def _error_doc(reason: str) -> dict:
    return {"schema": SCHEMA_VERSION, "kind": "error", "reason": reason}


class ZenohTransport(Transport):
    name = "zenoh"

    @classmethod
    def build(cls, cfg, daemon) -> "ZenohTransport":
        return cls(cfg, daemon)

    def __init__(self, cfg, endpoint: ShoreEndpoint):
        self.cfg = cfg
        self.endpoint = endpoint
        z = cfg["zenoh"]
        self.vehicle = z["vehicle"]
        self.keys = keys(self.vehicle)
        self.zconf = daemon_session_config(cfg.raw, cfg.path)
        self.mode = effective_mode(self.zconf)
        if self.mode == "client":
            # open() of a client fails at once when no router answers; the
            # publisher thread retries, so the daemon runs without one.
            self.zconf.insert_json5("connect/timeout_ms", str(OPEN_TIMEOUT_MS))
        self.commands = z["commands"]
        rate = z["telemetry_rate_hz"]
        self.every = 1 if rate <= 0 else max(1, round(cfg.controller.rate_hz / rate))
        self.status_wait_s = max(STATUS_WAIT_S, 2.0 / cfg.controller.rate_hz)
        self._q: deque = deque(maxlen=z["queue_size"])
        self._events: deque = deque(maxlen=EVENT_QUEUE)
        self._cmds: deque = deque()              # (query, name, args) for the loop thread
        self._replies: deque = deque()           # (query, ok, doc) for the publisher thread
        self._status_q: deque = deque()          # (query, monotonic arrival) for the loop thread, under _lock
        self._status_replies: deque = deque()    # (query, ok, text) for the publisher thread
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._lock = threading.Lock()            # for what both the loop and Zenoh's threads write
        self._thread: threading.Thread | None = None
        self._session = None
        self._last: TickRecord | None = None
        self._last_wall_s = 0.0          # time.time() at the last tick (the telemetry's timestamp)
        self._last_mono_s = 0.0          # time.monotonic() at the last tick (its age: a clock step moves no age)
        self._warn = RateLimitedLog(log)
        self._tick_t = 0.0                       # mission time of the tick in progress (events are stamped with it)
        self._n_ticks = 0
        self._t0_mono = time.monotonic()
        # Counters: c_loop written by the loop thread, c_pub by the publisher thread, and the
        # event and command counters (written from Zenoh's threads too) under self._lock.
        self.c_loop = {"records_queued": 0, "records_dropped_queue": 0, "commands_applied": 0,
                       "commands_refused_by_daemon": 0}
        self.c_ev = {"events_queued": 0, "events_dropped": 0}
        self.c_pub = {"records_published": 0, "records_unsent_no_session": 0, "events_published": 0,
                      "put_errors": 0, "put_max_s": 0.0, "session_opens": 0, "session_open_failures": 0,
                      "replies_sent": 0}
        self.c_zenoh = {"status_queries": 0, "commands_received": 0, "commands_refused": {}}
        self._seq = 0
        self._ev_seq = 0
        self._json = zenoh.Encoding.APPLICATION_JSON

    # -- loop thread: the Transport interface ------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="zenoh-publisher", daemon=True)
        self._thread.start()

    def on_tick(self, rec: TickRecord) -> None:
        wall = time.time()
        self._last = rec
        self._last_wall_s = wall
        self._last_mono_s = time.monotonic()
        self._n_ticks += 1
        if self._status_q:
            self._answer_status()
        if self._n_ticks % self.every:
            return
        q = self._q
        if len(q) == q.maxlen:
            self.c_loop["records_dropped_queue"] += 1
        q.append((rec, wall))
        self.c_loop["records_queued"] += 1
        self._wake.set()

    def on_event(self, kind: str, text: str, severity: str = "info") -> None:
        self._queue_event(kind, text, severity)

    def _queue_event(self, kind: str, text: str, severity: str) -> None:
        with self._lock:
            ev = self._events
            if len(ev) == ev.maxlen:
                self.c_ev["events_dropped"] += 1
            ev.append((kind, text, severity, self._tick_t, time.time()))
            self.c_ev["events_queued"] += 1
        self._wake.set()

    def service(self, t_s: float) -> None:
        self._tick_t = t_s
        cmds = self._cmds
        while cmds:
            query, name, args = cmds.popleft()
            try:
                r = self.endpoint.shore_command(name, args, t_s)
            except Exception as e:             # never into the loop
                log.error("zenoh: command %s failed: %r", name, e)
                r = CommandResult(False, f"internal error: {e!r}", self._setpoint_in_force())
            if r.refused_kind is not None:
                self._report_refusal("loop:" + r.refused_kind, name, r.reason)
            extra = {} if r.requested_m is None else {"requested_m": r.requested_m}
            doc = self._answer(name, r.accepted, r.reason, r.setpoint_m, **extra)
            if r.accepted:
                self.c_loop["commands_applied"] += 1
            else:
                self.c_loop["commands_refused_by_daemon"] += 1
            self._replies.append((query, r.accepted, doc))
            self._wake.set()
        if self._status_q and self._last is None:     # no tick yet (lockstep waits for the vehicle)
            self._answer_status()

    def counters(self) -> dict:
        with self._lock:
            ev, refused = dict(self.c_ev), dict(self.c_zenoh["commands_refused"])
            zc = {k: self.c_zenoh[k] for k in ("status_queries", "commands_received")}
        return {**self.c_loop, **ev, **self.c_pub, **zc, "commands_refused": refused,
                "connected": self._session is not None, "queue_len": len(self._q)}

    def close(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(CLOSE_JOIN_S)
            if self._thread.is_alive():
                # A session left open (its callbacks registered) keeps the interpreter from exiting.
                log.warning("zenoh: the publisher thread did not stop within %g s; closing the session", CLOSE_JOIN_S)
                s, self._session = self._session, None
                if s is not None:
                    try:
                        s.close()
                    except Exception as e:
                        log.warning("zenoh: close: %r", e)

    # -- commands: checked in Zenoh's thread, applied in the loop thread --------------------
    def _setpoint_in_force(self) -> float | None:
        """The setpoint of the last tick, as its record carried it (None before the first tick)."""
        rec = self._last
        return None if rec is None else rec.setpoint_m

    def _answer(self, name: str, accepted: bool, reason: str, setpoint_m: float | None, **extra) -> dict:
        return {"schema": SCHEMA_VERSION, "kind": "command_reply", "vehicle": self.vehicle, "command": name,
                "accepted": accepted, "reason": reason, "setpoint_m": _num(setpoint_m), **extra}

    def _report_refusal(self, kind: str, name: str, reason: str) -> None:
        """A refused command, on arrival or by the daemon: logged at a bounded rate per kind (as
        for MAVLink and CAN, a flood of bad commands must not flood the log) and an event."""
        self._warn.warning(kind, "zenoh: command %s refused: %s", name, reason)
        self._queue_event("command_refused", f"command {name} refused: {reason}", "warning")

    def _refuse(self, query, name: str, kind: str, reason: str) -> None:
        with self._lock:
            r = self.c_zenoh["commands_refused"]
            r[kind] = r.get(kind, 0) + 1
        self._report_refusal(kind, name, reason)        # every one counted, answered and an event
        try:
            query.reply_err(dumps(self._answer(name, False, reason, self._setpoint_in_force())),
                            encoding=self._json)
        finally:
            query.drop()

    def _on_command(self, query) -> None:
        """Zenoh's thread: check, then queue for the loop (which answers)."""
        with self._lock:
            self.c_zenoh["commands_received"] += 1
        key = str(query.key_expr)
        name = key.rsplit("/", 1)[-1]
        if not key.isprintable():
            # Zenoh keys may hold newlines and terminal escapes: never into the log or the events as they are.
            self._refuse(query, repr(name), "unknown_command", f"a command key is printable text, not {key!r}")
            return
        if key != self.keys["cmd"][:-1] + name or "*" in name:
            self._refuse(query, name, "unknown_command",
                         f"a command names one vehicle and one command: auv/{self.vehicle}/depth/cmd/"
                         f"{{{','.join(COMMANDS)}}}, not {key}")
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            args = parse_command(name, payload)
        except CommandError as e:
            self._refuse(query, name, e.kind, e.reason)
            return
        except Exception as e:
            self._refuse(query, name, "malformed", f"unreadable query: {e!r}")
            return
        if len(self._cmds) >= COMMAND_QUEUE or self._stopping.is_set():
            self._refuse(query, name, "busy", "too many commands waiting, or the daemon is stopping")
            return
        self._cmds.append((query, name, args))

    # -- status: queued in Zenoh's thread, answered in the loop thread --------------------------
    def _on_status(self, query) -> None:
        """Zenoh's thread: queue for the next tick (a full queue or a stopping daemon: an error now)."""
        with self._lock:
            self.c_zenoh["status_queries"] += 1
            queued = not self._stopping.is_set() and len(self._status_q) < STATUS_QUEUE
            if queued:
                self._status_q.append((query, time.monotonic()))
        if not queued:
            self._send_status(query, False, dumps(_error_doc("too many status queries waiting, "
                                                             "or the daemon is stopping")))

    def _answer_status(self) -> None:
        """The loop thread: one document for every query waiting, encoded here so that it is one
        moment of the daemon's state and no other thread reads it."""
        try:
            text, ok = dumps(self.status()), True
        except Exception as e:
            log.error("zenoh: status query failed: %r", e)
            text, ok = dumps(_error_doc(repr(e))), False
        with self._lock:
            waiting = list(self._status_q)
            self._status_q.clear()
        for query, _ in waiting:
            self._status_replies.append((query, ok, text))
        self._wake.set()

    def status(self) -> dict:
        """The status document (docs/shore.md): this link's envelope and config section around the
        daemon's own part.  Loop thread only."""
        rec = self._last
        state = telemetry_record(self.vehicle, self._seq, rec, self._last_wall_s) if rec is not None else None
        body = self.endpoint.status()
        now = time.time()
        doc = {"schema": SCHEMA_VERSION, "kind": "status", "vehicle": self.vehicle, "wall_time_s": now,
               "uptime_s": time.monotonic() - self._t0_mono, "state": state, **body}
        z = self.cfg["zenoh"]
        doc["config"]["zenoh"] = {"mode": self.mode, "connect": endpoints(self.zconf, "connect"),
                                  "listen": endpoints(self.zconf, "listen"), "lease_s": z["lease_s"],
                                  "telemetry_rate_hz": self.cfg.controller.rate_hz / self.every,
                                  "commands": self.commands}
        return doc

    def _expire_status(self) -> None:
        """The publisher thread: status queries the loop has not answered within status_wait_s
        (it stopped ticking) get an error that says when its last tick was."""
        if not self._status_q:
            return
        limit = time.monotonic() - self.status_wait_s
        with self._lock:
            late = []
            while self._status_q and self._status_q[0][1] < limit:
                late.append(self._status_q.popleft())
        if not late:
            return
        last = "no tick yet" if self._last is None else f"the last tick was {time.monotonic() - self._last_mono_s:.1f} s ago"
        reason = f"the control loop did not answer within {self.status_wait_s:g} s ({last})"
        self._warn.warning("status_unanswered", "zenoh: status query unanswered: %s", reason)
        text = dumps(_error_doc(reason))
        for query, _ in late:
            self._send_status(query, False, text)

    def _send_status(self, query, ok: bool, text: str) -> None:
        try:
            if ok:
                query.reply(self.keys["status"], text, encoding=self._json)
            else:
                query.reply_err(text, encoding=self._json)
        except Exception as e:
            log.warning("zenoh: status reply failed: %r", e)
        finally:
            query.drop()

    # -- the publisher thread ----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                if self._session is None and not self._open():
                    self._discard_unsent()
                    self._stopping.wait(RETRY_PERIOD_S)
                    continue
                self._wake.wait(0.5)
                self._wake.clear()
                self._expire_status()
                self._flush()
            self._flush()
        except Exception as e:                      # the daemon goes on without telemetry
            log.error("zenoh: publisher thread failed: %r", e)
        finally:
            self._shutdown()

    def _open(self) -> bool:
        try:
            s = zenoh.open(self.zconf)
        except Exception as e:
            self.c_pub["session_open_failures"] += 1
            if self.c_pub["session_open_failures"] == 1:
                log.warning("zenoh: no session yet (%s); retrying every %g s", str(e).split(" at ")[0],
                            RETRY_PERIOD_S)
            return False
        k = self.keys
        self._pub_tel = s.declare_publisher(k["telemetry"], encoding=self._json,
                                            congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.DATA)
        self._pub_ev = s.declare_publisher(k["events"], encoding=self._json,
                                           congestion_control=zenoh.CongestionControl.DROP,
                                           priority=zenoh.Priority.DATA_HIGH)
        self._q_status = s.declare_queryable(k["status"], self._on_status)
        self._q_cmd = s.declare_queryable(k["cmd"], self._on_command) if self.commands else None
        self._token = s.liveliness().declare_token(k["alive"])
        self._session = s
        self.c_pub["session_opens"] += 1
        # Hold the first puts until the router has told the session of shore's subscriptions:
        # a put before that is dropped, and with it every connection's first record and start
        # event.  Records queue meanwhile; with nobody subscribed, publishing goes on at the bound.
        wait_matched((self._pub_tel, self._pub_ev), MATCH_WAIT_S, self._stopping)
        log.info("zenoh: session %s open (%s; connect %s, listen %s): publishing on auv/%s/...%s",
                 s.zid(), self.mode, endpoints(self.zconf, "connect") or "-", endpoints(self.zconf, "listen") or "-",
                 self.vehicle, ", commands accepted" if self.commands else "")
        return True

    def _discard_unsent(self) -> None:
        n = 0
        while self._q:
            self._q.popleft()
            n += 1
        self.c_pub["records_unsent_no_session"] += n
        for replies in (self._replies, self._status_replies):   # cannot happen without a session, but
            while replies:                                       # never leave a query hanging
                q, _, _ = replies.popleft()
                q.drop()

    def _put(self, pub, text: str) -> bool:
        t0 = time.perf_counter()
        try:
            pub.put(text)
        except Exception as e:
            self.c_pub["put_errors"] += 1
            if self.c_pub["put_errors"] == 1:
                log.warning("zenoh: put failed: %r (further failures counted)", e)
            return False
        dt = time.perf_counter() - t0
        if dt > self.c_pub["put_max_s"]:
            self.c_pub["put_max_s"] = dt
        return True

    def _flush(self) -> None:
        """Send what is queued: answers first, then events, then telemetry, oldest first."""
        if self._session is None:
            self._discard_unsent()
            return
        q = self._q
        while True:
            while self._replies:
                self._send_reply(*self._replies.popleft())
            while self._status_replies:
                self._send_status(*self._status_replies.popleft())
            while self._events:
                kind, text, sev, t, wall = self._events.popleft()
                self._ev_seq += 1
                doc = {"schema": SCHEMA_VERSION, "kind": "event", "vehicle": self.vehicle, "seq": self._ev_seq,
                       "t_s": t, "wall_time_s": wall, "event": kind, "severity": sev, "text": text}
                if self._put(self._pub_ev, dumps(doc)):
                    self.c_pub["events_published"] += 1
            if not q:
                return
            rec, wall = q.popleft()
            self._seq += 1
            if self._put(self._pub_tel, dumps(telemetry_record(self.vehicle, self._seq, rec, wall))):
                self.c_pub["records_published"] += 1

    def _send_reply(self, query, ok: bool, doc: dict) -> None:
        try:
            if ok:
                query.reply(query.key_expr, dumps(doc), encoding=self._json)
            else:
                query.reply_err(dumps(doc), encoding=self._json)
            self.c_pub["replies_sent"] += 1
        except Exception as e:
            log.warning("zenoh: command reply failed: %r", e)
        finally:
            query.drop()

    def _shutdown(self) -> None:
        s, self._session = self._session, None
        while self._cmds:                           # commands that never reached a tick
            q, name, _ = self._cmds.popleft()
            try:
                q.reply_err(dumps(self._answer(name, False, "the daemon is stopping", self._setpoint_in_force())),
                            encoding=self._json)
            except Exception:
                pass
            q.drop()
        with self._lock:                            # status queries too
            waiting = list(self._status_q)
            self._status_q.clear()
        for q, _ in waiting:
            self._send_status(q, False, dumps(_error_doc("the daemon is stopping")))
        if s is None:
            return
        try:
            time.sleep(0.05)                # let the last event leave before the links close
            # Undeclare everything that holds a Python callback before the session goes:
            # a callback dropped by a native thread while the interpreter shuts down
            # aborts the process (seen as exit -6 with many daemons stopped at once).
            for ent in (self._token, self._q_status, self._q_cmd, self._pub_tel, self._pub_ev):
                if ent is not None:
                    ent.undeclare()
            self._token = self._q_status = self._q_cmd = self._pub_tel = self._pub_ev = None
            s.close()
        except Exception as e:
            log.warning("zenoh: close: %r", e)
