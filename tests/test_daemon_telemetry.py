"""The daemon's outputs besides the valves: sd_notify cadence, log writer, telemetry stream."""

from __future__ import annotations

import io
import os
import socket
import threading

import numpy as np
import pytest

from tailctl.config import ConfigError
from tailctl.net.protocol import Telemetry, decode
from tailctl.telemetry.logs import BackgroundWriter
from tailctl.telemetry.publisher import TelemetryPublisher, age_ms, parse_address
from tailctl.telemetry.sdnotify import Notifier


def _listener(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    return sock, path


def _drain(sock) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_ready_once_then_watchdog_at_half_the_period(tmp_path):
    sock, path = _listener(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    assert n.watchdog_s == pytest.approx(0.05)
    for k in range(11):  # 0 … 0.2 s in 20 ms ticks
        n.healthy_tick(k * 0.02)
    msgs = _drain(sock)
    assert msgs[0].startswith("READY=1") and sum(m.startswith("READY") for m in msgs) == 1
    assert msgs.count("WATCHDOG=1") == 3  # at 0.06, 0.12, 0.18 s
    sock.close()


def test_watchdog_for_another_pid_is_ignored_and_no_socket_is_a_no_op(tmp_path):
    sock, path = _listener(tmp_path)
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier(env).watchdog_s is None
    quiet = Notifier({})
    quiet.healthy_tick(0.0)
    assert quiet.send("READY=1") is False
    sock.close()


def test_abstract_socket_address(tmp_path):
    name = f"tailctl-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(1.0)
    assert Notifier({"NOTIFY_SOCKET": "@" + name}).send("READY=1")
    assert sock.recv(100) == b"READY=1"
    sock.close()


class _SlowStream(io.StringIO):
    def __init__(self, gate: threading.Event) -> None:
        super().__init__()
        self.gate = gate

    def write(self, s: str) -> int:
        self.gate.wait()
        return super().write(s)


def test_log_writer_never_blocks_the_caller_and_counts_what_it_drops():
    gate = threading.Event()
    stream = _SlowStream(gate)
    writer = BackgroundWriter(stream, maxsize=10)
    for i in range(50):  # the stream is stuck: the queue fills, then lines are dropped
        writer.put(f"line {i}")
    assert writer.dropped >= 39
    gate.set()
    writer.flush()
    lines = stream.getvalue().splitlines()
    assert lines[0] == "line 0" and len(lines) + writer.dropped == 50
    writer.close()


def _frame() -> Telemetry:
    return Telemetry(
        tick=7,
        state=2,
        flags=0,
        target_age_ms=12,
        valve_bits=0b101,
        measured_kpa=np.full(10, 101.3),
        setpoint_kpa=np.full(10, 120.0),
        target=(np.nan, np.nan),
        estimate=(np.nan, np.nan),
        lateness_us=3.5,
        overruns=0,
        net_drops=4,
        reason="COMMAND resume",
    )


def test_publisher_sends_to_fixed_and_subscribed_addresses_without_blocking():
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
        s.settimeout(1.0)
    pub = TelemetryPublisher(
        [f"127.0.0.1:{a.getsockname()[1]}"], extra=lambda: [b.getsockname()[:2]]
    )
    pub.publish(_frame())
    for s in (a, b):
        msg = decode(s.recv(2048))
        assert msg.body.tick == 7 and msg.body.reason == "COMMAND resume"
    assert pub.sent == 2 and pub.dropped == 0
    pub.close()
    a.close()
    b.close()


def test_subscriber_addresses_are_checked():
    assert parse_address("[::1]:5006") == ("::1", 5006)
    with pytest.raises(ConfigError, match=r"net\.telemetry\[0\]"):
        TelemetryPublisher(["localhost"])
    assert age_ms(10.0, None) == 0xFFFF and age_ms(10.0, 9.98) == 20
