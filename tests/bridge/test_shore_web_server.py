"""depth-watch serve's server (bridge/shore_web) without Zenoh: a fake source, aiohttp's test client.

Auth (no token: read-only; a wrong token refused; the right one accepted,
and only then a command reaches the source), a page that vanishes
mid-stream, a vehicle that vanishes, bad messages counted and answered,
a cross-origin WebSocket refused, the replay's reading of a recording.
"""
from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import threading

import pytest

pytest.importorskip("aiohttp")
from aiohttp.test_utils import TestClient, TestServer  # noqa: E402

from bridge.common.errors import OptionError  # noqa: E402
from bridge.shore_web import server as srv  # noqa: E402
from bridge.shore_web.replay import ReplaySource, load_items  # noqa: E402

TOKEN = "operator-token-for-tests-0123456789"


class FakeSource:
    mode = "live"

    def __init__(self):
        self.commands = []
        self.server = None

    def describe(self):
        return "fake source"

    async def start(self, server):
        self.server = server

    def stop(self):
        pass

    def status(self, vehicle):
        return [{"kind": "status", "vehicle": vehicle, "uptime_s": 1.0}], []

    def command(self, vehicle, name, payload):
        self.commands.append((vehicle, name, payload))
        body = json.loads(payload)
        return [{"kind": "command_reply", "accepted": True, "reason": "ok",
                 "setpoint_m": body.get("depth_m", 3.0)}], [], "fake"


def telemetry(seq, t_s, vehicle="auv1", **kw):
    return {"schema": 1, "kind": "telemetry", "vehicle": vehicle, "seq": seq, "t_s": t_s, "wall_time_s": 1e9 + t_s,
            "depth_m": 3.0, "setpoint_m": 3.0, "ballast_cmd": 0, "pwm_cmd": 0, "failsafe": None, **kw}


def run(coro_fn, token=None, source=None):
    """Run coro_fn(client, server, source) against a fresh server."""
    source = source or FakeSource()
    server = srv.ShoreServer(source, token=token, alpha1_kg_s=1e-4)

    async def main():
        client = TestClient(TestServer(server.app))
        await client.start_server()
        try:
            return await coro_fn(client, server, source)
        finally:
            await client.close()
    return asyncio.run(main())


async def recv_until(ws, pred, timeout_s=3.0):
    """Messages until one satisfies pred; returns it.  Every frame is a JSON array of messages:
    those after the one returned are kept for the next call."""
    if not hasattr(ws, "unread_for_test"):
        ws.unread_for_test = []
    buf = ws.unread_for_test

    async def go():
        while True:
            while buf:
                m = buf.pop(0)
                if pred(m):
                    return m
            frame = await ws.receive()
            assert frame.type.name == "TEXT", frame
            buf.extend(json.loads(frame.data))
    return await asyncio.wait_for(go(), timeout_s)


def of_type(t):
    return lambda m: m["type"] == t


# --- auth ----------------------------------------------------------------------------------------
def test_without_a_token_the_page_is_read_only_and_no_command_reaches_the_vehicle():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        hello = await recv_until(ws, of_type("hello"))
        assert hello["operate_possible"] is False and "no operator token" in hello["read_only_reason"]
        await ws.send_json({"type": "auth", "id": 1, "token": TOKEN})
        a = await recv_until(ws, of_type("auth"))
        assert a["ok"] is False and a["reason"].startswith("read-only")
        await ws.send_json({"type": "command", "id": 2, "vehicle": "auv1", "command": "setpoint", "depth_m": 6})
        r = await recv_until(ws, of_type("command_reply"))
        assert r["accepted"] is False and r["sent"] is False and "not authenticated" in r["reason"]
        await ws.close()
        return server.snapshot_counters()
    c = run(go)
    assert c["commands_refused"] == 1 and c.get("commands_sent", 0) == 0


def test_a_wrong_token_is_refused_the_right_one_accepted_and_only_then_commands_go_out():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        hello = await recv_until(ws, of_type("hello"))
        assert hello["operate_possible"] is True and hello["read_only_reason"] is None
        # unauthenticated: refused, the source never called
        await ws.send_json({"type": "command", "id": 1, "vehicle": "auv1", "command": "hold"})
        r = await recv_until(ws, of_type("command_reply"))
        assert not r["accepted"] and not r["sent"]
        for wrong in (TOKEN[:-1], TOKEN + "x", "", 12345, None):
            await ws.send_json({"type": "auth", "id": 2, "token": wrong})
            a = await recv_until(ws, of_type("auth"))
            assert a["ok"] is False and a["reason"] == "wrong token", wrong
            await ws.send_json({"type": "command", "id": 3, "vehicle": "auv1", "command": "setpoint", "depth_m": 6})
            r = await recv_until(ws, of_type("command_reply"))
            assert not r["accepted"] and not r["sent"]
            break                              # a fifth wrong token closes the socket: tested below
        assert source.commands == []
        await ws.send_json({"type": "auth", "id": 4, "token": TOKEN})
        a = await recv_until(ws, of_type("auth"))
        assert a["ok"] is True
        await ws.send_json({"type": "command", "id": 5, "vehicle": "auv1", "command": "setpoint", "depth_m": 6.5})
        r = await recv_until(ws, of_type("command_reply"))
        assert r["accepted"] and r["sent"] and r["setpoint_m"] == 6.5 and r["id"] == 5
        # checked on the server whatever the page does: a wildcard vehicle, NaN, an unknown command
        for bad in ({"vehicle": "*", "command": "hold"}, {"vehicle": "auv1", "command": "setpoint", "depth_m": "NaN"},
                    {"vehicle": "auv1", "command": "dive"}, {"vehicle": "auv1", "command": "setpoint", "depth_m": True}):
            await ws.send_str(json.dumps({"type": "command", "id": 6, **bad}).replace('"NaN"', "NaN"))
            e = await recv_until(ws, of_type("error"))
            assert e["id"] == 6, bad
        await ws.close()
        return source.commands
    assert run(go, token=TOKEN) == [("auv1", "setpoint", '{"depth_m": 6.5}')]


def test_repeated_wrong_tokens_close_the_websocket():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        for k in range(srv.AUTH_FAILURES_MAX):
            await ws.send_json({"type": "auth", "id": k, "token": f"guess-{k}-guess-guess-guess"})
        msg = await asyncio.wait_for(ws.receive(), 3)
        while msg.type.name == "TEXT":
            msg = await asyncio.wait_for(ws.receive(), 3)
        assert msg.type.name in ("CLOSE", "CLOSED", "CLOSING")
        return server.snapshot_counters()
    c = run(go, token=TOKEN)
    assert c["auth_refused"] == srv.AUTH_FAILURES_MAX and c["pages_open"] == 0


def test_token_checks(monkeypatch, tmp_path):
    assert srv.token_matches(TOKEN, TOKEN) and not srv.token_matches(TOKEN, TOKEN.upper())
    assert not srv.token_matches(None, "") and not srv.token_matches(TOKEN, None)
    monkeypatch.setenv(srv.TOKEN_ENV, "short")
    with pytest.raises(OptionError, match=r"\$DEPTH_WATCH_TOKEN: the operator token has 5 characters; at least 16"):
        srv.load_token(None)
    monkeypatch.setenv(srv.TOKEN_ENV, TOKEN)
    assert srv.load_token(None) == TOKEN
    (tmp_path / "tok").write_text(TOKEN + "-file\n")
    assert srv.load_token(str(tmp_path / "tok")) == TOKEN + "-file"
    with pytest.raises(OptionError, match="--token-file .*missing"):
        srv.load_token(str(tmp_path / "missing"))
    monkeypatch.delenv(srv.TOKEN_ENV)
    assert srv.load_token(None) is None
    with pytest.raises(OptionError, match="--http 'localhost'"):
        srv.parse_http("localhost")
    assert srv.parse_http("127.0.0.1:0") == ("127.0.0.1", 0)
    with pytest.raises(OptionError, match="VEHICLE=ENDPOINT"):
        srv.parse_command_endpoints(["auv1:tcp/127.0.0.1:7448"])
    assert srv.parse_command_endpoints(["auv1=tcp/127.0.0.1:7448"]) == {"auv1": "tcp/127.0.0.1:7448"}


def test_a_request_for_another_host_is_refused_on_loopback():
    async def go(client, server, source):
        bad = await client.get("/", headers={"Host": f"rebound.example:{client.port}"})
        good = await client.get("/", headers={"Host": f"localhost:{client.port}"})
        return bad.status, good.status, server.snapshot_counters()
    bad, good, c = run(go)
    assert bad == 421 and good == 200 and c["foreign_host_refused"] == 1


def test_a_cross_origin_websocket_is_refused():
    async def go(client, server, source):
        import aiohttp
        with pytest.raises(aiohttp.WSServerHandshakeError) as e:
            await client.ws_connect("/ws", headers={"Origin": "http://evil.example"})
        assert e.value.status == 403
        ws = await client.ws_connect("/ws", headers={"Origin": f"http://{client.host}:{client.port}"})
        await recv_until(ws, of_type("hello"))
        await ws.close()
        return server.snapshot_counters()
    assert run(go)["cross_origin_refused"] == 1


# --- streams ---------------------------------------------------------------------------------------
def test_a_page_closing_mid_stream_leaves_the_others_served():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        # A second "browser": the WebSocket handshake by hand, a few frames read, then the TCP
        # connection dropped without a closing handshake.
        reader, writer = await asyncio.open_connection(client.host, client.port)
        key = base64.b64encode(os.urandom(16)).decode()
        writer.write((f"GET /ws HTTP/1.1\r\nHost: {client.host}:{client.port}\r\nUpgrade: websocket\r\n"
                      f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        await writer.drain()
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 3)
        assert b" 101 " in head.split(b"\r\n")[0]
        assert await asyncio.wait_for(reader.read(100), 3)          # the hello frame
        for seq in range(1, 401):
            server.ingest("telemetry", "auv/auv1/depth/telemetry", json.dumps(telemetry(seq, seq * 0.1)), 0.0)
            if seq == 200:
                writer.transport.abort()                              # gone mid-stream
            if seq % 50 == 0:
                await asyncio.sleep(0.01)
        last = await recv_until(ws, lambda m: m["type"] == "telemetry" and m["record"]["seq"] == 400)
        assert last["lost"] == 0
        for _ in range(100):
            if server.snapshot_counters()["pages_open"] == 1:
                break
            await asyncio.sleep(0.02)
        await ws.send_json({"type": "ping", "id": 9})
        assert (await recv_until(ws, of_type("pong")))["id"] == 9
        await ws.close()
        return server.snapshot_counters()
    c = run(go)
    assert c["pages_opened"] == 2 and c["pages_closed"] >= 1 and c["telemetry_received"] == 400


def test_a_vehicle_vanishing_is_shown_and_a_restart_is_a_new_run():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        server.ingest("alive", "auv/auv1/alive", None, 0.0)
        server.ingest("alive", "auv/auv2/alive", None, 0.0)
        for seq in (1, 2, 3, 5):
            server.ingest("telemetry", "auv/auv1/depth/telemetry", telemetry(seq, seq * 0.1), 0.0)
        server.ingest("gone", "auv/auv1/alive", None, 0.0)
        gone = await recv_until(ws, lambda m: m["type"] == "alive" and m["vehicle"] == "auv1" and not m["alive"])
        assert gone["alive"] is False
        # a page opened now sees auv1 gone with its history, auv2 alive with none
        ws2 = await client.ws_connect("/ws")
        hello = await recv_until(ws2, of_type("hello"))
        by = {v["vehicle"]: v for v in hello["vehicles"]}
        assert by["auv1"]["alive"] is False and [r["seq"] for r in by["auv1"]["history"]] == [1, 2, 3, 5]
        assert by["auv1"]["lost"] == 1 and by["auv2"]["alive"] is True and by["auv2"]["history"] == []
        # the daemon restarted: alive again, its records numbered from 1: a new run
        server.ingest("alive", "auv/auv1/alive", None, 0.0)
        server.ingest("telemetry", "auv/auv1/depth/telemetry", telemetry(1, 0.0), 0.0)
        t = await recv_until(ws2, of_type("telemetry"))
        assert t["new_run"] is True and t["record"]["seq"] == 1
        await ws.close()
        await ws2.close()
        return server.fleet.vehicles["auv1"]
    v = run(go)
    assert v.alive is True and v.runs == 2 and len(v.history) == 1


def test_records_from_another_thread_reach_the_page():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        th = threading.Thread(target=lambda: [server.offer("telemetry", "auv/auv7/depth/telemetry",
                                                           json.dumps(telemetry(s, s * 0.1, "auv7")).encode())
                                              for s in range(1, 51)])
        th.start()
        last = await recv_until(ws, lambda m: m["type"] == "telemetry" and m["record"]["seq"] == 50)
        th.join()
        # NaN, Infinity and a number beyond a double: shown as no value, never a frame the page cannot parse
        server.offer("telemetry", "auv/auv7/depth/telemetry",
                     b'{"seq": 51, "t_s": 5.1, "depth_m": NaN, "setpoint_m": Infinity, "error_m": 1e999}')
        server.offer("event", "auv/auv7/depth/events", b'{"seq": 1, "t_s": -Infinity, "event": "x", "text": 1e999}')
        odd = await recv_until(ws, lambda m: m["type"] == "telemetry" and m["record"]["seq"] == 51)
        assert odd["record"]["depth_m"] is None and odd["record"]["setpoint_m"] is None and odd["record"]["error_m"] is None
        ev = await recv_until(ws, of_type("event"))
        assert ev["record"]["t_s"] is None and ev["record"]["text"] is None
        server.offer("telemetry", "auv/auv7/depth/telemetry", b"\xff not json")
        server.offer("event", "auv/auv7/depth/events", b"[1, 2]")
        for _ in range(100):
            if server.counters["records_unparsed"] == 2:
                break
            await asyncio.sleep(0.01)
        await ws.close()
        return last, server.snapshot_counters()
    last, c = run(go)
    assert last["vehicle"] == "auv7" and c["telemetry_received"] == 51 and c["records_unparsed"] == 2


def test_bad_messages_are_counted_and_answered_not_raised():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        bad = ["not json", "[1, 2]", '{"no": "type"}', '{"type": 7}', '{"type": "dive"}',
               '{"type": "status", "vehicle": "auv/**"}', "{" * 50]
        for text in bad:
            await ws.send_str(text)
            e = await recv_until(ws, of_type("error"))
            assert e["reason"], text
        await ws.send_bytes(b"\x00\x01")
        assert "binary" in (await recv_until(ws, of_type("error")))["reason"]
        # still served: a status query answered
        await ws.send_json({"type": "status", "id": 3, "vehicle": "auv1"})
        st = await recv_until(ws, of_type("status_reply"))
        assert st["ok"][0]["vehicle"] == "auv1"
        await ws.close()
        return server.snapshot_counters()
    c = run(go)
    assert c["bad_messages"] == 8 and c["status_queries"] == 1


def test_an_oversized_message_closes_only_that_page():
    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        await recv_until(ws, of_type("hello"))
        await ws.send_str(json.dumps({"type": "ping", "pad": "x" * (srv.MAX_MESSAGE_BYTES * 2)}))
        msg = await asyncio.wait_for(ws.receive(), 3)
        while msg.type.name == "TEXT":
            msg = await asyncio.wait_for(ws.receive(), 3)
        assert msg.type.name in ("CLOSE", "CLOSED", "CLOSING")
        ws2 = await client.ws_connect("/ws")
        await recv_until(ws2, of_type("hello"))
        await ws2.close()
        return server.snapshot_counters()
    assert run(go)["pages_opened"] == 2


# --- the page and the replay -----------------------------------------------------------------
def test_the_page_and_the_vendored_chart_library_are_served_from_here():
    async def go(client, server, source):
        page = await (await client.get("/")).text()
        refs = re.findall(r'(?:src|href)="([^"]*)"', page)
        assert "/static/vendor/uplot/uPlot.iife.min.js" in refs
        assert all(r.startswith("/static/") or r == "data:," for r in refs), refs      # nothing from a CDN
        shore_js = await (await client.get("/static/shore.js")).text()
        assert "http://" not in shore_js and "https://" not in shore_js
        js = await client.get("/static/vendor/uplot/uPlot.iife.min.js")
        assert js.status == 200 and "uPlot" in await js.text()
        lic = await (await client.get("/static/vendor/uplot/LICENSE")).text()
        assert "MIT License" in lic
        meta = json.loads(await (await client.get("/static/vendor/uplot/package.json")).text())
        vendored = await (await client.get("/static/vendor/uplot/VENDORED.md")).text()
        assert meta["name"] == "uplot" and meta["license"] == "MIT" and f"| version | {meta['version']} |" in vendored
        assert (await client.get("/static/../server.py")).status in (403, 404)
    run(go)


def test_replay_reads_jsonl_and_csv_recordings_and_names_a_bad_line(tmp_path):
    from bridge.watch import CSV_FIELDS, Recorder
    items = [{"rx_wall_s": 100.0, "key": "auv/auv1/alive", "kind": "alive", "record": {"vehicle": "auv1"}}]
    items += [{"rx_wall_s": 100.0 + s * 0.1, "key": "auv/auv1/depth/telemetry", "kind": "telemetry",
               "encoding": "application/json", "record": telemetry(s, s * 0.1)} for s in range(1, 11)]
    for ext in ("jsonl", "csv"):
        rec = Recorder(str(tmp_path / f"run.{ext}"))
        for i in items:
            rec.write(i)
        rec.close()
    j = load_items(tmp_path / "run.jsonl")
    assert [k for _, k, _, _ in j] == ["alive"] + ["telemetry"] * 10
    c = load_items(tmp_path / "run.csv")
    assert len(c) == 10 and c[3][3]["seq"] == 4 and c[3][3]["t_s"] == pytest.approx(0.4)
    assert c[3][3]["failsafe"] is None and c[3][3]["in_control"] is None and set(c[0][3]) == set(CSV_FIELDS) - {"rx_wall_s"}
    (tmp_path / "bad.jsonl").write_text(json.dumps(items[0]) + "\n{oops\n")
    with pytest.raises(OptionError, match="bad.jsonl: line 2"):
        load_items(tmp_path / "bad.jsonl")
    with pytest.raises(OptionError, match="no record to replay of vehicle auv9"):
        load_items(tmp_path / "run.jsonl", vehicle="auv9")


def test_replay_plays_at_the_chosen_speed_into_the_page(tmp_path):
    lines = [json.dumps({"rx_wall_s": 100.0 + s * 0.5, "key": "auv/auv1/depth/telemetry", "kind": "telemetry",
                         "record": telemetry(s, s * 0.5)}) for s in range(1, 21)]
    (tmp_path / "run.jsonl").write_text("\n".join(lines) + "\n")
    source = ReplaySource(str(tmp_path / "run.jsonl"), 50.0)

    async def go(client, server, source):
        ws = await client.ws_connect("/ws")
        hello = await recv_until(ws, of_type("hello"))
        assert hello["mode"] == "replay" and "replay" in hello["read_only_reason"]
        seqs = []
        end = await recv_until(ws, lambda m: (m["type"] == "telemetry" and seqs.append(m["record"]["seq"]))
                               or m["type"] == "replay_end", timeout_s=5)
        await ws.send_json({"type": "command", "id": 1, "vehicle": "auv1", "command": "hold"})
        r = await recv_until(ws, of_type("command_reply"))
        await ws.close()
        return seqs, end, r
    seqs, end, r = run(go, token=TOKEN, source=source)
    assert seqs == list(range(1, 21)) and end["played"] == 20
    assert not r["accepted"] and not r["sent"]
