"""atheris: received CAN frames through the frame checker both ends use and the daemon's CAN transport.

Each input is up to 32 frames (ID: a DBC frame's or any 11/29-bit number,
standard or extended, data or error or remote, 0 to 64 data bytes), handed
to the daemon's CanTransport as its receive thread would and checked by
``service()``, and checked again by a vehicle-side RxChecker.  The
checkers keep their counter state from input to input, so counter faults
build up as on a bus.  Invariants: the checkers raise nothing but
BadFrame, with a documented reason; every frame lands in exactly one
counter; only a depth within [min_m, max_m] reaches the validator; a
command the vehicle accepts is within its DBC range; receiving never sends.

    python -m fuzz.fuzz_can -runs=10000 out/fuzz/corpus/can
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import atheris

from fuzz._harness import main

with atheris.instrument_imports(include=["bridge"]):
    from bridge.common.dbc import RxChecker
    from bridge.common.errors import BadFrame
    from bridge.daemon_config import DaemonConfig
    from bridge.depth import DepthValidator
    from bridge.transports.can import CanTransport
import can  # noqa: E402

from sim import harness  # noqa: E402

REASONS = {"error_frame", "remote_frame", "unknown_id", "foreign_sender", "dlc", "decode", "range",
           "counter_repeat", "counter_stale", "sensor_status"}
MIN_M, MAX_M = -1.0, 300.0


class Rig:
    def __init__(self):
        tmp = Path(tempfile.mkdtemp(prefix="fuzz-can-"))
        self.cfg = DaemonConfig(harness.write_config(
            tmp / "can.toml", mavlink={"endpoint": ""}, depth={"source": "CAN", "min_m": MIN_M, "max_m": MAX_M},
            outputs={"actuators": "can"}, can={"interface": "virtual", "channel": f"fuzz-can-{os.getpid()}"}))
        self.val = DepthValidator(MIN_M, MAX_M, 3.0, 1.0)
        self.tr = CanTransport(self.cfg, self.val, time.monotonic)      # receive thread not started
        m = self.tr.map
        self.vehicle = RxChecker(m, ("heartbeat", "ballast", "thruster"), ("status", "depth"), 1.0)
        self.msgs = sorted(m.db.messages, key=lambda x: x.frame_id)
        self.t = 0.0

    def one_input(self, data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        frames = []
        for _ in range(fdp.ConsumeIntInRange(1, 32)):
            how = fdp.ConsumeIntInRange(0, 3)
            if how <= 1:
                m = fdp.PickValueInList(self.msgs)
                ident, ext = m.frame_id, how == 1 and fdp.ConsumeBool()
                n = m.length if fdp.ConsumeBool() else fdp.ConsumeIntInRange(0, 64)
            else:
                ident = fdp.ConsumeIntInRange(0, 0x7FF if how == 2 else 0x1FFFFFFF)
                ext = fdp.ConsumeBool()
                n = fdp.ConsumeIntInRange(0, 64)
            flags = fdp.ConsumeIntInRange(0, 7)
            payload = fdp.ConsumeBytes(n)
            frames.append(can.Message(arbitration_id=ident, is_extended_id=ext, data=payload, dlc=len(payload),
                                      is_error_frame=flags == 6, is_remote_frame=flags == 7))
        before = self._handled()
        offered = self.val.accepted + sum(self.val.rejected.values())
        for f in frames:
            self.t += fdp.ConsumeIntInRange(0, 1500) / 1000.0
            self.tr.link._rxq.append((self.t, f))
            try:
                role, values, lost = self.vehicle.check(f, self.t)
            except BadFrame as e:
                assert e.reason in REASONS, e
                continue
            assert 0 <= lost < 16
            if role in ("ballast", "thruster"):
                spec = self.tr.map.get(role)
                for s in spec.msg.signals:
                    v = values[s.name]
                    assert math.isfinite(v) and s.minimum - abs(s.scale) <= v <= s.maximum + abs(s.scale), (s.name, v)
        self.tr.service(self.t)
        c = self.tr.counters()
        assert "bad_handler_error" not in c, c                # something other than BadFrame left the checker
        assert {k[4:] for k in c if k.startswith("bad_")} <= REASONS, c
        assert self._handled() - before == len(frames), (c, len(frames))
        got = self.val.accepted + sum(self.val.rejected.values()) - offered
        assert 0 <= got <= len(frames)
        s = self.val.latest
        if s is not None:
            assert math.isfinite(s.depth_m) and MIN_M <= s.depth_m <= MAX_M, s
        assert not self.tr.link._txq and "tx" not in c

    def _handled(self) -> int:
        c = self.tr.counters()
        return (sum(v for k, v in c.items() if k.startswith("bad_") and k != "bad_sensor_status")
                + c.get("rx_depth", 0) + c.get("rx_status", 0) + c.get("rx_other", 0))


def seeds() -> list[bytes]:
    return [bytes([0, 0, 1, 0, 0x10, 0x27, 0, 0, 0x00] * 4), bytes(64), bytes(range(200))]


if __name__ == "__main__":
    rig = Rig()
    main("can", rig.one_input, seeds())
