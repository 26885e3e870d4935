"""Crash-safe recording of every tick (and every mocap sample) into ~1 s NPZ chunks.

A recording is a directory::

    header.json          what was recorded: format version, columns, rate, state names,
                         wall-clock ↔ monotonic anchor, anything the caller adds (config…)
    ticks-000000.npz     t float64 [n] (monotonic s), tick int64 [n], kpa float64 [n,10],
                         setpoint float64 [n,10], valves uint32 [n] (bit k inflate k open,
                         bit 10+k deflate k open), target float64 [n,2] (y, z mm; NaN = none),
                         state uint8 [n], mocap float64 [n,2] (last mocap sample; NaN = none)
    mocap-000000.npz     t float64 [m] (monotonic s at arrival), yz float64 [m,2] mm

Why chunks: a daemon killed with SIGKILL (or a power cut) loses only the rows not yet sealed,
at most one chunk (``chunk_s``, default 1 s). A chunk is written to ``*.tmp``, flushed,
fsynced and atomically renamed, so a file with the final name is always complete; readers
ignore ``*.tmp``. The tick only copies a row into a preallocated buffer; a background thread
does the file I/O, so recording never delays a valve write.

`read_recording(path)` concatenates the chunks back into one `Recording`.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "tailctl-recording"
FORMAT_VERSION = 1
N_CHANNELS = 10

TICK_COLUMNS: dict[str, tuple[str, tuple[int, ...]]] = {
    "t": ("float64", ()),
    "tick": ("int64", ()),
    "kpa": ("float64", (N_CHANNELS,)),
    "setpoint": ("float64", (N_CHANNELS,)),
    "valves": ("uint32", ()),
    "target": ("float64", (2,)),
    "state": ("uint8", ()),
    "mocap": ("float64", (2,)),
}
MOCAP_COLUMNS: dict[str, tuple[str, tuple[int, ...]]] = {
    "t": ("float64", ()),
    "yz": ("float64", (2,)),
}


class RecordingError(ValueError):
    """A recording directory that cannot be read back; the message names the file."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Any) -> None:
    """Write ``path`` through ``write(fileobj)`` into a temp file, fsync, rename, fsync dir."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class _Columns:
    """Preallocated column buffers for one chunk; grows by doubling if a chunk runs long."""

    def __init__(self, spec: Mapping[str, tuple[str, tuple[int, ...]]], capacity: int) -> None:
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


class Recorder:
    """Appends tick and mocap rows; seals a chunk every ``chunk_s`` of recorded time.

    ``tick_row`` and ``mocap_row`` are cheap (a copy into a buffer); sealing hands the arrays
    to a writer thread. ``close()`` seals what is left and waits for the writer. Errors in the
    writer (disk full…) stop recording, are kept in ``error`` and do not reach the caller's
    control loop.
    """

    def __init__(
        self,
        path: str | Path,
        header: Mapping[str, Any] | None = None,
        chunk_s: float = 1.0,
        rate_hz: float = 50.0,
    ) -> None:
        self.path = Path(path)
        self.chunk_s = chunk_s
        self.path.mkdir(parents=True, exist_ok=True)
        if (self.path / "header.json").exists():
            raise FileExistsError(f"{self.path} already holds a recording")
        capacity = max(8, int(chunk_s * rate_hz * 1.25) + 1)
        self._ticks = _Columns(TICK_COLUMNS, capacity)
        self._mocap = _Columns(MOCAP_COLUMNS, capacity)
        self._tick_chunk = 0
        self._mocap_chunk = 0
        self._chunk_start: float | None = None
        self._queue: queue.Queue[tuple[Path, dict[str, np.ndarray]] | None] = queue.Queue()
        self.error: BaseException | None = None
        self.chunks_written = 0
        self.closed = False
        full_header = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "chunk_s": chunk_s,
            "rate_hz": rate_hz,
            "columns": {k: [d, list(s)] for k, (d, s) in TICK_COLUMNS.items()},
            "mocap_columns": {k: [d, list(s)] for k, (d, s) in MOCAP_COLUMNS.items()},
            "started_wall": time.time(),
            "started_monotonic": time.monotonic(),
            **(header or {}),
        }
        text = json.dumps(full_header, indent=2, sort_keys=True, default=str).encode()
        write_atomic(self.path / "header.json", lambda f: f.write(text))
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
    ) -> None:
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
            }
        )

    def mocap_row(self, t: float, yz: tuple[float, float] | np.ndarray) -> None:
        """A mocap sample with its own arrival time; sealed together with the tick chunk."""
        if not self.closed:
            self._mocap.append({"t": t, "yz": yz})

    def seal(self) -> None:
        """Hand the buffered rows to the writer as the next chunk files."""
        if self._ticks.n:
            name = f"ticks-{self._tick_chunk:06d}.npz"
            self._tick_chunk += 1
            self._queue.put((self.path / name, self._ticks.take()))
        if self._mocap.n:
            name = f"mocap-{self._mocap_chunk:06d}.npz"
            self._mocap_chunk += 1
            self._queue.put((self.path / name, self._mocap.take()))

    def _write_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.error is not None:
                continue
            path, arrays = item
            try:
                write_atomic(path, lambda f, a=arrays: np.savez(f, **a))
                self.chunks_written += 1
            except OSError as exc:
                self.error = exc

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


@dataclass(frozen=True)
class Recording:
    """A recording read back: header plus the concatenated tick and mocap columns."""

    header: dict[str, Any]
    ticks: dict[str, np.ndarray]
    mocap: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.ticks["t"])


def _read_chunks(
    path: Path, prefix: str, spec: Mapping[str, tuple[str, tuple[int, ...]]]
) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {name: [] for name in spec}
    chunks = sorted(path.glob(f"{prefix}-*.npz"), key=lambda c: int(c.stem.split("-")[1]))
    for chunk in chunks:
        try:
            with np.load(chunk) as data:
                for name in spec:
                    parts[name].append(data[name])
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise RecordingError(f"{chunk}: unreadable chunk ({exc})") from exc
    out = {}
    for name, (dtype, shape) in spec.items():
        if parts[name]:
            out[name] = np.concatenate(parts[name])
        else:
            out[name] = np.empty((0, *shape), dtype=dtype)
    return out


def read_recording(path: str | Path) -> Recording:
    """Read a recording directory; chunks still named ``*.tmp`` (cut off by a crash) are
    not part of it."""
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
