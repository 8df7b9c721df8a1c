"""The CAN database and the frame checks (bridge/common/dbc.py): no sockets."""
import math

import can
import cantools
import pytest

from bridge.common.config import CONFIG_DIR, validate
from bridge.common.dbc import CAN, CanMap, Encoder, RxChecker
from bridge.common.errors import BadFrame, ConfigError
from bridge.daemon_config import DaemonConfig
from sim import harness

DBC = CONFIG_DIR / "auv.dbc"


def section(**over):
    return validate({"can": over}, (CAN,), "test")["can"]


@pytest.fixture(scope="module")
def cmap():
    return CanMap.from_config(section(), "test: [can] ")


def test_dbc_layout_is_standard_ids_documented_and_matches_the_default_mapping(cmap):
    db = cantools.database.load_file(str(DBC))
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"BALLAST_CMD": 0x100, "THRUSTER_CMD": 0x101, "DEPTH": 0x110, "PRESSURE": 0x111,
                   "VEHICLE_STATUS": 0x120, "BRIDGE_HEARTBEAT": 0x130}
    for m in db.messages:
        assert not m.is_extended_frame and m.frame_id <= 0x7FF
        assert m.comment and f"0x{m.frame_id:03X}" in m.comment
        cnt = m.get_signal_by_name("Counter")
        assert cnt.length == 4 and not cnt.is_signed
    assert set(cmap.frames) == {"depth", "ballast", "thruster", "status", "heartbeat"}
    assert cmap.depth_unit == "m"
    assert [s.name for s in cmap.get("thruster").signals["jets"]] == ["Bow", "Stern"]


def test_round_trips_through_the_codec(cmap):
    enc = Encoder()
    chk = RxChecker(cmap, ("depth", "ballast", "thruster", "status", "heartbeat"), ())
    cases = [
        ("depth", {"Depth": 12.3456, "Status": 0}),
        ("depth", {"Depth": -0.5, "Status": 2}),
        ("ballast", {"Ballast": -1}),
        ("thruster", {"Bow": -100, "Stern": 70}),
        ("status", {"TankWater": 0.12345, "Ballast": 1, "Bow": 30, "Stern": -30, "TimedOut": 1}),
        ("heartbeat", {"State": 2, "Failsafe": 3, "Setpoint": 4.25}),
    ]
    for i, (role, vals) in enumerate(cases):
        spec = cmap.get(role)
        msg = enc.message(spec, vals)
        assert msg.arbitration_id == spec.frame_id and msg.is_extended_id is False
        assert len(msg.data) == spec.msg.length
        got_role, got, lost = chk.check(msg, float(i))
        assert got_role == role and lost == 0
        for k, v in vals.items():
            assert got[k] == pytest.approx(v, abs=1e-9), (role, k)
    # counters run per frame ID, modulo 16
    spec = cmap.get("ballast")
    seen = [enc.message(spec, {"Ballast": 0}).data[1] & 0x0F for _ in range(20)]
    assert seen == [(1 + i) % 16 for i in range(20)]


def test_pressure_signal_converts_to_depth(cmap):
    m = CanMap.from_config(section(depth_frame="PRESSURE", depth_signal="Pressure"), "test: [can] ")
    assert m.depth_unit == "Pa"
    v = m.value_from_depth(7.5, 1013.25, 1025.0, 9.81)
    assert v == pytest.approx(101325 + 7.5 * 1025 * 9.81)
    assert m.depth_from_value(v, 1013.25, 1025.0, 9.81) == pytest.approx(7.5)
    msg = Encoder().message(m.get("depth"), {"Pressure": v, "Status": 0})
    role, vals, _ = RxChecker(m, ("depth",), ()).check(msg, 0.0)
    assert m.depth_from_value(vals["Pressure"], 1013.25, 1025.0, 9.81) == pytest.approx(7.5, abs=2e-5)


def _frame(ident, data, ext=False):
    return can.Message(arbitration_id=ident, data=bytes(data), is_extended_id=ext, dlc=len(data))


def test_every_kind_of_bad_frame_is_refused_with_its_reason(cmap):
    chk = RxChecker(cmap, ("depth", "status"), ("ballast", "thruster", "heartbeat"), resync_s=1.0)
    enc = Encoder()
    depth = cmap.get("depth")

    def reason(msg, t=0.0):
        with pytest.raises(BadFrame) as e:
            chk.check(msg, t)
        return e.value.reason

    good = enc.message(depth, {"Depth": 5.0, "Status": 0})              # counter 0
    assert chk.check(good, 0.0)[0] == "depth"
    assert reason(_frame(0x555, [1, 2])) == "unknown_id"
    assert reason(_frame(0x110, good.data, ext=True)) == "unknown_id"     # same number, extended: not ours
    assert reason(_frame(0x110, good.data[:4])) == "dlc"
    assert reason(_frame(0x110, bytes(good.data) + b"\0")) == "dlc"
    assert reason(enc.message(cmap.get("ballast"), {"Ballast": 1})) == "foreign_sender"
    # Depth raw 2**31 - 1 is 214748 m: outside the DBC's [-100|11000]
    assert reason(_frame(0x110, bytes([0xFF, 0xFF, 0xFF, 0x7F, 0x10]))) == "range"
    # Status 5 is in no VAL_ choice and above [0|3]
    assert reason(_frame(0x110, bytes([0, 0, 0, 0, 0x15]))) == "range"
    rem = can.Message(arbitration_id=0x110, is_remote_frame=True, is_extended_id=False, dlc=5)
    assert reason(rem) == "remote_frame"
    err = can.Message(arbitration_id=0x40, is_error_frame=True, is_extended_id=False)
    assert reason(err) == "error_frame"
    # counters: 0 was taken; 0 again is a repeat, 1 is fine, 4 loses two, 2 is stale, 15 is stale
    assert reason(good, 0.1) == "counter_repeat"
    assert chk.check(enc.message(depth, {"Depth": 5.0, "Status": 0}), 0.2)[2] == 0      # counter 1
    enc.message(depth, {"Depth": 5.0, "Status": 0})                                     # 2, lost
    enc.message(depth, {"Depth": 5.0, "Status": 0})                                     # 3, lost
    assert chk.check(enc.message(depth, {"Depth": 5.0, "Status": 0}), 0.3)[2] == 2      # counter 4
    stale = _frame(0x110, bytes([0x50, 0xC3, 0, 0, 0x20]))                               # counter 2
    assert reason(stale, 0.4) == "counter_stale"
    # a frozen counter stays refused however long it goes on (no resync while frames keep coming)
    for k in range(30):
        assert reason(_frame(0x110, bytes([0x50, 0xC3, 0, 0, 0x40])), 0.5 + 0.1 * k) == "counter_repeat"
    # after a silence longer than resync_s the next counter value starts afresh
    assert chk.check(_frame(0x110, bytes([0x50, 0xC3, 0, 0, 0x90])), 10.0)[0] == "depth"
    # a known frame we do not use is not an error
    assert chk.check(enc.message(_pressure(cmap), {"Pressure": 1e5, "Status": 0}), 0.0)[0] is None


def _pressure(cmap):
    from bridge.common.dbc import FrameSpec
    m = cmap.db.get_message_by_name("PRESSURE")
    return FrameSpec("pressure", m, m.get_signal_by_name("Counter"))


def test_mapping_errors_name_the_key_and_what_the_dbc_has():
    with pytest.raises(ConfigError, match=r"depth_frame = 'DEPTHS': no such frame .* frames: BALLAST_CMD"):
        CanMap.from_config(section(depth_frame="DEPTHS"), "f: [can] ")
    with pytest.raises(ConfigError, match=r"depth_signal = 'Dep': frame DEPTH .* signals: Depth, Status, Counter"):
        CanMap.from_config(section(depth_signal="Dep"), "f: [can] ")
    with pytest.raises(ConfigError, match=r"its unit .* '%'"):
        CanMap.from_config(section(depth_frame="THRUSTER_CMD", depth_signal="Bow"), "f: [can] ")
    with pytest.raises(ConfigError, match=r"thruster_signs"):
        CanMap.from_config(section(thruster_signs=[1, 0]), "f: [can] ")
    with pytest.raises(ConfigError, match=r"the same frame is also"):
        CanMap.from_config(section(status_frame="DEPTH", status_tank_signal="", status_ballast_signal="",
                                   status_thruster_signals=[], status_timeout_signal="",
                                   ), "f: [can] ")
    with pytest.raises(ConfigError, match=r"no such DBC file"):
        CanMap.from_config(section(dbc_file="/nonexistent/x.dbc"), "f: [can] ")


def test_daemon_config_checks_the_can_section_and_its_dbc(tmp_path):
    ok = harness.write_config(tmp_path / "ok.toml", depth={"source": "CAN"}, outputs={"actuators": "can"},
                           mavlink={"endpoint": ""})
    cfg = DaemonConfig(ok)
    assert cfg.can_map is not None and cfg.can_map.dbc_path == DBC
    assert DaemonConfig(harness.DEFAULT_BRIDGE_FILE).can_map is None        # MAVLink only: no DBC read
    shipped = DaemonConfig(CONFIG_DIR / "bridge-can.toml")
    assert shipped["depth"]["source"] == "CAN" and shipped["outputs"]["actuators"] == "can"
    assert shipped["can"]["interface"] == "socketcand" and shipped["can"]["host"] == "127.0.0.1"
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 272 DEPTH: 5 VEHICLE\n SG_ Depth : 0|32@1- (0.0001,0) [-100|11000] "m" X\n'
                   ' SG_ Oops : 30|8@1+ (1,0) [0|1] "" X\n')
    f = harness.write_config(tmp_path / "f.toml", depth={"source": "CAN"}, mavlink={"endpoint": "udpout:127.0.0.1:9"},
                          can={"dbc_file": str(bad)})
    with pytest.raises(ConfigError, match="not a valid DBC file"):
        DaemonConfig(f)
    # a DBC beside the config file is found there
    (tmp_path / "auv.dbc").write_text(DBC.read_text().replace(" 272 ", " 274 "))
    cfg = DaemonConfig(harness.write_config(tmp_path / "g.toml", depth={"source": "CAN"},
                                         mavlink={"endpoint": "udpout:127.0.0.1:9"}))
    assert cfg.can_map.get("depth").frame_id == 274
    with pytest.raises(ConfigError, match="reconnect_min_s"):
        DaemonConfig(harness.write_config(tmp_path / "h.toml", outputs={"actuators": "can"},
                                       can={"reconnect_min_s": 9.0, "reconnect_max_s": 1.0}))
    assert math.isfinite(cfg["can"]["counter_resync_s"])


def test_two_senders_on_one_id_put_it_in_conflict_until_the_counters_run_clean(cmap):
    """The vehicle's depth counter and a second sender's interleave: every other frame steps
    the counter back.  Three such steps in sixteen frames is a conflict; every frame of that
    ID is then refused until five seconds pass without one."""
    chk = RxChecker(cmap, ("depth", "status"), ("ballast", "thruster", "heartbeat"), resync_s=1.0)
    depth = cmap.get("depth")
    vehicle, rogue = Encoder(), Encoder()
    for _ in range(9):
        rogue.message(depth, {"Depth": 3.0, "Status": 0})        # the rogue's counter runs 9 ahead
    taken, reasons, t = [], [], 0.0
    for k in range(12):
        for enc, z in ((vehicle, 1.37), (rogue, 3.0)):
            t += 0.025
            try:
                role, values, _ = chk.check(enc.message(depth, {"Depth": z, "Status": 0}), t)
                taken.append((t, values["Depth"]))
            except BadFrame as e:
                reasons.append(e.reason)
    assert chk.conflicts == {"depth"}
    assert "two_senders" in reasons
    # the rogue's frames are never taken, and nothing once the conflict is declared (by its
    # third step back, 0.15 s in)
    assert all(z == pytest.approx(1.37) and tt < 0.15 for tt, z in taken), taken
    # the rogue stops: the vehicle's frames are refused for 5 s, then taken again
    t_stop = t
    while t < t_stop + 6.0:
        t += 0.05
        try:
            chk.check(vehicle.message(depth, {"Depth": 1.37, "Status": 0}), t)
            break
        except BadFrame as e:
            assert e.reason == "two_senders"
    assert t_stop + 5.0 <= t <= t_stop + 5.2 and chk.conflicts == set()


def test_one_sender_restarting_its_counter_is_not_a_conflict(cmap):
    """A sender that reboots steps its counter back once; the frames until its counter passes
    the old one are refused as stale or repeated, as before, and there is no conflict."""
    chk = RxChecker(cmap, ("depth",), (), resync_s=1.0)
    depth = cmap.get("depth")
    enc = Encoder()
    t = 0.0
    for _ in range(4):                                 # counters 0-3
        t += 0.05
        chk.check(enc.message(depth, {"Depth": 2.0, "Status": 0}), t)
    enc = Encoder()                                    # rebooted: counter from 0 again
    refused = 0
    for _ in range(40):
        t += 0.05
        try:
            chk.check(enc.message(depth, {"Depth": 2.0, "Status": 0}), t)
        except BadFrame as e:
            assert e.reason in ("counter_stale", "counter_repeat")
            refused += 1
    assert refused == 4 and chk.conflicts == set()          # 0, 1, 2 stale and 3 a repeat
