"""`tailctl recording repair`: a file a crash cut short becomes a complete, indexed one that
the reference reader seeks (``SeekingReader``) with every message the stream reader got from
the cut file; the original is kept; files it cannot help are named in one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.writer import CompressionType, Writer
from test_mcap import CUTS, _chunk, _write, cut_file

from tailctl.cli import main
from tailctl.telemetry.mcap import read_mcap
from tailctl.telemetry.mcap_repair import repair


def _seek_all(path: Path) -> tuple[list[tuple[int, int, bytes]], object]:
    """Every message through the reference indexed reader (CRCs checked), and the summary."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        got = [(m.channel_id, m.log_time, m.data) for _s, _c, m in reader.iter_messages()]
        summary = reader.get_summary()
        assert {m.name for m in reader.iter_metadata()} == {"info"}
        assert [a.data for a in reader.iter_attachments()] == [b"a: 1\n"]
    return got, summary


@pytest.mark.parametrize("cut", list(CUTS))
def test_a_cut_file_is_rewritten_whole_and_indexed(tmp_path: Path, cut: str) -> None:
    crashed = cut_file(tmp_path, cut)
    out = tmp_path / "repaired.mcap"
    with open(out, "wb") as f:
        report = repair(crashed, f)
    expected = [m for k in range(CUTS[cut]) for m in _chunk(k)]
    assert (report.messages, report.chunks) == (len(expected), CUTS[cut])
    assert report.stopped  # it says where the data stopped
    got, summary = _seek_all(out)
    assert got == sorted(expected, key=lambda m: m[1])  # log-time order, none lost
    assert summary.statistics.message_count == len(expected)
    assert len(summary.chunk_indexes) == CUTS[cut]
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
    with open(out, "rb") as f:  # the stream reader now reaches the footer without an error
        streamed = [
            (m.channel_id, m.log_time, m.data)
            for _s, _c, m in NonSeekingReader(f).iter_messages(log_time_order=False)
        ]
    assert streamed == expected
    assert read_mcap(out).truncated == ""


def test_a_complete_file_comes_back_byte_for_byte(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 3)
    with open(tmp_path / "again.mcap", "wb") as f:
        report = repair(path, f)
    assert report.stopped == "" and report.messages == 12
    assert (tmp_path / "again.mcap").read_bytes() == path.read_bytes()


def test_a_damaged_chunk_ends_the_repaired_file(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, 3)
    data = bytearray(path.read_bytes())
    data[data.index(b'{"k": 1, "i": 1}') + 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with open(tmp_path / "out.mcap", "wb") as f:
        report = repair(bad, f)
    assert "CRC" in report.stopped and report.chunks == 1
    assert _seek_all(tmp_path / "out.mcap")[0] == _chunk(0)


def test_a_cut_file_of_the_reference_writer_is_repaired_too(tmp_path: Path) -> None:
    """Its schemas and channels sit inside the chunks: the summary still gets them."""
    path = tmp_path / "ref.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE, chunk_size=200)
        writer.start(library="reference")
        schema = writer.register_schema("S", "jsonschema", b"{}")
        channel = writer.register_channel("/r", "json", schema)
        for i in range(30):
            writer.add_message(channel, 1000 + i, json.dumps({"i": i}).encode(), 1000 + i)
        writer.finish()
    whole = path.read_bytes()
    cut = tmp_path / "ref-cut.mcap"
    cut.write_bytes(whole[: whole.index(b'{"i": 20}')])  # inside a chunk: no summary left
    out = tmp_path / "out.mcap"
    with open(out, "wb") as f:
        report = repair(cut, f)
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        stamps = [m.log_time for _s, _c, m in reader.iter_messages()]
        topics = {c.topic for c in reader.get_summary().channels.values()}
    assert topics == {"/r"} and stamps == list(range(1000, 1000 + report.messages))
    assert 10 <= report.messages < 20


# ------------------------------------------------------------------------------ the verb


def test_the_verb_repairs_in_place_and_keeps_the_original(tmp_path: Path, capsys) -> None:
    folder = tmp_path / "rec"
    folder.mkdir()
    crashed = cut_file(tmp_path, "mid-chunk")
    original = crashed.read_bytes()
    crashed.rename(folder / "recording.mcap")
    assert main(["recording", "repair", str(folder)]) == 0  # the recording's folder will do
    line = capsys.readouterr().out
    assert "8 messages in 2 chunks, indexed" in line and "recording.mcap.orig" in line
    assert (folder / "recording.mcap.orig").read_bytes() == original
    assert len(_seek_all(folder / "recording.mcap")[0]) == 8
    assert sorted(p.name for p in folder.iterdir()) == ["recording.mcap", "recording.mcap.orig"]
    # Again: the kept original is not overwritten, nothing else changes.
    repaired = (folder / "recording.mcap").read_bytes()
    assert main(["recording", "repair", str(folder / "recording.mcap")]) == 2
    assert "recording.mcap.orig exists" in capsys.readouterr().err
    assert (folder / "recording.mcap").read_bytes() == repaired


def test_the_verb_writes_elsewhere_with_out(tmp_path: Path, capsys) -> None:
    crashed = cut_file(tmp_path, "mid-index")
    original = crashed.read_bytes()
    out = tmp_path / "fixed.mcap"
    assert main(["recording", "repair", str(crashed), "--out", str(out)]) == 0
    assert "12 messages in 3 chunks, indexed; cut short: record at byte" in capsys.readouterr().out
    assert crashed.read_bytes() == original and len(_seek_all(out)[0]) == 12
    assert main(["recording", "repair", str(crashed), "--out", str(out)]) == 2
    assert "exists (not overwritten)" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"PK\x03\x04 a zip file", "not an MCAP file"),
        (b"", "not an MCAP file"),
        (b"\x89MCAP0\r\n\x01\x00", "cut off at byte 8"),  # a magic, then half a header
    ],
)
def test_the_verb_names_a_file_it_cannot_repair(
    tmp_path: Path, capsys, content: bytes, message: str
) -> None:
    path = tmp_path / "recording.mcap"
    path.write_bytes(content)
    assert main(["recording", "repair", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and err.startswith("tailctl: recording repair:")
    assert [p.name for p in tmp_path.iterdir()] == ["recording.mcap"]  # no .orig, no .tmp
    assert path.read_bytes() == content


def test_the_verb_names_a_missing_file(tmp_path: Path, capsys) -> None:
    assert main(["recording", "repair", str(tmp_path / "nothing")]) == 2
    assert "no .mcap file or recording folder" in capsys.readouterr().err


def test_compressed_chunks_are_refused_and_the_file_left_as_it_was(tmp_path: Path, capsys) -> None:
    path = tmp_path / "z.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.LZ4)
        writer.start()
        channel = writer.register_channel("/z", "json", writer.register_schema("Z", "", b""))
        writer.add_message(channel, 1, b"{}", 1)
        writer.finish()
    before = path.read_bytes()
    assert main(["recording", "repair", str(path)]) == 2
    assert "'lz4' chunks are not supported" in capsys.readouterr().err
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["z.mcap"]
