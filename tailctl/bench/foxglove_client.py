"""A minimal ``foxglove.websocket.v1`` client, written from the public spec and RFC 6455 (not
from the server's code): what a lab's Foxglove app does, for `bench loop --viz-client` and
the tests. Blocking sockets; one connection; subscribe, then read Message Data frames.

Run as a program it subscribes to every channel, prints ``subscribed``, counts what arrives
for ``--seconds`` and prints one JSON line of counts:
``python -m tailctl.bench.foxglove_client HOST PORT --seconds S``.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import json
import os
import socket
import struct
import sys
import time
from collections.abc import Callable
from typing import Any

SUBPROTOCOL = "foxglove.websocket.v1"
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


class FoxgloveClient:
    def __init__(self, host: str, port: int, timeout: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self._buf = b""
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
            ).encode()
        )
        while b"\r\n\r\n" not in self._buf:
            self._fill()
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        fields = (x.partition(":") for x in lines[1:])
        headers = {k.strip().lower(): v.strip() for k, _, v in fields}
        expected = base64.b64encode(hashlib.sha1(key.encode() + _GUID).digest()).decode()
        if " 101 " not in lines[0] + " ":
            raise ConnectionError(f"upgrade refused: {lines[0]}")
        if headers.get("sec-websocket-accept") != expected:
            raise ConnectionError("wrong Sec-WebSocket-Accept")
        if headers.get("sec-websocket-protocol") != SUBPROTOCOL:
            raise ConnectionError(f"server chose {headers.get('sec-websocket-protocol')!r}")
        self._next_sub = 0

    def _fill(self) -> None:
        data = self.sock.recv(65536)
        if not data:
            raise ConnectionError("the server closed the connection")
        self._buf += data

    def _take(self, n: int) -> bytes:
        while len(self._buf) < n:
            self._fill()
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message (server frames are unmasked)."""
        parts: list[bytes] = []
        opcode = 0
        while True:
            b0, b1 = self._take(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._take(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._take(8))
            if b1 & 0x80:
                raise ConnectionError("the server masked a frame")
            payload = self._take(n)
            if b0 & 0x0F:
                opcode = b0 & 0x0F
            parts.append(payload)
            if b0 & 0x80:
                return opcode, b"".join(parts)

    def recv_json(self) -> dict[str, Any]:
        opcode, payload = self.recv()
        if opcode != 0x1:
            raise ConnectionError(f"expected a text message, got opcode {opcode}")
        return json.loads(payload)

    def send(self, opcode: int, payload: bytes) -> None:
        """One masked final frame (clients must mask, RFC 6455 §5.3)."""
        mask = os.urandom(4)
        n = len(payload)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 1 << 16:
            head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + body)

    def send_json(self, message: dict[str, Any]) -> None:
        self.send(0x1, json.dumps(message).encode())

    def subscribe(self, channel_ids: list[int]) -> dict[int, int]:
        """Subscribe to channels; returns subscription id → channel id."""
        subs = {self._next_sub + i: c for i, c in enumerate(channel_ids)}
        self._next_sub += len(subs)
        wanted = [{"id": s, "channelId": c} for s, c in subs.items()]
        self.send_json({"op": "subscribe", "subscriptions": wanted})
        return subs

    def message(self) -> tuple[int, int, bytes] | dict[str, Any]:
        """The next Message Data as (subscription id, timestamp ns, payload), or a JSON op."""
        opcode, payload = self.recv()
        if opcode == 0x1:
            return json.loads(payload)
        if opcode == 0x2 and payload[:1] == b"\x01":
            sub_id, stamp = struct.unpack_from("<IQ", payload, 1)
            return sub_id, stamp, payload[13:]
        raise ConnectionError(f"unexpected frame: opcode {opcode}, {payload[:1]!r}")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.send(0x8, struct.pack("!H", 1000))
        self.sock.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def watch(
    host: str, port: int, seconds: float, on_subscribed: Callable[[], None] | None = None
) -> dict[str, Any]:
    """Subscribe to everything advertised and count what arrives for ``seconds``."""
    with FoxgloveClient(host, port) as client:
        info = client.recv_json()
        advert = client.recv_json()
        topics = {c["id"]: c["topic"] for c in advert["channels"]}
        subs = client.subscribe(list(topics))
        if on_subscribed is not None:
            on_subscribed()
        counts = dict.fromkeys(topics.values(), 0)
        cpu0, end = time.process_time(), time.monotonic() + seconds
        while time.monotonic() < end:
            got = client.message()
            if isinstance(got, tuple):
                counts[topics[subs[got[0]]]] += 1
        return {
            "server": info.get("name"),
            "seconds": seconds,
            "messages": counts,
            "cpu_s": round(time.process_time() - cpu0, 3),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("host")
    parser.add_argument("port", type=int)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args(argv)
    # A lab's laptop, not the daemon: whatever policy the parent process had, the normal one.
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    figures = watch(args.host, args.port, args.seconds, lambda: print("subscribed", flush=True))
    print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
