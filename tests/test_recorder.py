"""The recorder's format-1 chunk files round-trip, seal by time, and survive a partial write
(format 2, MCAP, is tested in test_recording_mcap.py); on a full or small disk it stops with
one warning, and retention keeps its folder under the cap over a simulated day."""

from __future__ import annotations

import errno
import json
import os
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from structlog.testing import capture_logs

from tailctl.cli import main
from tailctl.telemetry.recorder import Recorder, RecordingError, is_recording, read_recording
from tailctl.telemetry.retention import MB, DiskError, DiskGuard, Policy, disk_bytes


def wait_for(condition: Callable[[], bool]) -> None:
    """Until the writer thread got there (no fixed sleeps)."""
    deadline = time.monotonic() + 60.0
    while not condition():
        assert time.monotonic() < deadline, "the writer never got there"
        time.sleep(0.002)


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


# ------------------------------------------------------------- disk: full, margin, retention


def _fill_towards_dev_full(rec_dir: Path, chunk: int) -> None:
    """From format-1 chunk ``chunk`` on, the temp file a chunk is written to is /dev/full,
    whose every write fails with the kernel's own ENOSPC: a disk that is full."""
    for k in range(chunk, chunk + 50):
        (rec_dir / f"ticks-{k:06d}.npz.tmp").symlink_to("/dev/full")


def test_a_full_disk_stops_the_recorder_with_one_warning(tmp_path):
    rec = Recorder(tmp_path / "r", chunk_s=0.1, rate_hz=50, format="npz")
    _fill_towards_dev_full(tmp_path / "r", 2)
    with capture_logs() as logs:
        for i in range(100):  # 2 s: 20 chunks, 18 of them onto the full disk
            rec.tick_row(**_row(i, i * 0.02))
        rec.close()
    assert isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
    assert (rec.state, rec.chunks_written) == ("stopped", 2)
    stopped = [e for e in logs if e["event"] == "recorder.stopped"]
    assert stopped == [
        {
            "event": "recorder.stopped",
            "log_level": "warning",
            "reason": "[Errno 28] No space left on device",
            "path": str(tmp_path / "r"),
        }
    ]
    assert len(read_recording(tmp_path / "r").ticks["t"]) == 10  # what came before is kept


def _small_partition(root: Path, size_mb: float):
    """A statvfs stand-in: a partition of ``size_mb`` holding only ``root``'s files."""
    return lambda _path: int(size_mb * MB) - disk_bytes(root)


def test_a_disk_below_the_margin_stops_recording_before_it_is_full(tmp_path):
    root = tmp_path / "recordings"
    policy = Policy(min_free_bytes=MB)  # 1 MB margin on a 1.5 MB partition
    disk = DiskGuard(root, policy, is_recording, free=_small_partition(root, 1.5))
    disk.check_start()
    with capture_logs() as logs:
        rec = Recorder(root / "run", chunk_s=1.0, rate_hz=50, format="mcap", disk=disk)
        i = 0
        while rec.error is None and i < 50 * 600:  # at most 10 simulated minutes
            rec.tick_row(**_row(i, i * 0.02))
            i += 1
            if i % 50 == 0:
                wait_for(lambda i=i: rec.error is not None or rec.chunks_written >= i // 50 - 1)
        for j in range(i, i + 200):  # the tick goes on calling it, untouched
            rec.tick_row(**_row(j, j * 0.02))
        rec.close()
    assert isinstance(rec.error, DiskError) and rec.state == "stopped"
    assert disk.free_bytes is not None and 0 < disk.free_bytes < MB
    assert str(rec.error) == (
        f"{root}: {disk.free_bytes / MB:.1f} MB free, need 1.0 MB (recorder.min_free_mb)"
    )
    assert [e["event"] for e in logs].count("recorder.stopped") == 1
    assert len(read_recording(root / "run").ticks["t"]) == 50 * rec.chunks_written


def test_start_up_refuses_a_disk_below_the_margin(tmp_path, capsys):
    cfg = tmp_path / "rec.yaml"
    cfg.write_text(
        f"recorder: {{enabled: true, dir: {tmp_path / 'recordings'}, min_free_mb: 1000000}}\n"
    )
    assert main(["run", "--mock", "-c", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert re.fullmatch(
        rf"tailctl: config error: recorder\.min_free_mb: {tmp_path / 'recordings'}: "
        r"\d+\.\d MB free, need 1000000\.0 MB\n",
        err,
    ), err


def test_retention_keeps_the_dir_under_its_cap_over_a_simulated_day(tmp_path):
    """A day at one row every 5 s in 1-minute chunks (1441 chunks, ≈ 19 MB): hourly
    segments, the oldest deleted first and never the current one."""
    root, cap = tmp_path / "recordings", 8 * MB
    seen: list[int] = []

    def partition(path: Path) -> int:  # called after each chunk's retention, in the writer
        seen.append(disk_bytes(root))
        return 10**12

    disk = DiskGuard(root, Policy(max_bytes=cap), is_recording, free=partition)
    disk.check_start()
    first = root / "run"
    with Recorder(
        first, chunk_s=60.0, rate_hz=0.2, format="mcap", disk=disk, segment_s=3600.0
    ) as rec:
        for i in range(86_400 // 5 + 1):
            rec.tick_row(**_row(i, 5.0 * i))
            if i % 720 == 0:  # an hour: let the writer catch up so the queue stays short
                wait_for(lambda i=i: rec.chunks_written >= i // 12 - 1)
    assert rec.error is None and len(seen) == 1 + 1441  # start-up, then every chunk
    assert max(seen) <= cap and disk_bytes(root) <= cap
    assert disk.deleted > 0 and not first.exists() and rec.path.exists()
    kept = sorted((read_recording(p) for p in root.iterdir()), key=lambda r: r.ticks["t"][0])
    segments = [r.header.get("segment", 0) for r in kept]
    assert rec.segments == 24 and segments == list(range(24 - len(kept), 24))  # the newest
    assert [len(r.ticks["t"]) for r in kept[:-1]] == [720] * (len(kept) - 1)  # an hour each
    t = np.concatenate([r.ticks["t"] for r in kept])
    assert t[-1] == 86_400.0 and np.all(np.diff(t) == 5.0)  # nothing lost between them


def test_a_segment_is_split_at_an_eighth_of_the_cap(tmp_path):
    root = tmp_path / "recordings"
    disk = DiskGuard(root, Policy(max_bytes=MB), is_recording)
    with Recorder(root / "run", chunk_s=1.0, rate_hz=50, disk=disk, segment_s=3600.0) as rec:
        for i in range(50 * 120):  # two minutes: far from an hour, several eighths of 1 MB
            rec.tick_row(**_row(i, i * 0.02))
    assert rec.error is None and rec.segments > 2 and disk_bytes(root) <= MB
    assert all(disk_bytes(p) <= MB / 8 + 64 * 1024 for p in root.iterdir())  # + one chunk


def test_retention_by_count_and_age_at_start_up(tmp_path):
    root = tmp_path / "recordings"
    for k in range(5):
        with Recorder(root / f"r{k}", chunk_s=0.1, format="npz") as rec:
            rec.tick_row(**_row(k, 0.0))
        age = (5 - k) * 86_400.0  # r0 last written 5 days ago … r4 one day ago
        for f in (root / f"r{k}").iterdir():
            os.utime(f, (time.time() - age, time.time() - age))
    (root / "notes.txt").write_text("not a recording: never deleted")
    DiskGuard(root, Policy(keep_s=3.5 * 86_400), is_recording).check_start()
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt", "r2", "r3", "r4"]
    DiskGuard(root, Policy(keep_count=2), is_recording).check_start()
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt", "r3", "r4"]
