"""MAVLink 2 signing: with a key the daemon signs, and obeys only signed commands."""
import hashlib
import os

import numpy as np
import pytest

from bridge.common.errors import ConfigError, SigningKeyError
from bridge.common.mavlink_codec import load_signing_key, mavlink
from bridge.daemon_config import DaemonConfig
from sim import harness
from tests.support.mavlink import recv_until
from tests.support.daemon import bridge_cfg, wait_daemon

pytestmark = pytest.mark.integration
KEY_HEX = "5a" * 32


def key_file(tmp_path, text=KEY_HEX, mode=0o600):
    f = tmp_path / "mav.key"
    f.write_text(text)
    os.chmod(f, mode)
    return f


def test_key_file_rules(tmp_path):
    assert load_signing_key(str(key_file(tmp_path))) == bytes.fromhex(KEY_HEX)
    assert load_signing_key(str(key_file(tmp_path, "my passphrase"))) == hashlib.sha256(b"my passphrase").digest()
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_signing_key(str(key_file(tmp_path, mode=0o644)))
    with pytest.raises(SigningKeyError, match="empty"):
        load_signing_key(str(key_file(tmp_path, "")))
    with pytest.raises(SigningKeyError, match="No such file"):
        load_signing_key(str(tmp_path / "none"))


def test_a_world_readable_key_is_refused_at_start(tmp_path):
    from bridge.daemon import Daemon
    f = key_file(tmp_path, mode=0o644)
    cfg = DaemonConfig(bridge_cfg(tmp_path, harness.free_udp_port(), mavlink={"signing_key_file": str(f)}))
    with pytest.raises(ConfigError) as e:
        Daemon(cfg)
    assert "signing_key_file" in str(e.value) or "signing key file" in str(e.value)
    assert KEY_HEX not in str(e.value)


def _set(gcs, name, value, texts=None):
    """PARAM_SET, then the PARAM_VALUE answer (or None); STATUSTEXTs seen meanwhile go to texts."""
    gcs.mav.param_set_send(255, 191, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)

    def pred(m):
        if m.get_type() == "STATUSTEXT" and texts is not None:
            texts.append(m.text)
        return m.get_type() == "PARAM_VALUE" and m.param_id == name
    return recv_until(gcs, pred, 1.5)


def test_only_signed_commands_are_obeyed(procs, tmp_path, mav_client):
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    procs.vehicle(port, "--initial-depth", "3")
    f = key_file(tmp_path)
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 3.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}", "signing_key_file": str(f)})
    procs.bridge(cfg)
    # An unsigned GCS: its heartbeats are telemetry (accepted), its PARAM_SET is not.
    plain = mav_client(f"udpout:127.0.0.1:{gport}")
    hb = wait_daemon(plain)
    assert hb is not None
    texts = []
    assert _set(plain, "CTL_K_PI", 0.3, texts) is None
    assert "unsigned PARAM_SET ignored" in texts
    # A GCS with the wrong key: refused too.
    wrong = mav_client(f"udpout:127.0.0.1:{gport}", compid=191 - 1)
    wrong.setup_signing(b"\x01" * 32, sign_outgoing=True)
    wait_daemon(wrong)
    assert _set(wrong, "CTL_K_PI", 0.3) is None
    # The right key: obeyed.
    good = mav_client(f"udpout:127.0.0.1:{gport}", compid=189)
    good.setup_signing(bytes.fromhex(KEY_HEX), sign_outgoing=True)
    hb = wait_daemon(good)
    assert hb is not None and hb.get_signed()          # what the daemon sends is signed
    m = _set(good, "CTL_K_PI", 0.3)
    assert m is not None and m.param_value == pytest.approx(0.3)
    log = procs.log("bridge")
    assert KEY_HEX not in log
    assert "ignored unsigned or wrongly signed PARAM_SET" in log


@pytest.mark.parametrize("daemon_key", ["same", "none", "wrong"])
def test_the_simulated_vehicle_can_require_signed_commands(procs, tmp_path, daemon_key):
    """With --signing-key-file the vehicle obeys only commands signed with its key (as ArduSub with
    signing on): an unsigned or wrongly keyed daemon is ignored and the thrusters stay neutral."""
    import json
    port = harness.free_udp_port()
    vkey = key_file(tmp_path)
    procs.vehicle(port, "--initial-depth", "1", "--speedup", "5", "--duration", "15", "--signing-key-file", str(vkey))
    over = {"setpoint": {"source": "fixed", "depth_m": 4.0}}
    if daemon_key != "none":
        d = tmp_path / "daemon"
        d.mkdir()
        over["mavlink"] = {"signing_key_file": str(key_file(d, KEY_HEX if daemon_key == "same" else "ab" * 32))}
    cfg = bridge_cfg(tmp_path, port, **over)
    b = procs.bridge(cfg, "--speedup", "5", "--duration", "20", "--stats", str(tmp_path / "stats.json"))
    assert b.wait(30) == 0, procs.log("bridge")
    assert procs.procs[0].wait(60) == 0, procs.log("vehicle")      # its own --duration, however loaded
    v = json.loads((tmp_path / "vehicle.json").read_text())
    c = v["counters"]
    tr = harness.read_trace(tmp_path / "vehicle.csv")
    if daemon_key == "same":
        assert c["overrides_received"] > 40 and c["commands_accepted"] >= 1
        assert not any(k.startswith("unsigned_") for k in c["ignored"]), c["ignored"]
        assert np.max(tr["pwm_cmd"]) > 0 and v["final"]["depth_m"] > 2.0     # it flew towards 4 m
    else:
        assert c["overrides_received"] == 0 and c["commands_acked"] == 0
        assert c["ignored"].get("unsigned_rc_channels_override", 0) > 40, c["ignored"]
        assert c["ignored"].get("unsigned_command_long", 0) >= 1, c["ignored"]
        assert np.all(tr["pwm_cmd"] == 0) and np.all(tr["ballast_cmd"] == 0)
        assert "ignoring unsigned or wrongly signed RC_CHANNELS_OVERRIDE" in procs.log("vehicle")
    assert KEY_HEX not in procs.log("vehicle")
