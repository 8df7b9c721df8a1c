"""sim/autopilot.py without sockets: the simulated ArduSub driven by decoded messages and time.

Each test checks one behaviour against what ArduSub does (sim/autopilot.py's docstring
names the ArduPilot source of each).  Messages are packed and decoded by pymavlink, so
the source system and component are those of a real frame.
"""
from __future__ import annotations

import math

import pytest

from bridge.common import ardusub as ap
from bridge.common.mavlink_codec import depth_to_pressure_hpa, mavlink as M, override_channels
from sim.autopilot import Autopilot, DepthReading
from sim.vehicle_config import load_vehicle

VP, _CP, SITL = load_vehicle(None, with_sitl=True)
RHO, G = VP.rho_kg_m3, VP.g_m_s2
SURF = SITL["surface_pressure_hpa"]
ARMED_BIT = M.MAV_MODE_FLAG_SAFETY_ARMED


def make(**sitl) -> Autopilot:
    return Autopilot(SITL | sitl, RHO, G, depth_loop_rate_hz=20.0)


def frame(kind: str, *args, src: int = 255, comp: int = 191):
    """A message as the autopilot receives it: packed by sysid/compid src/comp, decoded."""
    mav = M.MAVLink(None, src, comp)
    m = getattr(M, f"MAVLink_{kind}_message")(*args)
    return mav.decode(bytearray(m.pack(mav)))


def cmd(command: int, p1=0.0, p2=0.0, target=1, comp=1, **kw):
    return frame("command_long", target, comp, command, 0, p1, p2, 0, 0, 0, 0, 0, **kw)


def override(us: int, ch: int = 3, **kw):
    return frame("rc_channels_override", 1, 1, *override_channels([ch], us), **kw)


def of(out, kind: str) -> list:
    return [m for m in out if m.get_type() == kind]


def texts(out) -> list[str]:
    return [m.text for m in of(out, "STATUSTEXT")]


def ack(out, command: int):
    acks = [m for m in of(out, "COMMAND_ACK") if m.command == command]
    assert len(acks) == 1, out
    return acks[0]


def armed(ap_: Autopilot, t: float = 0.0) -> Autopilot:
    assert ack(ap_.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), t), 400).result == M.MAV_RESULT_ACCEPTED
    return ap_


def reading(depth: float, t: float, heave: float = 0.0) -> DepthReading:
    return DepthReading(t, depth, heave)


# --- arming, modes, HEARTBEAT ---------------------------------------------------------------

def test_boots_disarmed_in_manual_standby():
    hb = make().heartbeat()
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == ap.SUB_MODES["MANUAL"] and not hb.base_mode & ARMED_BIT
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == M.MAV_STATE_STANDBY


def test_arm_acked_to_sender_with_statustext_and_heartbeat_active():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), 1.0)
    k = ack(out, M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert (k.result, k.target_system, k.target_component) == (M.MAV_RESULT_ACCEPTED, 255, 191)
    assert texts(out) == [ap.TEXT_ARMING]
    hb = a.heartbeat()
    assert hb.base_mode & ARMED_BIT and hb.system_status == M.MAV_STATE_ACTIVE


def test_disarm_statustext_and_repeats_accepted_silently():
    a = armed(make())
    out = a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0), 1.0)
    assert ack(out, 400).result == M.MAV_RESULT_ACCEPTED and texts(out) == [ap.TEXT_DISARMING]
    out = a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0), 1.1)
    assert ack(out, 400).result == M.MAV_RESULT_ACCEPTED and texts(out) == []
    assert not a.heartbeat().base_mode & ARMED_BIT


def test_prearm_failure_refuses_arming_unless_forced():
    a = make(prearm_failure="Check RC min/max parameters")
    out = a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), 1.0)
    assert ack(out, 400).result == M.MAV_RESULT_FAILED
    assert "PreArm: Check RC min/max parameters" in texts(out) and not a.armed
    out = a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, ap.FORCE_ARM_MAGIC), 2.0)
    assert ack(out, 400).result == M.MAV_RESULT_ACCEPTED and a.armed


def test_prearm_failure_repeated_every_30_s_while_disarmed():
    a = make(prearm_failure="Baro not healthy", fs_pilot_input=0)
    assert texts(a.update(0.0)) == ["PreArm: Baro not healthy"]
    assert texts(a.update(29.0)) == []
    assert texts(a.update(30.5)) == ["PreArm: Baro not healthy"]


def test_armed_at_boot_switch():
    assert make(armed_at_boot=True).heartbeat().base_mode & ARMED_BIT


def test_disarmed_thrusters_neutral_whatever_the_override():
    a = make()
    a.handle(override(1900), 0.5)
    assert a.rc[2] == 1900 and a.motor_us() == 1500
    armed(a, 0.6)
    assert a.motor_us() == 1900 and a.thrust == pytest.approx(1.0)


def test_manual_channel3_above_1500_is_up():
    a = armed(make())
    a.handle(override(1600), 0.5)
    assert a.thrust == pytest.approx(0.25) and a.motor_us() == 1600
    a.handle(override(1300), 0.6)
    assert a.thrust == pytest.approx(-0.5) and a.motor_us() == 1300


def test_set_mode_acked_with_its_message_id_and_heartbeat_at_once():
    a = make()
    out = a.handle(frame("set_mode", 1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ap.SUB_MODES["STABILIZE"]), 1.0)
    k = ack(out, ap.SET_MODE_ACK_COMMAND)
    assert (k.command, k.result, k.target_system) == (11, M.MAV_RESULT_ACCEPTED, 255)
    assert [h.custom_mode for h in of(out, "HEARTBEAT")] == [ap.SUB_MODES["STABILIZE"]]
    assert texts(out) == []


def test_do_set_mode_command_acked():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ap.SUB_MODES["ALT_HOLD"]), 1.0)
    assert ack(out, M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
    assert a.heartbeat().custom_mode == ap.SUB_MODES["ALT_HOLD"]


def test_set_mode_without_custom_flag_denied():
    out = make().handle(frame("set_mode", 1, 0, ap.SUB_MODES["ALT_HOLD"]), 1.0)
    assert ack(out, 11).result == M.MAV_RESULT_DENIED


def test_unknown_and_position_modes_failed_with_their_texts():
    a = make()
    out = a.handle(frame("set_mode", 1, 1, 5), 1.0)
    assert ack(out, 11).result == M.MAV_RESULT_FAILED and texts(out) == ["No such mode 5"]
    out = a.handle(frame("set_mode", 1, 1, ap.SUB_MODES["POSHOLD"]), 1.0)
    assert ack(out, 11).result == M.MAV_RESULT_FAILED
    assert texts(out) == ["Mode change failed: POSHOLD requires position"]
    assert a.heartbeat().custom_mode == ap.SUB_MODES["MANUAL"]


def test_nav_land_enters_surface():
    a = make()
    assert ack(a.handle(cmd(M.MAV_CMD_NAV_LAND), 1.0), M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    assert a.mode == ap.SUB_MODES["SURFACE"]


def test_command_for_another_system_not_acked():
    a = make()
    assert a.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7), 1.0) == []
    assert not a.armed and a.ignored["command_wrong_target"] == 1


def test_unsupported_command():
    assert ack(make().handle(cmd(M.MAV_CMD_NAV_TAKEOFF), 1.0), M.MAV_CMD_NAV_TAKEOFF).result == \
        M.MAV_RESULT_UNSUPPORTED


# --- RC overrides ---------------------------------------------------------------------------

def test_override_only_from_gcs_sysid():
    a = make()
    a.handle(override(1800, src=42), 1.0)
    assert a.rc[2] == 1500 and a.ignored["rc_override_wrong_sysid"] == 1
    a.handle(override(1800), 1.0)
    assert a.rc[2] == 1800


def test_override_target_is_not_checked():
    a = make()
    a.handle(frame("rc_channels_override", 9, 9, *override_channels([3], 1700)), 1.0)
    assert a.rc[2] == 1700 and a.counters["overrides_other_target"] == 1


def test_override_ignore_and_release_values():
    a = make()
    a.handle(override(1700), 1.0)
    a.handle(override(65535), 1.1)                   # ignore
    assert a.rc[2] == 1700
    a.handle(override(0), 1.2)                       # release: no RC receiver, the value stays
    assert a.rc[2] == 1700
    a.handle(override(1234, ch=10), 1.3)
    a.handle(override(0, ch=10), 1.4)                # 9-16: 0 is ignore
    assert a.rc[9] == 1234


def test_override_held_after_rc_override_time():
    a = armed(make(fs_pilot_input=0, fs_gcs_enable=0))
    a.handle(override(1650), 1.0)
    a.update(4.5)
    assert a.rc[2] == 1650 and a.motor_us() == 1650
    assert not a.override_active and a.counters["override_expiries"] == 1


def test_override_timeout_neutral_switch():
    a = armed(make(override_timeout_neutral=True, fs_pilot_input=0))
    a.handle(override(1650), 1.0)
    a.update(3.9)
    assert a.rc[2] == 1650
    a.update(4.1)
    assert a.rc[2] == 1500 and a.motor_us() == 1500 and a.counters["override_timeouts"] == 1


# --- failsafes -------------------------------------------------------------------------------

def test_pilot_input_failsafe_neutral_and_disarm():
    a = armed(make(fs_gcs_enable=0))
    a.handle(override(1700), 1.0)
    assert texts(a.update(3.9)) == []
    out = a.update(4.05)
    assert texts(out) == [ap.TEXT_LOST_MANUAL_CONTROL, ap.TEXT_DISARMING]
    assert not a.armed and a.rc[2] == 1500 and a.motor_us() == 1500
    assert a.heartbeat().system_status == M.MAV_STATE_CRITICAL
    assert texts(a.update(10.0)) == []                   # once per loss
    assert a.failsafe_events[-1]["failsafe"] == "pilot_input"


def test_pilot_input_failsafe_warn_keeps_armed():
    a = armed(make(fs_pilot_input=1, fs_gcs_enable=0))
    a.handle(override(1700), 1.0)
    assert texts(a.update(4.1)) == [ap.TEXT_LOST_MANUAL_CONTROL]
    assert a.armed and a.motor_us() == 1500


def test_pilot_input_failsafe_off():
    a = armed(make(fs_pilot_input=0, fs_gcs_enable=0))
    a.handle(override(1700), 1.0)
    assert texts(a.update(60.0)) == [] and a.armed and a.motor_us() == 1700


def test_pilot_input_failsafe_at_boot_when_disarmed():
    a = make()
    assert texts(a.update(3.1)) == [ap.TEXT_LOST_MANUAL_CONTROL]
    assert a.heartbeat().system_status == M.MAV_STATE_CRITICAL
    a.handle(override(1500), 3.2)
    a.update(3.3)
    assert a.heartbeat().system_status == M.MAV_STATE_STANDBY


def test_manual_control_feeds_pilot_input_failsafe():
    a = armed(make())
    for k in range(10):
        a.handle(frame("manual_control", 1, 0, 0, 500, 0, 0), 1.0 + k)
    assert a.armed and not a.fs_pilot


def test_gcs_failsafe_disarms_after_timeout():
    a = armed(make(fs_pilot_input=0))
    a.handle(frame("heartbeat", M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), 1.0)
    assert a.update(3.4) == [] and a.armed
    out = a.update(3.6)
    assert texts(out) == [ap.TEXT_DISARMING] and not a.armed
    assert a.failsafe_events[-1] == {"t_s": 3.6, "failsafe": "gcs", "action": "disarm"}


def test_gcs_failsafe_needs_a_gcs_seen_and_armed():
    a = armed(make(fs_pilot_input=0))
    a.update(100.0)
    assert a.armed                                        # never saw the GCS
    b = make(fs_pilot_input=0)
    b.handle(frame("heartbeat", 6, 8, 0, 0, 0, 3), 1.0)
    b.update(10.0)
    assert not b.fs_gcs                                   # disarmed: no action
    armed(b, 11.0)
    b.update(11.1)
    assert b.fs_gcs and not b.armed                       # armed while lost: acts then


def test_gcs_heartbeat_from_other_sysid_does_not_count():
    a = armed(make(fs_pilot_input=0))
    a.handle(frame("heartbeat", 6, 8, 0, 0, 0, 3, src=42), 1.0)
    a.update(10.0)
    assert a.armed and a.gcs_seen_t is None


@pytest.mark.parametrize("fs, mode", [(3, "ALT_HOLD"), (4, "SURFACE")])
def test_gcs_failsafe_depth_hold_or_surface(fs, mode):
    a = armed(make(fs_pilot_input=0, fs_gcs_enable=fs))
    a.handle(override(1500), 1.0)
    out = a.update(3.6)
    assert a.armed and a.mode == ap.SUB_MODES[mode] and of(out, "HEARTBEAT")


def test_gcs_failsafe_hold_refused_without_depth_sensor_disarms():
    a = armed(make(fs_pilot_input=0, fs_gcs_enable=3, no_depth_sensor=True))
    a.handle(override(1500), 1.0)
    out = a.update(3.6)
    assert not a.armed and ap.TEXT_DEPTH_SENSOR_MISSING in texts(out)


def test_gcs_failsafe_text_every_30_s_from_boot():
    a = make(fs_pilot_input=0)
    a.handle(override(1500), 1.0)
    assert texts(a.update(20.0)) == []                    # last_gcs_warn_ms starts at 0
    assert texts(a.update(30.5)) == [ap.gcs_failsafe_text(255)]
    assert texts(a.update(50.0)) == []
    assert texts(a.update(61.0)) == ["MYGCS: 255, heartbeat lost"]


# --- MANUAL_CONTROL ---------------------------------------------------------------------------

@pytest.mark.parametrize("z, us", [(500, 1500), (1000, 1700), (0, 1300), (750, 1600)])
def test_manual_control_rewrites_channel3(z, us):
    a = make()
    a.handle(frame("manual_control", 1, 0, 0, z, 0, 0), 1.0)
    assert a.rc[2] == us and a.counters["manual_control_received"] == 1


def test_manual_control_from_other_sysid_or_target_ignored():
    a = make()
    a.handle(frame("manual_control", 1, 0, 0, 1000, 0, 0, src=7), 1.0)
    a.handle(frame("manual_control", 2, 0, 0, 1000, 0, 0), 1.0)
    assert a.rc[2] == 1500 and a.gcs_seen_t is None
    assert a.ignored["manual_control_wrong_sysid"] == 1 and a.ignored["manual_control_wrong_target"] == 1


def test_joystick_and_override_alternate_on_channel3():
    a = armed(make())
    a.handle(override(1580), 1.0)
    a.handle(frame("manual_control", 1, 0, 0, 1000, 0, 0), 1.01)
    assert a.rc[2] == 1700 and a.ch3_source == "joystick"
    a.handle(override(1580), 1.02)
    assert a.rc[2] == 1580 and a.ch3_source == "override"


# --- parameters -------------------------------------------------------------------------------

def test_param_read_by_name_with_types():
    a = make()
    pv, = a.handle(frame("param_request_read", 1, 1, b"FS_PILOT_INPUT", -1), 1.0)
    assert (pv.param_id, pv.param_value, pv.param_type) == ("FS_PILOT_INPUT", 2.0, M.MAV_PARAM_TYPE_INT8)
    pv, = a.handle(frame("param_request_read", 1, 1, b"FS_PILOT_TIMEOUT", -1), 1.0)
    assert (pv.param_value, pv.param_type) == (3.0, M.MAV_PARAM_TYPE_REAL32)
    pv, = a.handle(frame("param_request_read", 1, 1, b"SYSID_MYGCS", -1), 1.0)
    assert (pv.param_value, pv.param_type) == (255.0, M.MAV_PARAM_TYPE_INT16)


def test_param_defaults_follow_sitl_keys():
    a = make(fs_gcs_enable=4, fs_pilot_timeout_s=1.5, gcs_system_id=250, override_timeout_s=2.0)
    assert (a.p("FS_GCS_ENABLE"), a.p("FS_PILOT_TIMEOUT"), a.p("SYSID_MYGCS"), a.p("RC_OVERRIDE_TIME")) == \
        (4, 1.5, 250, 2.0)


def test_param_unknown_read_not_answered():
    assert make().handle(frame("param_request_read", 1, 1, b"NO_SUCH_PARAM", -1), 1.0) == []


def test_param_list_answers_every_parameter():
    a = make()
    out = a.handle(frame("param_request_list", 1, 1), 1.0)
    assert len(out) == len(a.params) and [m.param_index for m in out] == list(range(len(out)))
    assert {m.param_count for m in out} == {len(a.params)}
    assert {"BARO_PRIMARY", "BARO1_GND_PRESS", "BARO2_GND_PRESS", "BARO_SPEC_GRAV", "RELAY1_FUNCTION",
            "SERVO9_FUNCTION", "SR0_RAW_SENS"} <= {m.param_id for m in out}


def test_param_set_echoed_and_applied():
    a = armed(make(fs_gcs_enable=0))
    a.handle(override(1600), 1.0)
    pv, = a.handle(frame("param_set", 1, 1, b"FS_PILOT_TIMEOUT", 1.0, M.MAV_PARAM_TYPE_REAL32), 1.0)
    assert (pv.param_id, pv.param_value) == ("FS_PILOT_TIMEOUT", 1.0)
    assert ap.TEXT_LOST_MANUAL_CONTROL in texts(a.update(2.05))


def test_param_set_integer_truncated_like_ardupilot():
    a = make()
    pv, = a.handle(frame("param_set", 1, 1, b"FS_GCS_ENABLE", 2.995, M.MAV_PARAM_TYPE_INT8), 1.0)
    assert pv.param_value == 3.0


def test_param_set_unknown_or_nan_ignored_silently():
    a = make()
    assert a.handle(frame("param_set", 1, 1, b"NOPE", 1.0, 9), 1.0) == []
    assert a.handle(frame("param_set", 1, 1, b"FS_GCS_ENABLE", math.nan, 2), 1.0) == []
    assert a.p("FS_GCS_ENABLE") == 2 and a.counters["param_set_ignored"] == 2


def test_sysid_mygcs_param_moves_the_gcs():
    a = make()
    a.handle(frame("param_set", 1, 1, b"SYSID_MYGCS", 200.0, M.MAV_PARAM_TYPE_INT16), 1.0)
    a.handle(override(1800), 1.1)
    assert a.rc[2] == 1500
    a.handle(override(1800, src=200), 1.2)
    assert a.rc[2] == 1800


# --- streams ----------------------------------------------------------------------------------

def test_default_stream_intervals_are_subs():
    iv = make().intervals
    assert iv["SCALED_PRESSURE2"] == 0.5 and iv["GLOBAL_POSITION_INT"] == 0.333
    assert iv["SERVO_OUTPUT_RAW"] == iv["RC_CHANNELS"] == iv["SYS_STATUS"] == 0.5
    assert iv["VFR_HUD"] == 0.1 and iv["HEARTBEAT"] == 1.0


def test_set_message_interval_per_message():
    a = make()
    sp2 = M.MAVLINK_MSG_ID_SCALED_PRESSURE2
    k = ack(a.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, sp2, 50000), 1.0), M.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert k.result == M.MAV_RESULT_ACCEPTED and a.intervals["SCALED_PRESSURE2"] == 0.05
    assert a.intervals["SCALED_PRESSURE"] == 0.5 and a.interval_changes == {"SCALED_PRESSURE2"}
    a.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, sp2, -1), 1.1)
    assert a.intervals["SCALED_PRESSURE2"] == 0.0
    a.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, sp2, 0), 1.2)
    assert a.intervals["SCALED_PRESSURE2"] == 0.5


def test_set_message_interval_of_unmodelled_message_failed():
    out = make().handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100000), 1.0)
    assert ack(out, M.MAV_CMD_SET_MESSAGE_INTERVAL).result == M.MAV_RESULT_FAILED


def test_request_data_stream_resets_the_group():
    a = make()
    a.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_PRESSURE2, 20000), 1.0)
    assert a.handle(frame("request_data_stream", 1, 1, M.MAV_DATA_STREAM_RAW_SENSORS, 4, 1), 1.5) == []
    assert a.intervals["SCALED_PRESSURE2"] == a.intervals["SCALED_PRESSURE"] == 0.25
    assert a.p("SR0_RAW_SENS") == 4 and a.intervals["GLOBAL_POSITION_INT"] == 0.333
    a.handle(frame("request_data_stream", 1, 1, M.MAV_DATA_STREAM_ALL, 0, 0), 2.0)
    assert all(v == 0.0 for k, v in a.intervals.items() if k != "HEARTBEAT")


def test_get_message_interval():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT), 1.0)
    mi, = of(out, "MESSAGE_INTERVAL")
    assert (mi.message_id, mi.interval_us) == (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 333000)
    assert ack(out, M.MAV_CMD_GET_MESSAGE_INTERVAL).result == M.MAV_RESULT_ACCEPTED


def test_fixed_intervals_ignore_requests():
    a = Autopilot(SITL, RHO, G, 20.0, fixed_intervals={"SCALED_PRESSURE2": 0.05})
    a.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_PRESSURE2, 1e6), 1.0)
    assert a.intervals["SCALED_PRESSURE2"] == 0.05


def test_stream_message_stamped_at_send_time_with_newest_reading():
    a = make()
    a.on_depth(reading(2.0, 1.0))
    m = a.build("SCALED_PRESSURE2", 1.37)
    assert m.time_boot_ms == 1370
    assert m.press_abs == pytest.approx(depth_to_pressure_hpa(2.0, SURF, RHO, G))
    gp = a.build("GLOBAL_POSITION_INT", 1.4)
    assert (gp.time_boot_ms, gp.relative_alt, gp.alt) == (1400, -2000, -2000)


def test_no_depth_message_before_a_reading():
    a = make()
    assert a.build("SCALED_PRESSURE2", 0.5) is None and a.build("GLOBAL_POSITION_INT", 0.5) is None


def test_rc_channels_echo_the_value_in_force():
    a = make()
    a.handle(override(1620), 1.0)
    rc = a.build("RC_CHANNELS", 1.1)
    assert rc.chan3_raw == 1620 and rc.chan1_raw == 1500


# --- relays and servos ---------------------------------------------------------------------------

def test_relay_configured_accepted_while_disarmed():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_DO_SET_RELAY, SITL["valve_relay"], 1), 1.0)
    assert ack(out, M.MAV_CMD_DO_SET_RELAY).result == M.MAV_RESULT_ACCEPTED
    assert a.relay_on[SITL["valve_relay"]] and a.output_changes == [("relay", SITL["valve_relay"])]


def test_relay_unconfigured_failed():
    a = make()
    assert ack(a.handle(cmd(M.MAV_CMD_DO_SET_RELAY, 5, 1), 1.0), 181).result == M.MAV_RESULT_FAILED
    assert ack(make(relays_configured=False).handle(cmd(181, SITL["pump_relay"], 1), 1.0), 181).result == \
        M.MAV_RESULT_FAILED


def test_relay_needs_function_relay():
    a = make()
    inst = SITL["valve_relay"]
    a.handle(frame("param_set", 1, 1, ap.relay_param(inst, "FUNCTION").encode(), 0.0, 2), 1.0)
    assert ack(a.handle(cmd(181, inst, 1), 1.1), 181).result == M.MAV_RESULT_FAILED


def test_relay_other_values_toggle():
    a = make()
    inst = SITL["pump_relay"]
    a.handle(cmd(181, inst, 2), 1.0)
    assert a.relay_on[inst]
    a.handle(cmd(181, inst, 2), 1.1)
    assert not a.relay_on[inst]


def test_servo_on_disabled_output_accepted():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_DO_SET_SERVO, SITL["ballast_servo"], 1100), 1.0)
    assert ack(out, M.MAV_CMD_DO_SET_SERVO).result == M.MAV_RESULT_ACCEPTED
    assert a.build("SERVO_OUTPUT_RAW", 1.0).servo9_raw == 1100


def test_servo_on_thruster_output_in_use():
    a = make()
    out = a.handle(cmd(M.MAV_CMD_DO_SET_SERVO, 3, 1700), 1.0)
    assert ack(out, M.MAV_CMD_DO_SET_SERVO).result == M.MAV_RESULT_FAILED
    assert texts(out) == ["ServoRelayEvent: Channel 3 is already in use"]


# --- ALT_HOLD and SURFACE ------------------------------------------------------------------------

def hold_at(depth: float, mode: str = "ALT_HOLD", **sitl) -> Autopilot:
    a = armed(make(fs_pilot_input=0, **sitl))
    a.on_depth(reading(depth, 0.0))
    a.handle(frame("set_mode", 1, 1, ap.SUB_MODES[mode]), 0.0)
    return a


@pytest.mark.parametrize("us", [1460, 1500, 1539])
def test_althold_dead_band_holds_the_target(us):
    a = hold_at(5.0)
    a.handle(override(us), 0.0)
    for k in range(1, 41):
        a.on_depth(reading(5.0, k / 20))
    assert a.depth_target_m == pytest.approx(5.0)


def test_althold_above_dead_band_climbs_target():
    a = hold_at(5.0)
    a.handle(override(1600), 0.0)                        # 83 cm/s up, reached at 1 m/s^2
    for k in range(1, 41):
        a.on_depth(reading(5.0, k / 20))
    assert 5.0 - a.depth_target_m == pytest.approx(0.833 * 2 - 0.833 ** 2 / 2, abs=0.06)
    assert a.thrust > 0 and a.motor_us() > 1500          # pushing up


def test_althold_holds_depth_against_buoyancy():
    """The autopilot's loop against the plant: a heavy vehicle in ALT_HOLD stays near 4 m."""
    from sim.plant import HeavePlant, PlantState
    plant = HeavePlant(VP.with_(net_buoyancy_kg=-0.3), PlantState(depth_m=4.0), substeps=1)
    a = hold_at(4.0)
    for k in range(1, 20 * 60):
        a.handle(override(1500), k / 20)
        for _ in range(5):
            plant.advance(0.01, 0, -(a.motor_us() - 1500) / 4)
        a.on_depth(reading(plant.state.depth_m, k / 20, plant.state.heave_m_s))
    assert abs(plant.state.depth_m - 4.0) < 0.1


def test_surface_climbs_then_switches_to_althold():
    a = hold_at(3.0, "SURFACE")
    a.on_depth(reading(3.0, 0.05))
    assert a.thrust > 0
    out = a.on_depth(reading(0.05, 10.0))
    assert a.mode == ap.SUB_MODES["ALT_HOLD"] and of(out, "HEARTBEAT")


# --- depth source faults -----------------------------------------------------------------------

def test_depth_sensor_is_baro_1_by_default():
    a = make()
    assert a.p("BARO_PRIMARY") == 1
    assert a.p("BARO1_GND_PRESS") == a.p("BARO2_GND_PRESS") == pytest.approx(SURF * 100)


def test_dry_baro_in_scaled_pressure2():
    a = make(sp2_dry_baro=True)
    a.on_depth(reading(6.0, 1.0))
    assert abs(a.build("SCALED_PRESSURE2", 1.0).press_abs - SURF) < 1.0
    assert a.p("BARO_PRIMARY") == 2 and a.p("BARO3_GND_PRESS") == pytest.approx(SURF * 100)
    assert a.build("GLOBAL_POSITION_INT", 1.0).relative_alt == -6000     # the depth sensor still works


def test_no_depth_sensor_relative_alt_zero_and_no_althold():
    a = make(no_depth_sensor=True)
    a.on_depth(reading(6.0, 1.0))
    assert a.build("GLOBAL_POSITION_INT", 1.0).relative_alt == 0 and a.build("SCALED_PRESSURE2", 1.0) is None
    out = a.handle(frame("set_mode", 1, 1, ap.SUB_MODES["ALT_HOLD"]), 1.0)
    assert ack(out, 11).result == M.MAV_RESULT_FAILED and ap.TEXT_DEPTH_SENSOR_MISSING in texts(out)


def test_home_reset_at_arming():
    a = make(home_reset_at_arming=True)
    a.on_depth(reading(2.5, 1.0))
    armed(a, 1.0)
    a.on_depth(reading(4.0, 2.0))
    gp = a.build("GLOBAL_POSITION_INT", 2.0)
    assert (gp.relative_alt, gp.alt) == (-1500, -4000)


def test_spec_grav_parameter_scales_the_depth():
    a = make()
    a.on_depth(reading(10.0, 1.0))
    sg = a.p("BARO_SPEC_GRAV")
    assert sg == pytest.approx(RHO * G / 9800.0)
    a.handle(frame("param_set", 1, 1, b"BARO_SPEC_GRAV", 1.0, 9), 1.0)
    assert a.build("GLOBAL_POSITION_INT", 1.0).relative_alt == pytest.approx(-10000 * sg, abs=2)
