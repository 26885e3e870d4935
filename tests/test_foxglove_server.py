"""The Foxglove WebSocket server on its own (an event loop in a thread, the spec-written
client in the test): subscriptions, ping, framing errors, client limit, slow clients."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tailctl.bench.foxglove_client import FoxgloveClient
from tailctl.telemetry.channels import Clock
from tailctl.telemetry.foxglove import FoxgloveServer


class Served:
    """A FoxgloveServer on 127.0.0.1 with its event loop in a background thread."""

    def __init__(self, **options: int) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = FoxgloveServer("127.0.0.1", 0, Clock(1000.0, 0.0), **options)
        self.call(self.server.start())
        assert self.server.address is not None
        self.port = self.server.address[1]

    def call(self, coro: object) -> object:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10)  # type: ignore[arg-type]

    def until(self, condition: Callable[[], bool]) -> None:
        """Wait for the server to have handled what the client sent (no fixed sleeps)."""
        deadline = time.monotonic() + 10.0
        while not condition():
            assert time.monotonic() < deadline, "the server never got there"
            time.sleep(0.005)

    def subscribed(self) -> int:
        return sum(len(c.subscriptions) for c in list(self.server.clients))

    def flush(self, rows: int) -> None:
        """``rows`` ticks offered (as the tick thread does), then one flush on the loop."""
        for i in range(rows):
            self.server.offer(_row(i))

        async def flush() -> None:
            self.server.flush()

        self.call(flush())

    def close(self) -> None:
        self.call(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def _row(i: int) -> dict:
    return {
        "t": 1.0 + i * 0.02,
        "tick": i,
        "kpa": np.full(10, 100.0 + i),
        "setpoint": np.full(10, np.nan),
        "valves": 1,
        "target": (np.nan, np.nan),
        "state": 1,
        "mocap": (np.nan, np.nan),
        "estimate": (np.nan, np.nan),
        "reason": "idle",
        "lateness_us": 3.0,
        "skipped": 0,
        "net_drops": 0,
        "telemetry_drops": 0,
    }


@pytest.fixture
def served() -> Iterator[Served]:
    s = Served(max_clients=1, client_buffer_kb=16)
    yield s
    s.close()


def _connect(served: Served) -> tuple[FoxgloveClient, dict[str, int]]:
    client = FoxgloveClient("127.0.0.1", served.port)
    assert client.recv_json()["op"] == "serverInfo"
    channels = {c["topic"]: c["id"] for c in client.recv_json()["channels"]}
    return client, channels


def test_subscribe_receive_unsubscribe(served: Served) -> None:
    client, channels = _connect(served)
    with client:
        (sub,) = client.subscribe([channels["/tail/pressure"]])
        served.until(lambda: served.subscribed() == 1)
        served.flush(3)
        got = [client.message() for _ in range(3)]
        assert [g[0] for g in got] == [sub] * 3
        assert [json.loads(g[2])["tick"] for g in got] == [0, 1, 2]
        assert got[1][1] == round((1000.0 + 1.02) * 1e9)  # wall-clock ns of the row's time
        client.send_json({"op": "unsubscribe", "subscriptionIds": [sub]})
        served.until(lambda: served.subscribed() == 0)
        served.flush(2)
        client.send(0x9, b"are you there")  # ping: the pong comes after any data
        assert client.recv() == (0xA, b"are you there")  # and no pressure messages before it


def test_an_unmasked_frame_closes_the_connection(served: Served) -> None:
    client, _ = _connect(served)
    with client:
        client.sock.sendall(struct.pack("!BB", 0x81, 2) + b"{}")  # clients must mask
        opcode, payload = client.recv()
        assert opcode == 0x8 and struct.unpack("!H", payload[:2]) == (1002,)
    assert served.server.rejected == 1


def test_past_max_clients_a_connection_gets_503(served: Served) -> None:
    first, _ = _connect(served)
    with first, pytest.raises(ConnectionError, match="503"):
        FoxgloveClient("127.0.0.1", served.port)


def test_a_client_that_does_not_read_loses_messages_not_the_daemon(served: Served) -> None:
    client, channels = _connect(served)
    with client:
        client.subscribe(list(channels.values()))
        served.until(lambda: served.subscribed() == len(channels))
        (peer,) = served.server.clients  # small kernel buffers, as on a slow Wi-Fi link
        peer.writer.transport.get_extra_info("socket").setsockopt(
            socket.SOL_SOCKET, socket.SO_SNDBUF, 4096
        )
        client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        for _ in range(200):  # 200 flushes of 5 ticks, never read by the client
            served.flush(5)
        status = served.server.status()
        assert status["dropped"] > 0 and status["clients"] == 1
        assert status["sent"] + status["dropped"] == 200 * 5 * 8


def test_the_tick_asks_for_a_flush_once_its_rows_span_a_period(served: Served) -> None:
    """No timer: the tick's own `offer` wakes the event loop (just after a tick, so a flush
    never overlaps the next one's wake), and rows nobody watches are not kept."""
    assert served.server.period_s == pytest.approx(0.2)  # viz.update_hz 5
    for i in range(20):  # nobody connected: nothing is kept for whoever comes later
        served.server.offer(_row(i))
    client, channels = _connect(served)
    with client:
        (sub,) = client.subscribe([channels["/tail/pressure"]])
        served.until(lambda: served.subscribed() == 1)
        served.server.offer(_row(100))  # the first row asks at once
        assert json.loads(client.message()[2])["tick"] == 100
        for i in range(101, 110):  # 0.18 s of rows: held for the next flush
            served.server.offer(_row(i))
        client.send(0x9, b"held?")
        assert client.recv() == (0xA, b"held?")  # the pong, and no pressure before it
        served.server.offer(_row(110))  # 0.2 s after the last ask
        got = [client.message() for _ in range(10)]
        assert [g[0] for g in got] == [sub] * 10
        assert [json.loads(g[2])["tick"] for g in got] == list(range(101, 111))


def test_the_daemon_channel_carries_the_recorder_and_its_disk() -> None:
    """``/tail/daemon`` (live view only): what `Runtime.view_status` says, with a flush."""
    said = {
        "state": "RUN",
        "reason": "targets",
        "recorder": {"state": "stopped", "error": "[Errno 28] No space left on device",
                     "free_mb": 0.4, "used_mb": 12.5, "max_mb": 2048.0},
    }  # fmt: skip
    served = Served(status=lambda: said)  # type: ignore[arg-type]
    try:
        client, channels = _connect(served)
        with client:
            (sub,) = client.subscribe([channels["/tail/daemon"]])
            served.until(lambda: served.subscribed() == 1)
            served.flush(3)
            sub_id, _stamp, payload = client.message()  # type: ignore[misc]
            assert sub_id == sub and json.loads(payload) == said
    finally:
        served.close()
    assert "/tail/daemon" not in {s.topic for s in FoxgloveServer("", 0, Clock(0, 0)).specs}
