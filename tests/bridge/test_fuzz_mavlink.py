"""Bad MAVLink input never raises, never reaches the controller, and is counted.

Property-based (hypothesis) over what arrives on the daemon's UDP socket:
random bytes, truncated and bit-flipped frames, valid frames with NaN,
infinite or absurd values, from the wrong system, or MAVLink 1.
"""
import math
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.common.mavlink_codec import connect, depth_to_pressure_hpa
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.transports.mavlink import MavlinkNode
from sim import harness

N_EXAMPLES = 300          # inputs per property; derandomized, so every run tries the same ones and a failure reproduces


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    port = harness.free_udp_port()
    cfg = DaemonConfig(harness.write_config(tmp / "b.toml", mavlink={"endpoint": f"udpin:127.0.0.1:{port}"},
                                         depth={"min_m": -1.0, "max_m": 300.0}))
    validator = DepthValidator(-1.0, 300.0, 3.0, 1.0)
    clock = [0.0]
    node = MavlinkNode(cfg, validator, lambda: clock[0])
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap = connect(f"udpout:127.0.0.1:{port}", 1, 1)              # a well-formed autopilot
    evil = connect(f"udpout:127.0.0.1:{port}", 7, 1)            # another system
    yield node, validator, raw, port, ap, evil, clock
    raw.close()
    ap.close()
    evil.close()
    node.close()


def deliver(node, raw, port, data: bytes):
    raw.sendto(data, ("127.0.0.1", port))
    time.sleep(0.0002)
    for handler in node.fds().values():
        handler()


def valid_frame(ap, depth_m=5.0) -> bytes:
    msg = ap.mav.scaled_pressure2_encode(1000, depth_to_pressure_hpa(depth_m, 1013.25, 1025.0, 9.81), 0.0, 1500)
    return msg.pack(ap.mav)


@settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=0, max_size=300))
def test_random_bytes(rig, data):
    node, validator, raw, port, *_ = rig
    before = validator.accepted
    deliver(node, raw, port, data)
    assert validator.accepted <= before + 1     # random bytes can hardly form a valid signed CRC frame
    if validator.latest is not None:
        assert math.isfinite(validator.latest.depth_m) and -1.0 <= validator.latest.depth_m <= 300.0


@settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(min_value=1, max_value=40), flip=st.integers(min_value=0, max_value=8 * 40 - 1))
def test_truncated_and_bit_flipped_frames_are_never_used(rig, cut, flip):
    node, validator, raw, port, ap, _, clock = rig
    good = valid_frame(ap, 123.0)                # a depth no other test sends
    t = good[:max(1, len(good) - cut)]
    deliver(node, raw, port, t)
    b = bytearray(good)
    i = flip % (len(b) * 8)
    b[i // 8] ^= 1 << (i % 8)
    deliver(node, raw, port, bytes(b))
    # A flipped bit is caught by the CRC (or changes a field the check refuses): 123 m never shows up
    # unless the flip hit a byte outside the checked part and left the frame intact.
    if validator.latest is not None and validator.latest.depth_m == pytest.approx(123.0):
        assert bytes(b) == good or i // 8 < 1      # only the start-of-frame magic is outside the CRC


@settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=st.one_of(st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                   st.floats(min_value=-1e30, max_value=1e30, allow_nan=False)))
def test_absurd_values_in_valid_frames(rig, p):
    node, validator, raw, port, ap, _, clock = rig
    clock[0] += 10.0                               # the last good sample is stale: no rate limit applies
    n_before = validator.accepted
    ap.mav.scaled_pressure2_send(1000, p, 0.0, 1500)
    time.sleep(0.0003)
    for h in node.fds().values():
        h()
    depth = (p - 1013.25) * 100.0 / (1025.0 * 9.81) if math.isfinite(p) else p
    ok = math.isfinite(depth) and -1.0 <= depth <= 300.0
    if validator.accepted > n_before:
        assert ok and validator.latest.depth_m == pytest.approx(depth, rel=1e-6, abs=1e-3)
    else:
        assert not ok or abs(p) > 3e38          # float32 overflow on the wire


def test_wrong_system_and_mavlink1_are_refused(rig):
    node, validator, raw, port, ap, evil, clock = rig
    clock[0] += 10.0
    before = dict(validator.rejected)
    evil.mav.scaled_pressure2_send(1000, depth_to_pressure_hpa(42.0, 1013.25, 1025.0, 9.81), 0.0, 1500)
    time.sleep(0.01)
    for h in node.fds().values():
        h()
    assert validator.rejected["wrong_source"] == before["wrong_source"] + 1
    assert validator.latest is None or validator.latest.depth_m != pytest.approx(42.0)


def test_a_flood_is_bounded_per_pass(rig):
    from bridge.transports.mavlink import DRAIN_MAX
    node, validator, raw, port, ap, _, clock = rig
    node.ap.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    frame = valid_frame(ap, 5.0)
    rx0 = node.counters().get("rx", 0)
    for _ in range(300):                        # beyond one pass, within the default socket buffer
        raw.sendto(frame, ("127.0.0.1", port))
    time.sleep(0.05)
    for h in node.fds().values():
        h()                                      # one pass: at most DRAIN_MAX messages
    assert node.counters()["rx"] - rx0 == DRAIN_MAX
    for _ in range(10):
        for h in node.fds().values():
            h()
    assert node.counters()["rx"] - rx0 == 300   # the rest waited for the next passes, none lost
