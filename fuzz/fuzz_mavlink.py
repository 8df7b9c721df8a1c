"""atheris: the daemon's MAVLink receive path (bridge.transports.mavlink.MavlinkNode._drain) on arbitrary datagrams.

Each input is up to four UDP datagrams, handed to the node's autopilot link
in place of its socket's ``recv``, then drained as the loop does.  An
input's first byte picks, per datagram, raw bytes or a frame with a valid
CRC (built here from the message ID and payload bytes the input gives), so
the fuzzer reaches the handlers and not only the CRC check.  Invariants:
nothing escapes ``_drain``; a depth sample the validator took is finite and
within [min_m, max_m]; a parameter write that was taken is within the
schema's range; a setpoint passed on is finite.

    python -m fuzz.fuzz_mavlink -runs=10000 out/fuzz/corpus/mavlink
"""
from __future__ import annotations

import math
import struct
import tempfile
from pathlib import Path

import atheris

from fuzz._harness import main

with atheris.instrument_imports(include=["bridge"]):
    from bridge.common.mavlink_codec import depth_to_pressure_hpa, mavlink
    from bridge.daemon_config import DaemonConfig
    from bridge.depth import DepthValidator
    from bridge.params import BY_NAME, PARAMS, from_wire, to_wire
    from bridge.transports.mavlink import HANDLED, MavlinkNode
from sim import harness  # noqa: E402

MIN_M, MAX_M = -1.0, 300.0
IDS = sorted(mavlink.mavlink_map)
FAVOURED = [getattr(mavlink, f"MAVLINK_MSG_ID_{n}") for n in (*HANDLED, "SCALED_PRESSURE2", "GLOBAL_POSITION_INT",
                                                               "VFR_HUD")]


def frame(msgid: int, payload: bytes, sysid: int, compid: int, seq: int) -> bytes:
    """A MAVLink 2 frame with a valid CRC (payload cut to the message's length; short is allowed)."""
    cls = mavlink.mavlink_map[msgid]
    payload = payload[:cls.unpacker.size] or b"\0"
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    crc = mavlink.x25crc(hdr[1:] + payload)
    crc.accumulate(struct.pack("B", cls.crc_extra))
    return hdr + payload + struct.pack("<H", crc.crc)


class Rig:
    def __init__(self):
        tmp = Path(tempfile.mkdtemp(prefix="fuzz-mavlink-"))
        port = harness.free_udp_port()
        self.cfg = DaemonConfig(harness.write_config(tmp / "b.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{port}"},
                                                  depth={"min_m": MIN_M, "max_m": MAX_M}))
        self.validator = DepthValidator(MIN_M, MAX_M, 3.0, 1.0)
        self.clock = [0.0]
        self.node = MavlinkNode(self.cfg, self.validator, lambda: self.clock[0])
        self.values = {p.name: to_wire(p, self.cfg[p.section][p.key]) for p in PARAMS}
        self.node.on_param_list = lambda: list(self.values.items())
        self.node.on_param_set = self.param_set
        self.node.on_setpoint = self.setpoint
        self.queue: list[bytes] = []
        self.node.ap.recv = lambda n=None: self.queue.pop(0) if self.queue else b""

    def param_set(self, name: str, x: float):
        p = BY_NAME.get(name)
        if p is None:
            return False, f"unknown param {name}"
        try:
            v = from_wire(p, x)
        except ValueError as e:
            return False, str(e)
        k = p.schema
        if p.enum is not None:
            assert v in p.enum, (name, x, v)
        elif v is not None:
            assert math.isfinite(v) and (k.min is None or v >= k.min) and (k.max is None or v <= k.max), (name, x, v)
        self.values[name] = to_wire(p, v)
        return True, ""

    def setpoint(self, z: float) -> None:
        assert isinstance(z, float) and math.isfinite(z), z

    def one_input(self, data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        self.clock[0] += fdp.ConsumeIntInRange(0, 3000) / 1000.0
        for _ in range(fdp.ConsumeIntInRange(1, 4)):
            if fdp.ConsumeBool():
                msgid = (fdp.PickValueInList(FAVOURED) if fdp.ConsumeBool() else fdp.PickValueInList(IDS))
                sysid = fdp.PickValueInList([1, 255, fdp.ConsumeIntInRange(0, 255)])
                compid = fdp.PickValueInList([1, 191, fdp.ConsumeIntInRange(0, 255)])
                dgram = frame(msgid, fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 255)), sysid, compid,
                              fdp.ConsumeIntInRange(0, 255))
                if fdp.ConsumeIntInRange(0, 7) == 0:               # now and then: cut or extend a valid frame
                    dgram = dgram[:fdp.ConsumeIntInRange(0, len(dgram))] + fdp.ConsumeBytes(8)
            else:
                dgram = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 300))
            self.queue.append(dgram)
        self.node._drain(self.node.ap)          # raises only on a bug: it catches decoder errors itself
        self.queue.clear()
        s = self.validator.latest
        if s is not None:
            assert math.isfinite(s.depth_m) and MIN_M <= s.depth_m <= MAX_M, s


def seeds() -> list[bytes]:
    p = depth_to_pressure_hpa(5.0, 1013.25, 1025.0, 9.81)
    sp2 = struct.pack("<Iffh", 1000, p, 0.0, 1500)
    return [b"\x01\x00\x01" + sp2, b"\x00\x00\x01" + sp2, b"\x00" * 8, bytes(range(64))]


if __name__ == "__main__":
    rig = Rig()
    main("mavlink", rig.one_input, seeds())
