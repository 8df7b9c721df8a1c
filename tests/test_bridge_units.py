"""Unit tests of the daemon's pure parts: failsafes, depth checks, params, setpoints, config."""
import math
from pathlib import Path

import pytest

from bridge.common.errors import ConfigError, EndpointError
from bridge.daemon_config import DaemonConfig
from bridge.depth import DepthValidator
from bridge.failsafe import FailsafeConfig, Failsafes
from bridge.common.mavlink_codec import (ballast_to_relays, check_endpoint, depth_to_pressure_hpa,
                                         depth_to_relative_alt_mm, override_channels, pressure_to_depth_m,
                                         pwm_pct_to_us, relative_alt_to_depth_m, relays_to_ballast, servo_us_to_ballast,
                                         us_to_pwm_pct)
from bridge.params import BY_NAME, PARAMS, from_wire, to_wire
from bridge.setpoint import Setpoint, load_profile_csv
from sim.sitl import write_config


# --- failsafes -------------------------------------------------------------------

def fs(**kw):
    return Failsafes(FailsafeConfig(**kw))


def test_stale_depth_enters_at_once_and_clears_after_recovery_time():
    f = fs(depth_timeout_s=1.0, recovery_s=2.0)
    assert f.update(0.0, 0.1, 5.0, 0.0) == () and f.action() is None
    tr = f.update(1.0, 1.05, None, 0.0)
    assert [(t.cause, t.entered) for t in tr] == [("depth_stale", True)]
    assert f.action() == "surface"
    # samples come back: still in failsafe until they have been good for 2 s
    assert f.update(2.0, 0.05, 5.0, 0.0) == ()
    assert f.update(3.9, 0.05, 5.0, 0.0) == () and f.action() == "surface"
    tr = f.update(4.0, 0.05, 5.0, 0.0)
    assert [(t.cause, t.entered) for t in tr] == [("depth_stale", False)]
    assert f.action() is None


def test_recovery_restarts_when_the_cause_comes_back():
    f = fs(depth_timeout_s=1.0, recovery_s=2.0)
    f.update(0.0, 2.0, None, 0.0)
    f.update(1.0, 0.1, 5.0, 0.0)
    f.update(2.5, 1.5, None, 0.0)         # bad again: the clock restarts
    assert f.update(3.1, 0.1, 5.0, 0.0) == ()
    assert f.update(4.5, 0.1, 5.0, 0.0) == () and f.action() == "surface"
    assert f.update(5.2, 0.1, 5.0, 0.0)[0].entered is False


def test_max_depth_has_hysteresis():
    f = fs(max_depth_m=10.0, max_depth_hysteresis_m=1.0, recovery_s=0.0)
    assert f.update(0, 0.0, 10.5, 0.0)[0].cause == "depth_over_max"
    assert f.update(1, 0.0, 9.5, 0.0) == () and f.action() == "surface"   # inside the band
    assert f.update(2, 0.0, 8.9, 0.0)[0].entered is False


def test_most_severe_action_wins_and_warn_keeps_control():
    f = fs(heartbeat_action="warn", depth_action="neutral", heartbeat_timeout_s=3.0)
    f.update(0, 0.0, 5.0, 4.0)
    assert f.action() == "warn"
    f.update(1, 5.0, None, 4.0)
    assert f.action() == "neutral"
    assert {k: v for k, v in f.entries.items() if v} == {"depth_stale": 1, "heartbeat_lost": 1}


def test_a_frozen_reading_is_a_failsafe_only_when_enabled_and_only_while_samples_are_fresh():
    off = fs()
    assert off.update(0, 0.05, 5.0, 0.0, 100.0) == () and off.action() is None
    f = fs(frozen_timeout_s=1.5, frozen_action="neutral", recovery_s=1.0)
    assert f.update(0.0, 0.05, 5.0, 0.0, 1.5) == ()                  # at the limit: not yet
    tr = f.update(0.1, 0.05, 5.0, 0.0, 1.6)
    assert [(t.cause, t.entered) for t in tr] == [("depth_frozen", True)] and f.action() == "neutral"
    assert "1.60 s" in tr[0].detail and "1.5 s" in tr[0].detail
    assert f.update(0.2, 0.05, 5.0, 0.0, 0.0) == ()                  # moving again: recovery starts
    assert f.update(1.1, 0.05, 5.0, 0.0, 0.1) == () and f.action() == "neutral"
    assert f.update(1.2, 0.05, 5.0, 0.0, 0.1)[0].entered is False and f.action() is None
    # A stale stream is depth_stale's business, not a frozen reading.
    g = fs(frozen_timeout_s=1.0)
    assert [t.cause for t in g.update(0.0, 5.0, None, 0.0, None)] == ["depth_stale"]
    assert g.entries["depth_frozen"] == 0


# --- depth validation ------------------------------------------------------------------

def test_depth_validator_counts_each_reason():
    v = DepthValidator(-1.0, 100.0, max_rate_m_s=2.0, reseed_after_s=1.0)
    assert v.offer(0.0, 5.0) is None
    assert v.offer(0.1, math.nan) == "not_finite"
    assert v.offer(0.1, math.inf) == "not_finite"
    assert v.offer(0.1, 150.0) == "out_of_range"
    assert v.offer(0.1, -3.0) == "out_of_range"
    assert v.offer(0.1, 6.0) == "rate_of_change"      # 10 m/s
    assert v.offer(0.1, 5.1) is None                  # 1 m/s
    assert v.latest.depth_m == 5.1 and v.accepted == 2
    assert v.rejected["not_finite"] == 2 and v.rejected["out_of_range"] == 2
    assert v.rejected["rate_of_change"] == 1


def test_depth_validator_reseeds_after_the_timeout():
    v = DepthValidator(-1.0, 100.0, max_rate_m_s=1.0, reseed_after_s=1.0)
    v.offer(0.0, 5.0)
    assert v.offer(0.5, 20.0) == "rate_of_change"
    assert v.offer(1.5, 20.0) is None                  # last good one is stale: a real jump


def test_depth_validator_refuses_a_sample_stamped_earlier():
    v = DepthValidator(-1.0, 100.0, 2.0, 1.0)
    v.offer(0.0, 5.0, 1000)
    assert v.offer(0.05, 5.0, 900) == "stale_stamp"


def test_depth_validator_refuses_the_same_message_twice_and_tracks_when_the_reading_changed():
    v = DepthValidator(-1.0, 100.0, 2.0, 1.0)
    assert v.offer(0.0, 5.0, 1000) is None and v.changed_t == 0.0
    assert v.offer(0.3, 5.0, 1000) == "duplicate"          # a copy must not make the reading look fresh
    assert v.latest.t_s == 0.0 and v.rejected["duplicate"] == 1
    assert v.offer(0.05, 5.0, 1050) is None and v.changed_t == 0.0     # same reading: not a change
    assert v.offer(0.10, 5.01, 1100) is None and v.changed_t == 0.10
    assert v.offer(0.15, 5.02) is None                      # no stamp (CAN): no duplicate check
    assert v.offer(0.20, 5.02) is None and v.changed_t == 0.15


# --- the shared MAVLink codec ----------------------------------------------------------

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


# --- parameters ----------------------------------------------------------------------------

def test_param_names_fit_mavlink_and_ranges_follow_the_schema():
    assert all(len(p.name) <= 16 for p in PARAMS)
    p = BY_NAME["CTL_K_PI"]
    assert from_wire(p, 0.2) == 0.2
    with pytest.raises(ValueError, match="allowed"):
        from_wire(p, -1.0)
    with pytest.raises(ValueError, match="finite"):
        from_wire(p, math.nan)
    with pytest.raises(ValueError, match="read-only"):
        from_wire(BY_NAME["CTL_RATE_HZ"], 20.0)
    a = BY_NAME["CTL_ALLOC"]
    assert from_wire(a, 1.0) == "thrusters-only" and to_wire(a, "thrusters-only") == 1.0
    with pytest.raises(ValueError):
        from_wire(a, 0.5)
    assert from_wire(BY_NAME["CTL_F_LIM"], 0.0) is None          # 0 = auto


# --- setpoints and the daemon's config -------------------------------------------------------

def test_profile_csv(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("time_s,depth_m\n0,2\n10,4\n")
    prof = load_profile_csv(f)
    assert prof(5.0) == 3.0 and prof(100.0) == 4.0
    f.write_text("time_s,depth_m\n0,2\nten,4\n")
    with pytest.raises(ConfigError, match="line 3"):
        load_profile_csv(f)
    f.write_text("t,z\n0,2\n")
    with pytest.raises(ConfigError, match="header"):
        load_profile_csv(f)


def test_setpoint_sources_and_clamping(tmp_path):
    cfg = DaemonConfig(write_config(tmp_path / "a.toml", setpoint={"source": "paper", "max_m": 4.0}))
    sp = Setpoint(cfg)
    assert sp(0.0) == 4.0 and sp(250.0) == 1.0
    cfg = DaemonConfig(write_config(tmp_path / "b.toml", setpoint={"source": "mavlink", "depth_m": 3.0}))
    sp = Setpoint(cfg)
    assert sp(0.0) == 3.0
    assert sp.set_external(500.0) == (100.0, True) and sp(1.0) == 100.0


def test_shipped_daemon_configs_load():
    root = Path(__file__).resolve().parent.parent / "config"
    for name in ("bridge.toml", "bridge-ardusub.toml"):
        cfg = DaemonConfig(root / name)
        assert cfg.controller.k_pi == pytest.approx(0.1201)
        assert cfg["mavlink"]["component_id"] == 191


@pytest.mark.parametrize("overrides, words", [
    ({"depth": {"source": "DEPTH_PLEASE"}}, ["[depth]", "source", "DEPTH_PLEASE", "SCALED_PRESSURE2"]),
    ({"controller": {"rate_hz": 5000.0}}, ["[controller]", "rate_hz", "5000", "[1, 1000]"]),
    ({"failsafe": {"depth_action": "panic"}}, ["[failsafe]", "depth_action", "panic"]),
    ({"thrusters": {"channels": [3, 40]}}, ["[thrusters]", "channels", "item 1"]),
    ({"ballast": {"valve_relay": 1, "pump_relay": 1}}, ["[ballast]", "valve_relay"]),
    ({"setpoint": {"source": "profile"}}, ["[setpoint]", "profile_file"]),
    ({"mavlink": {"sytem_id": 3}}, ["[mavlink]", "sytem_id", "unknown key"]),
    ({"controller": {"tau_f_s": "fast"}}, ["[controller]", "tau_f_s", "'fast'", "wrong type"]),
])
def test_bad_daemon_config_is_refused_with_the_place(tmp_path, overrides, words):
    f = write_config(tmp_path / "bad.toml", **overrides)
    with pytest.raises(ConfigError) as e:
        DaemonConfig(f)
    msg = str(e.value)
    assert str(f) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_a_mavlink_depth_source_without_a_mavlink_link_is_refused(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[depth]\nsource = \"VFR_HUD\"\n")
    with pytest.raises(ConfigError, match=r"source = 'VFR_HUD' needs a MAVLink link"):
        DaemonConfig(f)


def test_actuators_on_a_bus_that_is_not_configured_are_refused(tmp_path):
    f = write_config(tmp_path / "d.toml", mavlink={"endpoint": ""}, depth={"source": "CAN"})
    with pytest.raises(ConfigError, match=r"actuators = \"mavlink\" needs a MAVLink link"):
        DaemonConfig(f)


def test_a_truncated_datagram_does_not_swallow_the_next():
    """Each UDP datagram is parsed on its own (pymavlink alone would carry the partial frame over)."""
    import socket as so
    from bridge.common.mavlink_codec import connect, recv_datagram
    from sim.sitl import free_udp_port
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


def test_lateness_window_keeps_the_last_n_in_order_without_growing():
    from bridge.daemon import Window
    w = Window(5)
    assert w.recent(3) == [] and w.order_stats((0.5,)) == [0.0]
    for x in range(3):
        w.append(float(x))
    assert w.recent(3) == [0.0, 1.0, 2.0] and w.recent(2) == [1.0, 2.0]
    size = len(w._a)
    for x in range(3, 12):
        w.append(float(x))
    assert w.order_stats((0.0, 0.5, 0.99)) == [7.0, 9.0, 11.0]
    assert w.recent(4) == [8.0, 9.0, 10.0, 11.0] and w.recent(99) == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert len(w._a) == size


def test_lateness_order_stats_match_sorting_and_make_no_float_per_value():
    import random
    import tracemalloc
    from bridge.daemon import Window
    w = Window(50_000)
    assert w.order_stats((0.5, 0.99)) == [0.0, 0.0]
    xs = [random.random() for _ in range(70_000)]
    for x in xs:
        w.append(x)
    held = sorted(xs[-50_000:])
    n = len(held)
    assert w.order_stats((0.5, 0.99)) == [held[n // 2], held[int(n * 0.99)]]
    tracemalloc.start()
    try:
        w.order_stats((0.5, 0.99))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50_000 * 24, peak          # one float object per value would be 1.2 MB


def test_depth_on_can_with_commands_on_mavlink_builds_and_decodes_only_what_it_handles(tmp_path, hub):
    """The MAVLink node's decode filter: the handled messages, plus the depth message only if depth is on MAVLink."""
    from bridge.common.mavlink_codec import mavlink
    from bridge.daemon import Daemon
    from bridge.daemon_config import DaemonConfig
    from sim import sitl
    port, cport = sitl.free_udp_port(), hub.port
    for source, has_depth in (("CAN", False), ("SCALED_PRESSURE2", True)):
        cfg = sitl.write_config(tmp_path / f"{source}.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                                depth={"source": source}, can={"port": cport})
        d = Daemon(DaemonConfig(cfg))
        try:
            w = d.node._wanted
            assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in w and mavlink.MAVLINK_MSG_ID_PARAM_SET in w
            assert (mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE2 in w) == has_depth
            assert mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW not in w
        finally:
            d.close()
