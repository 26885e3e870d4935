"""Recording format 2 (MCAP): the recorder's rows come back bit for bit, the header rides
as MCAP metadata, a crash-cut file reads to its last chunk, and format-1 recordings convert
to the same columns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from tailctl.cli import main
from tailctl.telemetry.channels import TOPICS
from tailctl.telemetry.recorder import Recorder, RecordingError, is_recording, read_recording
from tailctl.telemetry.recording import TICK_COLUMNS
from tailctl.telemetry.recording_mcap import convert


def _row(i: int, t: float) -> dict:
    return {
        "t": t,
        "tick": i,
        "kpa": np.full(10, 100.0 + i / 3),
        "setpoint": np.full(10, np.nan) if i % 3 == 0 else np.arange(10.0) + i,
        "valves": (1 << (i % 20)),
        "target": (float(i) / 7, -float(i)),
        "state": i % 6,
        "mocap": (np.nan, np.nan) if i % 2 else (1.0 * i, 2.0 * i),
    }


def _record(path: Path, fmt: str, n: int = 40, chunk_s: float = 0.2) -> Recorder:
    header = {"config": {"control": {"rate_hz": 50.0}}, "protocol": "paper", "set_index": 4}
    with Recorder(path, header=header, chunk_s=chunk_s, rate_hz=50, format=fmt) as rec:
        for i in range(n):
            t = 100.0 + i * 0.02
            extras = {"estimate": (i, i + 1.5), "reason": f"r{i // 10}", "lateness_us": i / 9}
            rec.tick_row(**_row(i, t), **(extras if fmt == "mcap" else {}))
            if i % 4 == 0:
                rec.mocap_row(t + 0.003, (i + 0.25, -i - 0.5))
    return rec


def test_mcap_round_trip_bit_for_bit(tmp_path: Path) -> None:
    rec = _record(tmp_path / "r", "mcap")
    assert rec.error is None and rec.chunks_written == 4
    assert (tmp_path / "r" / "recording.mcap").is_file() and is_recording(tmp_path / "r")
    r = read_recording(tmp_path / "r")
    assert r.truncated == "" and len(r) == 40
    for name in TICK_COLUMNS:
        expected = np.array([_row(i, 100.0 + i * 0.02)[name] for i in range(40)])
        assert r.ticks[name].dtype == np.dtype(TICK_COLUMNS[name][0])
        np.testing.assert_array_equal(r.ticks[name], expected.astype(r.ticks[name].dtype))
    assert r.ticks["reason"][15] == "r1" and r.ticks["estimate"][3].tolist() == [3.0, 4.5]
    assert r.ticks["lateness_us"][5] == 5 / 9
    assert r.mocap["yz"][2].tolist() == [8.25, -8.5] and len(r.mocap["t"]) == 10
    assert r.header["protocol"] == "paper" and r.header["set_index"] == 4
    assert r.header["version"] == 2


def _not_json(constant: str) -> None:
    raise ValueError(f"{constant} is not JSON")


def test_the_reference_reader_sees_the_channels_metadata_and_config(tmp_path: Path) -> None:
    _record(tmp_path / "r", "mcap")
    with open(tmp_path / "r" / "recording.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = [m.data for _s, _c, m in reader.iter_messages()]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert len(messages) == 40 * 8 + 10
    for data in messages:  # strict JSON for other tools: no NaN/Infinity, null instead
        json.loads(data, parse_constant=_not_json)
    assert set(topics) == {t.topic for t in TOPICS}
    assert all(s.encoding == "jsonschema" for s in topics.values())
    assert metadata["tailctl-recording"]["protocol"] == '"paper"'
    assert metadata["tailctl-recording"]["set_index"] == "4"
    assert yaml.safe_load(attachments["config.yaml"]) == {"control": {"rate_hz": 50.0}}


def test_a_crash_cut_recording_reads_to_its_last_chunk(tmp_path: Path) -> None:
    _record(tmp_path / "r", "mcap")
    whole = (tmp_path / "r" / "recording.mcap").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    # Where a SIGKILL leaves the file: in the middle of the third chunk, nothing after it.
    third = whole.index(b'"tick":20,')
    (cut / "recording.mcap").write_bytes(whole[: third + 100])
    r = read_recording(cut)
    assert r.truncated and len(r) == 20  # two whole chunks of 10 ticks
    assert r.ticks["tick"].tolist() == list(range(20))


def test_format_1_converts_to_the_same_columns(tmp_path: Path, capsys) -> None:
    _record(tmp_path / "old", "npz")
    out = tmp_path / "old.mcap"
    assert main(["recording", "convert", str(tmp_path / "old"), str(out)]) == 0
    assert "40 ticks, 10 mocap" in capsys.readouterr().out
    old, new = read_recording(tmp_path / "old"), read_recording(out)
    for name in TICK_COLUMNS:
        np.testing.assert_array_equal(new.ticks[name], old.ticks[name])
    for name in ("t", "yz"):
        np.testing.assert_array_equal(new.mocap[name], old.mocap[name])
    assert np.isnan(new.ticks["lateness_us"]).all()  # format 1 did not record it
    assert new.header["protocol"] == "paper" and new.header["version"] == 2
    with open(out, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) == 4  # one per old chunk
    assert main(["recording", "convert", str(tmp_path / "old"), str(out)]) == 2  # no overwrite


def test_convert_names_a_folder_that_is_no_recording(tmp_path: Path, capsys) -> None:
    assert main(["recording", "convert", str(tmp_path), str(tmp_path / "x.mcap")]) == 2
    assert "header.json" in capsys.readouterr().err


def test_a_foreign_mcap_file_is_refused(tmp_path: Path) -> None:
    recording = read_recording(_record(tmp_path / "r", "npz").path)
    convert(recording, tmp_path / "x.mcap")
    data = (tmp_path / "x.mcap").read_bytes().replace(b"tailctl-recording", b"someone-elses-rec")
    (tmp_path / "y.mcap").write_bytes(data)
    with pytest.raises(RecordingError, match="not a tailctl recording"):
        read_recording(tmp_path / "y.mcap")


def test_a_row_the_writer_cannot_encode_is_kept_as_the_error(tmp_path: Path) -> None:
    """The writer thread never dies silently: what stopped it is in ``error``."""
    rec = Recorder(tmp_path / "r", chunk_s=0.02)
    rec.tick_row(**_row(0, 0.0))
    rec.tick_row(**{**_row(1, 0.02), "state": 99})  # no such state: cannot be named
    rec.tick_row(**_row(2, 0.04))
    rec.close()
    assert isinstance(rec.error, IndexError) and rec.chunks_written == 1
    assert read_recording(tmp_path / "r").ticks["tick"].tolist() == [0]
