"""A full disk never reaches the control loop (issue 20, item 6).

Two kinds of full disk:

- injected, in-process: the log writers' files replaced by ones that take
  only ``room`` bytes and then raise ENOSPC (a partial write first, as a
  real disk does), or whose open raises ENOSPC;
- real: a small tmpfs (mounted here, as root; skipped where mounting is not
  allowed), filled by a file that is removed to free the space, in process
  and under the real daemon flying the simulated vehicle.

What must hold: the error is reported once and its end once, the counters
count every record, frame and row lost (written + lost = given), both the
.jsonl and the .tlog resume when space returns, rotation leaves no empty
file, every file holds whole lines (whole frames) only, no file is
overwritten.
"""
from __future__ import annotations

import builtins
import errno
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge import flightlog as flightlog_mod, logfile, trace as trace_mod
from bridge.common.mavlink_codec import mavlink
from bridge.flightlog import FlightLog
from bridge.logfile import FAILED, RESUMED, LogStream
from bridge.trace import TraceWriter
from bridge.transports import TickRecord
from sim import harness
from tests.support.daemon import bridge_cfg

WAIT_S = 10.0          # the longest any one condition is waited for
SUMMARY = re.compile(r"t=\d+ s ticks \d+")      # the daemon's summary line


# -- what the loop would give the writers ----------------------------------------------
def record(i: int) -> TickRecord:
    return TickRecord(i * 0.1, 4.0, 3.0 + i * 1e-3, None, 0, 10 * (i % 7), None, 0.05, 0.0)


_mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)


def frame(i: int) -> bytes:
    """A real MAVLink 2 frame, unique per i (custom_mode = i)."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, i, mavlink.MAV_STATE_ACTIVE, 3).pack(_mav)


def frames_of(path: Path) -> list[bytes]:
    """The tlog's frames, parsed strictly: each an 8-byte stamp and one whole MAVLink 2 frame,
    and nothing left over (a cut frame fails here)."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        assert len(data) - i >= 8 + 12, f"{path.name}: a cut frame at {i}"
        j = i + 8
        assert data[j] == 0xFD, f"{path.name}: no frame start at {j}"
        n = 10 + data[j + 1] + 2 + (13 if data[j + 2] & 0x01 else 0)
        assert j + n <= len(data), f"{path.name}: a cut frame at {i}"
        out.append(data[j:j + n])
        i = j + n
    return out


def _file_order(p: Path) -> tuple[str, int]:
    """A run's files in the order written: <stem>.jsonl, <stem>.1.jsonl, <stem>.2.jsonl, ..."""
    parts = p.name.split(".")
    return parts[0], int(parts[1]) if len(parts) == 3 else 0


def lines_of(path: Path) -> list[str]:
    """The file's lines, each whole (the file ends with a newline)."""
    text = path.read_text()
    assert text.endswith("\n"), f"{path.name} ends in a cut line"
    return text.splitlines()


def check_flight_files(logdir: Path, max_bytes: int) -> tuple[list[dict], list[bytes]]:
    """Every file non-empty, within its size, of whole lines or frames: their records and frames."""
    jsonl = sorted(logdir.glob("flight-*.jsonl"), key=_file_order)
    tlog = sorted(logdir.glob("flight-*.tlog"), key=_file_order)
    assert jsonl and tlog
    recs, frames = [], []
    for p in jsonl + tlog:
        size = p.stat().st_size
        assert size > 0, f"{p.name} is empty"
        assert size <= max_bytes, f"{p.name}: {size} bytes, over {max_bytes}"
    for p in jsonl:
        recs += [json.loads(x) for x in lines_of(p)]     # a cut line does not parse
    for p in tlog:
        frames += frames_of(p)
    return recs, frames


# -- an injected full disk -------------------------------------------------------------
class Disk:
    """A disk with ``room`` bytes free (None: unlimited).  A write takes what fits and returns
    that count (a partial write), the next raises ENOSPC; a truncate gives its bytes back."""

    def __init__(self):
        self.room: int | None = None
        self.fail_open = False
        self.fail_truncate = False
        self.opens = 0

    def open(self, path, mode="r", buffering=-1, **kw):
        if self.fail_open:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        self.opens += 1
        return DiskFile(builtins.open(path, mode, buffering, **kw), self)


class DiskFile:
    def __init__(self, f, disk: Disk):
        self.f, self.disk = f, disk

    def write(self, b) -> int:
        d = self.disk
        if d.room is None:
            return self.f.write(b)
        if d.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        k = min(len(b), d.room)
        k = self.f.write(bytes(b[:k]))
        d.room -= k
        return k

    def truncate(self, size):
        if self.disk.fail_truncate:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        before = os.fstat(self.f.fileno()).st_size
        r = self.f.truncate(size)
        if self.disk.room is not None:
            self.disk.room += max(0, before - size)
        return r

    def __getattr__(self, name):
        return getattr(self.f, name)


@pytest.fixture
def disk(monkeypatch):
    d = Disk()
    for mod in (logfile, flightlog_mod, trace_mod):
        monkeypatch.setattr(mod, "open", d.open, raising=False)    # the modules' own open()
    return d


class Feeder:
    """Plays the loop: queues records and frames, waits for the writer to have dealt with them
    (written or counted lost), takes the reports on its own thread (as service() does)."""

    def __init__(self, fl: FlightLog):
        self.fl, self.n, self.reports = fl, 0, []
        fl.on_report = lambda kind, text, sev: self.reports.append((kind, text, sev))

    def feed(self, k: int) -> None:
        for _ in range(k):
            self.fl.on_tick(record(self.n))
            self.fl.frame(frame(self.n), 1.7e9 + self.n)
            self.n += 1
        j, t = self.fl._jsonl, self.fl._tlog
        assert harness.wait_for(lambda: j.written + j.lost == self.n and t.written + t.lost == self.n, WAIT_S), \
            self.fl.counters()
        self.fl.service(0.0)

    def until(self, pred, batch: int = 5) -> None:
        """Feed small batches until pred() (a report, typically)."""
        end = time.monotonic() + WAIT_S
        while not pred():
            assert time.monotonic() < end, (self.reports, self.fl.counters())
            self.feed(batch)

    def kinds(self) -> list[str]:
        return [k for k, _, _ in self.reports]


def check_accounting(fl: FlightLog, n: int, recs: list[dict], frames: list[bytes]) -> None:
    c = fl.counters()
    assert c["records"] + c["lost_records"] == n and c["frames"] + c["lost_frames"] == n, c
    assert c["lost"] == c["lost_records"] + c["lost_frames"]
    assert len(recs) == c["records"] and len(frames) == c["frames"], c        # on disk: what it says
    ticks = [r["t_s"] for r in recs if r["type"] == "tick"]
    assert len(set(ticks)) == len(ticks)
    assert len(set(frames)) == len(frames) and set(frames) <= {frame(i) for i in range(n)}


def test_injected_full_disk_flight_log_reports_once_counts_resumes_and_keeps_whole_lines(tmp_path, disk):
    max_bytes = 4000                                         # a rotation every few flushes
    fl = FlightLog(tmp_path, max_bytes=max_bytes, flush_s=0.02, fsync_s=0.05)
    fl.report.resume_s = 0.2
    f = Feeder(fl)
    fl.start()
    try:
        f.feed(40)
        assert f.reports == [] and fl.lost == 0
        disk.room = 700            # room for a part of the next write only: cut back each time
        f.until(lambda: FAILED in f.kinds())
        for _ in range(10):
            f.feed(8)              # the disk stays full: dropped and counted, not reported again
        assert fl.lost > 0 and f.kinds() == [FAILED]
        disk.room = None           # space again
        f.until(lambda: RESUMED in f.kinds())
        f.feed(40)
        last = f.n - 1
    finally:
        fl.close()
    fl.service(0.0)
    assert f.kinds() == [FAILED, RESUMED], f.reports
    kind, text, sev = f.reports[0]
    assert text == "flight log write failed: No space left on device" and sev == "warning"
    c = fl.counters()
    assert c["lost_records"] > 0 and c["lost_frames"] > 0 and c["write_failures"] == 1
    # All the loss was in the outage, and the recovery said how much, per stream.
    assert f.reports[1][1] == f"flight log resumed: lost {c['lost_records']} records, {c['lost_frames']} frames"
    recs, frames = check_flight_files(tmp_path, max_bytes)
    check_accounting(fl, f.n, recs, frames)
    # Both streams resumed: the last record and the last frame are on disk.
    assert recs[-1]["t_s"] == record(last).t_s and frames[-1] == frame(last)
    assert c["files"] == [p.name for p in sorted(tmp_path.glob("flight-*.jsonl"), key=_file_order)] + \
        [p.name for p in sorted(tmp_path.glob("flight-*.tlog"), key=_file_order)]


def test_injected_open_failure_at_start_then_both_files_appear(tmp_path, disk):
    """The log's first file cannot even be created: the same single report, and nothing on disk
    until it can (no empty files meanwhile)."""
    disk.fail_open = True
    fl = FlightLog(tmp_path, max_bytes=100_000, flush_s=0.02)
    fl.report.resume_s = 0.2
    f = Feeder(fl)
    fl.start()
    try:
        f.until(lambda: FAILED in f.kinds())
        f.feed(20)
        assert list(tmp_path.iterdir()) == []
        disk.fail_open = False
        f.until(lambda: RESUMED in f.kinds())
    finally:
        fl.close()
    assert f.kinds() == [FAILED, RESUMED]
    recs, frames = check_flight_files(tmp_path, 100_000)
    check_accounting(fl, f.n, recs, frames)
    assert fl.counters()["lost_records"] > 0 and fl.counters()["lost_frames"] > 0


def test_a_disk_full_from_start_to_end_leaves_no_empty_file(tmp_path, disk):
    """The .jsonl that claims the run's name is created before its first write: on a disk that
    takes nothing from the start to the close, it was left behind empty."""
    disk.room = 0
    fl = FlightLog(tmp_path, max_bytes=100_000, flush_s=0.02)
    f = Feeder(fl)
    fl.start()
    try:
        f.until(lambda: FAILED in f.kinds())
        f.feed(10)
    finally:
        fl.close()
    c = fl.counters()
    assert c["records"] == 0 and c["lost_records"] == f.n and c["lost_frames"] == f.n, c
    assert list(tmp_path.iterdir()) == [] and c["files"] == []


def test_a_frame_backlog_does_not_starve_the_records(tmp_path, disk):
    """Through an outage neither stream keeps a backlog, so freed space is shared: a few kB
    freed after many frames were queued still lets records through at the next flush."""
    fl = FlightLog(tmp_path, max_bytes=1_000_000, flush_s=0.02)
    fl.report.resume_s = 0.2
    f = Feeder(fl)
    fl.start()
    try:
        f.feed(5)
        disk.room = 0
        for i in range(3000):                        # frames alone, as MAVLink traffic goes on
            fl.frame(frame(10_000 + i))
        assert harness.wait_for(lambda: fl._tlog.written + fl._tlog.lost == 3005, WAIT_S)
        disk.room = 3000                             # a little space back
        for i in range(3):
            fl.on_tick(record(5 + i))
            fl.frame(frame(5 + i))
        assert harness.wait_for(lambda: fl._jsonl.written + fl._jsonl.lost == 8 and
                             fl._tlog.written + fl._tlog.lost == 3008, WAIT_S)
        c = fl.counters()
        assert c["records"] == 8 and c["lost_records"] == 0, c              # the records went through
        assert c["frames"] == 8 and c["lost_frames"] == 3000, c             # and so did the new frames
    finally:
        disk.room = None
        fl.close()


def test_rotation_opens_a_file_only_for_a_record_and_removes_one_left_empty(tmp_path, disk):
    s = LogStream("jsonl", lambda i: logfile.open_exclusive(tmp_path, "flight-x", ".jsonl", i), max_bytes=100)
    line = "x" * 59 + "\n"
    s.write([line])
    assert [p.name for p in tmp_path.iterdir()] == ["flight-x.jsonl"]     # opened for its first record
    disk.room = 10
    s.write([line])                 # does not fit in the file: a new one, whose first write fails
    assert s.error == "No space left on device" and s.lost == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight-x.jsonl"]   # not left empty
    disk.room = None
    s.write([line, line])
    s.close()
    assert (tmp_path / "flight-x.jsonl").read_text() == line
    # The file the failed write removed is made again for the next record; one line more rotates.
    assert (tmp_path / "flight-x.1.jsonl").read_text() == line
    assert (tmp_path / "flight-x.2.jsonl").read_text() == line
    assert s.written == 3 and s.lost == 1


def test_a_file_that_cannot_be_cut_back_is_left_for_a_new_one(tmp_path, disk):
    """After a partial write, the file must go on at a line boundary: cut back, or, if the cut
    itself fails, the next lines go into a new file (the part stays at the old one's end)."""
    s = LogStream("jsonl", lambda i: logfile.open_exclusive(tmp_path, "flight-y", ".jsonl", i), max_bytes=10_000)
    line = '{"a":1}\n'
    s.write([line] * 3)
    disk.room, disk.fail_truncate = 5, True
    s.write([line] * 2)
    assert s.lost == 2
    disk.room, disk.fail_truncate = None, False
    s.write([line] * 4)
    s.close()
    first = (tmp_path / "flight-y.jsonl").read_text()
    assert first.startswith(line * 3) and first[len(line) * 3:] == line[:5]        # the cut part, at its end
    assert (tmp_path / "flight-y.1.jsonl").read_text() == line * 4
    assert s.written == 7


def test_flight_log_files_never_replace_a_file(tmp_path):
    """Exclusive creation: a name taken (another daemon started in the same second, a clock
    stepped back) moves the whole run to <stem>-1, -2; no file is overwritten."""
    a, b = FlightLog(tmp_path, flush_s=0.02), FlightLog(tmp_path, flush_s=0.02)
    b.stem = a.stem                                   # the same second, for sure
    taken = tmp_path / f"{a.stem}.jsonl"
    taken.write_text("an earlier run\n")
    for fl, who in ((a, "a"), (b, "b")):
        fl.start()
        fl.on_event("start", who)
        fl.frame(frame(ord(who)))
    for fl in (a, b):
        assert harness.wait_for(lambda: fl.counters()["records"] == 1 and fl.counters()["frames"] == 1, WAIT_S)
        fl.close()
    assert taken.read_text() == "an earlier run\n"
    assert {a.stem, b.stem} == {f"{taken.stem}-1", f"{taken.stem}-2"}
    for fl, who in ((a, "a"), (b, "b")):
        assert fl.counters()["files"] == [f"{fl.stem}.jsonl", f"{fl.stem}.tlog"]
        assert json.loads((tmp_path / f"{fl.stem}.jsonl").read_text())["text"] == who
        assert frames_of(tmp_path / f"{fl.stem}.tlog") == [frame(ord(who))]


def test_injected_full_disk_trace_never_raises_and_keeps_whole_rows(tmp_path, disk):
    header = "t_s,a,b\n"
    path = tmp_path / "trace.csv"
    tw = TraceWriter(path, header, flush_s=0.02)
    tw.report.resume_s = 0.2
    reports = []
    tw.on_report = lambda *r: reports.append(r)
    tw.start()
    n = 0

    def rows(k):
        nonlocal n
        for _ in range(k):
            tw.write(f"{n * 0.1!r},{n},{-n}\n")       # the loop's call: never raises
            n += 1
        assert harness.wait_for(lambda: tw.stream.written + tw.stream.lost == n, WAIT_S)
        tw.service(0.0)

    def until(pred):
        end = time.monotonic() + WAIT_S
        while not pred():
            assert time.monotonic() < end, reports
            rows(5)
    try:
        rows(30)
        disk.room = 40
        until(lambda: reports)
        rows(50)
        disk.room = None
        until(lambda: len(reports) == 2)
        rows(30)
    finally:
        tw.close()
    tw.service(0.0)
    assert [r[0] for r in reports] == [FAILED, RESUMED]
    assert reports[0][1] == "trace write failed: No space left on device"
    c = tw.counters()
    assert reports[1][1] == f"trace resumed: lost {c['lost']} rows"
    assert c["rows"] + c["lost"] == n and c["lost"] > 0 and c["write_failures"] == 1
    lines = lines_of(path)
    assert lines[0] + "\n" == header and not any(x.startswith("t_s") for x in lines[1:])
    assert len(lines) - 1 == c["rows"]
    for x in lines[1:]:
        t, i, j = x.split(",")
        assert float(t) == int(i) * 0.1 and int(j) == -int(i)     # each row whole
    assert lines[-1].split(",")[1] == str(n - 1)                   # resumed up to the last row


def test_trace_header_waits_for_the_disk(tmp_path, disk):
    """A trace started on a full disk: the header is the first line once the disk takes it."""
    disk.room = 0
    tw = TraceWriter(tmp_path / "t.csv", "h1,h2\n", flush_s=0.02)
    tw.report.resume_s = 0.05
    tw.start()
    tw.write("1,2\n")
    assert harness.wait_for(lambda: tw.stream.lost == 1, WAIT_S)
    disk.room = None
    tw.write("3,4\n")
    assert harness.wait_for(lambda: tw.stream.written == 1, WAIT_S)
    tw.close()
    assert (tmp_path / "t.csv").read_text() == "h1,h2\n3,4\n"


# -- a real full disk ------------------------------------------------------------------------
@pytest.fixture
def tmpfs(tmp_path, procs):
    """mount(size): a small tmpfs of our own, unmounted afterwards whatever happens, once the
    processes that may write there are stopped."""
    mounted = []

    def mount(size: str = "256k") -> Path:
        mnt = tmp_path / f"tmpfs{len(mounted)}"
        mnt.mkdir()
        if os.geteuid() != 0:
            pytest.skip("mounting a tmpfs needs root")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                           capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
        mounted.append(mnt)
        return mnt
    try:
        yield mount
    finally:
        procs.stop_all()              # a daemon still writing there would keep the mount busy
        for mnt in mounted:
            r = subprocess.run(["umount", str(mnt)], capture_output=True, timeout=20)
            if r.returncode != 0:
                subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=20)


def fill(directory: Path) -> Path:
    """Take all the room left on the file system, with one file; returns it (unlink to free)."""
    p = directory / "filler"
    with open(p, "wb", buffering=0) as f:
        block = b"\0" * 4096
        while True:
            try:
                if not f.write(block):
                    break
            except OSError as e:
                assert e.errno == errno.ENOSPC
                break
    return p


def test_real_full_disk_flight_log_in_process(tmpfs):
    mnt = tmpfs("256k")
    logdir = mnt / "flight"
    max_bytes = 20_000
    fl = FlightLog(logdir, max_bytes=max_bytes, flush_s=0.02)
    fl.report.resume_s = 0.2
    f = Feeder(fl)
    fl.start()
    filler = None
    try:
        f.feed(30)
        filler = fill(mnt)
        f.until(lambda: FAILED in f.kinds(), batch=20)
        for _ in range(5):
            f.feed(20)
        filler.unlink()
        filler = None
        f.until(lambda: RESUMED in f.kinds())
        f.feed(30)
        last = f.n - 1
    finally:
        if filler is not None:
            filler.unlink()
        fl.close()
    assert f.kinds() == [FAILED, RESUMED], f.reports
    c = fl.counters()
    assert c["lost_records"] > 0 and c["write_failures"] == 1
    recs, frames = check_flight_files(logdir, max_bytes)
    check_accounting(fl, f.n, recs, frames)
    assert recs[-1]["t_s"] == record(last).t_s and frames[-1] == frame(last)


@pytest.mark.integration
def test_daemon_flies_on_through_a_full_disk_and_reports_it_once(procs, tmp_path, tmpfs, mav_client):
    """The real daemon with --trace and the flight log on a tmpfs that fills: it keeps flying,
    says so once on each log (event and STATUSTEXT) and once again when the room is back, and the
    files hold whole lines, counted."""
    from tests.support.mavlink import recv_until
    port, gport = harness.free_udp_port(), harness.free_udp_port()
    mnt = tmpfs("1m")                 # room for the run before and after the outage
    logdir, trace = mnt / "flight", mnt / "bridge.csv"
    max_bytes = 20_000
    cfg = bridge_cfg(tmp_path, port, setpoint={"source": "fixed", "depth_m": 4.0},
                     mavlink={"gcs_endpoint": f"udpin:127.0.0.1:{gport}"},
                     log={"max_bytes": max_bytes, "flush_s": 0.1, "summary_period_s": 2.0})
    procs.vehicle(port, "--initial-depth", "3", "--speedup", "2")
    b = procs.bridge(cfg, "--speedup", "2", "--trace", str(trace), "--log-dir", str(logdir),
                     "--stats", str(tmp_path / "stats.json"))
    gcs = mav_client(f"udpout:127.0.0.1:{gport}")
    texts: list[str] = []

    def wait(pred, timeout_s=WAIT_S + 10):
        """As a GCS does meanwhile: heartbeats (so the daemon sends to us), STATUSTEXTs kept."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            assert b.poll() is None, procs.log("bridge")[-3000:]
            if pred():
                return True
            gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = recv_until(gcs, lambda m: m.get_type() == "STATUSTEXT", 0.1)
            if m is not None:
                texts.append(m.text)
        return pred()

    def log():
        return procs.log("bridge")

    filler = None
    try:
        assert wait(lambda: "in control at" in log(), 40), log()
        assert wait(lambda: list(logdir.glob("*.tlog")) and trace.stat().st_size > 2000), log()
        filler = fill(mnt)
        assert wait(lambda: "flight log write failed" in log() and "trace write failed" in log()), log()
        summaries = len(SUMMARY.findall(log()))
        assert wait(lambda: len(SUMMARY.findall(log())) >= summaries + 2), log()      # still flying
        filler.unlink()
        filler = None
        assert wait(lambda: "flight log resumed" in log() and "trace resumed" in log()), log()
        size = sum(p.stat().st_size for p in logdir.glob("*.tlog"))
        assert wait(lambda: sum(p.stat().st_size for p in logdir.glob("*.tlog")) > size + 2000), log()
        assert wait(lambda: sum("trace resumed" in t for t in texts) and
                    sum("flight log resumed" in t for t in texts)), texts
    finally:
        if filler is not None:
            filler.unlink()
    assert harness.stop(b) == 0, log()[-3000:]
    text = log()
    assert "Traceback" not in text, text[-3000:]
    for what in ("flight log", "trace"):
        assert text.count(f"{what} write failed") == 1 and text.count(f"{what} resumed") == 1, text[-3000:]
        assert sum(t.startswith(f"{what} write failed: No space left on device") for t in texts) == 1, texts
        assert sum(t.startswith(f"{what} resumed: lost") for t in texts) == 1, texts
    stats = json.loads((tmp_path / "stats.json").read_text())
    fc, tc = stats["transports"]["flightlog"], stats["transports"]["trace"]
    assert fc["lost_records"] > 0 and fc["lost_frames"] > 0 and fc["write_failures"] == 1, fc
    assert fc["lost"] == fc["lost_records"] + fc["lost_frames"]
    assert tc["lost"] > 0 and tc["write_failures"] == 1, tc
    # The files: whole lines and frames, no empty file, and what is on disk is what was counted.
    recs, frames = check_flight_files(logdir, max_bytes)
    assert len(recs) == fc["records"] and len(frames) == fc["frames"]
    ticks = sum(r["type"] == "tick" for r in recs)
    assert ticks + fc["lost_records"] >= stats["ticks"] > ticks
    rows = lines_of(trace)
    assert rows[0].startswith("t_s,") and all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)
    assert len(rows) - 1 == tc["rows"] and tc["rows"] + tc["lost"] == stats["ticks"]
    # Both flight log streams resumed: ticks and frames after the recovery's event.
    kinds = [r.get("kind") for r in recs]
    assert kinds.count(RESUMED) == 2, kinds                        # the flight log's and the trace's
    at = next(i for i, r in enumerate(recs) if r.get("kind") == RESUMED)
    assert any(r["type"] == "tick" for r in recs[at:])
    resumed_unix = recs[at]["unix_time_s"]
    stamps = [int.from_bytes(x, "big") / 1e6 for x in _stamps(logdir)]
    assert max(stamps) > resumed_unix


def _stamps(logdir: Path) -> list[bytes]:
    out = []
    for p in sorted(logdir.glob("*.tlog")):
        data, i = p.read_bytes(), 0
        while i < len(data):
            out.append(data[i:i + 8])
            j = i + 8
            i = j + 10 + data[j + 1] + 2 + (13 if data[j + 2] & 0x01 else 0)
    return out


@pytest.mark.integration
def test_stats_on_a_full_disk_at_exit_are_reported_not_a_crash(tmp_path):
    """--stats is written after the loop, on the exit path: ENOSPC there was a traceback and
    exit 1 (a crash to systemd) after a clean stop.  /dev/full: every write is ENOSPC."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    cfg = bridge_cfg(tmp_path, harness.free_udp_port())
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration", "0.5",
                        "--stats", "/dev/full"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "--stats /dev/full: not written: No space left on device" in r.stderr, r.stderr[-3000:]
