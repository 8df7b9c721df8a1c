"""Test-only hooks for a daemon started as a child process: put this directory first on its
PYTHONPATH (``tests.support.daemon.HOOKS_PATH``) and set the variables below.  Without them
nothing is changed.  The machine itself is never touched.

``SMALL_RCVBUF_BYTES=N``: the daemon's UDP receive buffers hold N bytes, as on a machine whose
  net.core.rmem_max is small (the Linux default, 208 KiB, is all an unprivileged daemon gets: the
  shipped unit has no CAP_NET_ADMIN for SO_RCVBUFFORCE).  A stall longer than the buffer holds
  then ends with the kernel having dropped the newest datagrams, as it does there.

``WALL_STEPS="t1:s1,t2:s2,..."``: CLOCK_REALTIME steps by s_k seconds as the first tick t_k
  seconds (monotonic) or more after the process started begins to read its MAVLink links
  (MavlinkNode.service): the worst instant, after the datagrams waiting in the socket arrived and
  just before the read whose newest sample the tick then judges.  NTP's first sync steps a
  Raspberry Pi's clock at any instant; this one is the instant a wrong conversion shows.  Emulated
  faithfully for what the daemon reads: time.time(), time_ns(), gmtime() and localtime() of the
  process, and the kernel's receive stamps (SIOCGSTAMPNS, read by
  bridge.transports.mavlink_udp.last_rx_realtime_s): a datagram the kernel stamped after a step
  carries the new wall time, one stamped before it the old.  A time namespace cannot do this
  (it offsets CLOCK_MONOTONIC and CLOCK_BOOTTIME only) and stepping the real clock would step it
  for every process on the machine.  ``WALL_STEPS_OUT=FILE`` gets {"steps": k, "across": n}: the
  steps made, and how many stamps were read after a step they came before (the case under test),
  rewritten every 0.1 s.
"""
import importlib.abc
import importlib.machinery
import json
import os
import sys
import time

_RCVBUF = os.environ.get("SMALL_RCVBUF_BYTES")
_STEPS = os.environ.get("WALL_STEPS")
_OUT = os.environ.get("WALL_STEPS_OUT")

if _STEPS:
    _real_time, _mono = time.time, time.monotonic
    _m0 = _mono()
    _due = [(float(a), float(b)) for a, b in (x.split(":") for x in _STEPS.split(","))]
    _made: list[tuple[float, float]] = []   # (real wall instant, size) of each step made
    _across = 0

    def _shift_now():
        return sum(s for _, s in _made)

    def _shift_at(real_wall):
        return sum(s for r, s in _made if real_wall >= r)

    def _reporter():
        """{"steps", "across"} into WALL_STEPS_OUT every 0.1 s, from a thread of its own: the
        daemon's reads stay as fast as they are without the emulation (a slower read would let
        the next datagram in before the tick looks at its sample, hiding what is tested)."""
        import threading
        last = None

        def run():
            nonlocal last
            while True:
                now = (len(_made), _across)
                if now != last:
                    with open(_OUT, "w") as f:
                        f.write(json.dumps({"steps": now[0], "across": now[1]}))
                    last = now
                time.sleep(0.1)
        threading.Thread(target=run, name="wall-steps-report", daemon=True).start()

    def _step_if_due():
        if _due and _mono() - _m0 >= _due[0][0]:
            _made.append((_real_time(), _due.pop(0)[1]))

    time.time = lambda: _real_time() + _shift_now()
    time.time_ns = lambda: int((_real_time() + _shift_now()) * 1e9)

    class _Conv:        # an object, not a function: kept unbound as logging.Formatter.converter
        def __init__(self, f):
            self.f = f

        def __call__(self, secs=None):
            return self.f(time.time() if secs is None else secs)
    time.gmtime, time.localtime = _Conv(time.gmtime), _Conv(time.localtime)


def _patch_stamps(module):
    real = module.last_rx_realtime_s

    def last_rx_realtime_s(sock):
        global _across
        r = real(sock)
        if r is None:
            return None
        if _shift_at(r) != _shift_now():
            _across += 1
        return r + _shift_at(r)
    module.last_rx_realtime_s = last_rx_realtime_s


def _patch_service(module):
    service = module.MavlinkNode.service

    def service_after_a_step(self, t_s):
        _step_if_due()
        return service(self, t_s)
    module.MavlinkNode.service = service_after_a_step


class _Hook(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in ("bridge.transports.mavlink_udp", "bridge.transports.mavlink"):
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)                       # then, before any socket is made or stamp read:
            if name == "bridge.transports.mavlink":
                if _STEPS:
                    _patch_service(module)
                return
            if _RCVBUF:
                module.RCVBUF_BYTES = int(_RCVBUF)
            if _STEPS:
                _patch_stamps(module)
        spec.loader.exec_module = exec_module
        return spec


if _RCVBUF or _STEPS:
    sys.meta_path.insert(0, _Hook())
if _STEPS and _OUT:
    _reporter()
