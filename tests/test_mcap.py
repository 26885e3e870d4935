"""Our MCAP writer against the reference reader (``mcap``), and our reader on cut-off and
damaged files."""

from __future__ import annotations

import io
import json
import shutil
import struct
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError as ReferenceError
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.records import MessageIndex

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
        assert isinstance(reader, SeekingReader)  # the indexed path: footer, then summary
        summary = reader.get_summary()
        assert summary is not None
        stats = summary.statistics
        assert (stats.message_count, stats.schema_count, stats.channel_count) == (12, 2, 2)
        assert (stats.attachment_count, stats.metadata_count, stats.chunk_count) == (1, 1, 3)
        assert (stats.message_start_time, stats.message_end_time) == (10**9, 3 * 10**9 + 5 * 10**6)
        assert stats.channel_message_counts == {1: 9, 2: 3}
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


def _record_at(f: io.BufferedReader, offset: int) -> tuple[int, bytes]:
    f.seek(offset)
    opcode, length = struct.unpack("<BQ", f.read(9))
    return opcode, f.read(length)


def test_each_chunk_is_followed_by_a_message_index_per_channel(tmp_path: Path) -> None:
    """What indexed readers (Foxglove's McapIndexedReader) seek by: the chunk index points at
    one Message Index record per channel right after its chunk, and each entry at a message
    of that log time inside the chunk's records."""
    path = tmp_path / "x.mcap"
    _write(path, 3)
    with open(path, "rb") as f:
        chunk_indexes = make_reader(f).get_summary().chunk_indexes
        for k, ci in enumerate(chunk_indexes):
            assert ci.message_index_offsets.keys() == {1, 2}
            assert min(ci.message_index_offsets.values()) == ci.chunk_start_offset + ci.chunk_length
            opcode, chunk = _record_at(f, ci.chunk_start_offset)
            assert opcode == 0x06 and ci.chunk_length == 9 + len(chunk)
            records = chunk[8 + 8 + 8 + 4 + 4 + 8 :]  # times, size, crc, "" compression, length
            found, size = {}, 0
            for channel_id, offset in ci.message_index_offsets.items():
                opcode, body = _record_at(f, offset)
                assert opcode == 0x07
                index = MessageIndex.read(
                    ReadDataStream(io.BytesIO(body))
                )  # the reference's parser
                assert index.channel_id == channel_id
                size += 9 + len(body)
                for log_time, at in index.records:
                    assert records[at] == 0x05  # a Message record starts there
                    cid, _seq, stamp = struct.unpack_from("<HIQ", records, at + 9)
                    assert (cid, stamp) == (channel_id, log_time)
                    found.setdefault(cid, []).append(stamp)
            assert ci.message_index_length == size
            expected = {}
            for cid, stamp, _data in _chunk(k):
                expected.setdefault(cid, []).append(stamp)
            assert found == expected


def test_our_reader_reads_what_we_wrote(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 2)
    contents = read_mcap(path)
    assert contents.truncated == ""
    assert [m for m in contents.messages] == _chunk(0) + _chunk(1)
    assert contents.metadata["info"]["set_index"] == "3"
    assert contents.attachments["config.yaml"] == b"a: 1\n"
    assert [c.topic for c in contents.channels.values()] == ["/a", "/b"]


def cut_file(tmp_path: Path, cut: str) -> Path:
    """What a SIGKILL or a power cut leaves of three chunks: no DataEnd, no summary, maybe
    the last chunk's message indexes or the chunk itself half written."""
    path = tmp_path / "x.mcap"
    writer = _write(path, 3, close=False)  # the writer never closes: the process died
    whole = path.read_bytes()
    writer._f.close()
    last_chunk = whole.rindex(b'{"k": 2, "i": 0}')
    ends = {"after-chunk": len(whole), "mid-index": len(whole) - 20, "mid-chunk": last_chunk}
    crashed = tmp_path / f"crashed-{cut}.mcap"
    crashed.write_bytes(whole[: ends[cut]])
    return crashed


#: Whole chunks left by each cut.
CUTS = {"after-chunk": 3, "mid-index": 3, "mid-chunk": 2}


@pytest.mark.parametrize("cut", list(CUTS))
def test_a_file_cut_short_reads_back_to_its_last_whole_chunk(tmp_path: Path, cut: str) -> None:
    crashed = cut_file(tmp_path, cut)
    contents = read_mcap(crashed)
    expected = CUTS[cut]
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


def test_the_writers_memory_does_not_grow_with_the_chunks(tmp_path: Path) -> None:
    """The chunk indexes wait on disk: 2,000 more chunks (half an hour of a recording) cost
    the writer no memory, nor does closing, and the summary still indexes every chunk."""
    import tracemalloc

    writer = McapWriter(tmp_path / "long.mcap", CHANNELS, "test", durable=False)
    tracemalloc.start()
    for k in range(100):
        writer.write_chunk(_chunk(k))
    before = tracemalloc.get_traced_memory()[0]
    for k in range(100, 2100):
        writer.write_chunk(_chunk(k))
    grown = tracemalloc.get_traced_memory()[0] - before
    spilled = writer._chunk_indexes.tell()
    tracemalloc.reset_peak()
    writer.close()
    close_peak = tracemalloc.get_traced_memory()[1] - before
    tracemalloc.stop()
    assert grown < 8_000  # in memory, 2,000 chunk indexes were ≈ 250 kB
    # Closing copies them in blocks: read whole and joined, closing took ≈ 3× their size.
    assert spilled > 150_000 and close_peak < 100_000, (spilled, close_peak)
    with open(tmp_path / "long.mcap", "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 2100
    assert summary.statistics is not None and summary.statistics.message_count == 4 * 2100
    assert list(tmp_path.iterdir()) == [tmp_path / "long.mcap"]
