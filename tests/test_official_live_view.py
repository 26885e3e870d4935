"""`tailctl run --sim` checked with Foxglove's own libraries: ``@foxglove/ws-protocol``'s
``FoxgloveClient`` gets serverInfo and the channels, subscribes to every one and gets
messages whose payloads are JSON with their schemas' fields; the run's recording opens with
``McapIndexedReader`` after SIGTERM, and after SIGKILL once `tailctl recording repair` has
rewritten it, with every message the stream reader finds in the cut file."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from official_js import node_json
from test_daemon_process import Daemon
from test_official_readers import assert_indexed_reads_all
from test_viz_live import VIZ

from tailctl.cli import main
from tailctl.telemetry.channels import MOCAP_TOPIC, TICK_TOPICS, TOPICS

RECORDED = {t.topic for t in TOPICS}


def test_foxglove_client_sees_every_channel_and_its_fields(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    daemon = Daemon(tmp_path, extra_args=["--record", str(rec)], cfg=VIZ)
    try:
        port = int(daemon.wait_event("viz.listening")["address"].rsplit(":", 1)[1])
        # Until 100 pressure messages arrived (2 s of ticks); 60 s only bounds a hang.
        seen = node_json("live_view.mjs", f"ws://127.0.0.1:{port}", "100", "60")
    finally:
        code = daemon.finish()
    assert code == 0
    assert seen["serverInfo"]["name"] == "tailctl" and seen["errors"] == []
    advertised = {c["topic"] for c in seen["channels"]}
    assert advertised >= RECORDED
    assert all(
        (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema") for c in seen["channels"]
    )
    assert set(seen["topics"]) == advertised  # every channel was subscribed
    assert seen["topics"]["/tail/pressure"] >= 100
    assert all(seen["topics"][t] > 0 for t in RECORDED), seen["topics"]
    assert seen["notJson"] == 0 and seen["missing"] == {}  # every schema field in every payload
    # Stopped with SIGTERM: the recording is complete and Foxglove's reader opens it with a
    # message a tick on each tick topic (the mocap samples counted by the stream reader).
    ticks = next(e for e in daemon.events if e.get("event") == "daemon.stop")["ticks"]
    mocap = node_json("mcap_read.mjs", "stream", str(rec / "recording.mcap"))["topics"]
    expected = {
        **{t.topic: ticks for t in TICK_TOPICS},
        MOCAP_TOPIC.topic: mocap[MOCAP_TOPIC.topic],
    }
    assert_indexed_reads_all(rec / "recording.mcap", expected)


def test_a_recording_cut_by_sigkill_is_repaired_for_the_indexed_reader(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    daemon = Daemon(tmp_path, extra_args=["--record", str(rec)], cfg={"viz": {"enabled": False}})
    path = rec / "recording.mcap"
    try:
        daemon.wait_event("state")
        deadline = time.monotonic() + 60.0  # bounds a hang only
        while path.stat().st_size < 200_000 and time.monotonic() < deadline:  # ≥ 2 chunks
            time.sleep(0.1)
        daemon.proc.send_signal(signal.SIGKILL)
    finally:
        code = daemon.finish()
    assert code == -signal.SIGKILL
    streamed = node_json("mcap_read.mjs", "stream", str(path))
    assert not streamed["complete"] and set(streamed["topics"]) == RECORDED
    assert main(["recording", "repair", str(rec)]) == 0
    got = assert_indexed_reads_all(path, streamed["topics"])
    ticks = {n for t, n in got["topics"].items() if t != MOCAP_TOPIC.topic}
    assert len(ticks) == 1 and ticks.pop() >= 100  # whole chunks of ticks, every topic alike
