"""atheris: shore commands through the check (parse_command) and the daemon's command path.

Each input is a command name (one of setpoint/hold/resume, another word,
or a wildcard) and a payload of arbitrary bytes.  It goes to
``bridge.common.zenoh_config.parse_command`` directly, and as a query to
``ZenohTransport._on_command`` (Zenoh's thread) followed by ``service``
(the loop thread), with a stand-in shore endpoint whose policy is the
Daemon's own ``shore_command`` and ``external_setpoint``.  No session is
opened.  Invariants: the check
raises nothing but CommandError, with a known kind; a command it takes is
{} or a finite depth; every query is answered exactly once; a setpoint the
daemon takes is within [0, max_depth_m] and ends clamped to the setpoint
limits.

    python -m fuzz.fuzz_zenoh_cmd -runs=10000 out/fuzz/corpus/zenoh_cmd
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import atheris

from fuzz._harness import ROOT, main

with atheris.instrument_imports(include=["bridge"]):
    from bridge.common.errors import CommandError
    from bridge.common.ratelog import RateGate
    from bridge.common.zenoh_config import COMMANDS, parse_command
    from bridge.daemon import SETPOINT_EVENT_S, Daemon
    from bridge.daemon_config import DaemonConfig
    from bridge.depth import DepthValidator
    from bridge.setpoint import Setpoint
    from bridge.transports.zenoh import ZenohTransport
from sim import harness  # noqa: E402

NAMES = list(COMMANDS) + ["*", "**", "dive", "Setpoint", ""]
KINDS = {"malformed", "invalid", "unknown_command", "busy"}


class Query:
    class _Payload:
        def __init__(self, b):
            self.b = b

        def to_bytes(self):
            return self.b

    def __init__(self, key, payload):
        self.key_expr, self.payload, self.answers = key, self._Payload(payload), []

    def reply(self, key, text, encoding=None):
        self.answers.append((True, json.loads(text)))

    def reply_err(self, text, encoding=None):
        self.answers.append((False, json.loads(text)))

    def drop(self):
        pass


class Loop:
    """A ShoreEndpoint (bridge.transports) with the Daemon's own command policy."""

    shore_command = Daemon.shore_command
    _refuse_shore = Daemon._refuse_shore
    external_setpoint = Daemon.external_setpoint
    _refuse_setpoint = Daemon._refuse_setpoint
    event = Daemon.event

    def __init__(self, cfg):
        d = cfg["depth"]
        self.cfg, self.setpoint, self.transports = cfg, Setpoint(cfg), []
        self.validator = DepthValidator(d["min_m"], d["max_m"], d["max_rate_m_s"], d["timeout_s"])
        self.last_setpoint_m = cfg["setpoint"]["depth_m"]
        self.setpoints_accepted = self.setpoints_refused = 0
        self._input_gate = RateGate(SETPOINT_EVENT_S)

    def status(self):
        return {"config": {}, "counters": {}}


class Rig:
    def __init__(self):
        tmp = Path(tempfile.mkdtemp(prefix="fuzz-zenoh-"))
        (tmp / "zenoh-vehicle-commands.json5").write_text((ROOT / "config" / "zenoh-vehicle-commands.json5").read_text())
        (tmp / "zenoh-users.txt").write_text("shore:pw\n")
        self.cfg = DaemonConfig(harness.write_config(
            tmp / "z.toml", base=ROOT / "config" / "bridge-zenoh.toml",
            setpoint={"source": "zenoh", "depth_m": 3.0, "min_m": 0.0, "max_m": 8.0}, failsafe={"max_depth_m": 20.0},
            zenoh={"enabled": True, "config_file": "zenoh-vehicle-commands.json5", "commands": True,
                   "mode": None, "connect": None, "listen": None}))
        self.loop = Loop(self.cfg)
        self.tr = ZenohTransport(self.cfg, self.loop)            # not started: no session
        self.loop.transports.append(self.tr)

    def one_input(self, data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        name = fdp.PickValueInList(NAMES) if fdp.ConsumeBool() else fdp.ConsumeUnicodeNoSurrogates(12)
        payload = fdp.ConsumeBytes(fdp.remaining_bytes())
        try:
            args = parse_command(name, payload)
        except CommandError as e:
            assert e.kind in KINDS and e.reason, e
        else:
            assert name in COMMANDS and isinstance(args, dict)
            assert set(args) == ({"depth_m"} if name == "setpoint" else set()), args
            if args:
                assert isinstance(args["depth_m"], float) and math.isfinite(args["depth_m"]), args
        q = Query(f"auv/auv1/depth/cmd/{name}", payload)
        self.tr._on_command(q)
        self.tr.service(1.0)
        answers = q.answers + [(ok, doc) for qq, ok, doc in self.tr._replies if qq is q]
        self.tr._replies.clear()
        assert len(answers) == 1, answers
        ok, doc = answers[0]
        assert doc["accepted"] is ok and isinstance(doc["reason"], str) and doc["reason"]
        assert doc["reason"].isprintable() and doc["command"].isprintable(), doc    # nothing that forges log lines
        if ok and name == "setpoint":
            z = doc["requested_m"]
            assert 0.0 <= z <= 20.0 and doc["setpoint_m"] == min(max(z, 0.0), 8.0), doc
        ext = self.loop.setpoint.external_m
        assert ext is None or 0.0 <= ext <= 8.0, ext
        assert all(text.isprintable() for _, text, *_ in self.tr._events)
        self.tr._events.clear()                   # no publisher drains them here
        refused = self.tr.counters()["commands_refused"]
        assert set(refused) <= KINDS, refused


def seeds() -> list[bytes]:
    return [b"\x01\x00" + b'{"depth_m": 5}', b"\x01\x00" + b'{"depth_m": 5, "schema": 1}', b"\x01\x01{}",
            b"\x01\x02", b"\x01\x00[1e999]", b"\x00setpoint\x00{\"depth_m\": NaN}"]


if __name__ == "__main__":
    rig = Rig()
    main("zenoh_cmd", rig.one_input, seeds())
