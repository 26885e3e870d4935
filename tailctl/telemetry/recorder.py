"""Crash-safe recording of every tick (and every mocap sample) in ~1 s chunks.

A recording is a directory. Format 2 (the default, ``recorder.format: mcap``) holds one
``recording.mcap`` (`tailctl.telemetry.recording_mcap`: Foxglove and the ``mcap`` tools open
it). Format 1 (``npz``, what older recordings are, still written on request)::

    header.json          what was recorded: format version, columns, rate, state names,
                         wall-clock ↔ monotonic anchor, anything the caller adds (config…)
    ticks-000000.npz     t float64 [n] (monotonic s), tick int64 [n], kpa float64 [n,10],
                         setpoint float64 [n,10], valves uint32 [n] (bit k inflate k open,
                         bit 10+k deflate k open), target float64 [n,2] (y, z mm; NaN = none),
                         state uint8 [n], mocap float64 [n,2] (last mocap sample; NaN = none)
    mocap-000000.npz     t float64 [m] (monotonic s at arrival), yz float64 [m,2] mm

Why chunks: a daemon killed with SIGKILL (or a power cut) loses only the rows not yet sealed,
at most one chunk (``chunk_s``, default 1 s). Format 1 writes a chunk to ``*.tmp``, flushes,
fsyncs and renames it, so a file with the final name is always complete (readers ignore
``*.tmp``); format 2 appends the chunk to the MCAP file and fsyncs it before the next. The
tick only copies a row into a preallocated buffer; a background thread encodes and writes,
so recording never delays a valve write.

On a long run, a `DiskGuard` (`tailctl.telemetry.retention`) bounds what recordings take: at
each chunk boundary, in the writer thread, old recordings are deleted and the free space is
read; the recording is split into segments (each a complete recording in a folder beside the
first) every ``segment_s`` of recorded time or at the guard's `segment_bytes`. A recorder that
stops (disk full, the free space below the margin, any write error) logs one warning,
``recorder.stopped`` with the reason and the path, and `state` says ``stopped``.

`read_recording(path)` reads either format back into one `Recording`.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from tailctl.telemetry.recording import (
    FORMAT,
    MCAP_TICK_COLUMNS,
    MOCAP_COLUMNS,
    TICK_COLUMNS,
    Recording,
    RecordingError,
    Spec,
    as_arrays,
)
from tailctl.telemetry.recording_mcap import FORMAT_VERSION as MCAP_VERSION
from tailctl.telemetry.recording_mcap import McapSink, mcap_file, read_mcap_recording
from tailctl.telemetry.retention import DiskError, DiskGuard

log = structlog.get_logger("tailctl.recorder")

__all__ = ["FORMATS", "Recorder", "Recording", "RecordingError", "is_recording", "read_recording"]

FORMAT_VERSION = 1
FORMATS = ("mcap", "npz")
NO_POINT = (np.nan, np.nan)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Any) -> None:
    """Write ``path`` through ``write(fileobj)`` into a temp file, fsync, rename, fsync dir;
    a write that fails leaves no temp file behind."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class _Columns:
    """Preallocated column buffers for one chunk; grows by doubling if a chunk runs long."""

    def __init__(self, spec: Spec, capacity: int) -> None:
        self.spec = spec
        self.n = 0
        self.arrays = {
            name: np.empty((capacity, *shape), dtype=dtype) for name, (dtype, shape) in spec.items()
        }

    def _grow(self) -> None:
        for name, arr in self.arrays.items():
            bigger = np.empty((2 * len(arr), *arr.shape[1:]), dtype=arr.dtype)
            bigger[: self.n] = arr[: self.n]
            self.arrays[name] = bigger

    def append(self, row: Mapping[str, Any]) -> None:
        if self.n == len(self.arrays["t"]):
            self._grow()
        i = self.n
        for name, arr in self.arrays.items():
            arr[i] = row[name]
        self.n = i + 1

    def take(self) -> dict[str, np.ndarray]:
        """The filled rows as fresh arrays; the buffer starts over."""
        out = {name: arr[: self.n].copy() for name, arr in self.arrays.items()}
        self.n = 0
        return out


class _NpzSink:
    """Format 1: each chunk as ``ticks-NNNNNN.npz`` / ``mocap-NNNNNN.npz``, written atomically."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.index = {"ticks": 0, "mocap": 0}
        self.bytes = 0  # on disk, for the retention's count of the recording being written

    def write(self, ticks: Mapping[str, np.ndarray], mocap: Mapping[str, np.ndarray]) -> int:
        written = 0
        for kind, arrays, spec in (("ticks", ticks, TICK_COLUMNS), ("mocap", mocap, MOCAP_COLUMNS)):
            if not arrays:
                continue
            name = f"{kind}-{self.index[kind]:06d}.npz"
            self.index[kind] += 1
            chosen = {k: arrays[k] for k in spec}
            write_atomic(self.path / name, lambda f, a=chosen: np.savez(f, **a))
            self.bytes += (self.path / name).stat().st_blocks * 512
            written += 1
        return written

    def close(self) -> None:
        """Every chunk is its own finished file: nothing to close."""


class Recorder:
    """Appends tick and mocap rows; seals a chunk every ``chunk_s`` of recorded time.

    ``tick_row`` and ``mocap_row`` are cheap (a copy into a buffer); sealing hands the arrays
    to a writer thread. ``close()`` seals what is left and waits for the writer. Errors in the
    writer (disk full…) stop recording, are kept in ``error``, logged once and do not reach
    the caller's control loop. ``format`` is ``"mcap"`` (format 2) or ``"npz"`` (format 1).
    ``disk`` bounds the disk use and ``segment_s`` (0 = never) splits a long recording; a
    segment is a new folder beside ``path``, so ``path`` is the one being written now.
    """

    def __init__(
        self,
        path: str | Path,
        header: Mapping[str, Any] | None = None,
        chunk_s: float = 1.0,
        rate_hz: float = 50.0,
        format: str = "mcap",
        *,
        disk: DiskGuard | None = None,
        segment_s: float = 0.0,
    ) -> None:
        if format not in FORMATS:
            raise ValueError(f"recording format {format!r} is not one of {FORMATS}")
        self.path = Path(path)
        self.chunk_s = chunk_s
        self.format = format
        self.disk = disk
        self.segment_s = segment_s
        self.path.mkdir(parents=True, exist_ok=True)
        if is_recording(self.path):
            raise FileExistsError(f"{self.path} already holds a recording")
        capacity = max(8, int(chunk_s * rate_hz * 1.25) + 1)
        tick_spec = MCAP_TICK_COLUMNS if format == "mcap" else TICK_COLUMNS
        self._ticks = _Columns(tick_spec, capacity)
        self._mocap = _Columns(MOCAP_COLUMNS, capacity)
        self._chunk_start: float | None = None
        self._queue: queue.Queue[tuple[dict, dict] | None] = queue.Queue()
        self.error: BaseException | None = None
        self.chunks_written = 0
        self.segments = 1
        self.closed = False
        self._segment_t: float | None = None  # recorded t the current segment began at
        self._header = {
            "format": FORMAT,
            "version": MCAP_VERSION if format == "mcap" else FORMAT_VERSION,
            "chunk_s": chunk_s,
            "rate_hz": rate_hz,
            "columns": {k: [d, list(s)] for k, (d, s) in tick_spec.items()},
            "mocap_columns": {k: [d, list(s)] for k, (d, s) in MOCAP_COLUMNS.items()},
            "started_wall": time.time(),
            "started_monotonic": time.monotonic(),
            **(header or {}),
        }
        self._sink = self._open_sink(self.path, self._header)
        self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._writer.start()

    def tick_row(
        self,
        t: float,
        tick: int,
        kpa: np.ndarray,
        setpoint: np.ndarray,
        valves: int,
        target: tuple[float, float] | np.ndarray,
        state: int,
        mocap: tuple[float, float] | np.ndarray,
        *,
        estimate: tuple[float, float] = NO_POINT,
        reason: str = "",
        lateness_us: float = np.nan,
        skipped: float = np.nan,
        net_drops: float = np.nan,
        telemetry_drops: float = np.nan,
    ) -> None:
        """One tick's row; the keyword columns are recorded by format 2 only."""
        if self.closed:
            return
        if self._chunk_start is None:
            self._chunk_start = t
        elif t - self._chunk_start >= self.chunk_s:
            self.seal()
            self._chunk_start = t
        self._ticks.append(
            {
                "t": t,
                "tick": tick,
                "kpa": kpa,
                "setpoint": setpoint,
                "valves": valves,
                "target": target,
                "state": state,
                "mocap": mocap,
                "estimate": estimate,
                "reason": reason,
                "lateness_us": lateness_us,
                "skipped": skipped,
                "net_drops": net_drops,
                "telemetry_drops": telemetry_drops,
            }
        )

    def mocap_row(self, t: float, yz: tuple[float, float] | np.ndarray) -> None:
        """A mocap sample with its own arrival time; sealed together with the tick chunk."""
        if not self.closed:
            self._mocap.append({"t": t, "yz": yz})

    @property
    def thread(self) -> threading.Thread:
        """The writer thread (the daemon schedules it beside the tick)."""
        return self._writer

    def seal(self) -> None:
        """Hand the buffered rows to the writer as the next chunk."""
        if self._ticks.n or self._mocap.n:
            ticks = self._ticks.take() if self._ticks.n else {}
            mocap = self._mocap.take() if self._mocap.n else {}
            self._queue.put((ticks, mocap))

    @property
    def state(self) -> str:
        """``recording``, ``stopped`` (an error ended it: see `error`) or ``closed``."""
        if self.error is not None:
            return "stopped"
        return "closed" if self.closed else "recording"

    def _open_sink(self, path: Path, header: Mapping[str, Any]) -> McapSink | _NpzSink:
        if self.format == "mcap":
            return McapSink(path / "recording.mcap", header)
        text = json.dumps(header, indent=2, sort_keys=True, default=str).encode()
        write_atomic(path / "header.json", lambda f: f.write(text))
        return _NpzSink(path)

    def _sink_bytes(self) -> int:
        sink = self._sink
        return sink.path.stat().st_blocks * 512 if isinstance(sink, McapSink) else sink.bytes

    def _stop(self, exc: BaseException) -> None:
        """Keep the first error and say so once: the journal must tell that recording ended."""
        if self.error is None:
            self.error = exc
            log.warning("recorder.stopped", reason=str(exc), path=str(self.path))

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                break
            if self.error is not None:
                continue
            try:
                self.chunks_written += self._sink.write(*item)
                self._chunk_boundary(item[0])
            except Exception as exc:  # disk full, or a row that cannot be encoded: kept
                self._stop(exc)
        try:
            self._sink.close()
        except Exception as exc:
            self._stop(exc)

    def _chunk_boundary(self, ticks: Mapping[str, np.ndarray]) -> None:
        """After a chunk is durable: a new segment if one is due, then the disk's bounds."""
        if ticks:
            t0, t1 = float(ticks["t"][0]), float(ticks["t"][-1])
            self._segment_t = t0 if self._segment_t is None else self._segment_t
            limit = None if self.disk is None else self.disk.segment_bytes
            due = self.segment_s > 0 and t1 - self._segment_t >= self.segment_s
            if due or (limit is not None and self._sink_bytes() >= limit):
                self._rotate(t1)
        if self.disk is not None:
            problem = self.disk.after_chunk(self.path, self._sink_bytes())
            if problem is not None:
                raise DiskError(problem)

    def _rotate(self, t: float) -> None:
        """Close this segment and go on in a new folder beside it, with its own header."""
        self._sink.close()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.path.parent / stamp
        n = 1
        while path.exists():
            path, n = self.path.parent / f"{stamp}-{n:03d}", n + 1
        path.mkdir()
        self._header = {
            **self._header,
            "started_wall": time.time(),
            "started_monotonic": time.monotonic(),
            "segment": self.segments,
            "previous_segment": self.path.name,
        }
        self.path, self._segment_t = path, t
        self._sink = self._open_sink(path, self._header)
        self.segments += 1

    def close(self) -> None:
        if self.closed:
            return
        self.seal()
        self.closed = True
        self._queue.put(None)
        self._writer.join()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_chunks(path: Path, prefix: str, spec: Spec) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {name: [] for name in spec}
    chunks = sorted(path.glob(f"{prefix}-*.npz"), key=lambda c: int(c.stem.split("-")[1]))
    for chunk in chunks:
        try:
            with np.load(chunk) as data:
                for name in spec:
                    parts[name].append(data[name])
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise RecordingError(f"{chunk}: unreadable chunk ({exc})") from exc
    return as_arrays(parts, spec)


def is_recording(path: str | Path) -> bool:
    """A folder holding a recording of either format (or a format-2 ``.mcap`` file)."""
    return (Path(path) / "header.json").is_file() or mcap_file(path) is not None


def read_recording(path: str | Path) -> Recording:
    """Read a recording of either format. Format 1: chunks still named ``*.tmp`` (cut off by
    a crash) are not part of it; format 2: a file cut short reads to its last whole chunk."""
    if mcap_file(path) is not None:
        return read_mcap_recording(path)
    p = Path(path)
    try:
        header = json.loads((p / "header.json").read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{p / 'header.json'}: {exc}") from exc
    if header.get("format") != FORMAT:
        raise RecordingError(f"{p / 'header.json'}: not a {FORMAT} header")
    return Recording(
        header=header,
        ticks=_read_chunks(p, "ticks", TICK_COLUMNS),
        mocap=_read_chunks(p, "mocap", MOCAP_COLUMNS),
    )
