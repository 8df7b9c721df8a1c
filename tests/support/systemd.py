"""The service manager's end of systemd's notify protocol, for the tests."""
from __future__ import annotations

import select
import socket
import time


class Listener:
    """The service manager's end: a datagram socket bound in tmp, each message stamped on arrival."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.messages: list[tuple[float, str]] = []

    def pump(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            r, _, _ = select.select([self.sock], [], [], max(0.0, left))
            if r:
                self.messages.append((time.monotonic(), self.sock.recv(65536).decode()))
            elif left <= 0:
                return

    def wait(self, pred, timeout_s: float, since: int = 0):
        """The first message from index ``since`` on for which pred(text) holds, waiting up to timeout_s."""
        end = time.monotonic() + timeout_s
        i = since
        while True:
            while i < len(self.messages):
                if pred(self.messages[i][1]):
                    return i
                i += 1
            if time.monotonic() >= end:
                return None
            self.pump(0.05)

    def times(self, text: str, start: int = 0, end: int | None = None) -> list[float]:
        return [t for t, m in self.messages[start:end] if m == text]

    def close(self):
        self.sock.close()
