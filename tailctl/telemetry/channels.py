"""The typed channels a lab watches and records: one table used by the live view (Foxglove
WebSocket) and by MCAP recordings, so both carry the same topics with the same JSON schemas.

A *row* is what the tick hands off: the recorder's columns (``t`` monotonic s, ``tick``,
``kpa[10]``, ``setpoint[10]``, ``valves`` bits, ``target``, ``state``, ``mocap`` (last sample
the tick saw), ``estimate`` (FK), ``reason``, ``lateness_us``, ``skipped``, ``net_drops``,
``telemetry_drops``). Each tick topic turns a row into one JSON message; ``/tail/mocap``
carries each mocap sample at its arrival. NaN (no value) is JSON ``null``. `decode` is the
inverse, so a recording read back gives the same columns bit for bit (floats go through
``repr``, which round-trips).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tailctl.net.protocol import STATE_NAMES
from tailctl.telemetry.mcap import ChannelSpec

N_CHANNELS = 10
Row = Mapping[str, Any]
Columns = dict[str, list[Any]]

#: Columns beyond the format-1 ones (`tailctl.telemetry.recorder.TICK_COLUMNS`).
EXTRA_COLUMNS: dict[str, tuple[str, tuple[int, ...]]] = {
    "estimate": ("float64", (2,)),
    "reason": ("object", ()),
    "lateness_us": ("float64", ()),
    "skipped": ("float64", ()),
    "net_drops": ("float64", ()),
    "telemetry_drops": ("float64", ()),
}


def _num(value: Any) -> float | None:
    v = float(value)
    return v if math.isfinite(v) else None


def _count(value: Any) -> int | None:
    v = float(value)
    return int(v) if math.isfinite(v) else None


def _nums(values: Any) -> list[float | None]:
    a = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
    if all(map(math.isfinite, a)):  # the common case, and the cheap one
        return a
    return [v if math.isfinite(v) else None for v in a]


def _point(p: Any) -> dict[str, float | None]:
    return {"y": _num(p[0]), "z": _num(p[1])}


def _back(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _unpoint(p: Mapping[str, Any]) -> tuple[float, float]:
    return (_back(p["y"]), _back(p["z"]))


def _drive(bits: int) -> list[int]:
    """Per channel: +1 inflate open, −1 deflate open, 0 both shut (plots as a step trace)."""
    inflate, deflate = bits, bits >> N_CHANNELS
    return [(inflate >> k & 1) - (deflate >> k & 1) for k in range(N_CHANNELS)]


# One plain type a field (the simplest JSON Schema for viewers to map); no value = null.
NUM = {"type": "number"}
INT = {"type": "integer"}
POINT = {"type": "object", "properties": {"y": NUM, "z": NUM}}
STAMP = {"t": {"type": "number", "description": "daemon monotonic clock, s"}, "tick": INT}


def _array(items: dict[str, Any], what: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "minItems": 10, "maxItems": 10, "description": what}


@dataclass(frozen=True)
class Topic:
    """One channel: topic, schema and the row ↔ message mapping."""

    topic: str
    schema_name: str
    properties: dict[str, Any]
    encode: Callable[[Row], dict[str, Any]]
    decode: Callable[[Mapping[str, Any], Columns], None]

    def schema(self) -> str:
        return json.dumps({"type": "object", "properties": self.properties}, sort_keys=True)


def _stamp(row: Row) -> dict[str, Any]:
    return {"t": float(row["t"]), "tick": int(row["tick"])}


def _put(cols: Columns, **values: Any) -> None:
    for name, value in values.items():
        cols.setdefault(name, []).append(value)


TICK_TOPICS: tuple[Topic, ...] = (
    Topic(
        "/tail/pressure",
        "tailctl.Pressure",
        {**STAMP, "kpa": _array(NUM, "measured chamber pressure, kPa abs")},
        lambda r: {**_stamp(r), "kpa": _nums(r["kpa"])},
        lambda m, c: _put(c, t=m["t"], tick=m["tick"], kpa=[_back(v) for v in m["kpa"]]),
    ),
    Topic(
        "/tail/setpoint",
        "tailctl.Setpoint",
        {**STAMP, "kpa": _array(NUM, "set-point, kPa abs (null = none)")},
        lambda r: {**_stamp(r), "kpa": _nums(r["setpoint"])},
        lambda m, c: _put(c, setpoint=[_back(v) for v in m["kpa"]]),
    ),
    Topic(
        "/tail/valves",
        "tailctl.Valves",
        {
            **STAMP,
            "bits": {**INT, "description": "bit k inflate k open, bit 10+k deflate k open"},
            "drive": _array(INT, "+1 inflate open, -1 deflate open, 0 shut"),
        },
        lambda r: {**_stamp(r), "bits": int(r["valves"]), "drive": _drive(int(r["valves"]))},
        lambda m, c: _put(c, valves=m["bits"]),
    ),
    Topic(
        "/tail/target",
        "tailctl.Target",
        {**STAMP, "y": NUM, "z": NUM},
        lambda r: {**_stamp(r), **_point(r["target"])},
        lambda m, c: _put(c, target=_unpoint(m)),
    ),
    Topic(
        "/tail/tip",
        "tailctl.Tip",
        {**STAMP, "estimate": POINT, "mocap": POINT},
        lambda r: {**_stamp(r), "estimate": _point(r["estimate"]), "mocap": _point(r["mocap"])},
        lambda m, c: _put(c, estimate=_unpoint(m["estimate"]), mocap=_unpoint(m["mocap"])),
    ),
    Topic(
        "/tail/state",
        "tailctl.State",
        {**STAMP, "state": INT, "name": {"type": "string"}, "reason": {"type": "string"}},
        lambda r: {
            **_stamp(r),
            "state": int(r["state"]),
            "name": STATE_NAMES[int(r["state"])],
            "reason": str(r["reason"]),
        },
        lambda m, c: _put(c, state=m["state"], reason=m["reason"]),
    ),
    Topic(
        "/tail/loop",
        "tailctl.Loop",
        {**STAMP, "lateness_us": NUM, "skipped": INT},
        lambda r: {
            **_stamp(r),
            "lateness_us": _num(r["lateness_us"]),
            "skipped": _count(r["skipped"]),
        },
        lambda m, c: _put(c, lateness_us=_back(m["lateness_us"]), skipped=_back(m["skipped"])),
    ),
    Topic(
        "/tail/drops",
        "tailctl.Drops",
        {**STAMP, "net": INT, "telemetry": INT},
        lambda r: {
            **_stamp(r),
            "net": _count(r["net_drops"]),
            "telemetry": _count(r["telemetry_drops"]),
        },
        lambda m, c: _put(c, net_drops=_back(m["net"]), telemetry_drops=_back(m["telemetry"])),
    ),
)

MOCAP_TOPIC = Topic(
    "/tail/mocap",
    "tailctl.Mocap",
    {"t": STAMP["t"], "y": NUM, "z": NUM},
    lambda r: {"t": float(r["t"]), **_point(r["yz"])},
    lambda m, c: _put(c, t=m["t"], yz=_unpoint(m)),
)

TOPICS: tuple[Topic, ...] = (*TICK_TOPICS, MOCAP_TOPIC)


def channel_specs() -> list[ChannelSpec]:
    """MCAP / WebSocket channel ids 1…n in table order."""
    return [
        ChannelSpec(i, t.topic, t.schema_name, t.schema()) for i, t in enumerate(TOPICS, start=1)
    ]


def encode(topic: Topic, row: Row) -> bytes:
    return json.dumps(topic.encode(row), separators=(",", ":")).encode()


class Clock:
    """Monotonic seconds → wall-clock nanoseconds (MCAP log time, Foxglove timestamps)."""

    def __init__(self, wall_s: float, monotonic_s: float) -> None:
        self.wall_s, self.monotonic_s = wall_s, monotonic_s

    def ns(self, t: float) -> int:
        return max(0, round((self.wall_s + (t - self.monotonic_s)) * 1e9))


def decode(topic: Topic, messages: list[bytes], where: str) -> Columns:
    """Messages of one topic → column lists; a message that does not fit is an error."""
    cols: Columns = {}
    for i, data in enumerate(messages):
        try:
            topic.decode(json.loads(data), cols)
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"{where}: {topic.topic} message {i} does not fit ({exc})") from exc
    return cols
