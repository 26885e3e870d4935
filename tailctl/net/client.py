"""TailClient: the sending side of the protocol, for tools, tests and a quadruped in Python.

    with TailClient("10.0.0.2", 5005, key_file="tailctl.key") as tail:  # the daemon's key
        tail.command(Command.RESUME)
        tail.pressure([120.0] * 10)          # one row of set-points, applies now
        tail.targets(circle()[:25])          # a chunk: row i applies at now + i·20 ms
        print(tail.status()["net"]["dropped_total"])
        tail.subscribe()
        frame = tail.telemetry(timeout=1.0)  # next TELEMETRY, or None

Synchronous and unconnected (replies and telemetry come from whichever daemon port sends
them). Each datagram gets the next seq (starting at 1, wrapping at 2³²) and a stamp from
CLOCK_REALTIME in µs, and is signed when a key is given; received datagrams are verified
with the same key and dropped (counted in ``rejected``) when they fail. ``key_file`` reads the
key as the daemon reads ``net.key_file`` (`tailctl.net.keyfile.read_key`); ``key`` is its bytes.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.net.keyfile import read_key
from tailctl.net.protocol import (
    SEQ_MOD,
    Command,
    Kind,
    Message,
    ProtocolError,
    Telemetry,
    decode,
    encode_command,
    encode_request,
    encode_samples,
)

Rows = np.ndarray | Sequence[Sequence[float]]


class TailClient:
    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 5005,
        key: bytes | None = None,
        timeout: float = 1.0,
        *,
        key_file: str | Path | None = None,
    ) -> None:
        if key is not None and key_file is not None:
            raise ValueError("give the key or its file, not both")
        self.destination = (host, port)
        self.key = read_key(key_file) if key_file is not None else key
        self.timeout = timeout
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        # Talking to this machine: listen on loopback only, so replies never need more.
        local = ("::1" if family == socket.AF_INET6 else "127.0.0.1") if _is_loopback(host) else ""
        self.sock.bind((local, 0))
        self.seq = 0
        self.sent = 0
        self.rejected = 0

    def __enter__(self) -> TailClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.sock.close()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def next_header(self) -> tuple[int, int]:
        """The next (seq, stamp_us), also for hand-made datagrams sent with `send_raw`."""
        self.seq = (self.seq + 1) % SEQ_MOD
        return self.seq, time.time_ns() // 1000

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.destination)
        self.sent += 1

    def _samples(self, kind: Kind, rows: Rows) -> int:
        seq, stamp = self.next_header()
        self.send_raw(encode_samples(kind, rows, seq, stamp, self.key))
        return seq

    def targets(self, points: Rows) -> int:
        """A TARGET chunk of (y, z) mm; returns its seq."""
        return self._samples(Kind.TARGET, points)

    def torso(self, angles: Rows) -> int:
        """TORSO (yaw, pitch) degrees, one row per tick."""
        return self._samples(Kind.TORSO, angles)

    def targets_world(self, points: Rows) -> int:
        """A TARGET_WORLD chunk of (y, z) mm in the world frame, composed with TORSO."""
        return self._samples(Kind.TARGET_WORLD, points)

    def mocap(self, points: Rows) -> int:
        return self._samples(Kind.MOCAP, points)

    def pressure(self, rows: Rows) -> int:
        """PRESSURE set-points: rows of 10 kPa abs (a flat list of 10 is one row)."""
        return self._samples(Kind.PRESSURE, rows)

    def command(self, command: Command) -> int:
        seq, stamp = self.next_header()
        self.send_raw(encode_command(command, seq, stamp, self.key))
        return seq

    def _request(self, kind: Kind, timeout: float | None) -> dict[str, Any]:
        seq, stamp = self.next_header()
        self.send_raw(encode_request(kind, seq, stamp, self.key))
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self._receive(deadline)
            if msg is None:
                raise TimeoutError(
                    f"no reply from {self.destination[0]}:{self.destination[1]} "
                    f"to {kind.name} (is the daemon running, and the key right?)"
                )
            body = msg.body
            if isinstance(body, dict) and body.get("request_seq") == seq:
                return body

    def status(self, timeout: float | None = None) -> dict[str, Any]:
        """The daemon's counters (STATUS → STATUS_REPLY); TimeoutError without an answer."""
        return self._request(Kind.STATUS, timeout)

    def subscribe(self, timeout: float | None = None) -> float:
        """Ask for TELEMETRY to this client's address; returns the lease in seconds."""
        reply = self._request(Kind.SUBSCRIBE, timeout)
        if "error" in reply:
            raise ConnectionRefusedError(f"SUBSCRIBE refused: {reply['error']}")
        return float(reply["subscribed_s"])

    def telemetry(self, timeout: float | None = None) -> Telemetry | None:
        """The next TELEMETRY record, None if none arrives in time."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self._receive(deadline)
            if msg is None:
                return None
            if msg.kind is Kind.TELEMETRY and isinstance(msg.body, Telemetry):
                return msg.body

    def _receive(self, deadline: float) -> Message | None:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65_535)
            except TimeoutError:
                return None
            try:
                return decode(data, self.key)
            except ProtocolError:
                self.rejected += 1


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")
