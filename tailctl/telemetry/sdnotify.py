"""systemd's notify protocol over ``$NOTIFY_SOCKET``, spoken directly (no dependency).

READY=1 once the first healthy tick is done; WATCHDOG=1 from the tick thread after healthy
ticks only, at half of ``$WATCHDOG_USEC``, so a wedged loop or a dead bus stops the pings
and systemd restarts the service (``ExecStopPost`` then shuts the valves). Outside systemd
(no ``NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.address = _address(env.get("NOTIFY_SOCKET", ""))
        self.sock: socket.socket | None = None
        if self.address is not None:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self.sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        owned = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 and owned else None
        self.ready = False
        self.failures = 0
        self._last_ping = float("-inf")

    def send(self, message: str) -> bool:
        if self.sock is None or self.address is None:
            return False
        try:
            self.sock.sendto(message.encode(), self.address)
            return True
        except OSError:  # systemd gone or its queue full: never stall the caller
            self.failures += 1
            return False

    def healthy_tick(self, now: float) -> None:
        """Called by the tick after a healthy tick: READY once, WATCHDOG at half the period."""
        if not self.ready:
            self.ready = True
            self.send("READY=1\nSTATUS=running")
            self._last_ping = now
            return
        if self.watchdog_s is not None and now - self._last_ping >= self.watchdog_s:
            self._last_ping = now
            self.send("WATCHDOG=1")

    def stopping(self, reason: str) -> None:
        self.send(f"STOPPING=1\nSTATUS=stopping: {reason}")

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _address(path: str) -> str | bytes | None:
    if not path:
        return None
    if path.startswith("@"):  # abstract namespace
        return b"\0" + path[1:].encode()
    if path.startswith("/"):
        return path
    return None
