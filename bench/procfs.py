"""What the benchmarks read of a running process from /proc: CPU time, per thread too, and memory."""
from __future__ import annotations

import os

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float | None:
    """utime + stime of a process (all threads), from /proc/PID/stat."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def run_s(pid: int) -> float | None:
    """Time on a CPU of every thread of a process, in ns precision (the scheduler's own sum,
    /proc/PID/task/*/schedstat), where /proc/PID/stat counts whole clock ticks: 10 ms each,
    as much as a 10 Hz daemon runs in a second."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    total = 0
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, IndexError, ValueError):
            continue
    return total / 1e9


def thread_cpu_s(pid: int) -> dict[int, tuple[str, float]]:
    """{tid: (kind, utime + stime)} of every thread of a process: kind is "main" for the main thread,
    Zenoh's runtime threads by their name without the number ("rx", "tx", "net", "app", ...), and
    "py-thread" for the other threads (Python 3.11 does not name them: the daemon's publisher, ...)."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/stat") as f:
                text = f.read()
        except OSError:
            continue
        comm = text[text.index("(") + 1:text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        tid = int(t)
        if tid == pid:
            kind = "main"
        elif comm.startswith("python"):
            kind = "py-thread"
        else:
            kind = comm.rstrip("0123456789").rstrip("-") or comm
        out[tid] = (kind, (int(fields[11]) + int(fields[12])) / CLK_TCK)
    return out


def _kb_field(path: str, prefix: str) -> int | None:
    """The kB value of the first line starting with prefix in a /proc file, or None."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(prefix):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_kb(pid: int) -> int | None:
    return _kb_field(f"/proc/{pid}/status", "VmRSS:")


def hwm_kb(pid: int) -> int | None:
    """Peak resident set size over the process's life so far (VmHWM), kB."""
    return _kb_field(f"/proc/{pid}/status", "VmHWM:")


def pss_kb(pid: int) -> int | None:
    """Proportional set size: RSS with each shared page (the interpreter, numpy's and scipy's
    libraries) divided among the processes sharing it, from /proc/PID/smaps_rollup."""
    return _kb_field(f"/proc/{pid}/smaps_rollup", "Pss:")


def listening(proto: str, port: int) -> bool:
    """A socket bound to 127.0.0.1:port (tcp: in LISTEN), from /proc/net (no packet sent)."""
    want = f"0100007F:{port:04X}"
    try:
        with open(f"/proc/net/{proto}") as f:
            next(f)
            for line in f:
                p = line.split()
                if p[1] == want and (proto != "tcp" or p[3] == "0A"):
                    return True
    except OSError:
        pass
    return False
