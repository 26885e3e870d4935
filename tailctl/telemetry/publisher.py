"""The kind-16 TELEMETRY stream: one datagram per tick to every subscriber, never blocking.

The socket is non-blocking: a full send buffer or an unreachable subscriber costs one
counted drop, never a wait, so the publisher may run on the tick thread right after the
valve write. Subscribers are the configured ``net.telemetry`` addresses plus whatever the
``extra`` callable returns (SUBSCRIBE-ed addresses held by the server).
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Iterable

from tailctl.config import ConfigError
from tailctl.net.protocol import Telemetry, TelemetryFlag, encode_telemetry

Address = tuple[str, int]


def parse_address(text: str, where: str = "net.telemetry") -> Address:
    """``"host:port"`` (``"[v6]:port"`` for IPv6) → (host, port)."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65_536:
        raise ConfigError(where, f"{text!r} is not host:port")
    return host, int(port)


class TelemetryPublisher:
    def __init__(
        self,
        subscribers: Iterable[str] = (),
        key: bytes | None = None,
        extra: Callable[[], Iterable[Address]] | None = None,
    ) -> None:
        self.fixed = [parse_address(s, f"net.telemetry[{i}]") for i, s in enumerate(subscribers)]
        self.key = key
        self.extra = extra
        self.seq = 0
        self.sent = 0
        self.dropped = 0
        self._socks: dict[int, socket.socket] = {}

    def _sock(self, host: str) -> socket.socket:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = self._socks.get(family)
        if sock is None:
            sock = socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            sock.setblocking(False)
            self._socks[family] = sock
        return sock

    def targets(self) -> list[Address]:
        found = list(self.fixed)
        if self.extra is not None:
            found.extend(a for a in self.extra() if a not in found)
        return found

    def publish(self, telemetry: Telemetry) -> None:
        targets = self.targets()
        if not targets:
            return
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        data = encode_telemetry(telemetry, self.seq, time.time_ns() // 1000, self.key)
        for address in targets:
            try:
                self._sock(address[0]).sendto(data, address)
                self.sent += 1
            except OSError:
                self.dropped += 1

    def close(self) -> None:
        for sock in self._socks.values():
            sock.close()
        self._socks.clear()


def telemetry_flags(
    stale: bool, sensor_fault: bool, bus_error: bool, ppc: bool, feedback: str = "off"
) -> int:
    flags = 0
    if stale:
        flags |= TelemetryFlag.TARGET_STALE
    if sensor_fault:
        flags |= TelemetryFlag.SENSOR_FAULT
    if bus_error:
        flags |= TelemetryFlag.BUS_ERROR
    if ppc:
        flags |= TelemetryFlag.PPC_ACTIVE
    if feedback == "estimate":
        flags |= TelemetryFlag.FEEDBACK_ESTIMATE
    elif feedback == "mocap":
        flags |= TelemetryFlag.FEEDBACK_MOCAP
    return flags


def age_ms(now: float, at: float | None) -> int:
    """Milliseconds since ``at``; 65535 when there was nothing."""
    if at is None or not math.isfinite(at):
        return 0xFFFF
    return round(min(max((now - at) * 1000.0, 0.0), 0xFFFE))
