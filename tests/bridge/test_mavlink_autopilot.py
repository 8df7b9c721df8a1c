"""The daemon's view of an ArduSub autopilot (bridge/transports/mavlink_autopilot.py): pure state machines."""
import pytest

from bridge.common.ardusub import SUB_MODES
from bridge.transports.mavlink_autopilot import (AutopilotState, ChannelEcho, DepthSourceCheck, RateMeter,
                                                 StartSequence, StreamRequest)
from bridge.common.mavlink_codec import mavlink
from bridge.failsafe import FailsafeConfig, Failsafes

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.mark.parametrize("base, mode, reason", [
    (DISARMED, SUB_MODES["MANUAL"], "vehicle_disarmed"),
    (ARMED, SUB_MODES["ALT_HOLD"], "vehicle_mode"),
    (ARMED, SUB_MODES["SURFACE"], "vehicle_mode"),
    (ARMED, SUB_MODES["MANUAL"], None),
    (ARMED, SUB_MODES["STABILIZE"], None),
])
def test_thrust_only_armed_in_a_direct_heave_mode(base, mode, reason):
    ap = AutopilotState()
    assert ap.hold_reason() is None and not ap.heave_ok      # not heard: the heartbeat failsafe's business
    ap.update(base, mode, mavlink.MAV_STATE_STANDBY)
    assert ap.hold_reason() == reason
    assert ap.heave_ok == (reason is None)


def test_heartbeat_changes_are_reported_once():
    ap = AutopilotState()
    assert ap.update(DISARMED, 19, 3) == ["disarmed", "mode MANUAL"]
    assert ap.update(DISARMED, 19, 3) == []
    assert ap.update(ARMED, 19, 4) == ["armed"]
    assert ap.update(ARMED, 2, 4) == ["mode ALT_HOLD"]
    assert ap.describe() == "armed ALT_HOLD"


def test_rate_meter_measures_a_2_hz_stream_and_its_rise():
    m = RateMeter(window_s=5.0)
    t = 0.0
    for _ in range(20):
        m.arrive(t)
        t += 0.5
    assert m.rate_hz(t) == pytest.approx(2.0, rel=0.15)
    for _ in range(200):
        m.arrive(t)
        t += 0.05
    assert m.rate_hz(t) == pytest.approx(20.0, rel=0.1)
    assert m.rate_hz(t + 10.0) == 0.0                          # the stream stopped


def test_stream_is_asked_again_when_its_rate_falls():
    s = StreamRequest("SCALED_PRESSURE2", 20.0, settle_s=3.0)
    assert s.due(0.0)
    s.sent(0.0)
    s.acked(mavlink.MAV_RESULT_ACCEPTED)
    t = 0.0
    while t < 10.0:                                 # at the rate asked: not again
        s.meter.arrive(t)
        t += 0.05
        assert not s.due(t)
    while t < 20.0:                                 # a GCS put the group back to 2 Hz
        s.meter.arrive(t)
        t += 0.5
    assert s.due(t)
    s.sent(t)
    assert not s.due(t + 1.0)                       # and not more often than settle_s
    assert s.requests == 2


def test_a_refused_stream_request_is_not_repeated_every_few_seconds():
    s = StreamRequest("SCALED_PRESSURE2", 20.0, settle_s=3.0, refused_retry_s=30.0)
    s.sent(0.0)
    s.acked(mavlink.MAV_RESULT_UNSUPPORTED)
    assert not s.due(10.0)
    assert s.due(31.0)


def test_channel_echo_sees_another_writer_and_gives_the_channel_back_at_rest():
    e = ChannelEcho(3, enter_n=3, release_s=5.0)
    t = 0.0
    for _ in range(20):                             # our values, echoed back
        e.sent(t, 1540)
        t += 0.1
        assert e.echo(t, 1540) is None
    assert not e.active
    # a joystick rewrites channel 3 between our overrides
    e.sent(t, 1540)
    assert e.echo(t + 0.05, 1700) is None
    assert e.echo(t + 0.15, 1700) is None
    assert e.echo(t + 0.25, 1700) is True
    assert e.active
    t += 0.3
    for _ in range(40):                              # the stick at rest, 4 s: not yet
        t += 0.1
        assert e.echo(t, 1500) is None
    for _ in range(20):
        t += 0.1
        r = e.echo(t, 1500)
        if r is False:
            break
    assert r is False and not e.active


def test_channel_echo_takes_a_late_echo_of_an_older_value_of_ours():
    e = ChannelEcho(3)
    for i, us in enumerate((1500, 1540, 1580, 1620, 1660)):
        e.sent(i * 0.1, us)
    assert e.echo(100.0, 1540) is None              # late, but ours: the loop or the link was slow
    assert e.echo(100.1, 1500) is None
    assert not e.active and e.mismatches == 0
    # and a one-off odd value does not enter it
    assert e.echo(100.2, 1733) is None and e.echo(100.3, 1660) is None and not e.active


def test_baro_primary_not_instance_1_refuses_scaled_pressure2():
    c = DepthSourceCheck("SCALED_PRESSURE2")
    assert c.on_baro_primary(1) is None
    c2 = DepthSourceCheck("SCALED_PRESSURE2")
    v = c2.on_baro_primary(2)
    assert v is not None and "BARO_PRIMARY = 2" in v and "GLOBAL_POSITION_INT" in v


def test_dry_barometer_is_refused_after_a_few_pairs_and_a_real_one_is_not():
    c = DepthSourceCheck("SCALED_PRESSURE2", pairs=5)
    for i in range(4):
        c.on_pressure_depth(0.01)
        assert c.on_position(-5000, 5.0) is None
    c.on_pressure_depth(0.02)
    v = c.on_position(-5000, 5.0)
    assert v is not None and "dry" in v
    ok = DepthSourceCheck("SCALED_PRESSURE2", pairs=5)
    for i in range(20):
        ok.on_pressure_depth(5.01)
        assert ok.on_position(-5000, 5.0) is None
    assert ok.settled and ok.verdict is None
    # at the surface both read about 0: nothing can be said, and nothing is refused
    surf = DepthSourceCheck("SCALED_PRESSURE2")
    for i in range(20):
        surf.on_pressure_depth(0.0)
        surf.on_position(0, 0.0)
    assert surf.verdict is None


def test_relative_alt_zero_with_depth_below_is_no_depth_sensor():
    c = DepthSourceCheck("GLOBAL_POSITION_INT", pairs=3)
    for _ in range(3):
        c.on_pressure_depth(4.0)
        v = c.on_position(0, 0.0)
    assert v is not None and "no depth sensor" in v


def test_start_sequence_sets_the_mode_then_arms_and_reports_a_prearm_refusal():
    ap = AutopilotState()
    seq = StartSequence(SUB_MODES["MANUAL"], arm=True)
    assert seq.next_command(0.0, ap) is None                      # nobody heard yet
    ap.update(DISARMED, SUB_MODES["STABILIZE"], 3)
    cmd, params = seq.next_command(0.0, ap)
    assert cmd == mavlink.MAV_CMD_DO_SET_MODE and params[1] == SUB_MODES["MANUAL"]
    assert seq.next_command(0.5, ap) is None                      # waiting for its effect
    ap.update(DISARMED, SUB_MODES["MANUAL"], 3)
    cmd, params = seq.next_command(1.0, ap)
    assert cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and params == (1,)
    reason = seq.on_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_FAILED)
    seq.last_text = "PreArm: Leak detected"          # the text may come just after the ACK
    assert reason and seq.reason == "arming refused by the autopilot: FAILED (PreArm: Leak detected)"
    assert seq.next_command(5.0, ap) is None


def test_start_sequence_done_once_armed():
    ap = AutopilotState()
    seq = StartSequence(None, arm=True)
    ap.update(DISARMED, SUB_MODES["MANUAL"], 3)
    assert seq.next_command(0.0, ap)[0] == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    seq.on_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED)
    ap.update(ARMED, SUB_MODES["MANUAL"], 4)
    assert seq.next_command(0.5, ap) is None and seq.done and not seq.failed


def test_start_sequence_gives_up_when_nothing_happens():
    ap = AutopilotState()
    ap.update(DISARMED, SUB_MODES["MANUAL"], 3)
    seq = StartSequence(None, arm=True)
    sent = [seq.next_command(t, ap) for t in (0.0, 2.5, 5.0, 7.5)]
    assert [s is not None for s in sent] == [True, True, True, False]
    assert seq.failed and "no effect" in seq.failed


def test_vehicle_causes_hold_at_once_and_clear_at_once():
    fs = Failsafes(FailsafeConfig(recovery_s=5.0))
    tr = fs.set_external("vehicle_disarmed", True, "autopilot disarmed MANUAL")
    assert tr.entered and fs.action() == "hold"
    assert fs.set_external("vehicle_disarmed", True, "again") is None
    # a real failsafe outranks the hold
    fs.update(0.0, 5.0, None, 0.0)
    assert fs.action() == "surface"
    tr = fs.set_external("vehicle_disarmed", False, "armed")
    assert tr is not None and not tr.entered
    assert fs.entries["vehicle_disarmed"] == 1


def test_no_depth_sensor_reported_in_sys_status_refuses_the_source():
    c = DepthSourceCheck("GLOBAL_POSITION_INT")
    assert c.on_sys_status(mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | 1) is None
    assert c.sensor_present
    c2 = DepthSourceCheck("GLOBAL_POSITION_INT")
    v = c2.on_sys_status(mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO)
    assert v is not None and "no depth sensor" in v


def test_an_accepted_arm_ack_counts_as_armed_before_the_next_heartbeat():
    ap = AutopilotState()
    ap.update(DISARMED, SUB_MODES["MANUAL"], 3)
    assert ap.accepted(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, None) == ["armed (COMMAND_ACK)"]
    assert ap.heave_ok
    assert ap.update(ARMED, SUB_MODES["MANUAL"], 4) == []                # the heartbeat agrees: no news
    assert ap.accepted(mavlink.MAV_CMD_DO_SET_MODE, SUB_MODES["STABILIZE"]) == ["mode STABILIZE (COMMAND_ACK)"]


def test_the_interval_rate_of_a_stopped_stream_stays_what_it_was():
    m = RateMeter(window_s=5.0)
    for i in range(40):
        m.arrive(i * 0.5)
    assert m.interval_rate_hz() == pytest.approx(2.0)
    assert m.rate_hz(19.5 + 10.0) == 0.0             # the count over the window falls ...
    assert m.interval_rate_hz() == pytest.approx(2.0)   # ... the intervals do not


def test_channel_echo_sees_a_joystick_interleaved_with_our_overrides():
    # A joystick at 20 Hz and the daemon at 10 Hz: the echo alternates between
    # its value and ours, so mismatches never come three in a row.
    e = ChannelEcho(3, enter_n=3, window=8)
    t, entered = 0.0, False
    for i in range(12):
        e.sent(t, 1380)
        t += 0.05
        entered = entered or e.echo(t, 1620 if i % 2 else 1380) is True
        if entered:
            break
    assert entered and e.active and e.mismatches == 3
