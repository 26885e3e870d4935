"""The recorder's format-1 chunk files round-trip, seal by time, and survive a partial write
(format 2, MCAP, is tested in test_recording_mcap.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tailctl.telemetry.recorder import Recorder, RecordingError, read_recording


def _row(i: int, t: float) -> dict:
    return {
        "t": t,
        "tick": i,
        "kpa": np.full(10, 100.0 + i),
        "setpoint": np.arange(10, dtype=float) + i,
        "valves": (1 << (i % 20)),
        "target": (float(i), -float(i)),
        "state": i % 6,
        "mocap": (np.nan, np.nan) if i % 2 else (1.0 * i, 2.0 * i),
    }


def test_round_trip_and_one_chunk_per_chunk_s(tmp_path):
    rec_dir = tmp_path / "rec"
    with Recorder(rec_dir, header={"note": "unit"}, chunk_s=0.1, rate_hz=50, format="npz") as rec:
        for i in range(25):  # 0.5 s at 50 Hz
            rec.tick_row(**_row(i, 10.0 + i * 0.02))
            if i % 5 == 0:
                rec.mocap_row(10.0 + i * 0.02 + 0.001, (i, i + 0.5))
    tick_files = sorted(p.name for p in rec_dir.glob("ticks-*.npz"))
    assert tick_files == [f"ticks-{k:06d}.npz" for k in range(5)]
    assert not list(rec_dir.glob("*.tmp"))

    r = read_recording(rec_dir)
    assert len(r) == 25
    assert r.header["note"] == "unit" and r.header["format"] == "tailctl-recording"
    assert r.ticks["tick"].tolist() == list(range(25))
    assert r.ticks["kpa"].shape == (25, 10) and r.ticks["kpa"][7, 3] == 107.0
    assert r.ticks["setpoint"][3].tolist() == [3.0 + k for k in range(10)]
    assert r.ticks["valves"].dtype == np.uint32 and r.ticks["valves"][19] == 1 << 19
    assert r.ticks["state"].dtype == np.uint8 and r.ticks["state"][5] == 5
    assert r.ticks["target"][4].tolist() == [4.0, -4.0]
    assert np.isnan(r.ticks["mocap"][1]).all() and r.ticks["mocap"][2].tolist() == [2.0, 4.0]
    assert np.all(np.diff(r.ticks["t"]) > 0)
    assert r.mocap["t"].shape == (5,) and r.mocap["yz"][2].tolist() == [10.0, 10.5]


def test_chunk_grows_when_ticks_come_faster_than_rate_hint(tmp_path):
    with Recorder(tmp_path / "r", chunk_s=1.0, rate_hz=10, format="npz") as rec:
        for i in range(200):  # 200 rows in 0.2 s: far beyond the 10 Hz capacity
            rec.tick_row(**_row(i, i * 0.001))
    r = read_recording(tmp_path / "r")
    assert r.ticks["tick"].tolist() == list(range(200))


def test_reader_ignores_tmp_and_reports_corrupt_chunk(tmp_path):
    with Recorder(tmp_path / "r", chunk_s=0.05, format="npz") as rec:
        for i in range(10):
            rec.tick_row(**_row(i, i * 0.02))
    d = tmp_path / "r"
    n = len(read_recording(d))
    (d / "ticks-000099.npz.tmp").write_bytes(b"half a zip")
    assert len(read_recording(d)) == n
    (d / "ticks-000100.npz").write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match=r"ticks-000100\.npz"):
        read_recording(d)


def test_refuses_to_overwrite_and_rejects_foreign_header(tmp_path):
    for fmt in ("npz", "mcap"):
        Recorder(tmp_path / fmt, format=fmt).close()
        for other in ("npz", "mcap"):
            with pytest.raises(FileExistsError):
                Recorder(tmp_path / fmt, format=other)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "header.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(RecordingError, match="not a tailctl-recording"):
        read_recording(tmp_path / "x")


def test_writer_failure_is_kept_not_raised(tmp_path):
    rec = Recorder(tmp_path / "r", chunk_s=0.02, format="npz")
    (tmp_path / "r" / "ticks-000001.npz").mkdir()  # the rename onto it fails
    for i in range(5):
        rec.tick_row(**_row(i, i * 0.02))
    rec.close()
    assert isinstance(rec.error, OSError)
    assert rec.chunks_written == 1
