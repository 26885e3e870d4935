"""Live view: a Foxglove WebSocket server (subprotocol ``foxglove.websocket.v1``) on asyncio.

Why our own (RFC 6455 framing and the Foxglove spec are small): it needs no package on the
Pi's core install, runs on the daemon's own event loop, and its back-pressure is ours. The
tick thread only appends its row to a deque (`offer`), and once the rows span a period of
``viz.update_hz`` it asks the event loop for a flush, which JSON-encodes each subscribed
topic once and queues the binary Message Data frames of a client in one write, without
waiting. The flush is started by a tick, so it runs just after one and is long done before
the next wakes: a flush on a timer sometimes held the interpreter lock when the tick woke and
made it late by the flush's length. A client whose send buffer is over
``viz.client_buffer_kb`` loses messages (counted in ``dropped``), never the tick.

What is spoken: the HTTP upgrade (``Sec-WebSocket-Protocol: foxglove.websocket.v1``),
``serverInfo`` and ``advertise`` (the channels of `tailctl.telemetry.channels`, JSON
encoding, JSON Schema), client ``subscribe`` / ``unsubscribe``, Message Data (opcode 1,
``u32`` subscription id, ``u64`` ns timestamp, JSON payload), ping/pong and close. Anything
else a client sends gets a ``status`` message and is counted in ``rejected``.

Given a ``status`` source, one more channel, ``/tail/daemon`` (live view only, not recorded),
carries what the daemon says of itself (its state, the recorder's state and the free space of
the recording disk) at most once every ``STATUS_PERIOD_S``, sent with a flush.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import math
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import structlog

from tailctl.telemetry import channels
from tailctl.telemetry.mcap import ChannelSpec

log = structlog.get_logger("tailctl.viz")

SUBPROTOCOL = "foxglove.websocket.v1"
WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
MAX_CLIENT_FRAME = 64 * 1024
HANDSHAKE_TIMEOUT_S = 5.0
OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x1, 0x2, 0x8, 0x9, 0xA
MESSAGE_DATA = 0x01
STATUS_WARNING, STATUS_ERROR = 1, 2
DAEMON_TOPIC = "/tail/daemon"
STATUS_PERIOD_S = 1.0
_TEXT, _NUM = {"type": ["string", "null"]}, {"type": ["number", "null"]}
DAEMON_SCHEMA = {
    "type": "object",
    "properties": {
        "state": {"type": "string"},
        "reason": {"type": "string"},
        "recorder": {
            "type": ["object", "null"],
            "description": "null: not recording",
            "properties": {
                "state": {"type": "string", "description": "recording, stopped or closed"},
                "path": _TEXT,
                "error": _TEXT,
                "chunks": {"type": "integer"},
                "dir": _TEXT,
                "free_mb": {**_NUM, "description": "free space of the recording disk, MB"},
                "used_mb": {**_NUM, "description": "what recordings in dir take, MB"},
                "max_mb": {**_NUM, "description": "recorder.max_mb (null: not retained)"},
                "deleted": {"type": "integer", "description": "recordings retention deleted"},
            },
        },
    },
}


class ProtocolError(Exception):
    """A client broke the WebSocket framing: the connection is closed."""


def accept_key(key: str) -> str:
    """RFC 6455 §4.2.2: base64(SHA-1(key ‖ GUID))."""
    return base64.b64encode(hashlib.sha1(key.encode() + WS_GUID).digest()).decode()


def frame(opcode: int, payload: bytes) -> bytes:
    """One unmasked, final server frame."""
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x80 | opcode, n)
    elif n < 1 << 16:
        head = struct.pack("!BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack("!BBQ", 0x80 | opcode, 127, n)
    return head + payload


async def read_frame(reader: asyncio.StreamReader) -> tuple[bool, int, bytes]:
    """(fin, opcode, payload) of the next client frame; client frames are masked (§5.1)."""
    b0, b1 = await reader.readexactly(2)
    n = b1 & 0x7F
    if n == 126:
        (n,) = struct.unpack("!H", await reader.readexactly(2))
    elif n == 127:
        (n,) = struct.unpack("!Q", await reader.readexactly(8))
    if not b1 & 0x80:
        raise ProtocolError("client frames must be masked")
    if n > MAX_CLIENT_FRAME:
        raise ProtocolError(f"frame of {n} bytes is over {MAX_CLIENT_FRAME}")
    mask = await reader.readexactly(4)
    payload = bytes(b ^ mask[i % 4] for i, b in enumerate(await reader.readexactly(n)))
    return bool(b0 & 0x80), b0 & 0x0F, payload


class _Client:
    def __init__(self, writer: asyncio.StreamWriter, peer: str, buffer_bytes: int) -> None:
        self.writer, self.peer, self.buffer_bytes = writer, peer, buffer_bytes
        self.subscriptions: dict[int, int] = {}  # subscription id → channel id
        self.sent = 0
        self.dropped = 0

    def send(self, opcode: int, payload: bytes) -> bool:
        return self.send_frames([frame(opcode, payload)])

    def send_frames(self, frames: list[bytes]) -> bool:
        """Queue frames in one write (one send call, not one a message); a client over its
        buffer loses them all, counted."""
        if self.writer.is_closing():
            return False
        if self.writer.transport.get_write_buffer_size() > self.buffer_bytes:
            self.dropped += len(frames)
            return False
        self.writer.write(b"".join(frames))
        self.sent += len(frames)
        return True

    def send_json(self, message: Mapping[str, Any]) -> None:
        self.send(OP_TEXT, json.dumps(message).encode())

    def status(self, level: int, message: str) -> None:
        self.send_json({"op": "status", "level": level, "message": message})


class FoxgloveServer:
    """Serves the daemon's channels to Foxglove clients; fed by `offer` from the tick."""

    def __init__(
        self,
        bind: str,
        port: int,
        clock: channels.Clock,
        *,
        max_clients: int = 4,
        client_buffer_kb: int = 1024,
        update_hz: float = 5.0,
        metadata: Mapping[str, str] | None = None,
        status: Callable[[], Mapping[str, Any]] | None = None,
    ) -> None:
        """``status``: the ``/tail/daemon`` message's source (cheap: no I/O), or None."""
        self.bind, self.port, self.clock = bind, port, clock
        self.max_clients = max_clients
        self.buffer_bytes = client_buffer_kb * 1024
        # a flush of cold code costs ≈ 0.4 ms of CPU however few rows it has: rows go in batches
        self.period_s = 1.0 / update_hz
        self.metadata = dict(metadata or {})
        self.specs = channels.channel_specs()
        self.topics = dict(zip((s.id for s in self.specs), channels.TOPICS, strict=True))
        self._status = status
        self._status_at = -math.inf
        self.daemon_id: int | None = None
        if status is not None:
            self.daemon_id = len(self.specs) + 1
            schema = json.dumps(DAEMON_SCHEMA, sort_keys=True)
            self.specs.append(ChannelSpec(self.daemon_id, DAEMON_TOPIC, "tailctl.Daemon", schema))
        self.clients: set[_Client] = set()
        self._rows: deque[Mapping[str, Any]] = deque(maxlen=256)
        self._mocap: deque[Mapping[str, Any]] = deque(maxlen=256)
        self._server: asyncio.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._asked_at = -math.inf  # ``t`` of the row that last asked for a flush
        self._flush_asked = False
        self.address: tuple[str, int] | None = None
        self.sent = 0
        self.rejected = 0
        self._gone_dropped = 0
        self.session = str(time.time_ns())

    # ---- tick thread: an append, and once a period a wake-up of the event loop

    def offer(self, row: Mapping[str, Any]) -> None:
        if not self.clients:  # nobody watching: nothing kept, nothing to wake
            return
        self._rows.append(row)
        t, loop = float(row["t"]), self._loop
        if self._flush_asked or loop is None or t - self._asked_at < self.period_s - 1e-3:
            return
        self._flush_asked, self._asked_at = True, t
        with contextlib.suppress(RuntimeError):  # the event loop has closed: we are stopping
            loop.call_soon_threadsafe(self._flush_asked_for)

    def offer_mocap(self, t: float, yz: tuple[float, float]) -> None:
        if self.clients:
            self._mocap.append({"t": t, "yz": yz})

    # ---- event loop

    @property
    def dropped(self) -> int:
        return self._gone_dropped + sum(c.dropped for c in self.clients)

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._server = await asyncio.start_server(self._handle, self.bind, self.port)
        self.address = self._server.sockets[0].getsockname()[:2]
        log.info("viz.listening", address=f"{self.address[0]}:{self.address[1]}")

    async def close(self) -> None:
        self._loop = None
        for client in list(self.clients):
            client.send(OP_CLOSE, struct.pack("!H", 1001))
            client.writer.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def status(self) -> dict[str, Any]:
        return {
            "clients": len(self.clients),
            "sent": self.sent,
            "dropped": self.dropped,
            "rejected": self.rejected,
        }

    def _flush_asked_for(self) -> None:
        self._flush_asked = False
        self.flush()

    def flush(self) -> None:
        """Encode every row offered since the last flush (subscribed topics only, each once)
        and queue it, one write per client."""
        rows, mocap = self._rows, self._mocap
        batches: dict[_Client, list[bytes]] = {client: [] for client in self.clients}
        Job = tuple[channels.Topic, list[tuple[list[bytes], bytes]]]  # → (client's batch, head)
        jobs: dict[int, Job] = {}
        for client, batch in batches.items():
            for sub_id, channel_id in client.subscriptions.items():
                if channel_id == self.daemon_id:
                    continue  # not a row's: `_daemon_status`
                job = jobs.setdefault(channel_id, (self.topics[channel_id], []))
                job[1].append((batch, struct.pack("<BI", MESSAGE_DATA, sub_id)))
        tick_jobs = [j for j in jobs.values() if j[0].ticked]
        mocap_jobs = [j for j in jobs.values() if not j[0].ticked]
        for source, todo in ((rows, tick_jobs), (mocap, mocap_jobs)):
            while source:
                row = source.popleft()
                if not todo:
                    continue
                stamp = struct.pack("<Q", self.clock.ns(float(row["t"])))
                text = channels.stamp_text(row) if source is rows else ""
                for topic, targets in todo:
                    body = stamp + channels.encode(topic, row, text)
                    for batch, head in targets:
                        batch.append(frame(OP_BINARY, head + body))
        self._daemon_status(batches)
        for client, frames in batches.items():
            if frames and client.send_frames(frames):
                self.sent += len(frames)

    def _daemon_status(self, batches: dict[_Client, list[bytes]]) -> None:
        """The ``/tail/daemon`` message into each subscriber's batch, once a period."""
        now = time.monotonic()
        if self._status is None or now - self._status_at < STATUS_PERIOD_S:
            return
        subs = [
            (batch, sub_id)
            for client, batch in batches.items()
            for sub_id, channel_id in client.subscriptions.items()
            if channel_id == self.daemon_id
        ]
        if not subs:
            return
        self._status_at = now
        body = struct.pack("<Q", time.time_ns()) + json.dumps(self._status()).encode()
        for batch, sub_id in subs:
            batch.append(frame(OP_BINARY, struct.pack("<BI", MESSAGE_DATA, sub_id) + body))

    # ---- one connection

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        host, port = writer.get_extra_info("peername")[:2]
        peer = f"{host}:{port}"
        client: _Client | None = None
        try:
            if not await self._upgrade(reader, writer):
                return
            client = _Client(writer, peer, self.buffer_bytes)
            if not self.clients:  # rows left from a client that has gone are old news
                self._rows.clear()
                self._mocap.clear()
            self.clients.add(client)
            log.info("viz.client", peer=peer, clients=len(self.clients))
            client.send_json(
                {
                    "op": "serverInfo",
                    "name": "tailctl",
                    "capabilities": [],
                    "supportedEncodings": [],
                    "metadata": self.metadata,
                    "sessionId": self.session,
                }
            )
            client.send_json({"op": "advertise", "channels": [self._advert(s) for s in self.specs]})
            await self._serve(reader, client)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError, TimeoutError):
            pass  # the client went away or never finished its request
        except ProtocolError as exc:
            self.rejected += 1
            log.warning("viz.protocol_error", peer=peer, error=str(exc))
            with contextlib.suppress(ConnectionError):
                writer.write(frame(OP_CLOSE, struct.pack("!H", 1002)))
        finally:
            if client is not None:
                self.clients.discard(client)
                self._gone_dropped += client.dropped
                log.info("viz.client_gone", peer=peer, sent=client.sent, dropped=client.dropped)
            writer.close()

    @staticmethod
    def _advert(spec: Any) -> dict[str, Any]:
        return {
            "id": spec.id,
            "topic": spec.topic,
            "encoding": spec.encoding,
            "schemaName": spec.schema_name,
            "schema": spec.schema,
            "schemaEncoding": spec.schema_encoding,
        }

    async def _upgrade(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        """The HTTP/1.1 upgrade; False (after an HTTP error reply) if it is not one for us."""
        request = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HANDSHAKE_TIMEOUT_S)
        lines = request.decode("latin-1").split("\r\n")
        headers = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        offered = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",")]
        problem: tuple[str, str] | None = None
        if not lines[0].startswith("GET ") or "websocket" not in headers.get("upgrade", "").lower():
            problem = "400 Bad Request", "a WebSocket upgrade is expected"
        elif "sec-websocket-key" not in headers:
            problem = "400 Bad Request", "no Sec-WebSocket-Key"
        elif SUBPROTOCOL not in offered:
            problem = "400 Bad Request", f"subprotocol {SUBPROTOCOL} is required"
        elif len(self.clients) >= self.max_clients:
            full = f"{self.max_clients} clients already (viz.max_clients)"
            problem = "503 Service Unavailable", full
        if problem:
            self.rejected += 1
            status, why = problem
            body = why.encode()
            writer.write(
                f"HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {len(body)}\r\n"
                f"Connection: close\r\n\r\n".encode()
                + body
            )
            await writer.drain()
            return False
        writer.write(
            (
                "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Accept: {accept_key(headers['sec-websocket-key'])}\r\n"
                f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
            ).encode()
        )
        return True

    async def _serve(self, reader: asyncio.StreamReader, client: _Client) -> None:
        parts: list[bytes] = []
        kind = 0
        while True:
            fin, opcode, payload = await read_frame(reader)
            if opcode == OP_CLOSE:
                client.send(OP_CLOSE, payload[:2])
                return
            if opcode == OP_PING:
                client.send(OP_PONG, payload)
                continue
            if opcode == OP_PONG:
                continue
            if opcode in (OP_TEXT, OP_BINARY):
                parts, kind = [payload], opcode
            elif opcode == 0 and parts:
                parts.append(payload)
            else:
                raise ProtocolError(f"unexpected opcode {opcode}")
            if sum(len(p) for p in parts) > MAX_CLIENT_FRAME:
                raise ProtocolError("message over the size limit")
            if fin:
                data = b"".join(parts)
                parts = []
                if kind == OP_TEXT:
                    self._on_text(client, data)
                else:
                    self._reject(client, "binary client messages are not supported", STATUS_WARNING)

    def _reject(self, client: _Client, why: str, level: int = STATUS_ERROR) -> None:
        """Counted and told to the client (Foxglove shows status messages); the link stays."""
        self.rejected += 1
        client.status(level, why)

    def _on_text(self, client: _Client, data: bytes) -> None:
        try:
            message = json.loads(data)
            op = message["op"]
            if op == "subscribe":
                for sub in message["subscriptions"]:
                    sub_id, channel_id = int(sub["id"]), int(sub["channelId"])
                    if channel_id not in self.topics and channel_id != self.daemon_id:
                        self._reject(client, f"no channel {channel_id}")
                    elif sub_id in client.subscriptions:
                        self._reject(client, f"subscription id {sub_id} is in use")
                    else:
                        client.subscriptions[sub_id] = channel_id
            elif op == "unsubscribe":
                for sub_id in message["subscriptionIds"]:
                    client.subscriptions.pop(int(sub_id), None)
            else:
                self._reject(client, f"op {op!r} is not supported by this server", STATUS_WARNING)
        except (ValueError, KeyError, TypeError) as exc:
            self._reject(client, f"bad message: {type(exc).__name__}: {exc}")
