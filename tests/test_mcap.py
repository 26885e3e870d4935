"""Our MCAP writer against the reference reader (``mcap``), and our reader on cut-off and
damaged files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mcap.exceptions import McapError as ReferenceError
from mcap.reader import NonSeekingReader, make_reader

from tailctl.telemetry.mcap import ChannelSpec, McapError, McapWriter, read_mcap

CHANNELS = [
    ChannelSpec(1, "/a", "A", json.dumps({"type": "object"})),
    ChannelSpec(2, "/b", "B", json.dumps({"type": "object"})),
]


def _chunk(k: int) -> list[tuple[int, int, bytes]]:
    """Chunk k: three messages on /a and one on /b, 1 ms apart."""
    base = 1_000_000_000 * (k + 1)
    msgs = [(1, base + i * 1_000_000, json.dumps({"k": k, "i": i}).encode()) for i in range(3)]
    return [*msgs, (2, base + 5_000_000, json.dumps({"k": k}).encode())]


def _write(path: Path, chunks: int, close: bool = True) -> McapWriter:
    writer = McapWriter(path, CHANNELS, "test")
    writer.metadata("info", {"protocol": "paper", "set_index": "3"})
    writer.attachment("config.yaml", "application/yaml", b"a: 1\n", 5)
    for k in range(chunks):
        writer.write_chunk(_chunk(k))
    if close:
        writer.close()
    return writer


def test_reference_reader_opens_a_closed_file_with_its_index(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 3)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == 12
        assert summary.statistics.channel_message_counts == {1: 9, 2: 3}
        assert len(summary.chunk_indexes) == 3
        assert {c.topic for c in summary.channels.values()} == {"/a", "/b"}
        assert {s.name for s in summary.schemas.values()} == {"A", "B"}
        got = [(ch.topic, m.log_time, json.loads(m.data)) for _s, ch, m in reader.iter_messages()]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert got[0] == ("/a", 1_000_000_000, {"k": 0, "i": 0})
    assert len(got) == 12 and [t for _, t, _ in got] == sorted(t for _, t, _ in got)
    assert metadata == {"info": {"protocol": "paper", "set_index": "3"}}
    assert attachments == {"config.yaml": b"a: 1\n"}
    # The CRCs are real: the reference stream reader validates the data section's too.
    with open(path, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 12


def test_our_reader_reads_what_we_wrote(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 2)
    contents = read_mcap(path)
    assert contents.truncated == ""
    assert [m for m in contents.messages] == _chunk(0) + _chunk(1)
    assert contents.metadata["info"]["set_index"] == "3"
    assert contents.attachments["config.yaml"] == b"a: 1\n"
    assert [c.topic for c in contents.channels.values()] == ["/a", "/b"]


@pytest.mark.parametrize("cut", ["after-chunk", "mid-chunk"])
def test_a_file_cut_short_reads_back_to_its_last_whole_chunk(tmp_path: Path, cut: str) -> None:
    """What a SIGKILL or a power cut leaves: no DataEnd, no summary, maybe half a chunk."""
    path = tmp_path / "x.mcap"
    writer = _write(path, 3, close=False)  # the writer never closes: the process died
    whole = path.read_bytes()
    writer._f.close()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(whole if cut == "after-chunk" else whole[:-40])
    contents = read_mcap(crashed)
    expected = 3 if cut == "after-chunk" else 2
    assert contents.messages == [m for k in range(expected) for m in _chunk(k)]
    assert contents.truncated  # says why it stopped
    # The reference reader, walking the file (it has no summary to seek), yields the same
    # messages, then raises at the cut (EndOfFile, or an error on the half record).
    got = []
    with open(crashed, "rb") as f, pytest.raises(ReferenceError):
        for _s, _ch, m in NonSeekingReader(f).iter_messages(log_time_order=False):
            got.append((m.channel_id, m.log_time, m.data))
    assert got == contents.messages


def test_a_damaged_chunk_is_named_not_returned(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 2)
    data = bytearray(path.read_bytes())
    at = data.index(b'{"k": 1, "i": 1}')
    data[at + 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    contents = read_mcap(bad)
    assert contents.messages == _chunk(0)
    assert "CRC" in contents.truncated


def test_not_mcap_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"PK\x03\x04 a zip file")
    with pytest.raises(McapError, match="not an MCAP file"):
        read_mcap(path)


def test_writer_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 1)
    copy = tmp_path / "copy.mcap"
    shutil.copy(path, copy)
    with pytest.raises(FileExistsError):
        McapWriter(path, CHANNELS, "test")
    assert path.read_bytes() == copy.read_bytes()
