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


def _f(value: Any) -> str:
    """One JSON number (``repr`` round-trips a float exactly), or null."""
    v = float(value)
    return repr(v) if math.isfinite(v) else "null"


def _count(value: Any) -> str:
    v = float(value)
    return str(int(v)) if math.isfinite(v) else "null"


def _fs(values: Any) -> str:
    a = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
    if all(map(math.isfinite, a)):  # the common case, and the cheap one
        return "[" + ",".join(map(repr, a)) + "]"
    return "[" + ",".join(repr(v) if math.isfinite(v) else "null" for v in a) + "]"


def _point(p: Any) -> str:
    return f'{{"y":{_f(p[0])},"z":{_f(p[1])}}}'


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
    # The JSON text from the row and its `stamp_text` (made once a row, not once a topic),
    # formatted directly: the live view's hot path.
    encode: Callable[[Row, str], str]
    decode: Callable[[Mapping[str, Any], Columns], None]
    ticked: bool = True  # a tick's row (with ``tick``); False: a mocap sample at its arrival

    def schema(self) -> str:
        return json.dumps({"type": "object", "properties": self.properties}, sort_keys=True)


def stamp_text(row: Row) -> str:
    """The ``t`` and ``tick`` fields every tick topic starts with."""
    return f'"t":{float(row["t"])!r},"tick":{int(row["tick"])}'


def _valves(row: Row, stamp: str) -> str:
    bits = int(row["valves"])
    return f'{{{stamp},"bits":{bits},"drive":[{",".join(map(str, _drive(bits)))}]}}'


def _state(row: Row, stamp: str) -> str:
    state = int(row["state"])
    name, reason = STATE_NAMES[state], json.dumps(str(row["reason"]))
    return f'{{{stamp},"state":{state},"name":"{name}","reason":{reason}}}'


def _put(cols: Columns, **values: Any) -> None:
    for name, value in values.items():
        cols.setdefault(name, []).append(value)


TICK_TOPICS: tuple[Topic, ...] = (
    Topic(
        "/tail/pressure",
        "tailctl.Pressure",
        {**STAMP, "kpa": _array(NUM, "measured chamber pressure, kPa abs")},
        lambda r, s: f'{{{s},"kpa":{_fs(r["kpa"])}}}',
        lambda m, c: _put(c, t=m["t"], tick=m["tick"], kpa=[_back(v) for v in m["kpa"]]),
    ),
    Topic(
        "/tail/setpoint",
        "tailctl.Setpoint",
        {**STAMP, "kpa": _array(NUM, "set-point, kPa abs (null = none)")},
        lambda r, s: f'{{{s},"kpa":{_fs(r["setpoint"])}}}',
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
        _valves,
        lambda m, c: _put(c, valves=m["bits"]),
    ),
    Topic(
        "/tail/target",
        "tailctl.Target",
        {**STAMP, "y": NUM, "z": NUM},
        lambda r, s: f'{{{s},"y":{_f(r["target"][0])},"z":{_f(r["target"][1])}}}',
        lambda m, c: _put(c, target=_unpoint(m)),
    ),
    Topic(
        "/tail/tip",
        "tailctl.Tip",
        {**STAMP, "estimate": POINT, "mocap": POINT},
        lambda r, s: f'{{{s},"estimate":{_point(r["estimate"])},"mocap":{_point(r["mocap"])}}}',
        lambda m, c: _put(c, estimate=_unpoint(m["estimate"]), mocap=_unpoint(m["mocap"])),
    ),
    Topic(
        "/tail/state",
        "tailctl.State",
        {**STAMP, "state": INT, "name": {"type": "string"}, "reason": {"type": "string"}},
        _state,
        lambda m, c: _put(c, state=m["state"], reason=m["reason"]),
    ),
    Topic(
        "/tail/loop",
        "tailctl.Loop",
        {**STAMP, "lateness_us": NUM, "skipped": INT},
        lambda r, s: (
            f'{{{s},"lateness_us":{_f(r["lateness_us"])},"skipped":{_count(r["skipped"])}}}'
        ),
        lambda m, c: _put(c, lateness_us=_back(m["lateness_us"]), skipped=_back(m["skipped"])),
    ),
    Topic(
        "/tail/drops",
        "tailctl.Drops",
        {**STAMP, "net": INT, "telemetry": INT},
        lambda r, s: (
            f'{{{s},"net":{_count(r["net_drops"])},"telemetry":{_count(r["telemetry_drops"])}}}'
        ),
        lambda m, c: _put(c, net_drops=_back(m["net"]), telemetry_drops=_back(m["telemetry"])),
    ),
)

MOCAP_TOPIC = Topic(
    "/tail/mocap",
    "tailctl.Mocap",
    {"t": STAMP["t"], "y": NUM, "z": NUM},
    lambda r, _: f'{{"t":{float(r["t"])!r},"y":{_f(r["yz"][0])},"z":{_f(r["yz"][1])}}}',
    lambda m, c: _put(c, t=m["t"], yz=_unpoint(m)),
    ticked=False,
)

TOPICS: tuple[Topic, ...] = (*TICK_TOPICS, MOCAP_TOPIC)


def channel_specs() -> list[ChannelSpec]:
    """MCAP / WebSocket channel ids 1…n in table order."""
    return [
        ChannelSpec(i, t.topic, t.schema_name, t.schema()) for i, t in enumerate(TOPICS, start=1)
    ]


def encode(topic: Topic, row: Row, stamp: str | None = None) -> bytes:
    """One message; ``stamp`` is the row's `stamp_text` when the caller has it already."""
    if stamp is None:
        stamp = stamp_text(row) if topic.ticked else ""
    return topic.encode(row, stamp).encode()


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
