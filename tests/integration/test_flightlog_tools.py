"""What a ground station's tools see of the daemon: its .tlog through pymavlink's log reader
(as mavlogdump.py reads it), and long STATUSTEXT in MAVLink 2 chunks.  Issue 15, items 2-3."""
import statistics
import time

import pytest
from pymavlink import mavutil

from sim import harness
from tests.support.daemon import bridge_cfg, wait_daemon

pytestmark = pytest.mark.integration
mavlink = mavutil.mavlink


def _read_tlog(path):
    """Every message of a .tlog with its stamp, as mavlogdump.py reads them."""
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            out.append(m)
    return out


def test_tlog_holds_each_frame_once_at_its_arrival_and_long_texts_arrive_in_chunks(procs, tmp_path, mav_client):
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "2", "--speedup", "5")
    logdir = tmp_path / "flight"
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "mavlink", "depth_m": 2.0, "max_m": 8.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"})
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "40", "--log-dir", str(logdir))
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    assert wait_daemon(gcs) is not None, procs.log("bridge")
    # A setpoint out of range: the refusal's text is over 50 characters, so it goes in chunks.
    gcs.mav.set_position_target_local_ned_send(0, 255, 191, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111011,
                                               0, 0, 30.0, 0, 0, 0, 0, 0, 0, 0, 0)
    chunks = []
    end = time.monotonic() + 20
    while time.monotonic() < end:
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if m is not None and m.get_srcComponent() == 191 and m.id != 0:
            chunks.append(m)
            if len(m.text) < 50:
                break
    assert len(chunks) >= 2, [c.text for c in chunks]
    assert len({c.id for c in chunks}) == 1 and [c.chunk_seq for c in chunks] == list(range(len(chunks)))
    text = "".join(c.text for c in chunks)
    assert "setpoint 30 m from mavlink refused: outside [setpoint] min_m..max_m = 0..8 m" in text
    while b.poll() is None:                                    # the GCS link stays alive to the end
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.recv_match(blocking=True, timeout=0.5)
    assert b.returncode == 0, procs.log("bridge")
    msgs = _read_tlog(next(logdir.glob("flight-*.tlog")))
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    ours = [m for m in hb if (m.get_srcSystem(), m.get_srcComponent()) == (255, 191)]
    vehicle = [m for m in hb if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
    # The daemon sends its heartbeat on both links; the log has it once, as the vehicle's own.
    assert vehicle and 0.8 <= len(ours) / len(vehicle) <= 1.25, (len(ours), len(vehicle))
    texts = [m for m in msgs if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191 and m.id != 0]
    assert len(texts) == len(chunks)                            # the chunks once, not once per link
    # Each received frame at its own arrival time, not its tick's: at 5x the 20 Hz sensor's
    # samples arrive every 10 ms of wall time, the 10 Hz ticks come every 20 ms.
    sp = [m._timestamp for m in msgs if m.get_type() == "SCALED_PRESSURE2"]
    d = [b_ - a for a, b_ in zip(sp, sp[1:])]
    assert len(d) > 500
    assert sum(1 for x in d if x == 0.0) < 0.05 * len(d), "receive stamps rounded to the tick"
    assert 0.005 < statistics.median(d) < 0.015, statistics.median(d)
