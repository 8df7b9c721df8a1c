"""The virtual CAN bus (sim/can_hub.py) with python-can's own socketcand client, on 127.0.0.1."""
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import pytest

import bridge.common.can_bus  # noqa: F401  (quiets python-can's socketcand split-read warnings)
from sim import harness
from sim.can_hub import CanHub, check_loopback

pytestmark = pytest.mark.integration


@pytest.fixture
def buses():
    made = []

    def make(port, channel="vcan0"):
        b = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)
        made.append(b)
        return b
    yield make
    for b in made:
        try:
            b.shutdown()
        except Exception:
            pass


def recv_all(bus, n, timeout_s=2.0):
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


def settle():
    time.sleep(0.12)          # past the hub's 50 ms hold for new raw-mode clients


FRAMES = [
    can.Message(arbitration_id=0x123, data=[1, 2, 3], is_extended_id=False),
    can.Message(arbitration_id=0x18FF50E5, data=[0xDE, 0xAD, 0xBE, 0xEF], is_extended_id=True),
    can.Message(arbitration_id=0x7FF, data=[], is_extended_id=False),
    can.Message(arbitration_id=0x5, data=list(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x000, data=[0], is_extended_id=False),
]


def same(a, b):
    return (a.arbitration_id, a.is_extended_id, bytes(a.data)) == (b.arbitration_id, b.is_extended_id, bytes(b.data))


def test_relays_standard_extended_and_empty_frames_to_every_other_client_never_back(hub, buses):
    a, b, c = buses(hub.port), buses(hub.port), buses(hub.port)
    other = buses(hub.port, channel="can1")
    settle()
    for m in FRAMES:
        a.send(m)
    for bus in (b, c):
        got = recv_all(bus, len(FRAMES))
        assert len(got) == len(FRAMES)
        assert all(same(x, y) for x, y in zip(got, FRAMES)), got
        assert all(x.dlc == len(y.data) for x, y in zip(got, FRAMES))
    assert a.recv(0.3) is None                       # never echoed to the sender
    assert other.recv(0.1) is None                   # another channel hears nothing
    b.send(can.Message(arbitration_id=0x42, data=[7], is_extended_id=False))
    assert same(recv_all(a, 1)[0], can.Message(arbitration_id=0x42, data=[7], is_extended_id=False))
    assert same(recv_all(c, 1)[0], can.Message(arbitration_id=0x42, data=[7], is_extended_id=False))
    assert hub.summary()["frames_dropped"] == 0


def test_survives_clients_coming_and_going(hub, buses):
    a, b = buses(hub.port), buses(hub.port)
    leaver = socket.create_connection(("127.0.0.1", hub.port))
    assert leaver.recv(64) == b"< hi >"
    leaver.sendall(b"< open vcan0 >")
    assert leaver.recv(64) == b"< ok >"
    leaver.sendall(b"< rawmode >")
    assert leaver.recv(64) == b"< ok >"
    settle()
    a.send(FRAMES[0])
    assert len(recv_all(b, 1)) == 1
    leaver.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\1\0\0\0\0\0\0\0")    # RST on close
    leaver.close()
    c = buses(hub.port)
    b.shutdown()
    settle()
    for m in FRAMES:
        a.send(m)
    assert len(recv_all(c, len(FRAMES))) == len(FRAMES)
    assert hub.summary()["clients_now"] == 2


def test_many_clients_join_while_frames_flow(hub, buses):
    """python-can matches the rawmode '< ok >' with one exact recv(256): a frame in the same read
    fails its constructor.  With frames flowing all the time, every join must still succeed."""
    tx = buses(hub.port)
    listener = buses(hub.port)
    stop = threading.Event()

    def flood():
        i = 0
        while not stop.is_set():
            tx.send(can.Message(arbitration_id=0x100 + (i % 16), data=[i & 0xFF] * 8, is_extended_id=False))
            i += 1
            if i % 50 == 0:
                time.sleep(0.0005)
    th = threading.Thread(target=flood, daemon=True)
    th.start()
    errors, joined = [], []
    try:
        def join():
            try:
                joined.append(buses(hub.port))
            except Exception as e:
                errors.append(repr(e))
        workers = [threading.Thread(target=join) for _ in range(32)]
        for w in workers:
            w.start()
            time.sleep(0.005)
        for w in workers:
            w.join(10)
        assert errors == [] and len(joined) == 32
        # The newcomers receive, while the frames still flow (the last one joined
        # only just now: stopping the flood first could leave it fewer than ten).
        got = len(recv_all(joined[-1], 10, timeout_s=10.0))
    finally:
        stop.set()
        th.join(2)
    assert hub.summary()["frames_in"] > 1000                 # the bus really was busy
    assert got == 10


def test_rawmode_ok_never_shares_a_read_with_a_frame():
    """A client that reads its '< ok >' 20 ms late: with the 50 ms hold it gets '< ok >' alone;
    with no hold (grace 0) the frames already flowing come with it (what breaks python-can)."""
    for grace, expect_alone in ((0.05, True), (0.0, False)):
        h = CanHub("127.0.0.1", 0, grace_s=grace).start()
        tx = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=h.port, tcp_tune=True)
        stop = threading.Event()

        def flood():
            while not stop.is_set():
                tx.send(can.Message(arbitration_id=0x123, data=[1], is_extended_id=False))
                time.sleep(0.0002)
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        try:
            s = socket.create_connection(("127.0.0.1", h.port))
            assert s.recv(256) == b"< hi >"
            s.sendall(b"< open vcan0 >")
            assert s.recv(256) == b"< ok >"
            s.sendall(b"< rawmode >")
            time.sleep(0.02)
            got = s.recv(256)
            assert (got == b"< ok >") == expect_alone, (grace, got[:60])
            if expect_alone:
                time.sleep(0.1)
                assert b"< frame 123 " in s.recv(4096)            # frames follow after the hold
            s.close()
        finally:
            stop.set()
            th.join(2)
            tx.shutdown()
            h.stop()


def test_a_stalled_client_does_not_stall_the_others():
    h = CanHub("127.0.0.1", 0, max_buffer=64 * 1024).start()
    try:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", h.port))
        assert stalled.recv(64) == b"< hi >"
        stalled.sendall(b"< open vcan0 >")
        assert stalled.recv(64) == b"< ok >"
        stalled.sendall(b"< rawmode >")
        assert stalled.recv(64) == b"< ok >"
        # ... and never reads again.
        good = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=h.port, tcp_tune=True)
        sender = socket.create_connection(("127.0.0.1", h.port))
        for cmd in (b"< open vcan0 >", b"< rawmode >"):
            sender.recv(64)
            sender.sendall(cmd)
        sender.recv(64)
        time.sleep(0.1)
        n = 40_000
        got = [0]

        def count():
            end = time.monotonic() + 20
            while got[0] < n and time.monotonic() < end:
                if good.recv(0.2) is not None:
                    got[0] += 1
        th = threading.Thread(target=count)
        th.start()
        t0 = time.monotonic()
        chunk = b"".join(b"< send 321 2 %x %x >" % (i & 0xFF, i >> 8 & 0xFF) for i in range(200))
        for k in range(n // 200):                 # 20k frames/s: a busy bus, not a burst
            sender.sendall(chunk)
            time.sleep(max(0.0, t0 + (k + 1) * 0.01 - time.monotonic()))
        th.join(20)
        took = time.monotonic() - t0
        assert got[0] == n, f"the reading client got {got[0]} of {n}"
        assert took < 10
        s = h.summary()
        assert s["frames_in"] == n
        assert s["frames_dropped"] > 0                       # the stalled one lost frames, and only it
        assert s["frames_out"] + s["frames_dropped"] == 2 * n
        good.shutdown()
        sender.close()
        stalled.close()
    finally:
        h.stop()


def test_malformed_sends_are_dropped_and_counted_without_error_replies(hub, buses):
    rx = buses(hub.port)
    s = socket.create_connection(("127.0.0.1", hub.port))
    for cmd in (b"< open vcan0 >", b"< rawmode >"):
        s.recv(64)
        s.sendall(cmd)
    s.recv(64)
    settle()
    s.sendall(b"< send 123 C 1 2 3 4 5 6 7 8 9 a b c >"      # CAN FD length
              b"< send 321 2  >"                             # python-can's remote frame
              b"< send 800 1 1 >"                            # 11-bit ID out of range
              b"< send 12 1 zz >"                            # not hex
              b"< bogus >"
              b"< send 124 1 ff >")                          # the one good frame
    got = recv_all(rx, 2, timeout_s=0.5)
    assert len(got) == 1 and got[0].arbitration_id == 0x124 and bytes(got[0].data) == b"\xff"
    st = hub.summary()
    assert st["bad_send"] == 3 and st["bad_remote_frame"] == 1 and st["bad_command"] == 1
    s.sendall(b"< send 125 0 >")                             # still connected and relaying
    got = recv_all(rx, 1, timeout_s=1.0)
    assert len(got) == 1 and got[0].arbitration_id == 0x125 and got[0].dlc == 0
    s.setblocking(False)
    with pytest.raises(BlockingIOError):                      # and no error reply was sent to it
        s.recv(64)
    s.close()


def test_channel_whitelist_and_loopback_only():
    h = CanHub("127.0.0.1", 0, channels=["vcan0"]).start()
    try:
        with pytest.raises(can.CanError, match="could not open bus"):
            can.Bus(interface="socketcand", channel="can7", host="127.0.0.1", port=h.port)
    finally:
        h.stop()
    for bad in ("0.0.0.0", "", "192.168.1.10", "example.org", "::"):
        with pytest.raises(ValueError, match="loopback"):
            check_loopback(bad)
    assert check_loopback("localhost") == "127.0.0.1"


def test_standalone_hub_process_relays_and_exits_cleanly(tmp_path):
    port = harness.free_tcp_port()
    p = harness.start(["-m", "sim.cli", "can-hub", "--port", str(port)], log_path=tmp_path / "hub.log")
    try:
        assert harness.wait_for(lambda: _listening(port), 10)
        a = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port, tcp_tune=True)
        b = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=port, tcp_tune=True)
        settle()
        a.send(FRAMES[1])
        assert same(recv_all(b, 1)[0], FRAMES[1])
        a.shutdown()
        b.shutdown()
        p.send_signal(signal.SIGINT)
        assert p.wait(5) == 0
    finally:
        harness.stop(p)
    assert "frames_in" in (tmp_path / "hub.log").read_text()
    r = subprocess.run([sys.executable, "-m", "sim.cli", "can-hub", "--port", "0", "--host", "0.0.0.0"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "loopback" in r.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        r = subprocess.run([sys.executable, "-m", "sim.cli", "can-hub", "--port", str(busy.getsockname()[1])],
                           capture_output=True, text=True, timeout=20)
        assert r.returncode == 3 and "cannot listen" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _listening(port):
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def test_recorded_with_can_logger_and_decoded_with_cantools(hub, buses, tmp_path):
    """Two clients plus python-can's own logger on one hub; the log decodes with the project's DBC."""
    from bridge.common.config import CONFIG_DIR, validate
    from bridge.common.dbc import CAN, CanMap, Encoder
    logf = tmp_path / "capture.log"
    lg = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", "vcan0",
                           "--bus-kwargs", "host=127.0.0.1", f"port={hub.port}", "tcp_tune=True",
                           "-f", str(logf)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          # can.logger stops on KeyboardInterrupt: SIGINT must not arrive ignored
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert harness.wait_for(lambda: hub.summary()["clients_now"] >= 1, 10)
        a, b = buses(hub.port), buses(hub.port)
        settle()
        cmap = CanMap.from_config(validate({"can": {}}, (CAN,), "t")["can"], "t: [can] ")
        enc = Encoder()
        a.send(enc.message(cmap.get("depth"), {"Depth": 4.2, "Status": 0}))
        b.send(enc.message(cmap.get("thruster"), {"Bow": -30, "Stern": 40}))
        assert len(recv_all(a, 1)) == 1 and len(recv_all(b, 1)) == 1
        time.sleep(0.3)
    finally:
        lg.send_signal(signal.SIGINT)
        try:
            lg.wait(10)
        except subprocess.TimeoutExpired:
            lg.kill()
            lg.wait()
    text = logf.read_text()
    assert text.count("vcan0") >= 2 or len(text.strip().splitlines()) >= 2, text
    r = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(CONFIG_DIR / "auv.dbc")],
                       input=text, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert "DEPTH(Depth: 4.2 m" in r.stdout and "THRUSTER_CMD(Bow: -30 %, Stern: 40 %" in r.stdout, r.stdout
