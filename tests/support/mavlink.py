"""MAVLink helpers of the tests: receive until a message matches."""
from __future__ import annotations

import time


def recv_until(conn, pred, timeout_s):
    """Receive until pred(msg) is true; returns the message or None."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_type() != "BAD_DATA" and pred(m):
            return m
    return None
