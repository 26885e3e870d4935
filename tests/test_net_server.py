"""NetServer + TailClient over a real UDP socket on 127.0.0.1 (never any other address)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from structlog.testing import capture_logs

from tailctl.cli import main
from tailctl.commands.net import shape_path
from tailctl.config import Config, ConfigError, load, to_dict
from tailctl.net import protocol as p
from tailctl.net.client import TailClient
from tailctl.net.server import NetServer

KEY = b"loopback-test-key-0123456789"


class Running:
    """A NetServer on its own asyncio loop thread, as the daemon runs it."""

    def __init__(
        self,
        cfg: Config,
        fail_on: p.Kind | None = None,
        clock=time.monotonic,
        status: dict[str, object] | None = None,
    ) -> None:
        self.messages: queue.Queue[tuple[p.Message, tuple[str, int], float]] = queue.Queue()
        self.fail_on = fail_on
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        reply = {"tick": 42} if status is None else status
        self.server = NetServer(cfg, self._on_message, status=lambda: reply, clock=clock)
        with capture_logs() as self.logs:
            asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(5)

    def _on_message(self, msg: p.Message, source: tuple[str, int], now: float) -> None:
        if msg.kind is self.fail_on:
            raise RuntimeError("consumer bug")
        self.messages.put((msg, source, now))

    def next(self) -> p.Message:
        return self.messages.get(timeout=2.0)[0]

    def drain(self) -> list[p.Message]:
        out = []
        while not self.messages.empty():
            out.append(self.messages.get_nowait()[0])
        return out

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


def loopback_cfg(tmp_path: Path, key: bool = True, **net: object) -> Config:
    cfg = load(None)
    fields: dict[str, object] = {"bind": "127.0.0.1", "port": 0, **net}
    if key:
        (tmp_path / "tail.key").write_bytes(KEY + b"\n")
        fields["key_file"] = str(tmp_path / "tail.key")
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, **fields))


@pytest.fixture
def signed(tmp_path: Path) -> Iterator[Running]:
    running = Running(loopback_cfg(tmp_path, allow=("127.0.0.1",)))
    yield running
    running.stop()


def test_signed_messages_reach_the_callback_and_bad_ones_are_counted(signed: Running) -> None:
    host, port = signed.server.address
    assert host == "127.0.0.1" and port > 0
    assert not any(e["event"] == "net.open" for e in signed.logs)
    with TailClient(host, port, key=KEY) as tail:
        tail.command(p.Command.RESUME)
        assert signed.next().body is p.Command.RESUME
        chunk = np.array([[10.0, 20.0], [11.0, 21.0], [12.0, 22.0]])
        tail.targets(chunk)
        msg = signed.next()
        assert msg.kind is p.Kind.TARGET and np.allclose(msg.body, chunk)
        tail.pressure([120.0] * 10)
        assert signed.next().body.shape == (1, 10)
        with TailClient(host, port) as unsigned:
            unsigned.command(p.Command.RESUME)
        with TailClient(host, port, key=b"wrong-key-wrong-key-wrong") as forger:
            forger.command(p.Command.RESUME)
        replay = p.encode_command(p.Command.VENT, *tail.next_header(), KEY)
        tail.send_raw(replay)
        assert signed.next().body is p.Command.VENT
        tail.send_raw(replay)
        tail.targets([[500.0, 0.0]])
        status = tail.status()
    assert signed.messages.empty()
    assert status["tick"] == 42
    net = status["net"]
    assert net["dropped"] == {
        "missing_tag": 1,
        "bad_tag": 1,
        "replay": 1,
        "out_of_workspace": 1,
    }
    assert net["accepted"]["COMMAND"] == 2 and net["accepted"]["TARGET"] == 1


def test_unsigned_status_request_gets_no_answer(signed: Running) -> None:
    with TailClient(*signed.server.address) as tail, pytest.raises(TimeoutError):
        tail.status(timeout=0.3)
    assert signed.server.gate.dropped["missing_tag"] == 1


def test_subscribe_lease_expires(tmp_path: Path) -> None:
    now = [100.0]
    running = Running(loopback_cfg(tmp_path, subscription_s=5.0), clock=lambda: now[0])
    try:
        with TailClient(*running.server.address, key=KEY) as tail:
            assert tail.subscribe() == 5.0
            assert running.server.subscribers() == [tail.address]
            now[0] = 104.0
            assert running.server.subscribers() == [tail.address]
            now[0] = 105.5
            assert running.server.subscribers() == []
    finally:
        running.stop()


def test_subscribers_are_capped(tmp_path: Path) -> None:
    running = Running(loopback_cfg(tmp_path, max_subscribers=1))
    try:
        with (
            TailClient(*running.server.address, key=KEY) as a,
            TailClient(*running.server.address, key=KEY) as b,
        ):
            a.subscribe()
            with pytest.raises(ConnectionRefusedError):
                b.subscribe()
            assert running.server.subscribers() == [a.address]
    finally:
        running.stop()


def test_a_failing_callback_is_counted_and_the_server_keeps_serving(tmp_path: Path) -> None:
    running = Running(loopback_cfg(tmp_path, key=False), fail_on=p.Kind.MOCAP)
    try:
        assert any(e["event"] == "net.open" and e["log_level"] == "warning" for e in running.logs)
        with TailClient(*running.server.address) as tail:
            tail.mocap([[1.0, 2.0]])
            tail.torso([[5.0, -3.0]])
            assert running.next().kind is p.Kind.TORSO
            assert tail.status()["net"]["callback_errors"] == 1
    finally:
        running.stop()


def test_client_reads_telemetry_and_rejects_unsigned_frames() -> None:
    with TailClient("127.0.0.1", 9, key=KEY) as tail:
        t = p.Telemetry(7, 2, 0, 10, 0b11, np.full(10, 101.0), np.full(10, 120.0),
                        (1.0, 2.0), (1.5, 2.5), 40.0, 0, 3, "resume")  # fmt: skip
        with TailClient("127.0.0.1", tail.address[1]) as sender:
            sender.send_raw(p.encode_telemetry(t, 1, 2))  # unsigned: ignored
            sender.send_raw(p.encode_telemetry(t, 2, 3, KEY))
        got = tail.telemetry(timeout=2.0)
        assert got is not None and got.tick == 7 and got.reason == "resume"
        assert tail.rejected == 1
        assert tail.telemetry(timeout=0.05) is None


def test_unreadable_or_short_key_file_is_a_config_error(tmp_path: Path) -> None:
    cfg = loopback_cfg(tmp_path)
    (tmp_path / "tail.key").write_bytes(b"short\n")
    with pytest.raises(ConfigError, match=r"net\.key_file: .* need at least 16"):
        NetServer(cfg, lambda *a: None)
    (tmp_path / "tail.key").unlink()
    with pytest.raises(ConfigError, match="cannot read"):
        NetServer(cfg, lambda *a: None)


# ------------------------------------------------------------- tailctl send / command


def cli_config(tmp_path: Path, cfg: Config, rate_hz: float = 500.0) -> str:
    data = to_dict(cfg)
    data["control"]["rate_hz"] = rate_hz
    path = tmp_path / "tailctl.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_command_verb_sends_the_command_and_reports_the_state(tmp_path, capsys) -> None:
    running = Running(loopback_cfg(tmp_path), status={"state": "SAFE", "reason": "COMMAND safe"})
    try:
        port = str(running.server.address[1])
        assert (
            main(
                ["command", "safe", "-c", cli_config(tmp_path, running.server.cfg), "--port", port]
            )
            == 0
        )
        assert running.next().body is p.Command.SAFE
        assert "sent safe: daemon SAFE (COMMAND safe)" in capsys.readouterr().out
    finally:
        running.stop()
    with pytest.raises(SystemExit):
        main(["command", "explode"])


def test_command_verb_fails_when_the_daemon_does_not_answer(tmp_path, capsys) -> None:
    cfg_file = cli_config(tmp_path, loopback_cfg(tmp_path))
    with TailClient("127.0.0.1", 9) as idle:  # a bound port that nobody answers on
        args = [
            "command",
            "hold",
            "-c",
            cfg_file,
            "--port",
            str(idle.address[1]),
            "--timeout",
            "0.2",
        ]
        assert main(args) == 1
    assert "no reply" in capsys.readouterr().err


def test_send_circle_streams_overlapping_chunks_after_a_lead_in(tmp_path, capsys) -> None:
    running = Running(loopback_cfg(tmp_path))
    try:
        cfg_file = cli_config(tmp_path, running.server.cfg)
        port = str(running.server.address[1])
        args = ["send", "circle", "--radius", "20", "--speed", "200", "--chunk", "5"]
        assert main([*args, "--resume", "-c", cfg_file, "--port", port]) == 0
        time.sleep(0.2)
        got = running.drain()
    finally:
        running.stop()
    assert got[0].body is p.Command.RESUME
    chunks = [m.body for m in got[1:]]
    out = capsys.readouterr().out
    assert f"sent {len(chunks)} TARGET datagrams" in out
    namespace = argparse.Namespace(shape="circle", radius=20.0, speed=200.0, repeat=1,
                                   centre=(0.0, 0.0))  # fmt: skip
    path = np.float32(shape_path(namespace, dataclasses.replace(
        running.server.cfg, control=dataclasses.replace(running.server.cfg.control, rate_hz=500.0)
    )))  # fmt: skip
    assert f"{len(path)} samples" in out
    # Lead-in from rest: 20 mm at 0.4 mm per tick, then the circle, back where it began.
    assert np.allclose(path[0], (0.0, 0.0)) and np.allclose(np.hypot(*path[50:].T), 20.0)
    assert np.allclose(path[-1], path[50])
    # Every chunk is the path from some index on, indices increase (a late tick skips
    # samples, never repeats them), and the stream ends on the last sample.
    starts = [-1]
    for c in chunks:
        matches = np.flatnonzero(np.all(path == c[0], axis=1))
        later = matches[matches > starts[-1]]
        assert later.size, "a chunk went back along the path"
        i = int(later[0])
        assert np.array_equal(c, path[i : i + 5])
        starts.append(i)
    assert starts[1] == 0 and starts[-1] == len(path) - 1
    assert len(chunks) > 0.5 * len(path)  # it kept up with the tick rate, mostly


def test_send_pressure_and_point(tmp_path) -> None:
    running = Running(loopback_cfg(tmp_path))
    try:
        cfg_file = cli_config(tmp_path, running.server.cfg)
        port = ["--port", str(running.server.address[1]), "-c", cfg_file]
        assert main(["send", "pressure", "120", "--for", "0.05", *port]) == 0
        assert main(["send", "point", "10", "-20", *port]) == 0
        time.sleep(0.2)
        got = running.drain()
    finally:
        running.stop()
    pressures = [m.body for m in got if m.kind is p.Kind.PRESSURE]
    assert len(pressures) >= 20 and all(np.all(b == 120.0) for b in pressures)
    (point,) = [m.body for m in got if m.kind is p.Kind.TARGET]
    assert point.tolist() == [[10.0, -20.0]]


@pytest.mark.parametrize(
    "argv",
    [
        ["send", "pressure", "120", "130"],
        ["send", "pressure", "500"],
        ["send", "point", "200", "0"],
        ["send", "circle", "--radius", "100", "--centre", "40", "0"],
        ["send", "hexagon", "--speed", "0"],
        ["send", "square", "--chunk", "500"],
    ],
)
def test_send_refuses_unusable_requests_before_sending(argv, tmp_path, capsys) -> None:
    cfg_file = cli_config(tmp_path, loopback_cfg(tmp_path, key=False))
    assert main([*argv, "-c", cfg_file, "--port", "9"]) == 2
    assert capsys.readouterr().err.startswith("tailctl: ")


@pytest.mark.parametrize(
    ("status", "error"),
    [({"log": "x" * 3000}, "status too large"), ({"obj": object()}, "status not JSON")],
)
def test_a_status_that_cannot_be_sent_becomes_an_error_reply(tmp_path, status, error) -> None:
    running = Running(loopback_cfg(tmp_path), status=status)
    try:
        with TailClient(*running.server.address, key=KEY) as tail:
            reply = tail.status()
        assert reply["error"] == error and running.server.internal_errors == 0
    finally:
        running.stop()
