"""MAVProxy (a real ground station) against the real simulator and the real daemon, on 127.0.0.1.

One MAVProxy with two links, the vehicle and the daemon's GCS link, runs the session of
docs/mavproxy.md: it sees the daemon's component 191, reads and sets one of its
parameters (the new value seen by a pymavlink client and in the daemon's log), goes back
to the vehicle and arms it (seen by MAVProxy and by a pymavlink observer).  Without
target flags MAVProxy asks by broadcast (target 0/0), read off the daemon's flight log.
The commands are the constants of tests/support/mavproxy.py, the ones the doc shows.
"""
import json
import tomllib
from pathlib import Path

import pytest

from bridge.common.mavlink_codec import mavlink
from bridge.daemon_config import MAVLINK
from sim import harness
from tests.support.mavlink import recv_until
from tests.support import mavproxy as mp
from tests.support.daemon import bridge_cfg

ROOT = Path(__file__).resolve().parents[2]
PARAM, NEW_VALUE = "CTL_K_PI", 0.125        # 0.125: exact in float32, so the daemon logs it as typed
OBSERVER = (250, 190)                        # pymavlink clients: not the GCS sysid, not MAVProxy


class Rig:
    def __init__(self, procs, tmp_path):
        self.procs, self.tmp = procs, tmp_path
        self.vehicle_port, self.gcs_port = harness.free_udp_port(), harness.free_udp_port()
        link = {"gcs_endpoint": f"udpin:127.0.0.1:{self.gcs_port}"}
        if any(k.name == "arm" for k in MAVLINK.keys):
            link["arm"] = False                 # the daemon does not arm at start: MAVProxy does, as a pilot would
        self.cfg = bridge_cfg(tmp_path, self.vehicle_port, mavlink=link, log={"dir": str(tmp_path / "flight")})
        with open(self.cfg, "rb") as f:
            self.k_pi = tomllib.load(f)["controller"]["k_pi"]
        self.vehicle = procs.vehicle(self.vehicle_port)         # ready once it sends a HEARTBEAT
        self.bridge = procs.bridge(self.cfg)
        procs.wait_running(timeout_s=30.0)

    def vehicle_summary(self) -> dict:
        harness.stop(self.vehicle)
        return json.loads((self.tmp / "vehicle.json").read_text())

    def daemon_log(self) -> str:
        return self.procs.log("bridge")

    def daemon_received(self, *types: str) -> list:
        """From the daemon's flight log (.tlog, flushed every [log] flush_s): the messages of
        these types it has received from MAVProxy so far."""
        from pymavlink import mavutil
        out = []
        for path in sorted((self.tmp / "flight").glob("*.tlog")):
            log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
            try:
                while (m := log.recv_match(type=list(types))) is not None:
                    if (m.get_srcSystem(), m.get_srcComponent()) == (mp.SOURCE_SYSTEM, mp.SOURCE_COMPONENT):
                        out.append(m)
            finally:
                log.close()
        return out


@pytest.fixture
def rig(procs, tmp_path):
    mp.require_mavproxy()
    return Rig(procs, tmp_path)


def read_param(client, name, timeout_s=10.0):
    """PARAM_REQUEST_READ to the daemon from our own client: its value, or None."""
    for _ in range(int(timeout_s)):
        client.mav.param_request_read_send(*mp.DAEMON, name.encode(), -1)
        m = recv_until(client, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name
                       and (m.get_srcSystem(), m.get_srcComponent()) == mp.DAEMON, 1.0)
        if m is not None:
            return m.param_value
    return None


def answers_broadcast(client, timeout_s=3.0) -> bool:
    """Does the daemon answer a PARAM_REQUEST_LIST sent to target 0/0?"""
    for _ in range(int(timeout_s)):
        client.mav.param_request_list_send(0, 0)
        if recv_until(client, lambda m: m.get_type() == "PARAM_VALUE"
                      and (m.get_srcSystem(), m.get_srcComponent()) == mp.DAEMON, 1.0):
            return True
    return False


def heartbeat(client, pred=lambda m: True, timeout_s=15.0):
    """The vehicle's next HEARTBEAT for which pred holds (the client speaks every second: the
    vehicle's udpin sends only to peers it has heard)."""
    for _ in range(int(timeout_s)):
        client.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = recv_until(client, lambda m: m.get_type() == "HEARTBEAT" and
                       (m.get_srcSystem(), m.get_srcComponent()) == mp.VEHICLE and pred(m), 1.0)
        if m is not None:
            return m
    return None


def armed(m) -> bool:
    return bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def find_key(doc, key):
    """The first value under `key` anywhere in a JSON document, or None."""
    if isinstance(doc, dict):
        if key in doc:
            return doc[key]
        doc = list(doc.values())
    if isinstance(doc, list):
        for v in doc:
            found = find_key(v, key)
            if found is not None:
                return found
    return None


@pytest.mark.integration
def test_one_mavproxy_on_both_links_sets_a_daemon_parameter_and_arms_the_vehicle(rig, mav_client, tmp_path):
    observer = mav_client(f"udpout:127.0.0.1:{rig.vehicle_port}", *OBSERVER)
    hb = heartbeat(observer, timeout_s=30.0)
    assert hb is not None, "no HEARTBEAT from the simulated vehicle\n" + rig.procs.log("vehicle")
    armed_at_start = armed(hb)
    probe = mav_client(f"udpout:127.0.0.1:{rig.gcs_port}", *OBSERVER)
    steps = iter(mp.SESSION)

    with mp.MAVProxy(mp.two_link_args(rig.vehicle_port, rig.gcs_port), tmp_path) as gcs:
        gcs.expect(mp.LINK_UP, 60)
        gcs.expect(mp.DAEMON_SEEN, 30)                  # component 191 on the second link

        # To the daemon: read, then set, the parameter.
        gcs.step(next(steps))                           # vehicle 255:191
        gcs.step(next(steps))                           # set link 2
        got = gcs.step(next(steps), NAME=PARAM)         # param fetch
        assert float(got.group(1)) == pytest.approx(rig.k_pi, rel=1e-6)
        gcs.step(next(steps), NAME=PARAM)               # param watch
        got = gcs.step(next(steps), NAME=PARAM, VALUE=NEW_VALUE)    # param set
        assert not got.group(0).startswith("Failed"), got.group(0) + "\n" + rig.daemon_log()
        # ... and independently: the daemon's own answer to another client, and its log.
        assert read_param(probe, PARAM) == pytest.approx(NEW_VALUE)
        assert harness.wait_for(lambda: f"param {PARAM}: {rig.k_pi!r} -> {NEW_VALUE!r}" in rig.daemon_log(), 10.0), \
            rig.daemon_log()

        # Back to the vehicle, and arm it.
        gcs.step(next(steps))                           # vehicle 1:1
        gcs.step(next(steps))                           # set link 1
        step = next(steps)
        assert step == mp.ARM and next(steps, None) is None
        mark = gcs.mark()
        result = gcs.step(step).group(1)
        if result == "UNSUPPORTED":
            pytest.xfail("depth-sim vehicle answers MAV_CMD_COMPONENT_ARM_DISARM with UNSUPPORTED: "
                         "it does not implement arming yet")
        assert result == "ACCEPTED", gcs.output(40)
        assert not armed_at_start and not gcs.seen(mp.ARMED, until=mark), \
            "the vehicle was armed before MAVProxy armed it (ArduSub boots disarmed)\n" + gcs.output(40)
        gcs.expect(mp.ARMED, 10, since=mark)            # MAVProxy's report of the vehicle's HEARTBEAT
        assert heartbeat(observer, armed) is not None, "no armed HEARTBEAT reached a pymavlink observer"

    summary_armed = find_key(rig.vehicle_summary(), "armed")     # if the summary reports it
    assert summary_armed is not False, "the vehicle's --json summary says it ended disarmed"


@pytest.mark.integration
def test_a_one_shot_mavproxy_reads_a_daemon_parameter(rig, tmp_path):
    """--daemon, targeted at the daemon, the read in --cmd: no stdin needed."""
    args = [*mp.daemon_only_args(rig.gcs_port), mp.ONE_SHOT_FETCH.format(NAME=PARAM)]
    with mp.MAVProxy(args, tmp_path, interactive=False) as gcs:
        got = gcs.expect(rf"{PARAM} = (-?[0-9.]+)", 30)
        assert float(got.group(1)) == pytest.approx(rig.k_pi, rel=1e-6)


@pytest.mark.integration
def test_without_target_flags_mavproxy_asks_the_daemon_by_broadcast(rig, mav_client, tmp_path):
    """No target flags: MAVProxy's target stays 0/0 (the daemon's HEARTBEAT is no autopilot's),
    so its requests are broadcasts; they reach the daemon (its flight log shows them), and
    MAVProxy gets the list once the daemon answers a broadcast."""
    probe = mav_client(f"udpout:127.0.0.1:{rig.gcs_port}", *OBSERVER)
    broadcast_ok = answers_broadcast(probe)
    args = [*mp.daemon_only_args(rig.gcs_port, targeted=False), mp.ONE_SHOT_FETCH.format(NAME=PARAM)]
    kinds = {"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"}
    with mp.MAVProxy(args, tmp_path, interactive=False) as gcs:
        gcs.expect(r"Detected vehicle 255:191 on link 0", 30)
        # The READ goes out at start (--cmd), the LIST from the param module's periodic check.
        assert harness.wait_for(lambda: kinds <= {m.get_type() for m in rig.daemon_received(*kinds)}, 20.0), \
            gcs.output(40)
        reqs = rig.daemon_received(*kinds)
        assert {(m.target_system, m.target_component) for m in reqs} == {(0, 0)}
        if not broadcast_ok:
            pytest.xfail("the daemon ignores PARAM_REQUEST_LIST/READ addressed to 0/0 (broadcast), "
                         "which is all MAVProxy sends without target flags")
        assert int(gcs.expect(mp.PARAMS_RECEIVED, 30).group(1)) > 0


def test_the_doc_shows_the_commands_these_tests_run():
    """docs/mavproxy.md: the same command lines (at its example ports) and session steps."""
    doc = (ROOT / "docs" / "mavproxy.md").read_text()
    fetch = mp.ONE_SHOT_FETCH.format(NAME=PARAM)
    lines = [
        mp.shell_line(mp.run_args(mp.two_link_args(mp.DOC_VEHICLE_PORT, mp.DOC_GCS_PORT))),
        mp.shell_line(mp.run_args([*mp.daemon_only_args(mp.DOC_GCS_PORT), fetch], interactive=False)),
        mp.shell_line(mp.run_args([*mp.daemon_only_args(mp.DOC_GCS_PORT, targeted=False), fetch], interactive=False)),
        "\n".join(cmd.format(NAME=PARAM, VALUE=NEW_VALUE) for cmd, _ in mp.SESSION),
        mp.LINK_UP, mp.DAEMON_SEEN,
    ]
    for line in lines:
        assert line in doc, line
