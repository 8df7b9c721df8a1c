"""depth-watch serve in a real headless browser: two simulated vehicles, two daemons, one page.

Debian's chromium driven by selenium through Debian's chromedriver (given by
path, so Selenium Manager never downloads a browser or driver).  On
127.0.0.1 with free ports: ``depth-watch serve`` is the Zenoh router the
daemons connect to; each daemon takes shore commands on its own endpoint
(usrpwd + ACL, config/zenoh-vehicle-commands.json5 renamed for it), and the
server sends the page's commands there as the user ``shore``.  The page
shows both vehicles, its charts advance, auv2's depth dropout shows as a
failsafe, an unauthenticated page's command is refused by the server, and
after the operator token an accepted setpoint reaches auv1's daemon.  A
screenshot is written (and copied to $SHORE_WEB_SCREENSHOT if set).
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest

from sim import harness

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or ("/usr/bin/chromedriver" if os.path.exists("/usr/bin/chromedriver")
                                                else None)
SHORE_PW = "shore-web-test-only-pw"
TOKEN = "page-operator-token-test-only-0123"
DROPOUT_START_S = 20.0          # auv2's depth dropout, simulated seconds from its start


def _skip_reason() -> str | None:
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    if not CHROMIUM or not CHROMEDRIVER:
        return ("no chromium/chromedriver on this machine: apt-get install -y chromium chromium-driver "
                "(.ci/run does) to run the browser test")
    return None


def open_browser(tmp: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    o = webdriver.ChromeOptions()
    o.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1000",
              "--no-first-run", "--disable-extensions", "--disable-background-networking", "--disable-sync",
              f"--user-data-dir={tmp / 'chromium-profile'}"):
        o.add_argument(a)
    return webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp / "chromedriver.log")), options=o)


@pytest.fixture
def browser(tmp_path):
    why = _skip_reason()
    if why:
        pytest.skip(why)
    d = open_browser(tmp_path)
    yield d
    d.quit()


def vehicle_acl(tmp: Path, vehicle: str, listen_port: int, router_port: int) -> str:
    """The shipped command config for one vehicle: its own listen port, the test's router, its name."""
    text = (CONFIG / "zenoh-vehicle-commands.json5").read_text()
    text = text.replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{listen_port}")
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{router_port}").replace("auv/auv1/", f"auv/{vehicle}/")
    name = f"zenoh-{vehicle}.json5"
    (tmp / name).write_text(text)
    return name


def daemon_config(tmp: Path, vehicle: str, udp_port: int, json5: str) -> Path:
    return harness.write_config(
        tmp / f"{vehicle}.toml", base=CONFIG / "bridge-zenoh.toml",
        mavlink={"endpoint": f"udpout:127.0.0.1:{udp_port}"}, log={"summary_period_s": 5.0},
        setpoint={"source": "zenoh", "depth_m": 3.0, "min_m": 0.0, "max_m": 8.0}, failsafe={"max_depth_m": 20.0},
        zenoh={"enabled": True, "vehicle": vehicle, "config_file": json5, "commands": True,
               "mode": None, "connect": None, "listen": None})


def js(d, script, *args):
    return d.execute_script(script, *args)


def card(d, name):
    return js(d, "const e = document.getElementById('veh-' + arguments[0]);"
                 "return e ? Object.assign({}, e.dataset, {events: e.querySelector('.events').innerText,"
                 "reply: e.querySelector('.cmd-reply').innerText,"
                 "accepted: e.querySelector('.cmd-reply').dataset.accepted || '',"
                 "setDisabled: e.querySelector('.cmd-setpoint').disabled,"
                 "status: e.querySelector('.status pre').innerText}) : null", name)


def test_the_page_shows_both_vehicles_a_failsafe_and_takes_only_authenticated_commands(procs, tmp_path, browser):
    d = browser
    pr, http = harness.free_tcp_port(), harness.free_tcp_port()
    (tmp_path / "zenoh-users.txt").write_text(f"shore:{SHORE_PW}\n")
    (tmp_path / "zenoh-users.txt").chmod(0o600)
    (tmp_path / "shore.pw").write_text(SHORE_PW + "\n")
    (tmp_path / "token").write_text(TOKEN + "\n")
    ports = {v: (harness.free_udp_port(), harness.free_tcp_port()) for v in ("auv1", "auv2")}
    serve = procs.start(["-m", "bridge.watch", "serve", "--listen", f"tcp/127.0.0.1:{pr}",
                         "--http", f"127.0.0.1:{http}", "--token-file", str(tmp_path / "token"),
                         "--command-user", "shore", "--command-password-file", str(tmp_path / "shore.pw"),
                         *[a for v, (_, pv) in ports.items()
                           for a in ("--command-endpoint", f"{v}=tcp/127.0.0.1:{pv}")]], "serve")
    assert harness.wait_for(lambda: f"http://127.0.0.1:{http}/" in procs.log("serve"), 15), procs.log("serve")
    assert "operate with the token" in procs.log("serve")
    for v, (uport, pv) in ports.items():
        cfg = daemon_config(tmp_path, v, uport, vehicle_acl(tmp_path, v, pv, pr))
        procs.bridge(cfg, name=f"bridge-{v}")
        procs.wait_running(f"bridge-{v}")
        fault = ["--fault", f"depth-dropout:{DROPOUT_START_S:g}:300"] if v == "auv2" else []
        procs.vehicle(uport, "--initial-depth", "3", *fault, name=f"vehicle-{v}")

    d.get(f"http://127.0.0.1:{http}/")
    # Both vehicles, alive, their charts advancing; auv2 not yet in failsafe.
    assert harness.wait_for(lambda: all((card(d, v) or {}).get("state") == "alive" and
                                     int((card(d, v) or {}).get("points", 0)) > 10 for v in ports), 30), \
        (card(d, "auv1"), card(d, "auv2"), procs.log("serve"))
    # Armed and in control (the daemon holds a failsafe until the vehicle is armed): no failsafe on either.
    assert harness.wait_for(lambda: all(card(d, v)["failsafe"] == "" for v in ports), 15), \
        (card(d, "auv1"), card(d, "auv2"))
    first = {v: card(d, v) for v in ports}
    assert harness.wait_for(lambda: all(float(card(d, v)["lastT"]) > float(first[v]["lastT"]) + 1.0 and
                                     int(card(d, v)["points"]) > int(first[v]["points"]) for v in ports), 10)
    assert js(d, "return window.shore.stats.frames") > 10

    # Unauthenticated: the buttons are disabled, nothing is sent; a command forced onto the socket is
    # refused by the server; a wrong token is refused.
    assert card(d, "auv1")["setDisabled"] is True
    js(d, "document.querySelector('#veh-auv1 .sp-input').value = '5';"
          "document.querySelector('#veh-auv1 .cmd-setpoint').click();")
    js(d, "window.shore.send({type: 'command', id: 900, vehicle: 'auv1', command: 'setpoint', depth_m: 5})")
    assert harness.wait_for(lambda: js(d, "return window.shore.stats.replies.length") >= 1, 5)
    forced = js(d, "return window.shore.stats.replies[0]")
    assert forced["id"] == 900 and forced["accepted"] is False and forced["sent"] is False
    assert "not authenticated" in forced["reason"]
    token_box = d.find_element("id", "token")
    token_box.send_keys("not-the-operator-token")
    d.find_element("id", "operate").click()
    assert harness.wait_for(lambda: "wrong token" in d.find_element("id", "auth-state").text, 5)
    assert js(d, "return window.shore.isAuthed()") is False

    # The operator's token: commands enabled; a setpoint from the page reaches auv1's daemon.
    d.find_element("id", "token").send_keys(TOKEN)
    d.find_element("id", "operate").click()
    assert harness.wait_for(lambda: js(d, "return window.shore.isAuthed()") is True, 5)
    assert harness.wait_for(lambda: card(d, "auv1")["setDisabled"] is False, 3)
    box = d.find_element("css selector", "#veh-auv1 .sp-input")
    box.clear()
    box.send_keys("6.5")
    d.find_element("css selector", "#veh-auv1 .cmd-setpoint").click()
    assert harness.wait_for(lambda: card(d, "auv1")["accepted"] != "", 15), card(d, "auv1")
    c1 = card(d, "auv1")
    assert c1["accepted"] == "true" and "setpoint in force 6.50 m" in c1["reply"], (c1, procs.log("serve"))
    assert harness.wait_for(lambda: card(d, "auv1")["setpoint"] == "6.5", 5), card(d, "auv1")
    assert "setpoint from zenoh: 6.50 m" in procs.log("bridge-auv1")
    assert card(d, "auv2")["setpoint"] == "3"

    # auv2's depth dropout: the failsafe appears on the page, with its event.
    assert harness.wait_for(lambda: card(d, "auv2")["failsafe"] != "", DROPOUT_START_S + 20), card(d, "auv2")
    assert harness.wait_for(lambda: "failsafe_entered: FAILSAFE depth_stale" in card(d, "auv2")["events"], 5), \
        card(d, "auv2")
    assert card(d, "auv1")["failsafe"] == ""

    # The status button: the daemon's own counters show the one command that reached it.
    d.find_element("css selector", "#veh-auv1 .status-btn").click()
    assert harness.wait_for(lambda: '"counters"' in card(d, "auv1")["status"], 10), card(d, "auv1")
    st = json.loads(card(d, "auv1")["status"])[0]
    z = st["counters"]["transports"]["zenoh"]
    assert z["commands_received"] == 1 and z["commands_applied"] == 1, z
    d.execute_script("document.querySelector('#veh-auv1 .status').open = false")
    d.set_window_size(1400, 1250)                 # both vehicles whole in the screenshot
    assert harness.wait_for(lambda: int(card(d, "auv2")["points"]) > int(first["auv2"]["points"]) + 20, 5)

    shot = tmp_path / "shore-web.png"
    d.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    if os.environ.get("SHORE_WEB_SCREENSHOT"):
        shutil.copy(shot, os.environ["SHORE_WEB_SCREENSHOT"])

    # auv1's daemon stops: the page shows it gone, auv2 still alive.
    harness.stop(next(p for p in procs.procs if p.name == "bridge-auv1"))
    assert harness.wait_for(lambda: card(d, "auv1")["state"] == "gone", 10), card(d, "auv1")
    assert card(d, "auv2")["state"] == "alive"
    counters = json.loads(js(d, "return fetch('/counters').then(r => r.text())"))
    assert counters["commands_sent"] == 1 and counters["commands_refused"] == 1 and counters["auth_refused"] == 1
    assert counters["auth_ok"] == 1 and counters["vehicles"] == 2
    assert not re.search(r"Traceback|ERROR", procs.log("serve")), procs.log("serve")
    errors = [e for e in d.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors


def test_a_recording_replays_into_the_page_at_the_chosen_speed(procs, tmp_path, browser):
    """A recording in depth-watch --record's format, 30 s of one vehicle, played at 20x: the page
    charts every record and says when the replay has ended; it offers no command."""
    import math

    from bridge.watch import Recorder
    rec = Recorder(str(tmp_path / "run.jsonl"))
    rec.write({"rx_wall_s": 1000.0, "key": "auv/auv9/alive", "kind": "alive", "record": {"vehicle": "auv9"}})
    for seq in range(1, 301):
        t = seq * 0.1
        rec.write({"rx_wall_s": 1000.0 + t, "key": "auv/auv9/depth/telemetry", "kind": "telemetry",
                   "record": {"schema": 1, "kind": "telemetry", "vehicle": "auv9", "seq": seq, "t_s": t,
                              "wall_time_s": 1000.0 + t, "depth_m": 4.0 + math.sin(t / 5.0), "setpoint_m": 4.0,
                              "ballast_cmd": 1 if seq < 150 else -1, "pwm_cmd": 10, "failsafe": None,
                              "in_control": True}})
    rec.close()
    http = harness.free_tcp_port()
    procs.start(["-m", "bridge.watch", "serve", "--replay", str(tmp_path / "run.jsonl"), "--speed", "20",
                 "--http", f"127.0.0.1:{http}"], "serve")
    assert harness.wait_for(lambda: "read-only" in procs.log("serve"), 15), procs.log("serve")
    d = browser
    d.get(f"http://127.0.0.1:{http}/")
    assert harness.wait_for(lambda: "(ended)" in d.find_element("id", "source").text, 15), procs.log("serve")
    c = card(d, "auv9")
    assert c["points"] == "300" and float(c["lastT"]) == pytest.approx(30.0) and c["setDisabled"] is True
    assert d.find_element("id", "operate").get_attribute("disabled") is not None
    assert "replay" in d.find_element("id", "auth-state").text
    # 300 records at 20x: about 1.5 s of replay; the page got them one by one, not as one snapshot
    assert js(d, "return window.shore.stats.telemetry") == 300
