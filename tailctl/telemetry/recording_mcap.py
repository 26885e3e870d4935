"""Recording format 2: one MCAP file (``recording.mcap``) with the channels of
`tailctl.telemetry.channels`, the header as MCAP metadata (and the config as an attachment),
one chunk per recorder chunk, each fsynced (see `tailctl.telemetry.mcap`).

Foxglove, PlotJuggler and the reference ``mcap`` reader open it. A file a crash cut short
has no summary: readers that walk it front to back (`read_mcap_recording` here;
``mcap.reader.NonSeekingReader`` of the reference library) get every complete chunk, and
`tailctl recording repair` (`tailctl.telemetry.mcap_repair`) gives it back its summary for
the indexed ones (Foxglove's).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tailctl import __version__
from tailctl.telemetry import channels
from tailctl.telemetry.mcap import McapError, McapWriter, read_mcap
from tailctl.telemetry.recording import (
    FORMAT,
    MCAP_TICK_COLUMNS,
    MOCAP_COLUMNS,
    Recording,
    RecordingError,
    as_arrays,
)

FILE_NAME = "recording.mcap"
FORMAT_VERSION = 2
METADATA_NAME = "tailctl-recording"
CHANNEL_IDS = {spec.topic: spec.id for spec in channels.channel_specs()}


def mcap_file(path: str | Path) -> Path | None:
    """The MCAP file of a recording given as the file or its folder; None if neither."""
    p = Path(path)
    if p.suffix == ".mcap" and p.is_file():
        return p
    return p / FILE_NAME if (p / FILE_NAME).is_file() else None


class McapSink:
    """Writes recorder chunks into one MCAP file (the recorder's writer thread calls it)."""

    def __init__(self, path: Path, header: Mapping[str, Any]) -> None:
        self.path = path
        self.clock = channels.Clock(header["started_wall"], header["started_monotonic"])
        self.writer = McapWriter(path, channels.channel_specs(), f"tailctl {__version__}")
        entries = {k: json.dumps(v, sort_keys=True, default=str) for k, v in header.items()}
        self.writer.metadata(METADATA_NAME, entries)
        if "config" in header:
            text = yaml.safe_dump(header["config"], sort_keys=False).encode()
            self.writer.attachment("config.yaml", "application/yaml", text, time.time_ns())

    def _messages(
        self, ticks: Mapping[str, np.ndarray], mocap: Mapping[str, np.ndarray]
    ) -> Iterator[tuple[int, int, bytes]]:
        ns = self.clock.ns
        for i in range(len(ticks["t"]) if ticks else 0):
            row = {name: col[i] for name, col in ticks.items()}
            stamp, text = ns(float(row["t"])), channels.stamp_text(row)
            for topic in channels.TICK_TOPICS:
                yield CHANNEL_IDS[topic.topic], stamp, channels.encode(topic, row, text)
        mocap_id = CHANNEL_IDS[channels.MOCAP_TOPIC.topic]
        for i in range(len(mocap["t"]) if mocap else 0):
            row = {"t": mocap["t"][i], "yz": mocap["yz"][i]}
            yield mocap_id, ns(float(row["t"])), channels.encode(channels.MOCAP_TOPIC, row)

    def write(self, ticks: Mapping[str, np.ndarray], mocap: Mapping[str, np.ndarray]) -> int:
        """One MCAP chunk holding these rows, durable on return; the number of files (1)."""
        self.writer.write_chunk(self._messages(ticks, mocap))
        return 1

    def close(self) -> None:
        self.writer.close()


def read_mcap_recording(path: str | Path) -> Recording:
    """A format-2 recording (the file or its folder) → `Recording`, truncated or not."""
    p = mcap_file(path)
    if p is None:
        raise RecordingError(f"{path}: no {FILE_NAME}")
    try:
        contents = read_mcap(p)
    except (OSError, McapError) as exc:
        raise RecordingError(f"{p}: {exc}") from exc
    raw = contents.metadata.get(METADATA_NAME)
    if raw is None:
        raise RecordingError(f"{p}: no {METADATA_NAME} metadata: not a tailctl recording")
    header = {k: json.loads(v) for k, v in raw.items()}
    if header.get("format") != FORMAT:
        raise RecordingError(f"{p}: not a {FORMAT} header")
    by_topic = contents.by_topic()
    ticks: channels.Columns = {}
    lengths = set()
    try:
        for topic in channels.TICK_TOPICS:
            found = [data for _ns, data in by_topic.get(topic.topic, [])]
            lengths.add(len(found))
            ticks.update(channels.decode(topic, found, str(p)))
        mocap_found = [data for _ns, data in by_topic.get(channels.MOCAP_TOPIC.topic, [])]
        mocap = channels.decode(channels.MOCAP_TOPIC, mocap_found, str(p))
    except ValueError as exc:
        raise RecordingError(str(exc)) from exc
    if len(lengths) > 1:
        raise RecordingError(f"{p}: tick topics hold different numbers of messages {lengths}")
    return Recording(
        header=header,
        ticks=as_arrays(ticks, MCAP_TICK_COLUMNS),
        mocap=as_arrays(mocap, MOCAP_COLUMNS),
        truncated=contents.truncated,
    )


def convert(recording: Recording, out: str | Path, chunk_s: float = 1.0) -> Path:
    """Write a read-back recording (e.g. format 1) as a format-2 MCAP file ``out``.

    Columns format 1 did not record (FK estimate, reason, loop counters) are written as
    null; the data set built from either file is the same."""
    header = {**recording.header, "version": FORMAT_VERSION}
    ticks = {**_missing(len(recording)), **recording.ticks}
    sink = McapSink(Path(out), header)
    t, mt = ticks["t"], recording.mocap["t"]
    if len(t):
        row_chunk = np.floor((t - t[0]) / chunk_s).astype(np.int64)
        last = int(row_chunk[-1])
        sample_chunk = np.clip(np.floor((mt - t[0]) / chunk_s), 0, last).astype(np.int64)
        for k in np.unique(row_chunk):
            rows, samples = row_chunk == k, sample_chunk == k
            sink.write(
                {name: col[rows] for name, col in ticks.items()},
                {name: col[samples] for name, col in recording.mocap.items()},
            )
    sink.close()
    return Path(out)


def _missing(n: int) -> dict[str, np.ndarray]:
    out = {}
    for name, (dtype, shape) in channels.EXTRA_COLUMNS.items():
        fill: Any = "" if dtype == "object" else np.nan
        out[name] = np.full((n, *shape), fill, dtype=dtype)
    return out
