"""Recordings checked with the official MCAP readers, the acceptance of issue 30: a clean
recording, a `recording convert` output of a format-1 recording and a repaired cut recording
each open with ``@mcap/core``'s ``McapIndexedReader`` (what the Foxglove app opens files
with) and with the Python ``mcap`` package's indexed ``SeekingReader``, and every message
written comes back; the stream readers of both read a cut file up to its last chunk."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from official_js import node_json, run_node
from test_recording_mcap import _record

from tailctl.cli import main
from tailctl.telemetry.channels import MOCAP_TOPIC, TICK_TOPICS


def _written(ticks: int, mocap: int) -> dict[str, int]:
    """Messages per topic for this many tick rows and mocap samples."""
    return {**{t.topic: ticks for t in TICK_TOPICS}, MOCAP_TOPIC.topic: mocap}


def _python_readers(path: Path) -> tuple[Counter, Counter]:
    """Messages per topic through the reference package's indexed and stream readers."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        seeking = Counter(c.topic for _s, c, _m in reader.iter_messages())
    with open(path, "rb") as f:
        streamed = Counter(c.topic for _s, c, _m in NonSeekingReader(f).iter_messages())
    return seeking, streamed


def assert_indexed_reads_all(
    path: Path, expected: dict[str, int], chunks: int | None = None
) -> dict:
    """McapIndexedReader opens the file and yields every message, in log-time order, each
    JSON; the summary's statistics count the same (and ``chunks`` chunks, if given)."""
    got = node_json("mcap_read.mjs", "indexed", str(path))
    assert got["topics"] == expected
    assert got["messages"] == sum(expected.values()) and got["notJson"] == 0 and got["ordered"]
    stats = got["statistics"]
    assert stats["channelMessageCounts"] == expected
    assert stats["messageCount"] == sum(expected.values())
    assert stats["chunkCount"] == got["chunkIndexes"] == (chunks or got["chunkIndexes"]) > 0
    assert (stats["channelCount"], stats["schemaCount"]) == (len(expected), len(expected))
    assert got["metadata"] == ["tailctl-recording"] and got["attachments"] == ["config.yaml"]
    assert _python_readers(path) == (Counter(expected), Counter(expected))
    return got


def test_a_clean_recording_opens_with_the_indexed_readers(tmp_path: Path) -> None:
    rec = _record(tmp_path / "r", "mcap")  # 40 ticks, 10 mocap samples, chunks of 0.2 s
    assert rec.error is None
    got = assert_indexed_reads_all(tmp_path / "r" / "recording.mcap", _written(40, 10), 4)
    assert got["library"].startswith("tailctl ")


def test_a_converted_format_1_recording_opens_with_the_indexed_readers(tmp_path: Path) -> None:
    _record(tmp_path / "old", "npz")
    out = tmp_path / "old.mcap"
    assert main(["recording", "convert", str(tmp_path / "old"), str(out)]) == 0
    assert_indexed_reads_all(out, _written(40, 10), 4)


def test_a_repaired_cut_recording_opens_with_the_indexed_readers(tmp_path: Path) -> None:
    _record(tmp_path / "r", "mcap")
    path = tmp_path / "r" / "recording.mcap"
    whole = path.read_bytes()
    cut = whole[: whole.index(b'"tick":20,') + 100]  # killed in the third chunk
    path.write_bytes(cut)
    kept = _written(20, 5)  # two whole chunks: ticks 0-19 and the mocap samples among them
    # The cut file: the stream readers walk it to its last whole chunk; the indexed reader
    # (Foxglove's way in) cannot open it.
    streamed = node_json("mcap_read.mjs", "stream", str(path))
    assert streamed["topics"] == kept and not streamed["complete"]
    refused = run_node("mcap_read.mjs", "indexed", str(path))
    assert refused.returncode != 0 and "magic" in refused.stderr
    got = Counter()
    with open(path, "rb") as f, pytest.raises(McapError):  # raised where the data stops
        for _s, channel, _m in NonSeekingReader(f).iter_messages(log_time_order=False):
            got[channel.topic] += 1
    assert got == Counter(kept)

    assert main(["recording", "repair", str(tmp_path / "r")]) == 0
    assert_indexed_reads_all(path, kept, 2)
    assert (tmp_path / "r" / "recording.mcap.orig").read_bytes() == cut
