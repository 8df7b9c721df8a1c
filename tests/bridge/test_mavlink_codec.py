"""The shared MAVLink codec (bridge/common/mavlink_codec.py): depth and actuator encodings, endpoints,
one datagram parsed on its own."""
import pytest

from bridge.common.errors import EndpointError
from bridge.common.mavlink_codec import (ballast_to_relays, check_endpoint, depth_to_pressure_hpa,
                                         depth_to_relative_alt_mm, override_channels, pressure_to_depth_m,
                                         pwm_pct_to_us, relative_alt_to_depth_m, relays_to_ballast, servo_us_to_ballast,
                                         us_to_pwm_pct)


@pytest.mark.parametrize("z", [0.0, 1.0, 5.0, 123.4])
def test_depth_encodings_round_trip(z):
    p = depth_to_pressure_hpa(z, 1013.25, 1025.0, 9.81)
    assert pressure_to_depth_m(p, 1013.25, 1025.0, 9.81) == pytest.approx(z, abs=1e-9)
    assert relative_alt_to_depth_m(depth_to_relative_alt_mm(z)) == pytest.approx(z, abs=5e-4)
    assert depth_to_relative_alt_mm(5.0) == -5000            # negative below the surface


def test_ardusub_pressure_convention():
    # 10 m of sea water is 1005.5 hPa above the surface pressure
    assert pressure_to_depth_m(1013.25 + 1005.525, 1013.25, 1025.0, 9.81) == pytest.approx(10.0)


def test_pwm_and_ballast_mappings():
    assert pwm_pct_to_us(0) == 1500 and pwm_pct_to_us(100) == 1900 and pwm_pct_to_us(-100) == 1100
    assert us_to_pwm_pct(1540) == 10
    ch = override_channels([3], 1540)
    assert len(ch) == 18 and ch[2] == 1540 and ch[0] == 65535 and ch[8] == 0
    for cmd in (-1, 0, 1):
        assert relays_to_ballast(*map(bool, ballast_to_relays(cmd))) == cmd
        assert servo_us_to_ballast({-1: 1100, 0: 1500, 1: 1900}[cmd], 1100, 1500, 1900) == cmd
    assert relays_to_ballast(True, True) == 0


@pytest.mark.parametrize("ep", ["udpin:127.0.0.1", "udpx:127.0.0.1:5", "udpin:127.0.0.1:notaport",
                                "udpout:127.0.0.1:70000", "bogus", "udpout:no-such-host.invalid:5"])
def test_malformed_endpoints_are_refused(ep):
    with pytest.raises(EndpointError) as e:
        check_endpoint(ep)
    assert ep.split(":")[0] in str(e.value) or "malformed" in str(e.value)


def test_busy_udp_port_is_detected():
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(EndpointError, match="already in use"):
            check_endpoint(f"udpin:127.0.0.1:{s.getsockname()[1]}")
    finally:
        s.close()


def test_a_truncated_datagram_does_not_swallow_the_next():
    """Each UDP datagram is parsed on its own (pymavlink alone would carry the partial frame over)."""
    import socket as so

    from bridge.common.mavlink_codec import connect, recv_datagram
    from sim.harness import free_udp_port
    port = free_udp_port()
    rx = connect(f"udpin:127.0.0.1:{port}", 1, 1)
    tx = connect(f"udpout:127.0.0.1:{port}", 255, 190)
    raw = so.socket(so.AF_INET, so.SOCK_DGRAM)
    try:
        raw.sendto(b"\xfd\x30", ("127.0.0.1", port))             # the start of a frame, and nothing more
        tx.mav.heartbeat_send(6, 8, 0, 0, 0)
        tx.mav.command_long_send(1, 1, 181, 0, 0, 1, 0, 0, 0, 0, 0)
        import time
        got, dropped = [], 0
        end = time.monotonic() + 2
        while time.monotonic() < end and len(got) < 2:
            r = recv_datagram(rx)
            if r:
                got += [m.get_type() for m in r[0] if m.get_type() != "BAD_DATA"]
                dropped += r[1]
        assert got == ["HEARTBEAT", "COMMAND_LONG"] and dropped == 2
    finally:
        raw.close()
        rx.close()
        tx.close()
