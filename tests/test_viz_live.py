"""Acceptance of the live view and MCAP recording, against `tailctl run --sim` as a process:
a Foxglove WebSocket client (`tailctl.bench.foxglove_client`, written from the public
``foxglove.websocket.v1`` spec) gets serverInfo, the channels and 50 Hz pressures; the
shipped layout plots only advertised topics; recordings open with the reference ``mcap``
reader, indexed after SIGTERM and walked front to back after SIGKILL."""

from __future__ import annotations

import json
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from test_daemon_process import SETPOINTS, Daemon

from tailctl.bench.foxglove_client import FoxgloveClient
from tailctl.cli import main
from tailctl.net.client import TailClient
from tailctl.net.protocol import Command
from tailctl.telemetry.recorder import read_recording

TOPICS = {
    "/tail/pressure",
    "/tail/setpoint",
    "/tail/valves",
    "/tail/target",
    "/tail/tip",
    "/tail/mocap",
    "/tail/state",
    "/tail/loop",
    "/tail/drops",
}
# viz.enabled is left null: `run --sim` turns the live view on by default.
VIZ = {"viz": {"bind": "127.0.0.1", "port": 0}}
WINDOW_S = 3.0


def _viz_port(daemon: Daemon) -> int:
    return int(daemon.wait_event("viz.listening")["address"].rsplit(":", 1)[1])


def _layout_topics(capsys: pytest.CaptureFixture[str]) -> set[str]:
    """Every topic a panel of `tailctl viz layout` plots (message path = topic + fields)."""
    assert main(["viz", "layout"]) == 0
    shipped = json.loads(capsys.readouterr().out)
    found = set()
    for panel in shipped["configById"].values():
        paths = [p["value"] for p in panel["paths"]]
        if "xAxisPath" in panel:
            paths.append(panel["xAxisPath"]["value"])
        found.update(p.split(".", 1)[0] for p in paths)
    assert {p.split("!")[0] for p in shipped["configById"]} == {"Plot", "StateTransitions"}
    return found


def _until_status(client: FoxgloveClient) -> dict:
    """The next status message (data frames of the subscription may come first)."""
    for _ in range(500):
        got = client.message()
        if isinstance(got, dict) and got.get("op") == "status":
            return got
    raise AssertionError("no status message")


def test_foxglove_client_gets_channels_and_pressures_at_50_hz(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "rec"
    daemon = Daemon(tmp_path, extra_args=["--record", str(rec)], cfg=VIZ)
    try:
        with FoxgloveClient("127.0.0.1", _viz_port(daemon)) as client:
            info = client.recv_json()
            assert info["op"] == "serverInfo" and info["name"] == "tailctl"
            advert = client.recv_json()
            assert advert["op"] == "advertise"
            channels = {c["topic"]: c for c in advert["channels"]}
            assert set(channels) == TOPICS | {"/tail/daemon"}  # the recorded ones + status
            for c in channels.values():
                assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema")
                assert json.loads(c["schema"])["type"] == "object"
            plotted = _layout_topics(capsys)
            assert len(plotted) >= 7 and plotted <= set(channels), plotted - set(channels)

            pressure = channels["/tail/pressure"]["id"]
            (sub_id,) = client.subscribe([pressure])
            first = client.message()  # the stream has started
            assert isinstance(first, tuple) and first[0] == sub_id
            # One message per tick: count over a measured window. 45 Hz leaves 10 % for
            # ticks the loaded 2-core CI machine makes the loop skip (each is counted).
            count, stamps, t0 = 0, [], time.monotonic()
            while time.monotonic() - t0 < WINDOW_S:
                got = client.message()
                assert isinstance(got, tuple) and got[0] == sub_id  # only what was asked for
                body = json.loads(got[2])
                assert len(body["kpa"]) == 10 and all(90 < v < 115 for v in body["kpa"])
                stamps.append(got[1])
                count += 1
            rate = count / (time.monotonic() - t0)
            assert rate >= 45.0, rate
            assert stamps == sorted(stamps)  # ns timestamps, in order
            assert abs(stamps[-1] / 1e9 - time.time()) < 5.0  # wall clock, as Foxglove shows

            client.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": 999}]})
            assert "no channel 999" in _until_status(client)["message"]
            client.send(0x1, b"{not json")
            assert "bad message" in _until_status(client)["message"]
        status = daemon_status(daemon)
        assert status["viz"]["rejected"] == 2 and status["viz"]["dropped"] == 0
        assert status["state"] == "IDLE" and status["overruns"] == status["skipped"]
    finally:
        code = daemon.finish()
    assert code == 0
    # Stopped cleanly, the recording is indexed: the reference reader seeks it.
    with open(rec / "recording.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
    assert summary is not None and summary.chunk_indexes
    counts = summary.statistics.channel_message_counts
    assert {summary.channels[i].topic for i, n in counts.items() if n > 0} == TOPICS


def daemon_status(daemon: Daemon) -> dict:
    with TailClient("127.0.0.1", daemon.port()) as client:
        return client.status()


def test_a_non_websocket_request_gets_400(tmp_path: Path) -> None:
    daemon = Daemon(tmp_path, cfg=VIZ)
    try:
        with socket.create_connection(("127.0.0.1", _viz_port(daemon)), timeout=5) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(200).startswith(b"HTTP/1.1 400 ")
        before = daemon_status(daemon)
        time.sleep(0.3)
        after = daemon_status(daemon)
        assert after["ticks"] > before["ticks"] and after["viz"]["rejected"] == 1
    finally:
        assert daemon.finish() == 0


def test_sigkill_after_6_s_reads_back_5_s_with_the_reference_reader(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    daemon = Daemon(tmp_path, extra_args=["--record", str(rec)], cfg={"viz": {"enabled": False}})
    try:
        port = daemon.port()
        daemon.wait_event("state")  # the first tick: recording has begun
        started = time.monotonic()
        with TailClient("127.0.0.1", port) as client:
            client.command(Command.RESUME)
            stop = threading.Event()

            def stream() -> None:
                while not stop.wait(0.02):
                    client.pressure(SETPOINTS)

            sender = threading.Thread(target=stream)
            sender.start()
            time.sleep(6.0 - (time.monotonic() - started))
            daemon.proc.send_signal(signal.SIGKILL)
            stop.set()
            sender.join()
    finally:
        code = daemon.finish()
    assert code == -signal.SIGKILL
    pressures, topics = [], set()
    with open(rec / "recording.mcap", "rb") as f, pytest.raises(McapError):
        # No summary after a kill: walk the file; it raises where the data stops.
        for _schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
            topics.add(channel.topic)
            if channel.topic == "/tail/pressure":
                pressures.append(json.loads(message.data))
    assert topics == TOPICS
    ticks = [p["tick"] for p in pressures]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # whole chunks, no gap
    assert len(ticks) >= 250, len(ticks)  # ≥ 5 s at 50 Hz: at most the open chunk was lost
    recording = read_recording(rec)  # our reader agrees and says why it stopped
    assert len(recording) == len(ticks) and recording.truncated
    assert (recording.ticks["state"] == 2).any()
