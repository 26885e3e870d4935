"""What a recording holds, whatever its file format: the column layout and the read-back
`Recording`. Format 1 is a folder of NPZ chunks (`tailctl.telemetry.recorder`), format 2 one
MCAP file (`tailctl.telemetry.recording_mcap`); both read back to the same columns."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tailctl.telemetry.channels import EXTRA_COLUMNS

FORMAT = "tailctl-recording"
N_CHANNELS = 10
Spec = Mapping[str, tuple[str, tuple[int, ...]]]

#: The format-1 tick columns (every format has them).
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
#: Format 2 (MCAP) also records the FK estimate, the state's reason and the loop's counters.
MCAP_TICK_COLUMNS: dict[str, tuple[str, tuple[int, ...]]] = {**TICK_COLUMNS, **EXTRA_COLUMNS}
MOCAP_COLUMNS: dict[str, tuple[str, tuple[int, ...]]] = {
    "t": ("float64", ()),
    "yz": ("float64", (2,)),
}


class RecordingError(ValueError):
    """A recording that cannot be read back; the message names the file."""


@dataclass(frozen=True)
class Recording:
    """A recording read back: header plus the concatenated tick and mocap columns.

    ``truncated`` says why reading stopped before the file's proper end ("" = it had one):
    a recording cut short by a crash reads back up to its last complete chunk."""

    header: dict[str, Any]
    ticks: dict[str, np.ndarray]
    mocap: dict[str, np.ndarray]
    truncated: str = ""

    def __len__(self) -> int:
        return len(self.ticks["t"])


def as_arrays(parts: Mapping[str, Any], spec: Spec) -> dict[str, np.ndarray]:
    """Column lists (or lists of arrays to concatenate) → arrays of the spec's dtypes."""
    out = {}
    for name, (dtype, shape) in spec.items():
        values = parts.get(name)
        if values is None or len(values) == 0:
            out[name] = np.empty((0, *shape), dtype=dtype)
        elif isinstance(values[0], np.ndarray) and values[0].shape[1:] == shape:
            out[name] = np.concatenate(values).astype(dtype, copy=False)
        else:
            out[name] = np.asarray(values, dtype=dtype).reshape((-1, *shape))
    return out
